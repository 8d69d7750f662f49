"""BCOLoss and OfflineSQILLoss: hand-computed formulas, gradient isolation, keys, bad input."""
from __future__ import annotations

import pytest
import torch
from conftest import OBS, assert_td_unchanged, make_transitions
from torchrl.objectives import HardUpdate

from torchrl_vfo.modules import (
    make_discretized_actor,
    make_inverse_dynamics_model,
    make_value_network,
)
from torchrl_vfo.objectives import BCOLoss, OfflineSQILLoss

GAMMA = 0.9


def bco(spec):
    actor = make_discretized_actor(OBS, spec, (16,))
    inverse = make_inverse_dynamics_model("discrete", OBS, spec, (16,))
    return BCOLoss(actor, inverse), actor, inverse


def test_bco_against_hand_formula(spec):
    loss, actor, inverse = bco(spec)
    td = make_transitions(10, n_expert=4)
    td["action"] = td["action"].clamp(-0.9, 0.9)
    td["action"][:4] = float("nan")
    out = loss(td)
    bg, ex = td[4:], td[:4]
    p_inv = inverse.get_dist(bg.select("observation", ("next", "observation")))
    torch.testing.assert_close(out["loss_inverse"], -p_inv.log_prob(bg["action"]).mean())
    labels = inverse.get_dist(ex.select("observation", ("next", "observation"))).mode
    actions = torch.cat([labels, bg["action"]])
    want = -actor.get_dist(td.select("observation")).log_prob(actions).mean()
    torch.testing.assert_close(out["loss_actor"], want)
    bg_labels = p_inv.mode
    torch.testing.assert_close(out["label_error"], (bg_labels - bg["action"]).abs().mean())


def test_bco_gradient_isolation_and_input_unchanged(spec):
    loss, *_ = bco(spec)
    td = make_transitions(8, n_expert=3)
    td["action"][:3] = float("nan")
    before = td.clone()
    out = loss(td)
    assert_td_unchanged(before, td)
    out["loss_actor"].backward(retain_graph=True)
    assert all(p.grad is None for p in loss.inverse_model_params.values(True, True))
    assert any(p.grad is not None for p in loss.actor_network_params.values(True, True))
    for p in loss.actor_network_params.values(True, True):
        p.grad = None
    out["loss_inverse"].backward()
    assert all(p.grad is None for p in loss.actor_network_params.values(True, True))
    assert any(p.grad is not None for p in loss.inverse_model_params.values(True, True))


def test_bco_without_flag_and_bad_input(spec):
    loss, actor, _ = bco(spec)
    td = make_transitions(6)
    torch.testing.assert_close(loss(td)["loss_actor"], -actor.get_dist(td.select("observation")).log_prob(td["action"]).mean())
    with pytest.raises(ValueError, match="no background row"):
        loss(make_transitions(4, n_expert=4))
    with pytest.raises(ValueError, match="reduction"):
        BCOLoss(actor, make_inverse_dynamics_model("discrete", OBS, spec, (8,)), reduction="sum")
    bad = make_transitions(6, n_expert=2)
    bad["action"][4] = float("nan")
    with pytest.raises(ValueError, match="background actions"):
        loss(bad)


def sqil(spec, **kwargs):
    actor = make_discretized_actor(OBS, spec, (16,))
    q = make_value_network(OBS + spec.shape[-1], (16,), in_keys=["observation", "action"], out_key="state_action_value")
    loss = OfflineSQILLoss(actor, q, **kwargs)
    loss.make_value_estimator(gamma=GAMMA)
    return loss, actor, q


def test_sqil_against_hand_formula(spec):
    loss, actor, q = sqil(spec, temperature=0.5, max_weight=3.0)
    HardUpdate(loss, value_network_update_interval=200)
    with torch.no_grad():
        loss.value_network_params.apply(lambda p: p.add_(0.1))  # target != online
    td = make_transitions(9, n_expert=3, terminated_every=4)
    td["action"] = td["action"].clamp(-0.9, 0.9)
    torch.manual_seed(5)
    out = loss(td)
    torch.manual_seed(5)
    with torch.no_grad():
        a_next = actor.get_dist(_td(td["next", "observation"])).sample()
        with loss.target_value_network_params.to_module(q):
            q_next = q(_td(td["next", "observation"], a_next))["state_action_value"]
        r, term = td["next", "reward"], td["next", "terminated"]
        target = torch.where(term, r / (1 - GAMMA), r + GAMMA * q_next)
        a_tilde = actor.get_dist(_td(td["observation"])).sample()
        baseline = q(_td(td["observation"], a_tilde))["state_action_value"]
    q_sa = q(_td(td["observation"], td["action"]))["state_action_value"]
    torch.testing.assert_close(out["loss_qvalue"], ((q_sa - target) ** 2).mean())
    w = torch.exp((q_sa.detach() - baseline).squeeze(-1) / 0.5).clamp_max(3.0)
    log_prob = actor.get_dist(td.select("observation")).log_prob(td["action"])
    torch.testing.assert_close(out["loss_actor"], -(w * log_prob).mean())


def _td(obs, action=None):
    from tensordict import TensorDict

    data = {"observation": obs} if action is None else {"observation": obs, "action": action}
    return TensorDict(data, batch_size=obs.shape[:1])


def test_sqil_gradients_targets_and_bad_input(spec):
    loss, *_ = sqil(spec)
    updater = HardUpdate(loss, value_network_update_interval=1)
    td = make_transitions(8, n_expert=2)
    out = loss(td)
    out["loss_actor"].backward(retain_graph=True)
    assert all(p.grad is None for p in loss.value_network_params.values(True, True))
    out["loss_qvalue"].backward()
    assert all(p.grad is not None for p in loss.value_network_params.values(True, True))
    assert all(not p.requires_grad for p in loss.target_value_network_params.values(True, True))
    opt = torch.optim.SGD(loss.value_network_params.values(True, True), lr=0.1)
    opt.step()
    updater.step()
    for k, v in loss.value_network_params.items(True, True):
        torch.testing.assert_close(v.detach(), loss.target_value_network_params.get(k))
    bad = make_transitions(4)
    bad["action"][0] = float("nan")
    with pytest.raises(ValueError, match="expert actions"):
        loss(bad)
    with pytest.raises(ValueError, match="temperature"):
        sqil(spec, temperature=-1)
