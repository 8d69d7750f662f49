"""Batched rollouts: TED layout, returns, termination, determinism."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_vfo.data import evaluate_policy, rollout_episodes
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.modules import make_tanh_normal_actor


def test_ted_layout_and_returns():
    data, returns = rollout_episodes("Hopper-v5", None, 3, num_envs=2, seed=0)
    assert data["next", "terminated"].any(), "random Hopper episodes terminate"
    for ep in range(3):
        rows = data[data["episode"] == ep]
        np.testing.assert_allclose(rows["next", "reward"].sum().item(), returns[ep], rtol=1e-5)
        torch.testing.assert_close(rows["observation"][1:], rows["next", "observation"][:-1])
        assert rows["next", "done"][-1].item() and not rows["next", "done"][:-1].any()
        assert bool((rows["step"] == torch.arange(len(rows))).all())
    torch.testing.assert_close(data["next", "done"], data["next", "terminated"] | data["next", "truncated"])
    assert data["observation"].dtype == torch.float32


def test_halfcheetah_truncates_not_terminates():
    data, _ = rollout_episodes("HalfCheetah-v5", None, 1)
    assert not data["next", "terminated"].any() and data["next", "truncated"][-1].item()
    assert data.shape == (1000,)


def test_result_does_not_depend_on_num_envs():
    torch.manual_seed(0)
    actor = make_tanh_normal_actor(11, action_spec_for("Hopper-v5"), (16,))
    _, a = rollout_episodes("Hopper-v5", actor, 4, num_envs=1, seed=3, exploration="deterministic", store=False)
    _, b = rollout_episodes("Hopper-v5", actor, 4, num_envs=3, seed=3, exploration="deterministic", store=False)
    np.testing.assert_allclose(a, b)


def test_evaluate_policy_and_errors():
    res = evaluate_policy("Hopper-v5", None, 2, num_envs=2)
    assert res["num_episodes"] == 2 and res["return_min"] <= res["return_mean"] <= res["return_max"]
    with pytest.raises(ValueError, match="num_episodes"):
        rollout_episodes("Hopper-v5", None, 0)
    with pytest.raises(ValueError, match="Unknown task"):
        rollout_episodes("Pong-v5", None, 1)
    with pytest.raises(ValueError, match="exploration"):
        rollout_episodes("Hopper-v5", None, 1, exploration="greedy")
