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


def test_train_expert_exports_the_validated_candidate(tmp_path):
    """output.policy=validated: the card's selected names the candidate chosen on the validation
    episodes, with every candidate's evaluations, and the export holds its weights."""
    cmd = [
        sys.executable, str(ROOT / "recipes" / "train_expert.py"), "env.task=Hopper-v5",
        "collector.total_frames=400", "collector.init_random_frames=100", "collector.frames_per_batch=100",
        "checkpoint.every_frames=100", "eval.every_frames=100", "eval.episodes=1", "eval.final_episodes=1",
        "eval.validation_episodes=2", "checkpoint.candidates=2", "output.policy=validated",
        "network.num_cells=[16,16]", f"output.dir={tmp_path / 'run'}", f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    card = json.loads((tmp_path / "run" / "Hopper-v5.json").read_text())
    selected, history = card["selected"], card["eval_history"]
    assert selected["policy"] == "validated" and len(history) == 4
    top2 = sorted(history, key=lambda e: -e["return_mean"])[:2]
    assert sorted(c["frames"] for c in selected["candidates"]) == sorted(e["frames"] for e in top2)
    assert all(c["validation"]["num_episodes"] == 2 and c["validation"]["seed"] == 30_000
               for c in selected["candidates"])
    score = {c["frames"]: c["validation"]["return_mean"] - c["validation"]["return_std"] for c in selected["candidates"]}
    assert selected["frames"] == max(score, key=score.get)
    chosen = next(c for c in load_checkpoint(tmp_path / "run" / "checkpoint.pt")["candidates"]
                  if c["frames"] == selected["frames"])
    exported = torch.load(tmp_path / "run" / "Hopper-v5.pt", weights_only=True)
    assert all(torch.equal(exported[k], chosen["actor"][k]) for k in exported)
