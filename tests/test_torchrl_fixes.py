"""Shows the TorchRL 0.15 behaviour worked around in torchrl_vfo._torchrl_fixes."""
from __future__ import annotations

import torch
from conftest import make_transitions
from torchrl.objectives import BCLoss

from torchrl_vfo._torchrl_fixes import SingleForwardBCLoss
from torchrl_vfo.modules import make_discretized_actor


def count_forwards(loss_cls, spec):
    torch.manual_seed(0)
    actor = make_discretized_actor(3, spec, (8,))
    calls = []
    actor.module[0].module.register_forward_hook(lambda *a: calls.append(1))
    out = loss_cls(actor)(make_transitions(5))
    return len(calls), out["loss_bc"]


def test_bcloss_evaluates_stochastic_actor_twice(spec):
    n_torchrl, loss_torchrl = count_forwards(BCLoss, spec)
    n_fixed, loss_fixed = count_forwards(SingleForwardBCLoss, spec)
    assert n_torchrl == 2, "upstream BCLoss runs the actor, then get_dist again"
    assert n_fixed == 1
    torch.testing.assert_close(loss_fixed, loss_torchrl)


def test_tensordict_numel_of_empty_batch_is_one():
    """tensordict 0.15.7: TensorDict.numel() is 1 for batch_size [0]; use batch_size.numel()."""
    from tensordict import TensorDict

    td = TensorDict({"a": torch.zeros(0, 3)}, [0])
    assert td.numel() == 1 and td.batch_size.numel() == 0


def test_minari_experience_replay_returns_zeros(tmp_path):
    """torchrl 0.15.0: MinariExperienceReplay converts a (local) Minari dataset into all-zero data,
    because its conversion ends with ``memmap_like`` instead of ``memmap``. read_minari is right.
    When this test fails, upstream is fixed and read_minari may delegate to TorchRL."""
    import os

    from torchrl.data.datasets import MinariExperienceReplay

    from torchrl_vfo.data.interop import read_minari, write_minari
    from torchrl_vfo.data.rollout import rollout_episodes

    data, _ = rollout_episodes("Hopper-v5", None, 2, num_envs=2)
    write_minari(data, "torchrl_vfo/hopper/bug-v0", task="Hopper-v5", minari_root=tmp_path / "minari")
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path / "minari")
    try:
        rb = MinariExperienceReplay(
            "torchrl_vfo/hopper/bug-v0", batch_size=4, root=tmp_path / "torchrl", download=False,
            load_from_local_minari=True,
        )
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH")
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
    converted = rb[:]
    assert converted["observation"].shape == data["observation"].shape  # the specs look right
    assert bool((converted["observation"] == 0).all()) and bool((converted["action"] == 0).all())
    assert not bool((data["observation"] == 0).all())
    torch.testing.assert_close(read_minari("torchrl_vfo/hopper/bug-v0", minari_root=tmp_path / "minari")["observation"],
                               data["observation"])
