"""VfOUpdater and the resumable fit loop."""
from __future__ import annotations

import pytest
import torch
from conftest import make_transitions

from torchrl_vfo.checkpoint import CheckpointError
from torchrl_vfo.data import MixtureReplayBuffer
from torchrl_vfo.modules import make_discretized_actor, make_value_network
from torchrl_vfo.trainers import NonFiniteError, VfOUpdater, fit
from torchrl_vfo.transforms import ObservationRewardTransform


def make_rb():
    return MixtureReplayBuffer(
        make_transitions(64, act_dim=None, reward=False), make_transitions(64), batch_size=16,
        transform=ObservationRewardTransform(),
    )


def make_updater(spec, interval=5, **kwargs):
    torch.manual_seed(0)
    return VfOUpdater(make_discretized_actor(3, spec, (16,), num_bins=11), make_value_network(3, (16,)),
                      target_update_interval=interval, **kwargs)


def actor_weights(upd):
    return {k: v.detach().clone() for k, v in upd.actor.named_parameters()}


def test_update_steps_both_networks_and_target(spec):
    upd = make_updater(spec, interval=3)
    rb = make_rb()
    v0 = upd.value_loss.value_network_params.clone()
    a0 = upd.actor_loss.actor_network_params.clone()
    t0 = upd.value_loss.target_value_network_params.clone()
    for _ in range(2):
        out = upd.update(rb.sample())
    assert {"loss_value", "loss_actor", "weight_mean"} <= set(out.keys())
    assert not torch.allclose(v0["module", "1", "0", "weight"], upd.value_loss.value_network_params["module", "1", "0", "weight"])
    assert (a0 != upd.actor_loss.actor_network_params).any()
    assert (t0 == upd.value_loss.target_value_network_params).all()  # not yet refreshed
    upd.update(rb.sample())
    assert (upd.value_loss.target_value_network_params == upd.value_loss.value_network_params).all()


def test_update_output_is_the_two_loss_outputs(spec):
    """update() builds its output from the losses' methods: the same entries and values as the
    two loss modules' own outputs on that batch (computed before the step), all detached."""
    upd = make_updater(spec)
    batch = make_rb().sample()
    expected = upd.value_loss(batch).update(upd.actor_loss(batch))
    out = upd.update(batch)
    assert set(out.keys()) == set(expected.keys())
    for key, value in expected.items():
        torch.testing.assert_close(out[key], value.detach(), msg=key)
        assert not out[key].requires_grad and out[key].shape == ()


def test_a_deep_copy_is_refused_and_its_state_dict_makes_a_working_one(spec):
    """A deep copy of the losses duplicates their parameter tensordicts but not the optimisers'
    references, so it would never learn: refused, with the way to copy an updater instead."""
    import copy

    upd = make_updater(spec)
    with pytest.raises(TypeError, match="cannot be deep-copied.*load_state_dict"):
        copy.deepcopy(upd)
    rb = make_rb()
    upd.update(rb.sample())
    other = make_updater(spec)
    other.load_state_dict(upd.state_dict())
    batch = rb.sample()
    upd.update(batch)
    other.update(batch)
    for (name, a), b in zip(upd.actor.named_parameters(), other.actor.parameters()):
        assert torch.equal(a, b), name


def test_fit_resumes_exactly(tmp_path, spec):
    rb = make_rb()
    ckpt = tmp_path / "ckpt.pt"
    torch.manual_seed(1)
    full = make_updater(spec)
    torch.manual_seed(1)
    fit(full, rb.sample, 10, checkpoint_path=tmp_path / "full.pt", evaluate=lambda s: {"return_mean": 0.0}, eval_every=5)
    torch.manual_seed(1)
    part = make_updater(spec)
    torch.manual_seed(1)
    fit(part, rb.sample, 6, checkpoint_path=ckpt, checkpoint_every=3, evaluate=lambda s: {"return_mean": 0.0}, eval_every=5)
    resumed = make_updater(spec)
    res = fit(resumed, rb.sample, 10, checkpoint_path=ckpt, evaluate=lambda s: {"return_mean": 0.0}, eval_every=5)
    # the interrupted run evaluated at its last step (6) too; the history carries over
    assert res["step"] == 10 and [h["step"] for h in res["history"]] == [5, 6, 10]
    torch.testing.assert_close(
        resumed.actor_loss.actor_network_params.to_dict(), full.actor_loss.actor_network_params.to_dict()
    )


def test_fit_counts_the_training_time_of_every_start(tmp_path, spec, monkeypatch):
    """A resumed run's training time is the earlier starts' (up to the checkpoint it resumes)
    plus its own: the checkpoint keeps the sum, fit returns both."""
    import time as time_module

    from torchrl_vfo.checkpoint import load_checkpoint, save_checkpoint

    clock = iter(range(0, 10_000, 7))  # every perf_counter call 7 s later than the last
    monkeypatch.setattr(time_module, "perf_counter", lambda: float(next(clock)))
    rb, ckpt = make_rb(), tmp_path / "ckpt.pt"
    first = fit(make_updater(spec), rb.sample, 4, checkpoint_path=ckpt, checkpoint_every=4, eval_every=50)
    assert first["resumed_time_s"] == 0.0 and first["train_time_s"] > 0
    kept = load_checkpoint(ckpt)["train_time_s"]
    assert 0 < kept <= first["train_time_s"]
    second = fit(make_updater(spec), rb.sample, 8, checkpoint_path=ckpt, checkpoint_every=4, eval_every=50)
    assert second["resumed_time_s"] == kept and second["train_time_s"] > kept
    assert load_checkpoint(ckpt)["train_time_s"] > kept
    # a checkpoint written before the time was recorded resumes from 0 s
    state = load_checkpoint(ckpt)
    del state["train_time_s"]
    save_checkpoint(ckpt, state)
    assert fit(make_updater(spec), rb.sample, 8, checkpoint_path=ckpt, eval_every=50)["resumed_time_s"] == 0.0


def test_fit_checkpoints_the_batch_stream_of_a_sampler(tmp_path, spec):
    """fit(sampler=OneRunSampler): the stream's state is checkpointed and restored, so a resumed
    run draws the batches the uninterrupted one draws (whatever the global RNG then holds); a
    checkpoint without a stream resumes with a warning, another sampler's state is refused."""
    from torchrl_vfo.trainers import OneRunSampler, StackedMixtureSampler

    def sampler():
        return OneRunSampler(StackedMixtureSampler(make_rb(), seeds=[4]))

    full, s_full = make_updater(spec), sampler()
    fit(full, s_full.sample, 10, sampler=s_full, eval_every=50)
    part, s_part = make_updater(spec), sampler()
    fit(part, s_part.sample, 6, sampler=s_part, checkpoint_path=tmp_path / "c.pt", checkpoint_every=3, eval_every=50)
    torch.manual_seed(123)  # the global stream is elsewhere now; the batches do not come from it
    resumed, s_res = make_updater(spec), sampler()
    fit(resumed, s_res.sample, 10, sampler=s_res, checkpoint_path=tmp_path / "c.pt", eval_every=50)
    torch.testing.assert_close(resumed.actor_loss.actor_network_params.to_dict(),
                               full.actor_loss.actor_network_params.to_dict(), rtol=0, atol=0)
    with pytest.raises(CheckpointError, match="another batch stream"):
        two = StackedMixtureSampler(make_rb(), seeds=[4, 5])
        fit(make_updater(spec), two.sample, 12, sampler=two, checkpoint_path=tmp_path / "c.pt", eval_every=50)
    fit(make_updater(spec), make_rb().sample, 6, checkpoint_path=tmp_path / "old.pt", eval_every=50)
    import logging

    from torchrl._utils import logger as torchrl_logger
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    torchrl_logger.addHandler(handler)
    try:
        s_old = sampler()
        fit(make_updater(spec), s_old.sample, 8, sampler=s_old, checkpoint_path=tmp_path / "old.pt", eval_every=50)
    finally:
        torchrl_logger.removeHandler(handler)
    assert any("holds no batch-stream state" in r.getMessage() for r in records)


def test_actor_ema_averages_without_changing_training(spec):
    """The average is e_k = decay * e_{k-1} + (1 - decay) * w_k, computed here by hand from the
    weights after each step; the trained weights are those of an updater without an average."""
    decay = 0.7
    plain, averaged = make_updater(spec), make_updater(spec, actor_ema=decay)
    rb = make_rb()
    expected = actor_weights(averaged)
    for _ in range(4):
        batch = rb.sample()
        plain.update(batch)
        averaged.update(batch)
        expected = {k: decay * expected[k] + (1 - decay) * w for k, w in actor_weights(averaged).items()}
    trained = actor_weights(averaged)
    torch.testing.assert_close(trained, actor_weights(plain), rtol=0, atol=0)
    assert all(not torch.equal(expected[k], trained[k]) for k in trained)
    with averaged.evaluation_actor() as policy:
        assert policy is averaged.actor
        torch.testing.assert_close(actor_weights(averaged), expected)
        policy(batch.select("observation"))
    torch.testing.assert_close(actor_weights(averaged), trained, rtol=0, atol=0)  # swapped back
    with plain.evaluation_actor() as policy:  # no average: the actor itself, untouched
        assert policy is plain.actor
        torch.testing.assert_close(actor_weights(plain), trained, rtol=0, atol=0)


def test_actor_ema_checkpoint_round_trip_and_start(tmp_path, spec):
    rb = make_rb()
    averaged = make_updater(spec, actor_ema=0.5)
    for _ in range(3):
        averaged.update(rb.sample())
    restored = make_updater(spec, actor_ema=0.5)
    restored.load_state_dict(averaged.state_dict())
    torch.testing.assert_close(restored.actor_average.average.to_dict(), averaged.actor_average.average.to_dict())
    # a checkpoint trained without an average starts it from the weights it holds
    started = make_updater(spec, actor_ema=0.5)
    started.load_state_dict(make_updater(spec).state_dict() | {"actor_loss": averaged.actor_loss.state_dict()})
    with started.evaluation_actor():
        torch.testing.assert_close(actor_weights(started), actor_weights(averaged))
    bad = averaged.state_dict()
    bad["actor_average"] = {"decay": 0.5, "average": {"weight": torch.zeros(1)}}
    with pytest.raises(KeyError, match="saved weight average does not match"):
        make_updater(spec, actor_ema=0.5).load_state_dict(bad)


@pytest.mark.parametrize("decay", [0.0, 1.0, -0.1, 2.0])
def test_actor_ema_out_of_range(spec, decay):
    with pytest.raises(ValueError, match="decay must be in"):
        make_updater(spec, actor_ema=decay)


def test_corrupt_checkpoint_is_reported_and_kept(tmp_path, spec):
    ckpt = tmp_path / "ckpt.pt"
    ckpt.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        fit(make_updater(spec), make_rb().sample, 2, checkpoint_path=ckpt)
    assert ckpt.read_bytes() == b"not a checkpoint"  # nothing already written is lost


def test_fresh_start_backs_up_old_checkpoint(tmp_path, spec):
    ckpt = tmp_path / "ckpt.pt"
    fit(make_updater(spec), make_rb().sample, 2, checkpoint_path=ckpt)
    fit(make_updater(spec), make_rb().sample, 2, checkpoint_path=ckpt, resume=False)
    assert len(list(tmp_path.glob("ckpt.pt.bak-*"))) == 1 and ckpt.exists()


def test_mismatched_checkpoint(tmp_path, spec):
    ckpt = tmp_path / "ckpt.pt"
    fit(make_updater(spec), make_rb().sample, 2, checkpoint_path=ckpt)
    other = VfOUpdater(make_discretized_actor(3, spec, (8,), num_bins=11), make_value_network(3, (8,)))
    with pytest.raises(CheckpointError, match="does not match"):
        fit(other, make_rb().sample, 4, checkpoint_path=ckpt)


def test_pretrained_discriminator_trains_once_then_loads(tmp_path):
    from conftest import OBS

    from torchrl_vfo.modules import make_discriminator
    from torchrl_vfo.trainers import pretrained_discriminator

    batch = make_transitions(8, n_expert=4)
    disc = make_discriminator(OBS, (8,))
    stats = pretrained_discriminator(disc, tmp_path / "d.pt", lambda: batch, 3)
    assert stats and not any(p.requires_grad for p in disc.parameters())
    other = make_discriminator(OBS, (8,))
    assert pretrained_discriminator(other, tmp_path / "d.pt", lambda: batch, 3) == {}
    for a, b in zip(disc.parameters(), other.parameters()):
        assert torch.equal(a, b)
    with pytest.raises(CheckpointError, match="does not match this run's discriminator"):
        pretrained_discriminator(make_discriminator(OBS, (4,)), tmp_path / "d.pt", lambda: batch, 3)
    assert (tmp_path / "d.pt").exists()


# --------------------------------------------------------------------------- non-finite values
def clean_then(tmp_path, spec, poison, **updater_kwargs):
    """Trains 3 clean steps (checkpointed), then resumes with ``poison(updater, sample)`` giving
    the sampler of the next steps; returns the error and whether the checkpoint is untouched."""
    rb, ckpt = make_rb(), tmp_path / "ckpt.pt"
    fit(make_updater(spec, **updater_kwargs), rb.sample, 3, checkpoint_path=ckpt)
    before = ckpt.read_bytes()
    upd = make_updater(spec, **updater_kwargs)
    with pytest.raises(NonFiniteError) as err:
        fit(upd, poison(upd, rb.sample), 10, checkpoint_path=ckpt, checkpoint_every=1)
    return str(err.value), ckpt.read_bytes() == before, upd


def test_a_nan_observation_on_an_expert_row_stops_before_the_step(tmp_path, spec):
    def poison(upd, sample):
        def poisoned():
            batch = sample()
            row = int(batch["is_expert"].squeeze(-1).nonzero()[0])
            batch["observation"][row, 0] = float("nan")
            return batch
        return poisoned

    message, untouched, upd = clean_then(tmp_path, spec, poison)
    assert message.startswith("Step 4 of 10: non-finite loss_value=nan")
    assert "the last checkpoint (" in message and "step 3) is untouched" in message
    assert untouched
    assert all(bool(torch.isfinite(p).all()) for p in upd.value_loss.value_network_params.values(True, True))


def test_a_nan_next_observation_stops_naming_the_step(tmp_path, spec):
    """The losses' own checks (here the TD target's) raise the same NonFiniteError, which fit
    gives the step."""
    def poison(upd, sample):
        def poisoned():
            batch = sample()
            row = int(batch["is_expert"].squeeze(-1).nonzero()[0])
            batch["next", "observation"][row, 0] = float("nan")
            return batch
        return poisoned

    message, untouched, _ = clean_then(tmp_path, spec, poison)
    assert message.startswith("Step 4 of 10: The TD target contains NaN or inf")
    assert untouched


def poison_once(upd, sample, change):
    """A sampler that applies ``change(upd)`` once, at the first batch (after fit has loaded
    the checkpoint into ``upd``)."""
    done = []

    def sampler():
        if not done:
            with torch.no_grad():
                change(upd)
            done.append(True)
        return sample()
    return sampler


def test_an_infinite_loss_stops_naming_it(tmp_path, spec):
    def overflow(upd):  # v(s) ~ 1e30: its squared error overflows float32
        last = list(upd.value_loss.value_network_params.values(True, True))[-2]
        last.mul_(1e30)

    message, untouched, _ = clean_then(tmp_path, spec, lambda upd, sample: poison_once(upd, sample, overflow))
    assert message.startswith("Step 4 of 10: non-finite loss_value=inf") and untouched


def test_a_nan_parameter_stops_naming_the_network(tmp_path, spec):
    def nan_weight(upd):
        next(iter(upd.actor_loss.actor_network_params.values(True, True))).view(-1)[0] = float("nan")

    message, untouched, _ = clean_then(tmp_path, spec, lambda upd, sample: poison_once(upd, sample, nan_weight))
    assert message.startswith("Step 4 of 10: non-finite loss_actor=nan")
    assert "non-finite gradient of the actor" in message and "loss_value" not in message
    assert untouched


def test_non_finite_evaluation_is_never_recorded(tmp_path, spec):
    ckpt = tmp_path / "ckpt.pt"
    with pytest.raises(NonFiniteError, match=r"Step 2 of 4: the evaluation returned non-finite return_mean=nan"
                                             r".*no checkpoint was written"):
        fit(make_updater(spec), make_rb().sample, 4, checkpoint_path=ckpt, eval_every=2,
            evaluate=lambda s: {"return_mean": float("nan")})
    assert not ckpt.exists()


@pytest.mark.parametrize("kwargs,message", [
    ({"num_steps": -5}, "num_steps=-5: expected an integer >= 0"),
    ({"num_steps": 2.5}, "num_steps=2.5: expected an integer >= 0"),
    ({"checkpoint_every": 0}, "checkpoint_every=0: expected an integer >= 1"),
    ({"eval_every": 0}, "eval_every=0: expected an integer >= 1"),
    ({"log_every": 0}, "log_every=0: expected an integer >= 1"),
])
def test_fit_refuses_bad_arguments_before_any_step(tmp_path, spec, kwargs, message):
    kwargs = {"num_steps": 4, **kwargs}
    num_steps = kwargs.pop("num_steps")
    with pytest.raises(ValueError, match=message):
        fit(make_updater(spec), make_rb().sample, num_steps, checkpoint_path=tmp_path / "c.pt", **kwargs)
    assert not (tmp_path / "c.pt").exists()
