"""Shows the TorchRL 0.15 behaviour worked around in torchrl_vfo._torchrl_fixes."""
from __future__ import annotations

import pytest
import torch
from conftest import make_transitions, plant_pickle
from tensordict import TensorDict
from torchrl.objectives import BCLoss, HardUpdate

from torchrl_vfo._torchrl_fixes import PeriodicHardUpdate, SingleForwardBCLoss
from torchrl_vfo.modules import make_discretized_actor, make_value_network
from torchrl_vfo.objectives import StateValueTDLoss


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


def count_target_steps(updater_cls, num_calls, interval=4):
    """``_step`` calls (one per target tensordict, over all its leaves) made by ``num_calls``
    calls of ``step()``."""
    loss = StateValueTDLoss(make_value_network(3, (8,)))
    updater = updater_cls(loss, value_network_update_interval=interval)
    calls = []
    original = updater._step
    updater._step = lambda src, dst: (calls.append(1), original(src, dst))
    for _ in range(num_calls):
        updater.step()
    return len(calls)


def test_hard_update_walks_the_targets_on_every_step():
    """torchrl 0.15.0: HardUpdate.step looks up the target tensordict, checks its leaves'
    ``requires_grad`` and calls ``_step`` on every call, though it copies only every
    ``value_network_update_interval`` calls; PeriodicHardUpdate does so on the copy calls.
    When this test fails, upstream returns early and PeriodicHardUpdate can go."""
    assert count_target_steps(HardUpdate, 8) == 8
    assert count_target_steps(PeriodicHardUpdate, 8) == 2  # the copies at calls 4 and 8


@pytest.mark.parametrize("interval", [1, 3])
def test_periodic_hard_update_copies_like_hard_update(interval):
    """Same copies at the same calls, same counter, after each of 7 calls."""
    runs = []
    for cls in (HardUpdate, PeriodicHardUpdate):
        torch.manual_seed(0)
        loss = StateValueTDLoss(make_value_network(3, (8,)))
        updater = cls(loss, value_network_update_interval=interval)
        trace = []
        for _ in range(7):
            with torch.no_grad():
                loss.value_network_params.apply(lambda p: p.add_(torch.randn_like(p)))
            updater.step()
            trace.append((updater.counter, loss.target_value_network_params.clone()))
        runs.append(trace)
    for (c_up, t_up), (c_fix, t_fix) in zip(*runs):
        assert c_up == c_fix
        assert (t_up == t_fix).all()


def test_periodic_hard_update_checks_target_not_in_graph_when_copying():
    loss = StateValueTDLoss(make_value_network(3, (8,)))
    updater = PeriodicHardUpdate(loss, value_network_update_interval=2)
    updater.step()
    loss.target_value_network_params.apply(lambda p: p.requires_grad_(True))
    with pytest.raises(RuntimeError, match="part of a graph"):
        updater.step()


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


def test_d4rl_experience_replay_unpickles_what_its_directory_holds(tmp_path):
    """Item 4: TorchRL 0.15's D4RLExperienceReplay loads its local memmap with
    TensorDict.load_memmap's default allow_pickle, so a planted pickle runs on load;
    torchrl_vfo reads such directories with store.read_memmap (allow_pickle=False)."""
    from torchrl.data.datasets import D4RLExperienceReplay

    from torchrl_vfo.data.store import DatasetError, read_memmap

    marker = tmp_path / "PWNED"
    td = TensorDict({"observation": torch.randn(4, 2), "action": torch.randn(4, 1),
                     ("next", "observation"): torch.randn(4, 2), ("next", "reward"): torch.randn(4, 1),
                     ("next", "done"): torch.zeros(4, 1, dtype=torch.bool),
                     ("next", "terminated"): torch.zeros(4, 1, dtype=torch.bool)}, [4])
    root = tmp_path / "d4rl" / "halfcheetah-random-v2"
    td.memmap(root)
    plant_pickle(root, marker)
    with pytest.raises(DatasetError, match="other.pickle"):
        read_memmap(root)
    assert not marker.exists()
    try:
        D4RLExperienceReplay("halfcheetah-random-v2", batch_size=2, root=tmp_path / "d4rl", download=False)
    except Exception:  # noqa: BLE001 - whatever it makes of the data, the payload already ran
        pass
    assert marker.exists(), "TorchRL no longer unpickles on load: drop item 4 of _torchrl_fixes"


def test_a_deep_copied_loss_no_longer_shares_its_networks_parameters():
    """Item 5: the original loss computes with its network's parameters; its deep copy holds
    separate tensors for the two, so stepping the copied network's parameters changes nothing
    that the copied loss reads (what VfOUpdater and LossUpdater refuse to deep-copy for)."""
    import copy

    from torch import nn
    from torchrl.data import OneHot
    from torchrl.modules import QValueActor
    from torchrl.objectives import DQNLoss

    loss = DQNLoss(QValueActor(nn.Linear(3, 2), in_keys=["observation"], spec=OneHot(2)),
                   action_space="one-hot", delay_value=False)

    def shared(module):
        params = [p.data_ptr() for p in module.value_network_params.values(True, True)]
        return all(p.data_ptr() in params for p in module.value_network.parameters())

    assert shared(loss)
    clone = copy.deepcopy(loss)
    assert not shared(clone), "fixed upstream: the deep copy keeps the sharing (item 5 can go)"
    with torch.no_grad():
        for p in clone.value_network.parameters():
            p.add_(1.0)
    assert all(torch.equal(a, b) for a, b in zip(clone.value_network_params.values(True, True),
                                                 loss.value_network_params.values(True, True)))
