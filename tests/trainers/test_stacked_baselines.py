"""The stacked baselines: one run is the LossUpdater, K runs are K LossUpdaters, runs are isolated.

Tolerances (``ATOL``, ``RTOL``), as in ``test_stacked.py``: every formula, the Adam update and the
target refresh are the same per element, but the engine computes each linear layer as a batched
``baddbmm`` over ``[K, in, out]`` weights where ``nn.Linear`` calls ``addmm`` on ``[out, in]``
weights, its per-run means reduce ``[K, n]`` tensors (DILO's: masked sums over the run's rows
divided by their count, where ``DILOLoss`` takes the mean of the selected rows), and the fused
Adam kernel is vectorised differently from the for-loop Adam ``LossUpdater`` runs on a CPU: the
CPU kernels may then round a sum or a division differently (1 ulp). Measured over the 12 steps
run here (K = 1 and K = 3, every algorithm): at most 2.4e-7 (absolute) on the weights, target
weights and Adam moments, and 4.8e-7 on the outputs (1 ulp of a loss of 2-4), well within
``ATOL = 1e-5`` / ``RTOL = 1e-4``; a wrong formula, a mixed-up run, a missed phase switch
or target refresh moves the parameters by ~1e-3 per step (lr 1e-3; every test checks that they
moved by more than ``MOVED``) and fails by orders of magnitude. SQIL's policy samples are the
same draws as the single run's (the single run is given the engine's per-run generator state),
so its runs are compared to the same tolerance.
"""
from __future__ import annotations

import copy

import pytest
import torch
from conftest import assert_refuses_unstackable_batches, make_transitions
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_vfo.modules import make_discretized_actor, make_discriminator, make_value_network
from torchrl_vfo.objectives import DiscriminatorLoss
from torchrl_vfo.trainers.algorithms import (
    LossUpdater,
    algorithm_spec,
    build_algorithm,
    make_sampler,
)
from torchrl_vfo.trainers.stacked import StackedMixtureSampler, StackedVfOUpdater
from torchrl_vfo.trainers.stacked_baselines import (
    StackedBaselineSampler,
    StackedBCOUpdater,
    StackedBCUpdater,
    StackedDILOUpdater,
    StackedSMODICEUpdater,
    StackedSQILUpdater,
    stack_updaters,
)

ATOL, RTOL = 1e-5, 1e-4
MOVED = 1e-3  # the least a trained weight must have moved over STEPS (100 x ATOL)
STEPS = 12
INTERVAL = 5  # SQIL's target refreshes at steps 5 and 10
PRETRAIN = 5  # BCO: 5 inverse-model steps, then the policy
ALGORITHMS = ("bc", "bco", "sqil", "smodice", "dilo")
CLASSES = {"bc": StackedBCUpdater, "bco": StackedBCOUpdater, "sqil": StackedSQILUpdater,
           "smodice": StackedSMODICEUpdater, "dilo": StackedDILOUpdater}
# what each algorithm's runs may differ in besides lr (one value per run of a 3-run engine)
PER_RUN = {"sqil": {"temperature": [0.5, 1.0, 2.0], "max_weight": [None, 1.5, None]},
           "dilo": {"temperature": [10.0, 0.5, 2.0], "max_weight": [None, 1.2, None]},
           "smodice": {"max_weight": [None, 1.1, None]}}


def _data():
    gen = torch.random.fork_rng()
    with gen:
        torch.manual_seed(123)
        expert = make_transitions(64, act_dim=None, reward=False, terminated_every=7)
        background = make_transitions(64, reward=False, terminated_every=5, truncated_every=6)
        expert_actions = TensorDict(action=torch.rand(64, 2) * 2 - 1, batch_size=[64])
        disc = make_discriminator(3, (8,)).requires_grad_(False)
    return expert, background, expert_actions, disc


def make_rb(name, batch_size=16):
    expert, background, expert_actions, disc = _data()
    return make_sampler(algorithm_spec(name), expert, background, batch_size=batch_size,
                        expert_actions=expert_actions, discriminator=disc)


def make_stream(name, seeds):
    return StackedBaselineSampler(make_rb(name), seeds=seeds)


def make_updater(name, spec, seed, *, lr=1e-3, **settings) -> LossUpdater:
    torch.manual_seed(seed)
    upd = build_algorithm(name, 3, spec, num_cells=(16, 16), num_bins=11, lr=lr, target_update_interval=INTERVAL,
                          pretrain_steps=PRETRAIN)[0]
    for key, value in settings.items():  # temperature / max_weight, as build_algorithm would set them
        setattr(upd.loss, key, value)
    return upd


def run_tensors(upd: LossUpdater) -> dict:
    """Everything a run's future depends on: weights, target weights, Adam moments, counters."""
    out = {f"loss.{k}": v for k, v in upd.loss.state_dict().items()}
    for key, opt in upd.optimizers.items():
        out[f"{key}.lr"] = torch.tensor(opt.param_groups[0]["lr"])
        for i, p in enumerate(opt.param_groups[0]["params"]):
            for n, v in opt.state.get(p, {}).items():
                out[f"{key}.{i}.{n}"] = v
    out["step_count"] = torch.tensor(upd.step_count)
    out["counter"] = torch.tensor(-1 if upd.target_updater is None else upd.target_updater.counter)
    return {k: v.detach().clone() for k, v in out.items()}


def assert_runs_close(a: LossUpdater, b: LossUpdater):
    ta, tb = run_tensors(a), run_tensors(b)
    assert ta.keys() == tb.keys()
    for key in ta:
        torch.testing.assert_close(ta[key], tb[key], atol=ATOL, rtol=RTOL, msg=key)


def assert_runs_equal(a: LossUpdater, b: LossUpdater):
    ta, tb = run_tensors(a), run_tensors(b)
    assert ta.keys() == tb.keys()
    for key in ta:
        assert torch.equal(ta[key], tb[key]), key


def assert_moved(before: dict, upd: LossUpdater):
    """Every trained network's weights moved by more than MOVED (so ATOL would catch an error)."""
    after = run_tensors(upd)
    for key in upd.optimizers:
        moved = max((after[k] - before[k]).abs().max().item() for k in before
                    if k.startswith("loss.") and "_params." in k and not k.startswith("loss.target")
                    and k.endswith("weight") and _in_group(upd, key, k))
        assert moved > MOVED, key


def _in_group(upd, key, state_key):
    net = {"loss_bc": "actor_network", "loss_actor": "actor_network", "loss_inverse": "inverse_model",
           "loss_value": "value_network", "loss_qvalue": "value_network"}[key]
    return state_key.startswith(f"loss.{net}_params.")


class Lockstep:
    """Steps an engine and single-run updaters (run k on ``batch[k]``) on the same batches; for
    SQIL the single runs draw their policy samples from the engine's per-run generator states."""

    def __init__(self, engine, singles):
        self.engine, self.singles = engine, singles

    def step(self, batch):
        states = [g.get_state() for g in getattr(self.engine, "generators", [])]
        out = self.engine.update(batch)
        refs = []
        for k, upd in self.singles.items():
            row = batch[k]
            if states:
                torch.set_rng_state(states[k])
            refs.append(upd.update(row))
            if states:  # the single run made exactly the engine's run-k draws
                assert torch.equal(torch.get_rng_state(), self.engine.generators[k].get_state())
            if "td_error" in row.keys():
                torch.testing.assert_close(batch["td_error"][k], row["td_error"], atol=ATOL, rtol=RTOL)
        return out, refs


# ----------------------------------------------------------------------------------- one run
@pytest.mark.parametrize("name", ALGORITHMS)
def test_one_run_reproduces_loss_updater(spec, name):
    """K = 1, fp32, the same batches: each step's outputs, and the weights, target weights,
    Adam moments and counters of the single-run LossUpdater (to ATOL, see the module docstring)."""
    upd = make_updater(name, spec, 0)
    engine = stack_updaters([make_updater(name, spec, 0)], **({"seeds": [7]} if name == "sqil" else {}))
    assert type(engine) is CLASSES[name]
    before = run_tensors(upd)
    stream = make_stream(name, [0])
    lock = Lockstep(engine, {0: upd})
    for _ in range(STEPS):
        out, (ref,) = lock.step(stream.sample())
        assert set(out.keys()) == set(ref.keys()) | {"failed"}
        for key in ref.keys():
            torch.testing.assert_close(out[key][0], ref[key], atol=ATOL, rtol=RTOL, msg=key)
        assert_runs_close(engine.run_updater(0), upd)
    assert_moved(before, upd)
    if name == "bco":
        assert engine.step_count == STEPS and engine._group_steps == {"loss_inverse": PRETRAIN,
                                                                      "loss_actor": STEPS - PRETRAIN}


def test_one_run_reproduces_loss_updater_with_for_loop_adam(spec):
    upd = make_updater("dilo", spec, 0)
    engine = StackedDILOUpdater.from_updaters([make_updater("dilo", spec, 0)], optimizer="for-loop")
    stream = make_stream("dilo", [0])
    for _ in range(STEPS):
        batch = stream.sample()
        engine.update(batch)
        upd.update(batch[0])
    assert_runs_close(engine.run_updater(0), upd)


# ------------------------------------------------------------------------------------ K runs
@pytest.mark.parametrize("name", ALGORITHMS)
def test_stacked_runs_reproduce_separate_updaters(spec, name):
    """Three runs with their own seeds, learning rates, temperatures and clips (where the loss has
    them) and, for SQIL, target phases: each is the LossUpdater of its settings on its batches."""
    lrs = [1e-3, 5e-4, 1e-3]
    per_run = PER_RUN.get(name, {})
    def make():
        made = [make_updater(name, spec, seed, lr=lrs[seed], **{n: v[seed] for n, v in per_run.items()})
                for seed in range(3)]
        if name == "sqil":
            made[1].target_updater.counter = 2  # a run whose target refreshes at other steps
        return made

    updaters = make()
    engine = stack_updaters(make())
    for n, values in per_run.items():
        assert engine.settings[n] == values
    before = [run_tensors(u) for u in updaters]
    stream = make_stream(name, [0, 1, 2])
    lock = Lockstep(engine, dict(enumerate(updaters)))
    for _ in range(STEPS):
        out, refs = lock.step(stream.sample())
        for k, ref in enumerate(refs):
            for key in ref.keys():
                torch.testing.assert_close(out[key][k], ref[key], atol=ATOL, rtol=RTOL, msg=f"{key} of run {k}")
    for k, upd in enumerate(updaters):
        assert_runs_close(engine.run_updater(k), upd)
        assert_moved(before[k], upd)
    if name == "sqil":
        assert engine.run_updater(1).target_updater.counter == updaters[1].target_updater.counter != \
            updaters[0].target_updater.counter
    if name == "smodice":  # the clipped run's weights were clipped
        assert out["weight_max"][1] <= 1.1 < max(out["weight_max"][0], out["weight_max"][2])


def test_dilo_runs_count_their_own_valid_rows(spec):
    """DILO's rows with an unknown s'' differ between runs' batches: each run's means and weight
    maximum are over its own valid rows (one run's batch is made all valid, the other's not)."""
    updaters = [make_updater("dilo", spec, seed) for seed in range(2)]
    engine = StackedDILOUpdater.from_updaters([make_updater("dilo", spec, seed) for seed in range(2)])
    batch = make_stream("dilo", [0, 1]).sample()
    valid = batch["next", "next_valid"]
    valid[0] = True
    valid[1, -3:] = False
    assert not torch.equal(valid[0], valid[1])
    out = engine.update(batch)
    for k, upd in enumerate(updaters):
        ref = upd.update(batch[k])
        for key in ref.keys():
            torch.testing.assert_close(out[key][k], ref[key], atol=ATOL, rtol=RTOL, msg=key)
        assert_runs_close(engine.run_updater(k), upd)
    # a run with no valid expert row stops (DILOLoss raises), the other goes on
    batch = make_stream("dilo", [2, 3]).sample()
    batch["next", "next_valid"][1][batch["is_expert"][1]] = False
    out = engine.update(batch)
    assert out["failed"].tolist() == [False, True] and "no valid expert row" in engine.failures[1]


@pytest.mark.parametrize("name", ["sqil", "smodice", "dilo"])
def test_multi_step_data_discounts_per_row(spec, name):
    """MultiStep data (``steps_to_next_obs``): the TD targets discount v(s') by gamma ** steps
    per row, as the single-run losses do (and the result differs from one-step data)."""
    updaters = [make_updater(name, spec, seed) for seed in range(2)]
    kwargs = {"seeds": [0, 1]} if name == "sqil" else {}
    engine = stack_updaters([make_updater(name, spec, seed) for seed in range(2)], **kwargs)
    one_step = stack_updaters([make_updater(name, spec, seed) for seed in range(2)], **kwargs)
    stream = make_stream(name, [0, 1])
    lock = Lockstep(engine, dict(enumerate(updaters)))
    for i in range(4):
        batch = stream.sample()
        plain = batch.clone()
        steps = torch.randint(1, 4, (2, 16, 1))
        batch["steps_to_next_obs"] = torch.where(batch["next", "terminated"], 1, steps)
        out, refs = lock.step(batch)
        for k, ref in enumerate(refs):
            for key in ref.keys():
                torch.testing.assert_close(out[key][k], ref[key], atol=ATOL, rtol=RTOL, msg=key)
        if i == 0:
            first = one_step.update(plain)
            assert not torch.allclose(first["loss_value" if name != "sqil" else "loss_qvalue"],
                                      out["loss_value" if name != "sqil" else "loss_qvalue"], atol=1e-4)
    for k, upd in enumerate(updaters):
        assert_runs_close(engine.run_updater(k), upd)


# ----------------------------------------------------------------------------- isolation
@pytest.mark.parametrize("where", ["observation", "action"])
@pytest.mark.parametrize("name", ALGORITHMS)
def test_a_non_finite_batch_stops_its_run_only(spec, name, where):
    """A NaN in run 1's batch: run 1 is reported by index and keeps its state from before that
    step (its exported actor and its policy_action too); runs 0 and 2 are bitwise what they are
    when run 1's batch is clean."""
    kwargs = {"seeds": [0, 1, 2]} if name == "sqil" else {}
    engine = stack_updaters([make_updater(name, spec, seed) for seed in range(3)], **kwargs)
    clean = stack_updaters([make_updater(name, spec, seed) for seed in range(3)], **kwargs)
    stream = make_stream(name, [0, 1, 2])
    batches = [stream.sample() for _ in range(7)]
    for batch in batches[:PRETRAIN + 1]:  # BCO: into the policy phase
        engine.update(batch)
        clean.update(batch)
    before = engine.run_updater(1)
    broken = batches[PRETRAIN + 1].clone()
    broken[where][1, -1] = float("nan")  # the last row is a background row
    out = engine.update(broken)
    clean.update(batches[PRETRAIN + 1])
    assert out["failed"].tolist() == [False, True, False]
    assert engine.alive == [True, False, True] and list(engine.failures) == [1]
    assert f"update {PRETRAIN + 2}" in engine.failures[1]
    loss = next(k for k in out.keys() if k.startswith("loss"))
    assert torch.isnan(out[loss][1]) and torch.isfinite(out[loss][[0, 2]]).all()
    for _ in range(2):  # the others go on; run 1 stays stopped, its outputs NaN
        out = engine.update(batches[-1])
        clean.update(batches[-1])
    assert out["failed"].tolist() == [False, True, False] and torch.isnan(out[loss][1])
    for k in (0, 2):
        assert_runs_equal(engine.run_updater(k), clean.run_updater(k))
    assert_runs_equal(engine.run_updater(1), before)
    obs = torch.randn(3, 6, 3)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        frozen = before.loss.actor_network(TensorDict(observation=obs[1], batch_size=[6]))["action"]
    torch.testing.assert_close(engine.policy_action(obs)[1], frozen)
    # loading a state revives the run
    engine.load_run_state_dict(1, clean.run_state_dict(1))
    assert engine.alive == [True, True, True] and not engine.failures
    assert_runs_equal(engine.run_updater(1), clean.run_updater(1))


# ---------------------------------------------------------------------------------- state
@pytest.mark.parametrize("name", ALGORITHMS)
def test_run_state_dict_resumes_in_a_fresh_loss_updater(spec, name):
    """run_state_dict(k) is the LossUpdater.state_dict format: a fresh single-run updater loads it
    and goes on as the engine's run (across BCO's phase switch and SQIL's target refresh); a
    one-run engine loads it too, and the engine's own state_dict round-trips."""
    updaters = [make_updater(name, spec, seed) for seed in range(2)]
    engine = stack_updaters(updaters, **({"seeds": [3, 4]} if name == "sqil" else {}))
    stream = make_stream(name, [0, 1])
    for _ in range(3):
        engine.update(stream.sample())
    state = engine.run_state_dict(1)
    single = make_updater(name, spec, 5)
    single.load_state_dict(copy.deepcopy(state))
    assert_runs_equal(single, engine.run_updater(1))
    one = stack_updaters([make_updater(name, spec, 6)], **({"seeds": [4]} if name == "sqil" else {}))
    one.load_run_state_dict(0, state)
    assert one.step_count == engine.step_count
    if name == "sqil":
        one.generators[0].set_state(engine.generators[1].get_state())
    other = stack_updaters([make_updater(name, spec, 8 + k) for k in range(2)])
    other.load_state_dict(copy.deepcopy(engine.state_dict()))
    lock = Lockstep(engine, {1: single})
    before = run_tensors(single)
    for _ in range(INTERVAL + 1):
        batch = stream.sample()
        other_out = other.update(batch.clone())
        one.update(batch[1:].clone())
        out, _ = lock.step(batch)
        assert (out == other_out).all()
    assert_runs_close(engine.run_updater(1), single)
    # to ATOL: a [2, ...] GEMM may round like a [1, ...] one or not, by shape
    assert_runs_close(one.run_updater(0), engine.run_updater(1))
    assert_moved(before, single)
    for k in range(2):
        assert_runs_equal(other.run_updater(k), engine.run_updater(k))
    with pytest.raises(ValueError, match="step together"):
        engine.load_run_state_dict(0, make_updater(name, spec, 0).state_dict())


# ---------------------------------------------------------------------------------- bf16
@pytest.mark.parametrize("name", ALGORITHMS)
def test_bf16_runs_and_stays_close_to_fp32(spec, name):
    """bf16 autocast forward passes: float32 weights, Adam states and outputs, finite losses
    within bf16 accuracy (~3 significant digits: 5%) of the fp32 engine's on the same batch."""
    kwargs = {"seeds": [0, 1]} if name == "sqil" else {}
    fp32 = stack_updaters([make_updater(name, spec, seed) for seed in range(2)], **kwargs)
    bf16 = stack_updaters([make_updater(name, spec, seed) for seed in range(2)], precision="bf16", **kwargs)
    stream = make_stream(name, [0, 1])
    batch = stream.sample()
    a, b = fp32.update(batch.clone()), bf16.update(batch.clone())
    for key in a.keys():
        if key != "failed":
            assert b[key].dtype == torch.float32 and torch.isfinite(b[key]).all(), key
            torch.testing.assert_close(b[key], a[key], atol=0.05, rtol=0.05, msg=key)
    for _ in range(PRETRAIN + 1):
        out = bf16.update(stream.sample())
    assert not out["failed"].any()
    assert all(torch.isfinite(v).all() for k, v in out.items() if k != "failed")
    assert all(p.dtype == torch.float32 for m in bf16.nets.values() for p in m.parameters())
    assert all(v.dtype == torch.float32 for o in bf16.optimizers.values() for s in o.state.values()
               for v in s.values())


# ------------------------------------------------------------------------------ actions
@pytest.mark.parametrize("name", ALGORITHMS)
def test_policy_action_is_each_runs_exported_actor(spec, name):
    updaters = [make_updater(name, spec, seed) for seed in range(3)]
    engine = stack_updaters(updaters)
    stream = make_stream(name, [0, 1, 2])
    for _ in range(2):
        engine.update(stream.sample())
    obs = torch.randn(3, 7, 3)
    action = engine.policy_action(obs, "deterministic")
    assert action.shape == (3, 7, 2)
    for k in range(3):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            ref = engine.export_actor(k)(TensorDict(observation=obs[k], batch_size=[7]))["action"]
        torch.testing.assert_close(action[k], ref)
    sampled = engine.policy_action(obs, ExplorationType.RANDOM)
    assert sampled.shape == (3, 7, 2) and (sampled.abs() <= 1).all() and not torch.equal(sampled, action)


def test_vfo_policy_action_is_each_runs_exported_actor(spec):
    """StackedVfOUpdater.policy_action: run k's deterministic action is export_actor(k)'s, a
    failed run's is its frozen actor's."""
    from torchrl_vfo.data import MixtureReplayBuffer
    from torchrl_vfo.transforms import ObservationRewardTransform

    torch.manual_seed(0)
    rb = MixtureReplayBuffer(make_transitions(64, act_dim=None, reward=False), make_transitions(64), batch_size=16,
                             transform=ObservationRewardTransform())
    engine = StackedVfOUpdater([make_discretized_actor(3, spec, (16,), num_bins=11) for _ in range(3)],
                               [make_value_network(3, (16,)) for _ in range(3)], lr=1e-3)
    sampler = StackedMixtureSampler(rb, seeds=[0, 1, 2])
    engine.update(sampler.sample())
    broken = sampler.sample()
    broken["observation"][2, -1] = float("nan")
    engine.update(broken)
    engine.update(sampler.sample())
    assert engine.alive == [True, True, False]
    obs = torch.randn(3, 5, 3)
    action = engine.policy_action(obs)
    assert action.shape == (3, 5, 2)
    for k in range(3):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            ref = engine.export_actor(k)(TensorDict(observation=obs[k], batch_size=[5]))["action"]
        torch.testing.assert_close(action[k], ref)
    assert engine.policy_action(obs, "random").shape == (3, 5, 2)


# --------------------------------------------------------------------------- construction
def test_stack_updaters_dispatches_and_refuses(spec):
    from torchrl_vfo.trainers import VfOUpdater

    vfo = [build_algorithm("vfo_bin", 3, spec, num_cells=(8,))[0] for _ in range(2)]
    assert isinstance(vfo[0], VfOUpdater) and type(stack_updaters(vfo)) is StackedVfOUpdater
    with pytest.raises(ValueError, match="different kinds"):
        stack_updaters([make_updater("bc", spec, 0), make_updater("dilo", spec, 1)])
    disc = DiscriminatorLoss(make_discriminator(3, (8,)))
    with pytest.raises(NotImplementedError, match="DiscriminatorLoss"):
        stack_updaters([LossUpdater(disc, {"loss_discriminator": disc.discriminator_network_params})])
    with pytest.raises(NotImplementedError, match="str"):
        stack_updaters(["not an updater"])
    # shared settings must agree, and are named
    with pytest.raises(ValueError, match="gamma"):
        stack_updaters([make_updater("sqil", spec, 0), build_algorithm(
            "sqil", 3, spec, num_cells=(16, 16), num_bins=11, gamma=0.9, target_update_interval=INTERVAL)[0]])
    with pytest.raises(ValueError, match="phases"):
        stack_updaters([make_updater("bco", spec, 0), build_algorithm(
            "bco", 3, spec, num_cells=(16, 16), num_bins=11, pretrain_steps=PRETRAIN + 1)[0]])
    lamda = make_updater("dilo", spec, 1)
    lamda.loss.lamda = 0.5
    with pytest.raises(ValueError, match="lamda"):
        stack_updaters([make_updater("dilo", spec, 0), lamda])
    with pytest.raises(ValueError, match="architecture"):
        stack_updaters([make_updater("bc", spec, 0),
                        build_algorithm("bc", 3, spec, num_cells=(8, 8), num_bins=11)[0]])
    stepped = make_updater("bc", spec, 1)
    stepped.update(make_stream("bc", [0]).sample()[0])
    with pytest.raises(ValueError, match="step together"):
        stack_updaters([make_updater("bc", spec, 0), stepped])
    engine = stack_updaters([make_updater("dilo", spec, 0), make_updater("dilo", spec, 1)])
    batch = make_stream("dilo", [0, 1]).sample()
    assert_refuses_unstackable_batches(engine, batch)


def test_sampler_draws_initial_observations_per_run():
    """SMODICE's buffer (its transform ends with an InitialObservationSampler, which cannot take
    a [K, B] batch): the other entries are StackedMixtureSampler's, the initial observations come
    from the dataset's episode starts, from per-run streams that the state dict restores."""
    rb = make_rb("smodice")
    with pytest.raises(RuntimeError, match="initial_observation"):
        StackedMixtureSampler(rb, seeds=[0, 1]).sample()
    sampler = StackedBaselineSampler(rb, seeds=[0, 1])
    state = sampler.state_dict()
    batch = sampler.sample()
    assert batch["initial_observation"].shape == (2, 16, 3)
    pool = rb.transform[-1].initial_observations
    assert (batch["initial_observation"].reshape(-1, 1, 3) == pool).all(-1).any(-1).all()
    assert not torch.equal(batch["initial_observation"][0], batch["initial_observation"][1])
    plain = StackedMixtureSampler(make_rb("dilo"), seeds=[0, 1]).sample()  # the same row indices
    torch.testing.assert_close(batch["observation"], plain["observation"])
    sampler.load_state_dict(state)
    again = sampler.sample()
    assert set(again.keys(True, True)) == set(batch.keys(True, True))
    for key in batch.keys(True, True):  # NaN: the expert rows' background-only entries
        torch.testing.assert_close(again[key], batch[key], rtol=0, atol=0, equal_nan=True, msg=str(key))


def test_sampler_refuses_a_state_without_its_initial_observation_streams():
    """A state without the initial-observation generators (a StackedMixtureSampler's, or one of
    another buffer) would resume SMODICE's s_0 draws from fresh streams: it is refused, not
    half-loaded."""
    sampler = StackedBaselineSampler(make_rb("smodice"), seeds=[0, 1])
    plain = StackedMixtureSampler(make_rb("dilo"), seeds=[0, 1]).state_dict()
    with pytest.raises(ValueError, match="initial-observation"):
        sampler.load_state_dict(plain)
    with pytest.raises(ValueError, match="initial-observation"):
        StackedBaselineSampler(make_rb("dilo"), seeds=[0, 1]).load_state_dict(sampler.state_dict())
    before = [g.get_state() for g in sampler.generators]
    with pytest.raises(ValueError):
        sampler.load_state_dict({**sampler.state_dict(), "initial_generators": []})
    assert all(torch.equal(a, g.get_state()) for a, g in zip(before, sampler.generators))  # untouched


@pytest.mark.parametrize("name", ["bc", "dilo"])
def test_adamw_weight_decay_is_kept(spec, name):
    """Updaters with AdamW (weight_decay > 0, the paper's robomimic setting) stack into AdamW, not
    Adam's coupled L2: the runs match their separate AdamW updaters."""
    def make(seed):
        torch.manual_seed(seed)
        return build_algorithm(name, 3, spec, num_cells=(16, 16), num_bins=11, lr=1e-3, weight_decay=0.1)[0]

    updaters = [make(0), make(1)]
    engine = stack_updaters([make(0), make(1)])
    assert all(type(opt) is torch.optim.AdamW for opt in engine.optimizers.values())
    stream = make_stream(name, [0, 1])
    for _ in range(STEPS):
        batch = stream.sample()
        engine.update(batch)
        for k, upd in enumerate(updaters):
            upd.update(batch[k])
    for k, upd in enumerate(updaters):
        assert_runs_close(engine.run_updater(k), upd)


def test_sampler_gives_each_run_its_own_dataset_and_initial_observations():
    """SMODICE runs on two datasets (one buffer each): run k's batch, its initial observations
    included, is what the one-run sampler of buffer k with seed k draws."""
    expert, _, expert_actions, disc = _data()
    rbs = []
    for i in range(2):
        torch.manual_seed(200 + i)
        background = make_transitions(48 + 16 * i, reward=False, terminated_every=5, truncated_every=6)
        rbs.append(make_sampler(algorithm_spec("smodice"), expert, background, batch_size=16,
                                expert_actions=expert_actions, discriminator=disc))
    pools = [rb.transform[-1].initial_observations for rb in rbs]
    assert not torch.equal(pools[0][:1], pools[1][:1])
    sampler = StackedBaselineSampler(rbs, seeds=[3, 3])
    singles = [StackedBaselineSampler(rb, seeds=[3]) for rb in rbs]
    for _ in range(3):
        batch = sampler.sample()
        for k, single in enumerate(singles):
            ref = single.sample()[0]
            for key in ref.keys(True, True):
                torch.testing.assert_close(batch[k][key], ref[key], rtol=0, atol=0, equal_nan=True, msg=str(key))
            assert (batch["initial_observation"][k][:, None] == pools[k][None]).all(-1).any(-1).all()
    with pytest.raises(ValueError, match="initial observations and others do not"):
        StackedBaselineSampler([rbs[0], make_rb("dilo")], seeds=[0, 1])
