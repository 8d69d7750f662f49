"""Every algorithm of the benchmark: built, fed by its sampler, updated, checkpointed."""
from __future__ import annotations

import copy
import re

import pytest
import torch
from conftest import OBS, make_transitions
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_vfo.modules import make_discriminator
from torchrl_vfo.trainers import ALGORITHMS, algorithm_spec, build_algorithm
from torchrl_vfo.trainers.algorithms import make_sampler


def datasets(n=60):
    def with_episodes(td):
        td["episode"] = torch.arange(n) // 10
        td["step"] = torch.arange(n) % 10
        done = (td["step"] == 9).unsqueeze(-1)
        td["next", "truncated"] = done
        td["next", "done"] = done
        return td

    expert = with_episodes(make_transitions(n, act_dim=None, reward=False))
    background = with_episodes(make_transitions(n))
    actions = make_transitions(n).select("action")
    return expert, background, actions


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_each_algorithm_trains_and_checkpoints(name, spec):
    expert, background, actions = datasets()
    algo = algorithm_spec(name)
    updater, actor = build_algorithm(name, OBS, spec, num_cells=(16,), pretrain_steps=2)
    disc = make_discriminator(OBS, (8,)).requires_grad_(False) if algo.reward in ("disc", "log_ratio") else None
    rb = make_sampler(algo, expert, background, batch_size=16, expert_actions=actions, discriminator=disc)
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    for _ in range(4):
        out = updater.update(rb.sample())
        assert all(bool(torch.isfinite(v).all()) for k, v in out.items() if k.startswith("loss"))
    assert any(not torch.equal(before[k], v) for k, v in actor.state_dict().items()), "the policy trained"
    state = updater.state_dict()
    other, _ = build_algorithm(name, OBS, spec, num_cells=(16,), pretrain_steps=2)
    other.load_state_dict(state)
    batch = rb.sample()
    torch.manual_seed(1)
    a = updater.update(batch.clone())
    torch.manual_seed(1)
    b = other.update(batch.clone())
    for key in a.keys():
        if key.startswith("loss"):
            torch.testing.assert_close(a[key], b[key])


def test_batches_match_the_spec(spec):
    expert, background, actions = datasets()
    rb = make_sampler(algorithm_spec("bc"), expert, background, batch_size=8)
    assert not bool(rb.sample()["is_expert"].any())  # background only
    rb = make_sampler(algorithm_spec("sqil"), expert, background, batch_size=10, expert_actions=actions)
    batch = rb.sample()
    assert int(batch["is_expert"].sum()) == 1 and bool(torch.isfinite(batch["action"]).all())  # alpha 0.9
    assert batch["next", "reward"].squeeze(-1).tolist()[:2] == [1.0, 0.0]
    rb = make_sampler(algorithm_spec("dilo"), expert, background, batch_size=8)
    assert ("next", "next_observation") in rb.sample().keys(True)
    rb = make_sampler(algorithm_spec("smodice"), expert, background, batch_size=8,
                      discriminator=make_discriminator(OBS, (8,)))
    assert rb.sample()["initial_observation"].shape == (8, OBS)


def test_bad_algorithm_and_missing_actions(spec):
    with pytest.raises(ValueError, match="Unknown algorithm 'gail'"):
        algorithm_spec("gail")
    expert, background, _ = datasets()
    with pytest.raises(ValueError, match="needs the expert actions"):
        make_sampler(algorithm_spec("sqil"), expert, background)


def test_bco_phases(spec):
    updater, _ = build_algorithm("bco", OBS, Bounded(-torch.ones(2), torch.ones(2), (2,)), num_cells=(8,),
                                 pretrain_steps=3)
    assert [updater._active() for _ in range(1)] == [["loss_inverse"]]
    updater.step_count = 3
    assert updater._active() == ["loss_actor"]
    updater.step_count = 100
    assert updater._active() == ["loss_actor"]
    with pytest.raises(ValueError, match=r"pretrain_steps=10\) must be shorter than the 10 updates"):
        build_algorithm("bco", OBS, Bounded(-torch.ones(2), torch.ones(2), (2,)), num_cells=(8,),
                        pretrain_steps=10, num_steps=10)


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_building_an_algorithm_warns_nothing(name, spec):
    """Every loss declares the names LossModule.convert_to_functional expects (it warns about
    any attribute it sets that the class does not annotate)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        build_algorithm(name, OBS, spec, num_cells=(8,))


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_each_algorithm_stops_on_a_non_finite_loss_before_stepping(name, spec):
    """A NaN parameter of the policy reaches the policy's loss: the update raises naming that
    loss and the policy's gradient, and no parameter or optimiser state changes."""
    from torchrl_vfo.trainers import NonFiniteError

    expert, background, actions = datasets()
    algo = algorithm_spec(name)
    updater, actor = build_algorithm(name, OBS, spec, num_cells=(16,), pretrain_steps=0)
    disc = make_discriminator(OBS, (8,)).requires_grad_(False) if algo.reward in ("disc", "log_ratio") else None
    rb = make_sampler(algo, expert, background, batch_size=16, expert_actions=actions, discriminator=disc)
    updater.update(rb.sample())
    # SQIL samples its policy inside the loss (a NaN policy fails there): its Q-network instead
    loss = getattr(updater, "loss", None) or updater.actor_loss
    poisoned = loss.value_network_params if name == "sqil" else loss.actor_network_params
    with torch.no_grad():
        next(iter(poisoned.values(True, True))).view(-1)[0] = float("nan")
    before = copy.deepcopy(updater.state_dict())
    with pytest.raises(NonFiniteError, match=r"non-finite loss_(actor|bc|qvalue)=nan.*non-finite gradient of the "):
        updater.update(rb.sample())
    after = updater.state_dict()
    torch.testing.assert_close(after, before, equal_nan=True, rtol=0, atol=0)  # weights, moments, counters


def test_a_loss_updater_refuses_a_deep_copy_and_its_state_dict_makes_a_working_one():
    from torchrl_vfo.data.generation import action_spec_for

    upd, _ = build_algorithm("bc", 17, action_spec_for("HalfCheetah-v5"), num_cells=(8,))
    with pytest.raises(TypeError, match="cannot be deep-copied"):
        copy.deepcopy(upd)
    other, _ = build_algorithm("bc", 17, action_spec_for("HalfCheetah-v5"), num_cells=(8,))
    other.load_state_dict(upd.state_dict())
    before = [p.detach().clone() for p in other.loss.actor_network_params.values(True, True)]
    batch = TensorDict(observation=torch.randn(16, 17), action=torch.rand(16, 6) * 2 - 1, batch_size=[16])
    other.update(batch)
    assert any(not torch.equal(b, p) for b, p in zip(before, other.loss.actor_network_params.values(True, True)))


CAMERAS = ("agentview_image", "robot0_eye_in_hand_image")
CONV = {"num_cells": (4,), "kernel_sizes": (3,), "strides": (2,), "out_features": 8}
IMAGE_NETWORKS = {"encoder": "conv", "image_keys": CAMERAS, "image_shape": (12, 12, 3), "conv_kwargs": CONV}


def with_images(td):
    """``td`` with uint8 camera images under every key and ``("next", key)``: step ``t``'s next
    image is step ``t + 1``'s image, as the image rollouts record them."""
    n = td.batch_size[0]
    for key in CAMERAS:
        frames = torch.randint(0, 256, (n + 1, 12, 12, 3), dtype=torch.uint8)
        td[key], td["next", key] = frames[:-1], frames[1:]
    return td


@pytest.mark.parametrize("name", [n for n, a in ALGORITHMS.items() if not a.no_images])
def test_each_image_algorithm_trains_through_the_cameras(name, spec):
    """uint8 images go through the sampler (the mixture's gather, the reward transform, with
    ``("next", key)`` for the targets) into networks whose convolutions train."""
    expert, background, actions = (with_images(d) if i < 2 else d for i, d in enumerate(datasets()))
    algo = algorithm_spec(name)
    updater, actor = build_algorithm(name, OBS, spec, num_cells=(16,), pretrain_steps=1, **IMAGE_NETWORKS)
    disc = None
    if algo.reward in ("disc", "log_ratio"):
        disc = make_discriminator(OBS, (8,), **IMAGE_NETWORKS).requires_grad_(False)
        assert disc.in_keys == ["observation", *CAMERAS]
    rb = make_sampler(algo, expert, background, batch_size=16, expert_actions=actions, discriminator=disc)
    batch = rb.sample()
    for key in (*CAMERAS, *(("next", k) for k in CAMERAS)):
        assert batch[key].dtype == torch.uint8 and batch[key].shape == (16, 12, 12, 3)
    images = torch.cat([expert[CAMERAS[0]], background[CAMERAS[0]]])
    assert all(bool((images == image).all((1, 2, 3)).any()) for image in batch[CAMERAS[0]])  # the datasets' rows
    assert actor.in_keys[:3] == ["observation", *CAMERAS]
    convs = [m for m in actor.modules() if isinstance(m, torch.nn.Conv2d)]
    before = [c.weight.detach().clone() for c in convs]
    for _ in range(3):
        out = updater.update(rb.sample())
        assert all(bool(torch.isfinite(v).all()) for k, v in out.items() if k.startswith("loss"))
    assert len(convs) == 2 and all(not torch.equal(b, c.weight) for b, c in zip(before, convs))


@pytest.mark.parametrize("name", [n for n, a in ALGORITHMS.items() if a.no_images])
def test_an_algorithm_that_cannot_read_images_is_refused_with_the_reason(name, spec):
    reason = re.escape(f"cannot train on camera images (encoder='conv'): {ALGORITHMS[name].no_images}")
    with pytest.raises(ValueError, match=reason):
        build_algorithm(name, OBS, spec, num_cells=(16,), **IMAGE_NETWORKS)
    assert {n for n, a in ALGORITHMS.items() if a.no_images} == {"smodice", "dilo", "sqil"}
