"""Expert checkpoints: the shipped expert, round trip, corrupt files."""
from __future__ import annotations

import pytest
import torch

from torchrl_vfo.data import load_expert, save_expert
from torchrl_vfo.data.experts import EXPERTS_DIR
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.modules import make_tanh_normal_actor


def test_round_trip(tmp_path):
    actor = make_tanh_normal_actor(17, action_spec_for("HalfCheetah-v5"), (8,))
    save_expert(tmp_path, actor, {"task": "HalfCheetah-v5", "num_cells": [8]})
    loaded, card = load_expert("HalfCheetah-v5", tmp_path)
    for a, b in zip(actor.state_dict().values(), loaded.state_dict().values()):
        torch.testing.assert_close(a, b)


def test_missing_and_corrupt(tmp_path):
    with pytest.raises(FileNotFoundError, match="train_expert.py"):
        load_expert("Hopper-v5", tmp_path)
    actor = make_tanh_normal_actor(17, action_spec_for("HalfCheetah-v5"), (8,))
    save_expert(tmp_path, actor, {"task": "HalfCheetah-v5", "num_cells": [8]})
    (tmp_path / "HalfCheetah-v5.pt").write_bytes(b"garbage")
    with pytest.raises(RuntimeError, match="corrupt"):
        load_expert("HalfCheetah-v5", tmp_path)
    (tmp_path / "HalfCheetah-v5.json").write_text("{")
    with pytest.raises(RuntimeError, match="card"):
        load_expert("HalfCheetah-v5", tmp_path)


@pytest.mark.skipif(not (EXPERTS_DIR / "HalfCheetah-v5.pt").exists(), reason="expert not shipped")
def test_shipped_halfcheetah_expert_card():
    actor, card = load_expert("HalfCheetah-v5")
    assert card["eval_episodes"] >= 20 and "command" in card
    assert card["return_mean"] > 1000


@pytest.mark.parametrize("task", ["HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "Ant-v5"])
def test_every_shipped_expert_has_a_usable_card(task):
    if not (EXPERTS_DIR / f"{task}.pt").exists():
        pytest.skip(f"no {task} expert shipped")
    import torch
    from tensordict import TensorDict

    from torchrl_vfo.envs import task_spec

    actor, card = load_expert(task)
    assert card["task"] == task and card["eval_episodes"] >= 20
    assert card["command"].startswith("python recipes/train_expert.py")
    assert f"env.task={task}" in card["command"] or task == "HalfCheetah-v5"  # the recipe default
    assert {"return_mean", "return_std", "train_time_s", "config"} <= set(card)
    obs = torch.randn(4, task_spec(task).obs_dim)
    action = actor(TensorDict(observation=obs, batch_size=[4]))["action"]
    assert action.shape == (4, task_spec(task).action_dim) and bool((action.abs() <= 1).all())
