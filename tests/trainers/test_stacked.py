"""The stacked multi-run engine: one run is VfOUpdater, K runs are K VfOUpdaters, runs are isolated.

Tolerances. Every formula, the Adam update and the target refresh are the same per element, but
the engine computes each linear layer as a batched ``baddbmm`` over ``[K, in, out]`` weights
where ``nn.Linear`` calls ``addmm`` on ``[out, in]`` weights, and the ``"fused"`` Adam kernel
is vectorised differently from the for-loop Adam ``VfOUpdater`` uses on a CPU: the CPU GEMM and
vector kernels may then round a sum or a division differently (measured on this project's CPU:
bitwise over 30 steps at 64 units with ``optimizer="for-loop"``; 1 ulp differences at 16 units,
from the GEMM, and with the fused Adam). Such a 1-ulp difference stays at the 1e-7 level over the
few steps run here (``ATOL``); a wrong formula, a mixed-up run or a missed target refresh moves
the parameters by ~1e-3 per step (lr 1e-3) and fails by orders of magnitude.
"""
from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import assert_refuses_unstackable_batches, make_transitions
from tensordict import TensorDict
from torch import nn

from torchrl_vfo.data import MixtureReplayBuffer
from torchrl_vfo.modules import make_discretized_actor, make_mlp, make_value_network
from torchrl_vfo.objectives._params import plain_actor_parts
from torchrl_vfo.trainers import VfOUpdater
from torchrl_vfo.trainers.stacked import (
    StackedLinear,
    StackedMixtureSampler,
    StackedVfOUpdater,
    batch_stream_seed,
    run_view,
    stack_modules,
)
from torchrl_vfo.transforms import ObservationRewardTransform

ROOT = Path(__file__).resolve().parents[2]
ATOL, RTOL = 1e-5, 1e-4
STEPS = 12
INTERVAL = 5  # target refreshes at steps 5 and 10 (and at other steps for a shifted counter)


def make_rb(batch_size=16):
    expert = make_transitions(64, act_dim=None, reward=False, terminated_every=7)
    background = make_transitions(64, terminated_every=5)
    return MixtureReplayBuffer(expert, background, batch_size=batch_size, transform=ObservationRewardTransform())


def make_updater(spec, seed, *, cells=(16, 16), encoder="none", **kwargs):
    torch.manual_seed(seed)
    kwargs.setdefault("lr", 1e-3)
    kwargs.setdefault("target_update_interval", INTERVAL)
    return VfOUpdater(make_discretized_actor(3, spec, cells, num_bins=11, encoder=encoder),
                      make_value_network(3, cells, encoder=encoder), **kwargs)


def run_tensors(upd: VfOUpdater) -> dict:
    """Everything a run's future depends on: weights, target weights, Adam moments, counter."""
    out = {f"value.{n}": p for n, p in upd.value_network.named_parameters()}
    out.update({f"actor.{n}": p for n, p in upd.actor.named_parameters()})
    out.update({f"target.{k}": v for k, v in upd.value_loss.target_value_network_params.items(True, True)})
    for opt_name, opt in (("value_optim", upd.value_optim), ("actor_optim", upd.actor_optim)):
        for i, p in enumerate(opt.param_groups[0]["params"]):
            for key, value in opt.state.get(p, {}).items():
                out[f"{opt_name}.{i}.{key}"] = value
    out["counter"] = torch.tensor(upd.target_updater.counter)
    return {k: v.detach().clone() for k, v in out.items()}


def assert_runs_close(a: VfOUpdater, b: VfOUpdater, **tol):
    ta, tb = run_tensors(a), run_tensors(b)
    assert ta.keys() == tb.keys()
    for key in ta:
        torch.testing.assert_close(ta[key], tb[key], msg=key, **({"atol": ATOL, "rtol": RTOL} | tol))


def assert_runs_equal(a: VfOUpdater, b: VfOUpdater):
    ta, tb = run_tensors(a), run_tensors(b)
    assert ta.keys() == tb.keys()
    for key in ta:
        assert torch.equal(ta[key], tb[key]), key


def assert_td_equal(got, ref):
    assert set(ref.keys(True, True)) == set(got.keys(True, True))
    for key in ref.keys(True, True):
        torch.testing.assert_close(got[key], ref[key], equal_nan=True, rtol=0, atol=0, msg=str(key))


def test_stack_modules_computes_each_module_and_refuses_what_it_cannot_stack():
    nets = [make_mlp(3, 2, (8, 8), encoder="multiscale") for _ in range(3)]
    stacked = stack_modules(nets)
    assert sum(isinstance(m, StackedLinear) for m in stacked.modules()) == 3
    x = torch.randn(3, 4, 5, 3)  # any batch shape after the run dimension
    for k in range(3):
        torch.testing.assert_close(stacked(x)[k], nets[k](x[k]))
    # the stacked parameters have the modules' names; run_view gives run k's tensor back
    for name, p in stacked.named_parameters():
        assert torch.equal(run_view(name, p, 2), nets[2].get_parameter(name))
    with pytest.raises(NotImplementedError, match="LayerNorm|0.weight"):
        stack_modules([nn.Sequential(nn.LayerNorm(3), nn.Linear(3, 1)) for _ in range(2)])
    with pytest.raises(ValueError, match="architecture"):
        stack_modules([make_mlp(3, 1, (8,)), make_mlp(3, 1, (4,))])


def test_sampler_gives_each_run_its_own_single_run_stream():
    """Run k's batches are what the single-run MixtureReplayBuffer draws with a generator seeded
    like run k's (ReplayBuffer.set_rng, seeded batch_stream_seed(seed): not the initialisation's
    stream), entry for entry, NaN fill and flag included."""
    rb = make_rb()
    sampler = StackedMixtureSampler(rb, seeds=[3, 7])
    references = []
    for seed in (3, 7):
        assert batch_stream_seed(seed) != seed
        gen = torch.Generator().manual_seed(batch_stream_seed(seed))
        rb.expert.set_rng(gen)
        rb.background.set_rng(gen)
        references.append([rb.sample() for _ in range(3)])
    stacked = [sampler.sample() for _ in range(3)]
    for k in range(2):
        for step in range(3):
            assert_td_equal(stacked[step][k], references[k][step])
    state = sampler.state_dict()
    after = sampler.sample()
    sampler.load_state_dict(state)
    assert_td_equal(sampler.sample(), after)


@pytest.mark.parametrize("optimizer", ["for-loop", "fused"])
def test_one_run_reproduces_vfo_updater(spec, optimizer):
    """K = 1, fp32, the same batches: the weights, target weights, Adam moments and counter of
    VfOUpdater after each step (to ATOL, see the module docstring), and the same diagnostics."""
    upd = make_updater(spec, 0)
    engine = StackedVfOUpdater.from_updaters([upd], optimizer=optimizer)
    sampler = StackedMixtureSampler(make_rb(), seeds=[0])
    for _ in range(STEPS):
        batch = sampler.sample()
        out = engine.update(batch)
        ref = upd.update(batch[0])
        assert set(out.keys()) == set(ref.keys()) | {"failed"}
        for key in ref.keys():
            torch.testing.assert_close(out[key][0], ref[key], atol=ATOL, rtol=RTOL, msg=key)
        assert_runs_close(engine.run_updater(0), upd)
    # the exported run is a VfOUpdater that goes on where the run is
    resumed = engine.run_updater(0)
    batch = sampler.sample()
    resumed.update(batch[0])
    engine.update(batch)
    assert_runs_close(engine.run_updater(0), resumed)


def test_stacked_runs_reproduce_separate_updaters(spec):
    """Three runs with their own seeds, temperatures, clips, learning rates and target phases:
    each is the VfOUpdater of its settings on its own batches."""
    settings = [dict(temperature=0.5, max_weight=None, lr=1e-3), dict(temperature=1.0, max_weight=5.0, lr=5e-4),
                dict(temperature=2.0, max_weight=None, lr=1e-3)]
    updaters = [make_updater(spec, seed, encoder="multiscale", **s) for seed, s in enumerate(settings)]
    updaters[1].target_updater.counter = 2  # a run whose target refreshes at other steps
    engine = StackedVfOUpdater.from_updaters(updaters)
    sampler = StackedMixtureSampler(make_rb(), seeds=[0, 1, 2])
    for _ in range(STEPS):
        batch = sampler.sample()
        out = engine.update(batch)
        for k, upd in enumerate(updaters):
            ref = upd.update(batch[k])
            torch.testing.assert_close(out["loss_actor"][k], ref["loss_actor"], atol=ATOL, rtol=RTOL)
            torch.testing.assert_close(out["loss_value"][k], ref["loss_value"], atol=ATOL, rtol=RTOL)
    for k, upd in enumerate(updaters):
        assert_runs_close(engine.run_updater(k), upd)
    assert engine.run_updater(1).target_updater.counter == updaters[1].target_updater.counter != \
        updaters[0].target_updater.counter


def test_stacked_runs_equal_one_run_engines(spec):
    """A run's result does not depend on the runs stacked with it: K runs and K one-run engines
    agree (to ATOL: a [K, ...] GEMM may round like K [1, ...] GEMMs or not, by shape)."""
    updaters = [make_updater(spec, seed) for seed in range(3)]
    engine = StackedVfOUpdater.from_updaters(updaters)
    singles = [StackedVfOUpdater.from_updaters([u]) for u in updaters]
    sampler = StackedMixtureSampler(make_rb(), seeds=[0, 1, 2])
    for _ in range(STEPS):
        batch = sampler.sample()
        engine.update(batch)
        for k, single in enumerate(singles):
            single.update(batch[k:k + 1])
    for k, single in enumerate(singles):
        assert_runs_close(engine.run_updater(k), single.run_updater(0))


@pytest.mark.parametrize("where", ["observation", "action", "reward"])
def test_a_non_finite_batch_stops_its_run_only(spec, where):
    """A NaN in run 1's batch: run 1 is reported by index and keeps its state from before that
    step; runs 0 and 2 are bitwise what they are when run 1's batch is clean."""
    updaters = [make_updater(spec, seed) for seed in range(3)]
    engine = StackedVfOUpdater.from_updaters(updaters)
    clean = StackedVfOUpdater.from_updaters(updaters)
    sampler = StackedMixtureSampler(make_rb(), seeds=[0, 1, 2])
    batches = [sampler.sample() for _ in range(6)]
    for batch in batches[:3]:
        engine.update(batch)
        clean.update(batch)
    before = engine.run_updater(1)
    broken = batches[3].clone()
    key = {"observation": "observation", "action": "action", "reward": ("next", "reward")}[where]
    broken[key][1, -1] = float("nan")  # the last row is a background row
    out = engine.update(broken)
    clean.update(batches[3])
    assert out["failed"].tolist() == [False, True, False]
    assert engine.alive == [True, False, True]
    assert list(engine.failures) == [1] and "update 4" in engine.failures[1]
    assert torch.isnan(out["loss_value"][1]) and torch.isfinite(out["loss_value"][[0, 2]]).all()
    for batch in batches[4:]:  # the others go on; run 1 stays stopped, its diagnostics NaN
        out = engine.update(batch)
        clean.update(batch)
    assert out["failed"].tolist() == [False, True, False] and torch.isnan(out["loss_actor"][1])
    for k in (0, 2):
        assert_runs_equal(engine.run_updater(k), clean.run_updater(k))
    assert_runs_equal(engine.run_updater(1), before)
    # loading a state revives the run
    engine.load_run_state_dict(1, clean.run_state_dict(1))
    assert engine.alive == [True, True, True] and not engine.failures
    assert_runs_equal(engine.run_updater(1), clean.run_updater(1))


def test_state_dict_round_trip_and_per_run_resume(spec):
    updaters = [make_updater(spec, seed) for seed in range(2)]
    engine = StackedVfOUpdater.from_updaters(updaters)
    sampler = StackedMixtureSampler(make_rb(), seeds=[0, 1])
    for _ in range(3):
        engine.update(sampler.sample())
    other = StackedVfOUpdater([make_discretized_actor(3, spec, (16, 16), num_bins=11) for _ in range(2)],
                              [make_value_network(3, (16, 16)) for _ in range(2)],
                              lr=1e-3, target_update_interval=INTERVAL)
    other.load_state_dict(copy.deepcopy(engine.state_dict()))
    batch = sampler.sample()
    a, b = engine.update(batch), other.update(batch)
    assert (a == b).all()
    for k in range(2):
        assert_runs_equal(engine.run_updater(k), other.run_updater(k))
    # a run's slice in VfOUpdater's format: a single-run job resumes it, an engine reloads it
    state = engine.run_state_dict(1)
    single = make_updater(spec, 5)
    single.load_state_dict(state)
    assert_runs_equal(single, engine.run_updater(1))
    one = StackedVfOUpdater([make_discretized_actor(3, spec, (16, 16), num_bins=11)], [make_value_network(3, (16, 16))],
                            lr=1e-3, target_update_interval=INTERVAL)
    one.load_run_state_dict(0, state)
    assert one.num_updates == engine.num_updates
    assert_runs_equal(one.run_updater(0), single)
    for _ in range(INTERVAL):  # and both go on alike (their Adam states were loaded, not reset)
        batch = sampler.sample()
        one.update(batch[1:])
        single.update(batch[1])
    assert_runs_close(one.run_updater(0), single)
    with pytest.raises(ValueError, match="step together"):
        other.load_run_state_dict(0, make_updater(spec, 0).state_dict())
    # the exported actor is a plain TorchRL actor holding run 1's weights
    actor = engine.export_actor(1)
    net = plain_actor_parts(actor)[0].module
    for name, p in engine.policy.named_parameters():
        assert torch.equal(net.get_parameter(name), run_view(name, p, 1))


def test_bf16_precision_keeps_float32_weights_and_losses(spec):
    """bf16: autocast forward passes, float32 master weights, Adam state, losses and
    diagnostics; the first step's losses are the fp32 engine's to bf16 accuracy, and the target
    network computes in bf16 from a copy refreshed with it (the encoder's gains stay float32)."""
    updaters = [make_updater(spec, seed, cells=(32, 32), encoder="multiscale") for seed in range(2)]
    fp32 = StackedVfOUpdater.from_updaters(updaters)
    bf16 = StackedVfOUpdater.from_updaters(updaters, precision="bf16")
    sampler = StackedMixtureSampler(make_rb(), seeds=[0, 1])
    batch = sampler.sample()
    a, b = fp32.update(batch), bf16.update(batch)
    for key in ("loss_value", "loss_actor", "value", "advantage"):
        assert b[key].dtype == torch.float32
        torch.testing.assert_close(b[key], a[key], atol=0.05, rtol=0.05, msg=key)
    assert all(p.dtype == torch.float32 for p in bf16.value.parameters())
    assert all(v.dtype == torch.float32 for s in bf16.optim.state.values() for v in s.values())
    assert {p.dtype for p in bf16._target_lowp.parameters()} == {torch.bfloat16}
    assert bf16._target_lowp.get_buffer("0.scales").dtype == torch.float32
    for _ in range(INTERVAL):
        bf16.update(sampler.sample())
    for p, low in zip(bf16.target_value.parameters(), bf16._target_lowp.parameters()):
        assert torch.equal(p.to(torch.bfloat16), low)
    assert not torch.equal(bf16.target_value.get_parameter("1.0.weight"), fp32.target_value.get_parameter("1.0.weight"))


@pytest.mark.parametrize("hardware", [True, False])
def test_bf16_warns_on_a_cpu_without_bf16_matmuls(spec, monkeypatch, recwarn, hardware):
    from torchrl_vfo.trainers import stacked

    monkeypatch.setattr(stacked, "cpu_has_bf16_matmul", lambda: hardware)
    updaters = [make_updater(spec, seed) for seed in range(2)]
    StackedVfOUpdater.from_updaters(updaters)  # fp32: never
    StackedVfOUpdater.from_updaters(updaters, precision="bf16")
    slow = [w for w in recwarn.list if "bf16 matrix instructions" in str(w.message)]
    assert len(slow) == (0 if hardware else 1)
    if slow:
        assert "precision='fp32'" in str(slow[0].message)


def test_refuses_batches_it_cannot_stack(spec):
    engine = StackedVfOUpdater.from_updaters([make_updater(spec, 0), make_updater(spec, 1)])
    batch = StackedMixtureSampler(make_rb(), seeds=[0, 1]).sample()
    assert_refuses_unstackable_batches(engine, batch)
    with pytest.raises(ValueError, match="differs"):
        StackedVfOUpdater.from_updaters([make_updater(spec, 0), make_updater(spec, 1, gamma=0.9)])
    with pytest.raises(ValueError, match="3 values for 2 runs"):
        StackedVfOUpdater([make_discretized_actor(3, spec, (8,))] * 2, [make_value_network(3, (8,))] * 2,
                          temperature=[1.0, 2.0, 3.0])


def test_no_background_rows_gives_a_zero_policy_loss(spec):
    rb = MixtureReplayBuffer(make_transitions(64, act_dim=None, reward=False), None, alpha=0.0, batch_size=8,
                             transform=ObservationRewardTransform())
    engine = StackedVfOUpdater([make_discretized_actor(3, spec, (8,))] * 2, [make_value_network(3, (8,))] * 2)
    out = engine.update(StackedMixtureSampler(rb, seeds=[0, 1]).sample())
    assert out["loss_actor"].tolist() == [0.0, 0.0] and torch.isfinite(out["loss_value"]).all()


def test_benchmark_stacked_mode_prints_the_speed_up_last():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "update_speed.py"), "--runs", "2", "--precision", "bf16",
         "--num-cells", "16", "--blocks", "1", "--steps", "2", "--threads", "1"],
        capture_output=True, text=True, check=True, timeout=300,
    ).stdout.strip().splitlines()
    assert out[-1].startswith("aggregate speed-up") and float(out[-1].split()[-1]) > 0


def test_docstring_example_batch_layout():
    """The [K, B] layout update() takes: run-major, the same expert rows in every run."""
    batch = StackedMixtureSampler(make_rb(8), seeds=[0, 1, 2]).sample()
    assert isinstance(batch, TensorDict) and batch.batch_size == (3, 8)
    assert (batch["is_expert"] == batch["is_expert"][:1]).all()


def make_rbs(sizes, expert=None, **kwargs):
    """One mixture buffer per run, each with its own background dataset (``sizes`` rows, other
    data), all sharing one expert dataset."""
    expert = make_transitions(64, act_dim=None, reward=False, terminated_every=7) if expert is None else expert
    out = []
    for i, n in enumerate(sizes):
        torch.manual_seed(100 + i)
        background = make_transitions(n, terminated_every=5)
        out.append(MixtureReplayBuffer(expert, background, batch_size=kwargs.get("batch_size", 16),
                                       alpha=kwargs.get("alpha", 0.5), transform=ObservationRewardTransform()))
    return out


def test_sampler_gives_each_run_its_own_dataset():
    """One buffer per run (the rungs of a ladder): run k's batches are what a one-run sampler on
    buffer k with seed k draws, entry for entry; a dataset shared by the buffers (the expert
    demonstrations) is stored once, the background datasets one after the other."""
    rbs = make_rbs([40, 64, 90])
    seeds = [5, 5, 9]  # the same seed on two datasets still gives each its own rows
    sampler = StackedMixtureSampler(rbs, seeds=seeds)
    singles = [StackedMixtureSampler(rb, seeds=[s]) for rb, s in zip(rbs, seeds)]
    assert sampler._expert["observation"].shape[0] == 64
    assert sampler._background["observation"].shape[0] == 40 + 64 + 90
    for _ in range(4):
        batch = sampler.sample()
        for k, single in enumerate(singles):
            assert_td_equal(batch[k], single.sample()[0])
    # each run's background rows come from its own dataset
    batch = sampler.sample()
    for k, rb in enumerate(rbs):
        own = rb.background.storage[: len(rb.background)]["observation"]
        rows = batch["observation"][k][~batch["is_expert"][k].squeeze(-1)]
        assert (rows[:, None] == own[None]).all(-1).any(-1).all()
    state = sampler.state_dict()
    after = sampler.sample()
    sampler.load_state_dict(state)
    assert_td_equal(sampler.sample(), after)


def test_engine_trains_runs_on_their_own_datasets(spec):
    """K runs on K datasets reproduce K VfOUpdaters, each on its own buffer and stream."""
    rbs = make_rbs([40, 90])
    updaters = [make_updater(spec, s) for s in (0, 1)]
    engine = StackedVfOUpdater.from_updaters(updaters)
    sampler = StackedMixtureSampler(rbs, seeds=[0, 1])
    singles = [StackedMixtureSampler(rb, seeds=[s]) for rb, s in zip(rbs, (0, 1))]
    for _ in range(STEPS):
        engine.update(sampler.sample())
        for upd, single in zip(updaters, singles):
            upd.update(single.sample()[0])
    for k, upd in enumerate(updaters):
        assert_runs_close(engine.run_updater(k), upd)


def test_sampler_refuses_buffers_that_do_not_stack():
    rbs = make_rbs([40, 64])
    with pytest.raises(ValueError, match="2 buffers for 3 runs"):
        StackedMixtureSampler(rbs, seeds=[0, 1, 2])
    other_alpha = make_rbs([40], alpha=0.25)[0]
    with pytest.raises(ValueError, match="same alpha and batch size"):
        StackedMixtureSampler([rbs[0], other_alpha], seeds=[0, 1])
    bigger = make_rbs([40], batch_size=32)[0]
    with pytest.raises(ValueError, match="same alpha and batch size"):
        StackedMixtureSampler([rbs[0], bigger], seeds=[0, 1])
    background = make_transitions(50, terminated_every=5)
    background.set("extra", torch.zeros(50, 2))
    odd = MixtureReplayBuffer(rbs[0].expert.storage[: len(rbs[0].expert)], background, batch_size=16,
                              transform=ObservationRewardTransform())
    with pytest.raises(ValueError, match="different entries.*extra"):
        StackedMixtureSampler([rbs[0], odd], seeds=[0, 1])
    wide = make_transitions(50, obs_dim=4, terminated_every=5)
    wide_rb = MixtureReplayBuffer(make_transitions(64, obs_dim=4, act_dim=None, reward=False), wide,
                                  batch_size=16, transform=ObservationRewardTransform())
    with pytest.raises(ValueError, match="different shapes or dtypes"):
        StackedMixtureSampler([rbs[0], wide_rb], seeds=[0, 1])
    untransformed = MixtureReplayBuffer(rbs[0].expert.storage[: 64], make_transitions(50), batch_size=16)
    with pytest.raises(ValueError, match="transforms"):
        StackedMixtureSampler([rbs[0], untransformed], seeds=[0, 1])
