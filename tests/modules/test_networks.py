"""Networks and policy heads."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_vfo.modules import (
    DiscretizedActionDistribution,
    GaussianKernelHead,
    MultiScaleEncoder,
    make_actor,
    make_discretized_actor,
    make_encoder,
    make_value_network,
)


def test_distribution_log_prob_hand_formula():
    logits = torch.randn(4, 2, 5)
    dist = DiscretizedActionDistribution(logits, low=-1.0, high=1.0)
    action = torch.tensor([[-1.0, 0.2], [0.9, -0.3], [0.0, 1.0], [-0.6, 0.45]])
    centres = torch.linspace(-1, 1, 5)
    idx = (action.unsqueeze(-1) - centres).abs().argmin(-1)  # nearest bin, independently
    logp = torch.log_softmax(logits, -1).gather(-1, idx.unsqueeze(-1)).squeeze(-1).sum(-1)
    torch.testing.assert_close(dist.log_prob(action), logp)


def test_distribution_mode_sample_entropy():
    logits = torch.full((3, 2, 101), -10.0)
    logits[..., 75] = 10.0
    dist = DiscretizedActionDistribution(logits, low=-2.0, high=2.0)
    torch.testing.assert_close(dist.mode, torch.full((3, 2), -2.0 + 4.0 * 75 / 100))
    samples = dist.sample((50,))
    assert samples.shape == (50, 3, 2) and bool((samples.abs() <= 2).all())
    uniform = DiscretizedActionDistribution(torch.zeros(2, 3, 101), low=-1.0, high=1.0)
    centres = torch.linspace(-1, 1, 101)
    s = uniform.sample((20,))
    assert bool((s.unsqueeze(-1) - centres).abs().min(-1).values.max() < 1e-6)  # on bin centres
    torch.testing.assert_close(uniform.entropy(), torch.full((2,), 3 * torch.log(torch.tensor(101.0)).item()))
    assert uniform.bin_index(torch.tensor([[-5.0, 5.0, 0.0]])).tolist() == [[0, 100, 50]]


def test_distribution_rejects_bad_logits():
    with pytest.raises(ValueError, match="num_bins"):
        DiscretizedActionDistribution(torch.zeros(2, 3, 1), low=-1.0, high=1.0)
    with pytest.raises(ValueError, match="shape"):
        DiscretizedActionDistribution(torch.zeros(5), low=-1.0, high=1.0)


def test_gaussian_kernel_head():
    head = GaussianKernelHead(4, 3, 101, kernel_width=2.0)
    k = head.kernel_t.T
    torch.testing.assert_close(k.sum(-1), torch.ones(101))
    assert k[50, 50] > k[50, 52] > k[50, 54] > 0 and k[50, 60] == 0  # truncated at 4 sigma
    assert not (k[(k > 0)] < 1e-30).any(), "no denormal entries"
    plain = GaussianKernelHead(4, 3, 11, kernel_width=0.0)
    torch.testing.assert_close(plain.kernel_t, torch.eye(11))
    x = torch.randn(5, 4)
    raw = head.linear(x).reshape(5, 3, 101)
    torch.testing.assert_close(head(x), torch.einsum("bak,jk->baj", raw, k))
    with pytest.raises(ValueError, match="kernel_width"):
        GaussianKernelHead(4, 3, 11, kernel_width=-1.0)


def test_multiscale_encoder_values():
    enc = MultiScaleEncoder(2, scales=(0.1, 10.0))
    x = torch.tensor([[1.0, -2.0]])
    expected = torch.tensor([[1.0, torch.tanh(torch.tensor(0.1)), torch.tanh(torch.tensor(10.0)),
                              -2.0, torch.tanh(torch.tensor(-0.2)), torch.tanh(torch.tensor(-20.0))]])
    torch.testing.assert_close(enc(x), expected)
    with pytest.raises(ValueError, match="scales"):
        MultiScaleEncoder(2, scales=(0.0,))
    with pytest.raises(ValueError, match="encoder"):
        make_encoder(3, "fourier")


def test_discretized_actor_deterministic_is_mode(spec):
    actor = make_discretized_actor(3, spec, (16,), num_bins=11)
    td = TensorDict(observation=torch.randn(6, 3), batch_size=[6])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a = actor(td.clone())["action"]
    torch.testing.assert_close(a, actor.get_dist(td).mode)


@pytest.mark.parametrize("head", ["discrete", "tanh_normal"])
@pytest.mark.parametrize("encoder", ["none", "multiscale"])
def test_make_actor_heads(spec, head, encoder):
    actor = make_actor(head, 3, spec, (16, 16), encoder=encoder, num_bins=11, kernel_width=1.0)
    out = actor(TensorDict(observation=torch.randn(4, 3), batch_size=[4]))
    assert out["action"].shape == (4, 2) and bool((out["action"].abs() <= 1).all())
    v = make_value_network(3, (16,), encoder=encoder)
    assert v(TensorDict(observation=torch.randn(4, 3), batch_size=[4]))["state_value"].shape == (4, 1)


def test_unknown_head(spec):
    with pytest.raises(ValueError, match="policy head"):
        make_actor("gmm", 3, spec)
    with pytest.raises(TypeError, match="Bounded"):
        make_discretized_actor(3, object())


@pytest.mark.parametrize("head", ["discrete", "tanh_normal"])
def test_the_first_weights_drawn_are_the_trunks_first_layer(head):
    """Networks draw their initial weights input side first (encoder, trunk, head): a reordered
    constructor would silently change every seed's initial network, and with it every BC
    background dataset a fresh machine builds (the cached ones would no longer be rebuilt)."""
    from torch import nn

    from torchrl_vfo.data.generation import action_spec_for
    from torchrl_vfo.modules import make_actor

    torch.manual_seed(0)
    actor = make_actor(head, 17, action_spec_for("HalfCheetah-v5"), (8, 8))
    torch.manual_seed(0)
    first = nn.Linear(17, 8)
    weights = [v for k, v in actor.state_dict().items() if k.endswith("weight")]
    assert torch.equal(weights[0], first.weight)
    torch.manual_seed(0)
    nn.Linear(17, 8), nn.Linear(8, 8)
    last = nn.Linear(8, weights[-1].shape[0])
    assert torch.equal(weights[-1], last.weight), "the head's weights are drawn last"
