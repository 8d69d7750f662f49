"""ObservationRewardTransform in the contexts TorchRL tests its transforms in."""
from __future__ import annotations

import pytest
import torch
from conftest import OBS, make_transitions
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv, check_env_specs

from torchrl_vfo.envs import make_env
from torchrl_vfo.transforms import ObservationRewardTransform

TASK = "HalfCheetah-v5"
OBS_DIM = 17


def disc(obs_dim=3):
    torch.manual_seed(1)
    return TensorDictModule(nn.Linear(obs_dim, 1), in_keys=["observation"], out_keys=["logits"])


def hcheetah_env():
    return make_env(TASK, seed=0)


def test_no_env_bin_overwrites_reward():
    td = make_transitions(6, n_expert=2)
    keys = set(td.keys(True, True))
    out = ObservationRewardTransform()(td)
    assert set(out.keys(True, True)) == keys  # overwritten, no second reward leaf
    torch.testing.assert_close(out["next", "reward"].squeeze(-1), torch.tensor([1.0, 1, 0, 0, 0, 0]))


def test_no_env_custom_constants():
    td = make_transitions(4, n_expert=1, reward=False)
    out = ObservationRewardTransform(expert_reward=2.0, background_reward=-1.0)(td)
    torch.testing.assert_close(out["next", "reward"].squeeze(-1), torch.tensor([2.0, -1, -1, -1]))


def test_no_env_disc_reads_next_observation_without_grad():
    d = disc()
    td = make_transitions(5)
    out = ObservationRewardTransform(d)(td.clone())
    expected = torch.sigmoid(d.module(td["next", "observation"])).detach()
    torch.testing.assert_close(out["next", "reward"], expected)
    assert not out["next", "reward"].requires_grad
    probs = TensorDictModule(nn.Sequential(d.module, nn.Sigmoid()), ["observation"], ["p"])
    out2 = ObservationRewardTransform(probs, discriminator_output="probs")(td.clone())
    torch.testing.assert_close(out2["next", "reward"], expected)


def test_compose_no_env():
    td = make_transitions(4, n_expert=2)
    out = Compose(ObservationRewardTransform())(td)
    assert out["next", "reward"].sum() == 2


def test_bad_inputs():
    with pytest.raises(KeyError, match="is_expert"):
        ObservationRewardTransform()(make_transitions(4))
    td = make_transitions(4, n_expert=2)
    td["is_expert"] = td["is_expert"].float()
    with pytest.raises(ValueError, match="bool"):
        ObservationRewardTransform()(td)
    with pytest.raises(KeyError, match="next"):
        ObservationRewardTransform()(TensorDict({"observation": torch.zeros(2, 3)}, [2]))
    with pytest.raises(TypeError, match="TensorDictModule"):
        ObservationRewardTransform(nn.Linear(3, 1))
    with pytest.raises(ValueError, match="discriminator_output"):
        ObservationRewardTransform(disc(), discriminator_output="scores")


def test_replay_buffer_transform():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20), transform=ObservationRewardTransform(), batch_size=10)
    rb.extend(make_transitions(20, n_expert=20))
    assert bool((rb.sample()["next", "reward"] == 1).all())


@pytest.mark.parametrize("mode", ["bin", "disc"])
def test_env_spec_and_rewards(mode):
    d = disc(OBS_DIM) if mode == "disc" else None
    env = TransformedEnv(hcheetah_env(), ObservationRewardTransform(d))
    check_env_specs(env)
    spec = env.output_spec["full_reward_spec"]["reward"]
    assert isinstance(spec, Bounded)
    roll = env.rollout(5)
    if mode == "bin":
        assert bool((roll["next", "reward"] == 0).all())  # every env transition is background
    else:
        expected = torch.sigmoid(d.module(roll["next", "observation"])).detach()
        torch.testing.assert_close(roll["next", "reward"], expected)
    # the true reward summed by RewardSum upstream is untouched
    assert roll["next", "episode_reward"].abs().sum() > 0


def test_env_compose():
    env = TransformedEnv(hcheetah_env(), Compose(ObservationRewardTransform()))
    check_env_specs(env)


def test_serial_env():
    env = TransformedEnv(SerialEnv(2, hcheetah_env), ObservationRewardTransform(disc(OBS_DIM)))
    check_env_specs(env)
    assert env.rollout(3)["next", "reward"].shape == (2, 3, 1)
    env.close()


def test_parallel_env():
    env = TransformedEnv(ParallelEnv(2, hcheetah_env, mp_start_method="spawn"), ObservationRewardTransform())
    try:
        check_env_specs(env)
        assert bool((env.rollout(3)["next", "reward"] == 0).all())
    finally:
        env.close()


def test_transform_as_model_inside_workers():
    def make():
        return TransformedEnv(hcheetah_env(), ObservationRewardTransform(disc(OBS_DIM)))

    env = SerialEnv(2, make)
    check_env_specs(env)
    env.close()


def test_log_ratio_reward_for_smodice():
    from torchrl.data import Unbounded

    disc = TensorDictModule(nn.Linear(OBS, 1), in_keys=["observation"], out_keys=["logits"])
    td = make_transitions(6, n_expert=2)
    with torch.no_grad():
        logits = disc.module(td["next", "observation"])
    out = ObservationRewardTransform(disc, disc_reward="log_ratio")(td.clone())
    torch.testing.assert_close(out["next", "reward"], logits)
    probs = TensorDictModule(nn.Sequential(nn.Linear(OBS, 1), nn.Sigmoid()), in_keys=["observation"], out_keys=["p"])
    probs.module[0].load_state_dict(disc.module.state_dict())
    out = ObservationRewardTransform(probs, discriminator_output="probs", disc_reward="log_ratio")(td.clone())
    torch.testing.assert_close(out["next", "reward"], logits, rtol=1e-4, atol=1e-4)
    spec = ObservationRewardTransform(disc, disc_reward="log_ratio").transform_reward_spec(Unbounded(shape=(1,)))
    assert isinstance(spec, Unbounded)
    with pytest.raises(ValueError, match="disc_reward"):
        ObservationRewardTransform(disc, disc_reward="logit")
