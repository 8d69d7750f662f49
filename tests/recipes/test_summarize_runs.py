"""recipes/summarize_runs.py groups finished runs over seeds."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]


def fake_run(path: Path, seed: int, ret: float, actor_ema=None, mode=None) -> None:
    path.mkdir(parents=True)
    cfg = {"loss": {"reward": "bin", "temperature": 1.0}, "optim": {"steps": 10, "actor_ema": actor_ema},
           "env": {"seed": seed}}
    (path / "config.yaml").write_text(yaml.safe_dump(cfg))
    res = {"seed": seed, "return_mean": ret, "return_std": 5.0, "background_return": 100.0,
           "improvement": ret - 100.0,
           "history": [{"step": 5, "return_mean": ret - 20}, {"step": 10, "return_mean": ret - 10}]}
    if mode is not None:
        res["deterministic_return_mean"] = mode
    (path / "results.json").write_text(json.dumps(res))


def test_group_over_seeds(tmp_path):
    fake_run(tmp_path / "a", 0, 110.0)
    fake_run(tmp_path / "b", 1, 130.0)
    (tmp_path / "unfinished").mkdir()
    out = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "summarize_runs.py"), "--group", *map(str, tmp_path.iterdir())],
        capture_output=True, text=True, check=True,
    ).stdout
    rows = [line for line in out.splitlines() if line.startswith("| bin")]
    assert len(rows) == 1 and "| 0,1 |" in rows[0].replace("1,0", "0,1")
    assert "120 ± 10" in rows[0] and "+20" in rows[0]


def test_runs_of_other_tasks_or_settings_are_other_groups(tmp_path):
    fake_run(tmp_path / "a", 0, 110.0)
    fake_run(tmp_path / "b", 1, 130.0)
    cfg = yaml.safe_load((tmp_path / "b" / "config.yaml").read_text())
    cfg["env"]["task"] = "HalfCheetah-v5"
    (tmp_path / "b" / "config.yaml").write_text(yaml.safe_dump(cfg))
    fake_run(tmp_path / "c", 2, 170.0)
    cfg = yaml.safe_load((tmp_path / "c" / "config.yaml").read_text())
    cfg["optim"]["lr"] = 1e-3  # a setting the table does not show still splits the group
    (tmp_path / "c" / "config.yaml").write_text(yaml.safe_dump(cfg))
    out = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "summarize_runs.py"), "--group", *map(str, tmp_path.iterdir())],
        capture_output=True, text=True, check=True,
    ).stdout
    rows = [line for line in out.splitlines() if line.startswith("| bin")]
    assert len(rows) == 3 and all("(episodes)" in r for r in rows)


def test_weight_averaged_runs_are_their_own_group(tmp_path):
    fake_run(tmp_path / "a", 0, 110.0)
    fake_run(tmp_path / "b", 0, 150.0, actor_ema=0.9999)
    out = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "summarize_runs.py"), "--group", *map(str, tmp_path.iterdir())],
        capture_output=True, text=True, check=True,
    ).stdout
    rows = sorted(line for line in out.splitlines() if line.startswith("| bin"))
    assert len(rows) == 2 and any("| 0.9999 |" in r and "150 ± 5" in r for r in rows)


def test_last_evaluations_and_plot(tmp_path):
    fake_run(tmp_path / "a", 0, 110.0)
    fake_run(tmp_path / "b", 1, 130.0)
    png = tmp_path / "curves.png"
    out = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "summarize_runs.py"), "--group", "--last", "1",
         "--plot", str(png), str(tmp_path / "a"), str(tmp_path / "b")],
        capture_output=True, text=True, check=True,
    ).stdout
    row = next(line for line in out.splitlines() if line.startswith("| bin"))
    assert "| 110 |" in row  # mean of (100, 120), the last evaluation of each seed
    assert png.stat().st_size > 0
    bad = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "summarize_runs.py"), "--last", "-1", str(tmp_path / "a")],
        capture_output=True, text=True,
    )
    assert bad.returncode != 0 and "--last must be >= 0" in bad.stderr


def test_policy_mode_column(tmp_path):
    fake_run(tmp_path / "a", 0, 110.0, mode=150.0)
    fake_run(tmp_path / "b", 1, 130.0, mode=170.0)
    out = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "summarize_runs.py"), "--group", *map(str, tmp_path.iterdir())],
        capture_output=True, text=True, check=True,
    ).stdout
    assert "policy mode (improvement)" in out
    row = next(line for line in out.splitlines() if line.startswith("| bin"))
    assert "| 160 (+60) |" in row
