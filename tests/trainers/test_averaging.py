"""ActorWeightAverage: the moving average, its swap into the module, and its state."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from torchrl_vfo.trainers import ActorWeightAverage


class WithBuffers(nn.Module):
    def __init__(self):
        super().__init__()
        self.linear = nn.Linear(3, 2)
        self.register_buffer("scale", torch.ones(2))
        self.register_buffer("count", torch.zeros((), dtype=torch.long))

    def forward(self, x):
        return self.linear(x) * self.scale


def test_average_matches_hand_computed_sequence():
    torch.manual_seed(0)
    net = WithBuffers()
    average = ActorWeightAverage(net, decay=0.9)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    expected = {k: v.detach().clone() for k, v in net.state_dict().items() if v.is_floating_point()}
    for _ in range(5):
        opt.zero_grad()
        net(torch.randn(4, 3)).pow(2).sum().backward()
        opt.step()
        with torch.no_grad():
            net.scale.mul_(1.1)  # buffers are averaged too
        average.step()
        expected = {k: 0.9 * expected[k] + 0.1 * net.state_dict()[k] for k in expected}
    trained = {k: v.clone() for k, v in net.state_dict().items()}
    x = torch.randn(4, 3)
    with average.swapped_in() as module:
        assert module is net
        for key, value in expected.items():
            torch.testing.assert_close(net.state_dict()[key], value, msg=key)
        assert net.count.dtype == torch.long  # integer buffers are left alone
        out = net(x)
    torch.testing.assert_close(out, (x @ expected["linear.weight"].T + expected["linear.bias"]) * expected["scale"])
    for key, value in net.state_dict().items():
        assert torch.equal(value, trained[key]), key  # the trained weights are back


def stepped_average(net: nn.Module) -> ActorWeightAverage:
    """An average of ``net`` (decay 0.5) one step after its weight moved by 1."""
    average = ActorWeightAverage(net, decay=0.5)
    with torch.no_grad():
        net.weight.add_(1.0)
    average.step()
    return average


def test_swap_restores_weights_on_error():
    net = nn.Linear(2, 2)
    average = stepped_average(net)
    before = net.weight.detach().clone()
    with pytest.raises(RuntimeError, match="boom"), average.swapped_in():
        raise RuntimeError("boom")
    assert torch.equal(net.weight, before)
    assert net.weight.requires_grad and isinstance(net.weight, nn.Parameter)


def test_state_round_trip_and_mismatch():
    average = stepped_average(nn.Linear(2, 2))
    other = ActorWeightAverage(nn.Linear(2, 2), decay=0.5)
    other.load_state_dict(average.state_dict())
    torch.testing.assert_close(other.average.to_dict(), average.average.to_dict())
    kept = other.average.clone()
    with pytest.raises(KeyError, match="does not match"):
        other.load_state_dict(ActorWeightAverage(nn.Linear(2, 2, bias=False), 0.5).state_dict())
    with pytest.raises(KeyError, match="other shapes"):
        other.load_state_dict(ActorWeightAverage(nn.Linear(2, 3), 0.5).state_dict())
    assert (other.average == kept).all()  # nothing loaded from a bad state


@pytest.mark.parametrize("decay", [0.0, 1.0, -0.5, 1.5])
def test_decay_out_of_range(decay):
    with pytest.raises(ValueError, match=r"decay must be in \(0, 1\)"):
        ActorWeightAverage(nn.Linear(2, 2), decay)
