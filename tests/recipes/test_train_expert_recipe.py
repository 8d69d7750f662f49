"""Smoke test of recipes/train_expert.py: trains a few SAC steps and exports a loadable expert."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import torch

from torchrl_vfo.checkpoint import load_checkpoint
from torchrl_vfo.data import load_expert

ROOT = Path(__file__).resolve().parents[2]


def test_train_expert_exports_checkpoint_and_card(tmp_path):
    cmd = [
        sys.executable, str(ROOT / "recipes" / "train_expert.py"),
        "collector.total_frames=600", "collector.init_random_frames=300",
        "collector.frames_per_batch=100", "checkpoint.every_frames=300", "eval.every_frames=300", "eval.episodes=1",
        "eval.final_episodes=1", "network.num_cells=[16,16]", f"output.dir={tmp_path / 'run'}",
        f"output.export_to={tmp_path / 'experts'}", f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    card = json.loads((tmp_path / "experts" / "HalfCheetah-v5.json").read_text())
    assert card["eval_episodes"] == 1 and "train_expert.py" in card["command"]
    actor, loaded_card = load_expert("HalfCheetah-v5", tmp_path / "experts")
    assert loaded_card["return_mean"] == card["return_mean"]
    # the default export is the best evaluation's actor, evaluated beside the last one
    best = load_checkpoint(tmp_path / "run" / "checkpoint.pt")["best"]
    assert card["selected"]["policy"] == "best" and card["selected"]["frames"] == best["frames"]
    assert best["return_mean"] == max(e["return_mean"] for e in card["eval_history"])
    exported = torch.load(tmp_path / "experts" / "HalfCheetah-v5.pt", weights_only=True)
    assert exported.keys() == best["actor"].keys()
    assert all(torch.equal(exported[k], best["actor"][k]) for k in exported)
    assert set(card["last_actor"]) == {"return_mean", "return_std"}
