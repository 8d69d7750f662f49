"""Steps/s of self-improvement collection: TorchRL's Collector pipeline against the batched rollout stepper.

Both collect complete episodes of the same policy (a discrete-head 512x512 MLP, the project's
default actor, untrained) on HalfCheetah-v5 (every episode 1000 steps, so both do the same
work) through :func:`torchrl_vfo.data.collect.collect_episodes`, in the dataset layout:

* ``torchrl``: ``Collector`` (the first episodes to start, complete) over a ``SerialEnv`` of
  ``--num-envs`` ``TransformedEnv(GymEnv, DoubleToFloat, RenameTransform, ObservationRewardTransform)``;
* ``rollout``: :func:`~torchrl_vfo.data.rollout.rollout_episodes` over ``--num-envs`` plain
  gymnasium envs, then the same reward transform on the stored rows.

Repeated in interleaved blocks (the median is reported), one thread:

    python benchmarks/collect_speed.py [--episodes 16] [--num-envs 16] [--blocks 3]

The last number of the last line is the ratio rollout / torchrl.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from torchrl_vfo.data.collect import collect_episodes
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.envs import task_spec
from torchrl_vfo.modules import make_actor


def steps_per_s(task, actor, episodes, collector, num_envs, seed) -> float:
    t0 = time.perf_counter()
    data, _ = collect_episodes(task, actor, episodes, collector=collector, num_envs=num_envs, seed=seed)
    return data.batch_size.numel() / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="HalfCheetah-v5")
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--blocks", type=int, default=3)
    parser.add_argument("--num-cells", type=int, nargs="+", default=[512, 512])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    actor = make_actor("discrete", task_spec(args.task).obs_dim, action_spec_for(args.task), tuple(args.num_cells))
    rates = {"torchrl": [], "rollout": []}
    for block in range(args.blocks):
        for name in rates:
            rates[name].append(steps_per_s(args.task, actor, args.episodes, name, args.num_envs, seed=block))
            print(f"block {block} {name}: {rates[name][-1]:.0f} steps/s", flush=True)
    median = {k: statistics.median(v) for k, v in rates.items()}
    print(f"{args.task}, {args.episodes} episodes, {args.num_envs} envs, {args.threads} thread(s): "
          f"torchrl {median['torchrl']:.0f} steps/s, rollout {median['rollout']:.0f} steps/s")
    print(f"speed ratio rollout / torchrl {median['rollout'] / median['torchrl']:.2f}")


if __name__ == "__main__":
    main()
