"""DiscriminatorLoss (ORIL objective of VfO-disc)."""
from __future__ import annotations

import pytest
import torch
from conftest import OBS, assert_td_unchanged, make_transitions
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_vfo.objectives import DiscriminatorLoss


def make(**kwargs):
    net = nn.Linear(OBS, 1)
    return DiscriminatorLoss(TensorDictModule(net, ["observation"], ["logits"]), **kwargs), net


def test_numerical_against_hand_formula():
    loss, net = make()
    td = make_transitions(10, n_expert=3)
    d = torch.sigmoid(td["observation"] @ net.weight.T + net.bias).squeeze(-1).detach()
    expected = -torch.log(d[:3]).mean() - torch.log(1 - d[3:]).mean()
    out = loss(td)
    torch.testing.assert_close(out["loss_discriminator"], expected)
    torch.testing.assert_close(out["d_expert"], d[:3].mean())
    torch.testing.assert_close(out["d_background"], d[3:].mean())
    acc = torch.cat([d[:3] > 0.5, d[3:] <= 0.5]).float().mean()
    torch.testing.assert_close(out["accuracy"], acc)


def test_stable_for_extreme_logits():
    loss, net = make(reduction="none")
    with torch.no_grad():
        net.weight.zero_()
        net.bias.fill_(200.0)  # d = 1 up to float precision: log(1 - d) would be -inf
    td = make_transitions(4, n_expert=2)
    rows = loss(td)["loss_discriminator"]
    torch.testing.assert_close(rows, torch.tensor([0.0, 0.0, 200.0, 200.0]))


@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_reduction(reduction):
    loss, net = make(reduction=reduction)
    td = make_transitions(6, n_expert=2)
    out = loss(td)["loss_discriminator"]
    assert out.shape == ((6,) if reduction == "none" else ())


def test_gradients_and_input_unchanged():
    loss, _ = make()
    td = make_transitions(6, n_expert=2)
    before = td.clone()
    loss(td)["loss_discriminator"].backward()
    assert all(p.grad is not None for p in loss.discriminator_network_params.values(True, True))
    assert_td_unchanged(before, td)


def test_missing_or_bad_flag():
    loss, _ = make()
    with pytest.raises(KeyError, match="is_expert"):
        loss(make_transitions(4))
    td = make_transitions(4, n_expert=2)
    td["is_expert"] = td["is_expert"].long()
    with pytest.raises(ValueError, match="bool"):
        loss(td)
