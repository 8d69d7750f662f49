"""Batched rollouts: TED layout, returns, termination, determinism."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_vfo.data import evaluate_policies, evaluate_policy, rollout_episodes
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


def _linear_policies(k, obs_dim, act_dim, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(k, obs_dim, act_dim, generator=gen) * 0.3


def test_evaluate_policies_matches_one_evaluation_per_policy():
    """K deterministic policies in one batched call get the returns of K separate
    evaluations (same episode seeds), and each policy sees only its own environments."""
    weights = _linear_policies(3, 11, 3)

    def stacked(obs):  # [K, n, 11] -> [K, n, 3]
        assert obs.shape[:2] == (3, 2)
        return torch.tanh(torch.bmm(obs, weights))

    together = evaluate_policies("Hopper-v5", stacked, 3, 5, seed=11, num_envs=2, exploration="deterministic")
    for k in range(3):
        alone = evaluate_policy("Hopper-v5", lambda o, k=k: torch.tanh(o @ weights[k]), 5, seed=11,
                                num_envs=2, exploration="deterministic")
        # bmm and a single matmul may round the actions 1 ulp apart; nothing else differs
        np.testing.assert_allclose(together[k]["returns"], alone["returns"], rtol=1e-5)
    assert abs(together[0]["return_mean"] - together[1]["return_mean"]) > 1e-2, "the policies differ"
    one = evaluate_policies("Hopper-v5", lambda o: torch.tanh(torch.bmm(o, weights[:1])), 1, 5, seed=11,
                            num_envs=2, exploration="deterministic")
    np.testing.assert_allclose(one[0]["returns"], together[0]["returns"], rtol=1e-5)


def test_evaluate_policies_errors():
    zero = lambda obs: torch.zeros(*obs.shape[:2], 3)  # noqa: E731
    with pytest.raises(ValueError, match="num_policies"):
        evaluate_policies("Hopper-v5", zero, 0, 2)
    with pytest.raises(ValueError, match="num_episodes"):
        evaluate_policies("Hopper-v5", zero, 2, 0)
    with pytest.raises(TypeError, match="callable"):
        evaluate_policies("Hopper-v5", None, 2, 2)
    with pytest.raises(ValueError, match="expected \\[2, 2, A\\]"):
        evaluate_policies("Hopper-v5", lambda obs: torch.zeros(4, 3), 2, 2, num_envs=2)


def test_evaluation_horizon():
    """``max_episode_steps`` truncates every evaluated episode there, in both evaluations."""
    calls = []

    def zero(obs):
        calls.append(obs.shape)
        return torch.zeros(*obs.shape[:-1], 6)

    res = evaluate_policy("HalfCheetah-v5", zero, 2, num_envs=1, max_episode_steps=4)
    assert res["num_episodes"] == 2 and len(calls) == 8  # HalfCheetah never terminates
    calls.clear()
    evaluate_policies("HalfCheetah-v5", zero, 2, 1, num_envs=1, max_episode_steps=3)
    assert calls == [(2, 1, 17)] * 3
    with pytest.raises(ValueError, match="max_episode_steps must be a positive integer"):
        evaluate_policy("HalfCheetah-v5", zero, 1, max_episode_steps=0)
    with pytest.raises(ValueError, match="camera_size=32 without image_keys"):
        evaluate_policy("HalfCheetah-v5", zero, 1, camera_size=32)


def test_an_image_policy_is_evaluated_with_its_cameras():
    """With ``image_keys`` the evaluated policy reads the uint8 images beside the observation."""
    pytest.importorskip("robosuite")
    from tensordict import TensorDict

    from torchrl_vfo.envs.robosuite import RobosuiteGymEnv

    try:
        RobosuiteGymEnv("Lift", image_keys=["agentview_image"], camera_size=16, max_episode_steps=1).close()
    except Exception as err:  # noqa: BLE001 - any failure to render means no offscreen GL here
        pytest.skip(f"offscreen rendering is unavailable (MUJOCO_GL=egl needs libEGL): {type(err).__name__}: {err}")

    seen = []

    def policy(td: TensorDict) -> torch.Tensor:
        seen.append({k: (v.dtype, tuple(v.shape)) for k, v in td.items()})
        return torch.zeros(td.batch_size[0], 7)

    res = evaluate_policy("Lift", policy, 1, num_envs=1, max_episode_steps=2, image_keys=["agentview_image"],
                          camera_size=16)
    assert res["num_episodes"] == 1 and res["return_mean"] == 0.0
    assert seen == [{"observation": (torch.float32, (1, 19)), "agentview_image": (torch.uint8, (1, 16, 16, 3))}] * 2
