"""DILOLoss: hand-computed formulas, expert rows, invalid rows, gradient isolation, bad input."""
from __future__ import annotations

import pytest
import torch
from conftest import OBS, assert_td_unchanged, make_transitions
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_vfo.data.pairs import with_next_next_observation
from torchrl_vfo.modules import ConcatInputs, make_discretized_actor
from torchrl_vfo.objectives import DILOLoss
from torchrl_vfo.objectives.dilo import chi_square_conjugate

GAMMA = 0.9


def make(spec, **kwargs):
    net = nn.Linear(2 * OBS, 1)
    value = TensorDictModule(ConcatInputs(net), in_keys=["observation", ("next", "observation")],
                             out_keys=["pair_value"])
    actor = make_discretized_actor(OBS, spec, (16,))
    loss = DILOLoss(actor, value, **kwargs)
    loss.make_value_estimator(gamma=GAMMA)
    return loss, actor, net


def batch(n=12, n_expert=4):
    td = make_transitions(n, n_expert=n_expert, terminated_every=5)
    td["next", "next_observation"] = torch.randn(n, OBS)
    valid = torch.ones(n, 1, dtype=torch.bool)
    valid[7] = False
    td["next", "next_valid"] = valid
    td["action"] = td["action"].clamp(-0.9, 0.9)
    return td


def hand(td, net, actor, lamda, beta, temperature, max_weight):
    def V(a, b):
        return (torch.cat([a, b], -1) @ net.weight.T + net.bias).squeeze(-1)

    v = V(td["observation"], td["next", "observation"])
    v_next = V(td["next", "observation"], td["next", "next_observation"])
    not_term = (~td["next", "terminated"]).float().squeeze(-1)
    delta = GAMMA * not_term * v_next - v
    w = torch.clamp(delta / 2 + 1, min=0)
    conj = delta * w - (w - 1) ** 2
    valid = td["next", "next_valid"].squeeze(-1)
    e = td["is_expert"].squeeze(-1) & valid
    b = ~td["is_expert"].squeeze(-1) & valid
    loss_v = (1 - lamda) * v[b].mean() + lamda * (beta * conj[e].mean() + (1 - beta) * (conj[b] - delta[b]).mean())
    weights = torch.exp(v[b].detach() / temperature).clamp_max(max_weight)
    log_prob = actor.get_dist(td[b].select("observation")).log_prob(td[b]["action"])
    return loss_v, -(weights * log_prob).mean()


@pytest.mark.parametrize("lamda,beta,temperature,max_weight", [(0.8, 0.5, 10.0, 100.0), (1.0, 0.2, 0.5, 1.5)])
def test_numerical_against_hand_formula(spec, lamda, beta, temperature, max_weight):
    loss, actor, net = make(spec, lamda=lamda, beta=beta, temperature=temperature, max_weight=max_weight)
    td = batch()
    out = loss(td)
    loss_v, loss_pi = hand(td, net, actor, lamda, beta, temperature, max_weight)
    torch.testing.assert_close(out["loss_value"], loss_v)
    torch.testing.assert_close(out["loss_actor"], loss_pi)


def test_conjugate_matches_closed_form():
    x = torch.linspace(-5, 5, 101)
    expected = torch.where(x >= -2, x + x**2 / 4, torch.full_like(x, -1.0))
    torch.testing.assert_close(chi_square_conjugate(x), expected)


def test_expert_actions_and_invalid_rows_never_count(spec):
    loss, *_ = make(spec)
    td = batch()
    ref = loss(td)
    td["action"][:4] = float("nan")
    td["next", "next_observation"][7] = float("nan")  # invalid row: its s'' is never used
    out = loss(td)
    torch.testing.assert_close(out["loss_actor"], ref["loss_actor"])
    torch.testing.assert_close(out["loss_value"], ref["loss_value"])
    out["loss_value"].backward()
    assert all(bool(torch.isfinite(p.grad).all()) for p in loss.value_network_params.values(True, True))


def test_gradient_isolation_and_input_unchanged(spec):
    loss, *_ = make(spec)
    td = batch()
    before = td.clone()
    out = loss(td)
    assert_td_unchanged(before, td)
    out["loss_actor"].backward(retain_graph=True)
    assert all(p.grad is None for p in loss.value_network_params.values(True, True))
    for p in loss.actor_network_params.values(True, True):
        p.grad = None
    out["loss_value"].backward()
    assert all(p.grad is None for p in loss.actor_network_params.values(True, True))
    assert all(p.grad is not None for p in loss.value_network_params.values(True, True))


def test_with_next_next_observation_on_rollouts():
    from torchrl_vfo.data.rollout import rollout_episodes

    data, _ = rollout_episodes("Hopper-v5", None, 3, num_envs=2)
    out = with_next_next_observation(data)
    same = ~data["next", "done"].squeeze(-1)[:-1]
    torch.testing.assert_close(out["next", "next_observation"][:-1][same], data["next", "observation"][1:][same])
    assert bool(out["next", "next_valid"][data["next", "terminated"]].all())
    assert "next_observation" not in data["next"].keys()


def test_bad_input(spec):
    for kwargs, msg in (({"lamda": 0.0}, "lamda"), ({"beta": 1.5}, "beta"), ({"temperature": 0}, "temperature"),
                        ({"reduction": "sum"}, "reduction")):
        with pytest.raises(ValueError, match=msg):
            make(spec, **kwargs)
    with pytest.raises(ValueError, match="pair"):
        DILOLoss(make_discretized_actor(OBS, spec, (8,)),
                 TensorDictModule(nn.Linear(OBS, 1), in_keys=["observation"], out_keys=["pair_value"]))
    loss, *_ = make(spec)
    no_expert = batch()
    no_expert["is_expert"] = torch.zeros(12, 1, dtype=torch.bool)
    with pytest.raises(ValueError, match="expert and background rows"):
        loss(no_expert)
    with pytest.raises(KeyError, match="next_observation"):
        loss(make_transitions(6, n_expert=2))
    with pytest.raises(KeyError, match="is_expert"):
        loss(batch().exclude("is_expert"))
