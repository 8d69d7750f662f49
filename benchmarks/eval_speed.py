"""Evaluating K stacked policies at once against K evaluations of one policy each.

The stacked engine's ``policy_action`` acts for all ``K`` runs in one batched call per step
(:func:`torchrl_vfo.data.evaluate_policies`: run ``k`` on its own ``--envs`` environments);
the baseline evaluates the ``K`` exported actors one after the other
(:func:`torchrl_vfo.data.evaluate_policy`, ``--envs`` environments each), and the reference is
one policy over ``K x --envs`` environments (the cost the batched evaluation should approach).
Paper sizes: 512-unit MLPs, 101-bin discretised head, HalfCheetah-v5 (1000-step episodes).

    python benchmarks/eval_speed.py [--runs 4] [--episodes 16] [--envs 16] [--threads 1]

Prints env steps/s of each and, as the last number of the last line, the speed-up of the
batched evaluation over the one-after-the-other one (time of the K evaluations / batched time).
"""
from __future__ import annotations

import argparse
import time

import torch

from torchrl_vfo.data import evaluate_policies, evaluate_policy
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.modules import make_discretized_actor, make_value_network
from torchrl_vfo.trainers import StackedVfOUpdater

TASK, OBS, STEPS = "HalfCheetah-v5", 17, 1000


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=16, help="per policy")
    parser.add_argument("--envs", type=int, default=16, help="environments per policy")
    parser.add_argument("--num-cells", type=int, default=512)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    k, cells = args.runs, (args.num_cells, args.num_cells)
    spec = action_spec_for(TASK)
    engine = StackedVfOUpdater([make_discretized_actor(OBS, spec, cells, encoder="multiscale") for _ in range(k)],
                               [make_value_network(OBS, cells, encoder="multiscale") for _ in range(k)])
    actors = [engine.export_actor(run) for run in range(k)]
    steps = k * args.episodes * STEPS

    def batched():
        evaluate_policies(TASK, lambda obs: engine.policy_action(obs, "random"), k, args.episodes,
                          num_envs=args.envs, exploration="random")

    def one_by_one():
        for actor in actors:
            evaluate_policy(TASK, actor, args.episodes, num_envs=args.envs, exploration="random")

    def one_wide():
        evaluate_policy(TASK, actors[0], k * args.episodes, num_envs=k * args.envs, exploration="random")

    times = {}
    for name, fn in (("batched", batched), ("one_by_one", one_by_one), ("one_wide", one_wide),
                     ("batched", batched), ("one_by_one", one_by_one), ("one_wide", one_wide)):
        t0 = time.perf_counter()
        fn()
        times.setdefault(name, []).append(time.perf_counter() - t0)
    best = {name: min(t) for name, t in times.items()}
    print(f"threads={args.threads} runs={k} episodes/policy={args.episodes} envs/policy={args.envs} "
          f"hidden={args.num_cells} ({steps} env steps per evaluation, best of 2)")
    print(f"K policies one after the other: {steps / best['one_by_one']:8.0f} env steps/s")
    print(f"one policy over K x envs:       {steps / best['one_wide']:8.0f} env steps/s")
    print(f"K stacked policies, batched:    {steps / best['batched']:8.0f} env steps/s "
          f"({best['batched'] / best['one_wide']:.2f}x the one-policy time)")
    print(f"speed-up of the batched evaluation over one policy at a time: {best['one_by_one'] / best['batched']:.2f}")


if __name__ == "__main__":
    main()
