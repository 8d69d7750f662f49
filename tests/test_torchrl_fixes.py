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
