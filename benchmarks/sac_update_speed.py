"""Milliseconds per SAC update of the expert trainer (:class:`torchrl_vfo.trainers.expert.ResumableSAC`),
with torch's fused Adam (``optim.fused=true``, the default) against its default one (``false``).

Both updaters are built from the same seed (the same initial weights) and step on batches of the
same random replay buffer, in interleaved blocks of alternating order; the ratio is the median
over adjacent pairs of blocks of fused / default time (these machines are noisy and drift, and a
pair's two blocks see the same machine state). The SAC update is TorchRL's ``SACLoss`` with the
trainer's networks (256-unit actor and two critics for the given task), batch 256.

    python benchmarks/sac_update_speed.py [--task Walker2d-v5] [--blocks 6] [--steps 50] [--threads 1] [--profile]

The last number of the last line is the ratio fused_time / default_time (< 1: fused is faster).
``--profile`` prints instead a ``torch.profiler`` table (operators by self CPU time) of
``--steps`` updates of the fused trainer: where an update's time goes.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_vfo.envs import task_spec
from torchrl_vfo.trainers.expert import ResumableSAC, SACSettings


def make_trainer(task: str, fused: bool) -> ResumableSAC:
    settings = SACSettings(task, fused_adam=fused, total_frames=10_000, buffer_size=10_000)
    return ResumableSAC(settings, tempfile.mkdtemp())  # seeded by settings.seed: same weights


def random_buffer(task: str, rows: int = 10_000, batch_size: int = 256) -> TensorDictReplayBuffer:
    spec = task_spec(task)
    g = torch.Generator().manual_seed(0)
    data = TensorDict({
        "observation": torch.randn(rows, spec.obs_dim, generator=g),
        "action": torch.rand(rows, spec.action_dim, generator=g) * 2 - 1,
        ("next", "observation"): torch.randn(rows, spec.obs_dim, generator=g),
        ("next", "reward"): torch.randn(rows, 1, generator=g),
        ("next", "done"): torch.zeros(rows, 1, dtype=torch.bool),
        ("next", "terminated"): torch.zeros(rows, 1, dtype=torch.bool),
    }, [rows])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(rows), batch_size=batch_size)
    rb.extend(data)
    return rb


def block(trainer: ResumableSAC, steps: int) -> float:
    start = time.perf_counter()
    trainer._update(steps)
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="Walker2d-v5")
    parser.add_argument("--blocks", type=int, default=6)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        trainer = make_trainer(args.task, True)
        trainer.rb = random_buffer(args.task)
        block(trainer, 10)  # warm-up
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            ms = 1e3 * block(trainer, args.steps)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
        print(f"{args.task}, {args.threads} thread(s): {ms:.2f} ms/update under the profiler")
        return
    trainers = {name: make_trainer(args.task, fused) for name, fused in (("default", False), ("fused", True))}
    for trainer in trainers.values():
        trainer.rb = random_buffer(args.task)
        block(trainer, 10)  # warm-up
    times = {name: [] for name in trainers}
    for b in range(args.blocks):
        order = ("default", "fused") if b % 2 == 0 else ("fused", "default")
        for name in order:
            times[name].append(block(trainers[name], args.steps))
    ratios = [f / d for f, d in zip(times["fused"], times["default"])]
    for name, values in times.items():
        print(f"{name:8s} Adam: {1e3 * statistics.median(values):6.2f} ms/update (median of {args.blocks} blocks)")
    print(f"{args.task}, {args.threads} thread(s): fused / default time {statistics.median(ratios):.3f}")


if __name__ == "__main__":
    main()
