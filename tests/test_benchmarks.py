"""The speed benchmark runs and ends with its ratio (timings themselves are never asserted)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_update_speed_prints_the_ratio_last():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "update_speed.py"), "--blocks", "1", "--steps", "2",
         "--threads", "1"],
        capture_output=True, text=True, check=True, timeout=300,
    ).stdout.strip().splitlines()
    assert out[-1].startswith("overhead ratio")
    assert float(out[-1].split()[-1]) > 0


def test_eval_speed_prints_the_speedup_last():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "eval_speed.py"), "--runs", "2", "--episodes", "1",
         "--envs", "1", "--num-cells", "16"],
        capture_output=True, text=True, check=True, timeout=300,
    ).stdout.strip().splitlines()
    assert out[-1].startswith("speed-up of the batched evaluation")
    assert float(out[-1].split()[-1]) > 0
