"""What the end-to-end tests of recipes/vfo_offline.py share: tiny settings and the recipe run in
a subprocess (their expert directory is ``tests/conftest.py``'s ``tiny_experts``)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "vfo_offline.py"
TINY = [
    "data.expert_episodes=3", "data.background_episodes=3", "data.bc_steps=20", "data.num_envs=3",
    "network.num_cells=[16,16]", "discriminator.num_cells=[16]", "discriminator.steps=10",
    "optim.batch_size=32", "eval.episodes=2", "eval.final_episodes=2", "eval.num_envs=2",
    "logger.log_every=5", "checkpoint.every=10",
]


def run(tmp_path, expert_dir, *overrides, out="out", check=True):
    env = {**os.environ, "TORCHRL_VFO_DATA": str(tmp_path / "data")}
    cmd = [sys.executable, str(RECIPE), f"data.expert_dir={expert_dir}", f"output_dir={tmp_path / out}",
           *TINY, *overrides]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc
