"""Updates/s of a full VfO update: torchrl_vfo loss modules + MixtureReplayBuffer vs plain PyTorch.

Paper sizes: two 512-unit MLPs (value, policy), batch 256, 101 bins per action dimension
(Gaussian-kernel head), HalfCheetah dimensions (17 obs, 6 actions), alpha = 0.5.
Both loops run the same maths (TD(0) value step with target network + terminal bootstrap,
exponentiated AWR on background rows, Adam, hard target update every 200 steps). Blocks of
the two are interleaved, in alternating order, and the ratio is the median over adjacent pairs
of blocks of library time / plain time: these machines are noisy and drift, and a pair's two
blocks see the same machine state.

    python benchmarks/update_speed.py [--blocks 10] [--steps 50] [--threads 0] [--compile]
    python benchmarks/update_speed.py --runs K [--precision {fp32,bf16}] [--num-cells N]

The last number of the last line is the ratio library_time / plain_time (1.0 = no overhead).
``--compile`` also times the library update under ``torch.compile`` (what the recipes'
``compile.enabled=true`` does), interleaved with the other two; its compilation is not timed.
``--num-cells N`` sets the width of both hidden layers of every network (default 512).
``--device cuda`` runs both loops (data, networks, batches) on a GPU, each block timed to its
last kernel.
Both loops run in one process after ``torchrl_vfo.allocator.keep_freed_memory()`` (what the
recipes do); ``--default-malloc`` leaves glibc's thresholds alone. The library's Adam is the
fused one (``torchrl_vfo.trainers.vfo.make_adam``); the plain loop's is torch's default on a CPU
(the for-loop Adam) unless ``--plain-fused``.

With ``--runs K`` it times the stacked engine instead (``torchrl_vfo.trainers.stacked``: K
independent runs, seeds 0..K-1, each with its own batch stream, in ``--precision``) against the
plain single-run fp32 loop, blocks interleaved the same way; the last number of the last line is
then the aggregate speed-up, K x plain_time / stacked_time (K runs' updates/s over one plain
run's), median over adjacent block pairs. ``--optimizer`` picks the stacked engine's Adam
(``fused``, ``foreach``, ``for-loop``), ``--compile`` compiles its losses
(``StackedVfOUpdater(compile=True)``; compilation not timed) and ``--profile`` prints a
``torch.profiler`` table of a few stacked steps after the timing.
"""
from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch
from tensordict import TensorDict
from torch import nn

from torchrl_vfo.allocator import keep_freed_memory
from torchrl_vfo.data import MixtureReplayBuffer
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.modules import make_discretized_actor, make_value_network
from torchrl_vfo.trainers import VfOUpdater
from torchrl_vfo.trainers.stacked import OneRunSampler, StackedMixtureSampler, StackedVfOUpdater
from torchrl_vfo.transforms import ObservationRewardTransform

OBS, ACT, BINS, HIDDEN, BATCH, GAMMA, N = 17, 6, 101, 512, 256, 0.99, 100_000
PLAIN_ADAM: dict = {}  # the plain loop's Adam flags (--plain-fused: {"fused": True})
DEVICE = torch.device("cpu")  # --device


def datasets():
    g = torch.Generator().manual_seed(0)
    term = torch.rand(N, 1, generator=g) < 0.001

    def base():
        return {
            "observation": torch.randn(N, OBS, generator=g),
            ("next", "observation"): torch.randn(N, OBS, generator=g),
            ("next", "terminated"): term.clone(),
            ("next", "truncated"): torch.zeros(N, 1, dtype=torch.bool),
            ("next", "done"): term.clone(),
        }

    expert = TensorDict(base(), [N])
    background = TensorDict(
        {**base(), "action": torch.rand(N, ACT, generator=g) * 2 - 1, ("next", "reward"): torch.randn(N, 1, generator=g)},
        [N],
    )
    return expert.to(DEVICE), background.to(DEVICE)


class Library:
    def __init__(self, expert, background):
        actor = make_discretized_actor(OBS, action_spec_for("HalfCheetah-v5"), (HIDDEN, HIDDEN), num_bins=BINS)
        value = make_value_network(OBS, (HIDDEN, HIDDEN))
        self.updater = VfOUpdater(actor.to(DEVICE), value.to(DEVICE), gamma=GAMMA, max_weight=100.0)  # Plain's clip
        rb = MixtureReplayBuffer(expert, background, alpha=0.5, batch_size=BATCH,
                                 transform=ObservationRewardTransform())
        self.sampler = OneRunSampler(StackedMixtureSampler(rb, seeds=[0]))  # the recipes' one-seed stream

    def step(self):
        self.updater.update(self.sampler.sample())


class Stacked:
    """``runs`` independent VfO runs (seeds 0..runs-1) in one stacked engine, same sizes and clip."""

    def __init__(self, expert, background, runs, precision, optimizer, compile=False):
        actors, values = [], []
        for seed in range(runs):
            torch.manual_seed(seed)
            actors.append(make_discretized_actor(OBS, action_spec_for("HalfCheetah-v5"), (HIDDEN, HIDDEN),
                                                 num_bins=BINS).to(DEVICE))
            values.append(make_value_network(OBS, (HIDDEN, HIDDEN)).to(DEVICE))
        self.updater = StackedVfOUpdater(actors, values, gamma=GAMMA, max_weight=100.0, precision=precision,
                                         optimizer=optimizer, compile=compile)
        rb = MixtureReplayBuffer(expert, background, alpha=0.5, batch_size=BATCH, transform=ObservationRewardTransform())
        self.sampler = StackedMixtureSampler(rb, seeds=range(runs))

    def step(self):
        self.updater.update(self.sampler.sample())


class CompiledLibrary(Library):
    def __init__(self, expert, background):
        super().__init__(expert, background)
        self.updater.update = torch.compile(self.updater.update)


class Plain:
    """The same maths written directly against tensors and nn.Modules."""

    def __init__(self, expert, background):
        def mlp(out):
            return nn.Sequential(nn.Linear(OBS, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, out))

        self.value = mlp(1).to(DEVICE)
        self.target = copy.deepcopy(self.value).requires_grad_(False)
        self.policy = mlp(ACT * BINS).to(DEVICE)
        pos = torch.arange(BINS, dtype=torch.float32)
        d = pos[:, None] - pos[None, :]
        k = torch.where(d.abs() <= 8, torch.exp(-(d**2) / 8), 0.0)
        self.kernel_t = (k / k.sum(-1, keepdim=True)).T.contiguous().to(DEVICE)
        # torch's default Adam on a CPU is the for-loop one; --plain-fused gives this loop the
        # fused kernel the library uses (torchrl_vfo.trainers.vfo.make_adam)
        self.opt_v = torch.optim.Adam(self.value.parameters(), lr=3e-4, **PLAIN_ADAM)
        self.opt_p = torch.optim.Adam(self.policy.parameters(), lr=3e-4, **PLAIN_ADAM)
        self.e = {k: expert.get(k) for k in ("observation", ("next", "observation"), ("next", "terminated"))}
        self.b = {k: background.get(k) for k in ("observation", ("next", "observation"), ("next", "terminated"), "action")}
        self.n_e = round(0.5 * BATCH)
        self.count = 0

    def step(self):
        ie = torch.randint(N, (self.n_e,), device=DEVICE)
        ib = torch.randint(N, (BATCH - self.n_e,), device=DEVICE)
        obs = torch.cat([self.e["observation"][ie], self.b["observation"][ib]])
        nobs = torch.cat([self.e[("next", "observation")][ie], self.b[("next", "observation")][ib]])
        term = torch.cat([self.e[("next", "terminated")][ie], self.b[("next", "terminated")][ib]])
        action = self.b["action"][ib]
        r = torch.cat([torch.ones(self.n_e, 1, device=DEVICE), torch.zeros(BATCH - self.n_e, 1, device=DEVICE)])
        v = self.value(obs)
        with torch.no_grad():
            target = r + GAMMA * torch.where(term, r / (1 - GAMMA), self.target(nobs))
            nb = slice(self.n_e, BATCH)
            v_both = self.value(torch.cat([obs[nb], nobs[nb]]))  # v(s), v(s') in one pass
            v_s, v_next = v_both[: BATCH - self.n_e], v_both[BATCH - self.n_e :]
            adv = r[nb] + GAMMA * torch.where(term[nb], r[nb] / (1 - GAMMA), v_next) - v_s
            w = torch.exp(adv.squeeze(-1)).clamp_max(100.0)
        loss_v = ((v - target) ** 2).mean()
        logits = (self.policy(obs[nb]).reshape(-1, BINS) @ self.kernel_t).reshape(-1, ACT, BINS)
        idx = ((action + 1) / 2 * (BINS - 1)).round().clamp(0, BINS - 1).long()
        logp = torch.log_softmax(logits, -1).gather(-1, idx.unsqueeze(-1)).squeeze(-1).sum(-1)
        loss_p = -(w * logp).mean()
        self.opt_v.zero_grad(set_to_none=True)
        self.opt_p.zero_grad(set_to_none=True)
        loss_v.backward()
        loss_p.backward()
        self.opt_v.step()
        self.opt_p.step()
        self.count += 1
        if self.count % 200 == 0:
            self.target.load_state_dict(self.value.state_dict())


def interleaved_times(impls: dict, blocks: int, steps: int) -> dict:
    """``{name: [seconds per update of each block]}``: one warm-up block each (compilation
    included), then ``blocks`` rounds of one block each, in alternating order."""
    for impl in impls.values():
        time_block(impl, 10)
    times = {name: [] for name in impls}
    names = list(impls)
    for block in range(blocks):
        for name in names if block % 2 == 0 else names[::-1]:
            times[name].append(time_block(impls[name], steps))
    return times


def time_block(impl, steps):
    _sync()
    t0 = time.perf_counter()
    for _ in range(steps):
        impl.step()
    _sync()
    return (time.perf_counter() - t0) / steps


def _sync():
    if DEVICE.type == "cuda":  # the kernels queued by a block belong to its time
        torch.cuda.synchronize(DEVICE)


def main():
    global HIDDEN, DEVICE
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=10)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--compile", action="store_true", help="also time the compiled update")
    parser.add_argument("--compile-mode", default=None,
                        help="torch.compile mode of the stacked losses (e.g. reduce-overhead: CUDA graphs)")
    parser.add_argument("--num-cells", type=int, default=HIDDEN, help="hidden width of every network")
    parser.add_argument("--runs", type=int, default=0, help="time K stacked runs against the plain loop")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32", help="of the stacked runs")
    parser.add_argument("--optimizer", choices=("fused", "foreach", "for-loop"), default="fused",
                        help="Adam of the stacked runs")
    parser.add_argument("--profile", action="store_true", help="profile a few stacked steps")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:i]: where both loops run")
    parser.add_argument("--plain-fused", action="store_true",
                        help="the plain loop uses the fused Adam too (default: torch's CPU default, for-loop)")
    parser.add_argument("--default-malloc", action="store_true",
                        help="leave glibc's malloc thresholds as they are (default: keep_freed_memory)")
    args = parser.parse_args()
    if not args.default_malloc:
        keep_freed_memory()
    if args.plain_fused:
        PLAIN_ADAM["fused"] = True
    DEVICE = torch.device(args.device)
    if DEVICE.type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: this torch build sees no CUDA device")
    if args.threads:
        torch.set_num_threads(args.threads)
    HIDDEN = args.num_cells
    torch.manual_seed(0)
    expert, background = datasets()
    if args.runs:
        return stacked_main(args, expert, background)
    impls = {"library": Library(expert, background), "plain": Plain(expert, background)}
    if args.compile:
        impls["compiled"] = CompiledLibrary(expert, background)
    times = interleaved_times(impls, args.blocks, args.steps)
    med = {k: statistics.median(v) for k, v in times.items()}
    ratio = {k: statistics.median(a / b for a, b in zip(times[k], times["plain"])) for k in times}
    print(f"device={DEVICE} threads={torch.get_num_threads()} batch={BATCH} hidden={HIDDEN} bins={BINS} "
          f"plain_adam={PLAIN_ADAM or 'default'} "
          f"blocks={args.blocks}x{args.steps} steps")
    print(f"plain PyTorch loop : {1 / med['plain']:7.1f} updates/s ({1000 * med['plain']:.2f} ms/update)")
    if args.compile:
        print(f"torchrl_vfo compiled: {1 / med['compiled']:6.1f} updates/s "
              f"({1000 * med['compiled']:.2f} ms/update), "
              f"compiled / plain: {ratio['compiled']:.3f}")
    print(f"torchrl_vfo modules: {1 / med['library']:7.1f} updates/s ({1000 * med['library']:.2f} ms/update)")
    print(f"overhead ratio (library time / plain time, median over block pairs): {ratio['library']:.3f}")


def stacked_main(args, expert, background):
    compile = (args.compile_mode or True) if (args.compile or args.compile_mode) else False
    impls = {"stacked": Stacked(expert, background, args.runs, args.precision, args.optimizer, compile),
             "plain": Plain(expert, background)}
    times = interleaved_times(impls, args.blocks, args.steps)
    med = {k: statistics.median(v) for k, v in times.items()}
    speedup = statistics.median(args.runs * p / s for s, p in zip(times["stacked"], times["plain"]))
    print(f"device={DEVICE} threads={torch.get_num_threads()} batch={BATCH} hidden={HIDDEN} bins={BINS} runs={args.runs} "
          f"precision={args.precision} optimizer={args.optimizer} blocks={args.blocks}x{args.steps} steps")
    print(f"plain PyTorch loop (1 run, fp32): {1 / med['plain']:7.1f} updates/s ({1000 * med['plain']:.2f} ms/update)")
    print(f"stacked torchrl_vfo ({args.runs} runs, {args.precision}): {args.runs / med['stacked']:7.1f} aggregate "
          f"updates/s ({1000 * med['stacked']:.2f} ms per stacked update)")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            time_block(impls["stacked"], 5)
        print(prof.key_averages(group_by_input_shape=True).table(
            sort_by="self_cpu_time_total", row_limit=25, max_name_column_width=40, max_shapes_column_width=70))
    print(f"aggregate speed-up (stacked aggregate updates/s / plain updates/s, median over block pairs): {speedup:.3f}")


if __name__ == "__main__":
    main()
