"""Environment steps/s of the SIBench builder's rollouts against a plain gymnasium loop.

Three loops roll out the same policy (the shipped expert's TanhNormal MLP, or a random
256x256 one with ``--random-policy``), one after the other, repeated in interleaved blocks:

* ``plain``: one ``gymnasium`` environment, the policy's ``nn.Module`` called on every step
  (``obs -> torch -> MLP -> tanh(loc) -> numpy``), nothing stored. This is the reference.
* ``builder``: :func:`torchrl_vfo.data.rollout_episodes`, the function every dataset builder
  uses: ``--num-envs`` gymnasium environments in lockstep, one batched call of the TorchRL
  actor per step, every transition stored and returned as a TED ``TensorDict``.
* ``collector`` (``--collector``): TorchRL's ``Collector`` over one ``GymEnv``, for reference.

    python benchmarks/rollout_speed.py [--task HalfCheetah-v5] [--steps 20000] [--blocks 3]

The last number of the last line is the ratio builder / plain (issue target: >= 0.7).
"""
from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_vfo.data import load_expert, rollout_episodes
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.envs import make_env, task_spec
from torchrl_vfo.modules import make_tanh_normal_actor


def plain_loop(task: str, mlp: torch.nn.Module, steps: int, seed: int) -> float:
    env = gym.make(task)
    obs, _ = env.reset(seed=seed)
    t0 = time.perf_counter()
    with torch.no_grad():
        for _ in range(steps):
            out = mlp(torch.as_tensor(obs, dtype=torch.float32))
            action = torch.tanh(out[: out.shape[-1] // 2]).numpy()
            obs, _, term, trunc, _ = env.step(action)
            if term or trunc:
                obs, _ = env.reset()
    elapsed = time.perf_counter() - t0
    env.close()
    return steps / elapsed


def builder_loop(task: str, actor, steps: int, seed: int, num_envs: int) -> float:
    episodes = max(num_envs, steps // task_spec(task).max_episode_steps)
    t0 = time.perf_counter()
    data, _ = rollout_episodes(task, actor, episodes, num_envs=num_envs, seed=seed, exploration="deterministic")
    return data.batch_size.numel() / (time.perf_counter() - t0)


def collector_loop(task: str, actor, steps: int, seed: int) -> float:
    from torchrl.collectors import Collector

    env = make_env(task, seed=seed)
    collector = Collector(env, actor, frames_per_batch=1000, total_frames=steps)
    t0 = time.perf_counter()
    frames = 0
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for batch in collector:
            frames += batch.numel()
    elapsed = time.perf_counter() - t0
    collector.shutdown()
    return frames / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="HalfCheetah-v5")
    parser.add_argument("--steps", type=int, default=20_000, help="environment steps per loop and block")
    parser.add_argument("--blocks", type=int, default=3)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--random-policy", action="store_true")
    parser.add_argument("--collector", action="store_true", help="also time TorchRL's Collector")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.random_policy:
        torch.manual_seed(0)
        actor = make_tanh_normal_actor(task_spec(args.task).obs_dim, action_spec_for(args.task), (256, 256))
    else:
        actor, _ = load_expert(args.task)
    mlp = actor.module[0].module[0]  # the MLP producing (loc, raw scale)
    rates: dict[str, list[float]] = {"plain": [], "builder": []}
    if args.collector:
        rates["collector"] = []
    for block in range(args.blocks):
        rates["plain"].append(plain_loop(args.task, mlp, args.steps, seed=block))
        rates["builder"].append(builder_loop(args.task, actor, args.steps, block, args.num_envs))
        if args.collector:
            rates["collector"].append(collector_loop(args.task, actor, args.steps, seed=block))
        print(f"block {block}: " + ", ".join(f"{k} {v[-1]:.0f} steps/s" for k, v in rates.items()), flush=True)
    med = {k: statistics.median(v) for k, v in rates.items()}
    print(
        f"{args.task}, {args.threads} thread(s), {args.steps} steps x {args.blocks} blocks, "
        f"builder num_envs={args.num_envs}: "
        + ", ".join(f"{k} {v:.0f} steps/s (median)" for k, v in med.items())
    )
    if args.collector:
        print(f"collector / plain: {med['collector'] / med['plain']:.3f}")
    print(f"builder / plain: {np.round(med['builder'] / med['plain'], 3)}")


if __name__ == "__main__":
    main()
