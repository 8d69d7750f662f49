"""Success rate of the scripted robosuite demonstrators, and the env's steps/s.

For each task, ``--episodes`` attempts of :func:`torchrl_vfo.envs.robosuite_demos.record_demos`
(attempt ``i`` reset with seed ``--seed + i``, failures kept so that they are counted), then
the steps/s of :class:`~torchrl_vfo.envs.robosuite.RobosuiteEnv` under random actions, with
low-dimensional observations only and with the two 84x84 cameras (``--images``).

    MUJOCO_GL=egl python benchmarks/robosuite_demos.py [--tasks Lift PickPlaceCan NutAssemblySquare]
        [--episodes 50] [--seed 0] [--speed-steps 400] [--images]

Prints one line per task: successes / attempts, the mean and range of the successful
episodes' lengths, and the demonstrator's own steps/s.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from torchrl_vfo.envs.robosuite import IMAGE_KEYS, ROBOSUITE_TASKS, RobosuiteEnv
from torchrl_vfo.envs.robosuite_demos import record_demos


def env_speed(task: str, steps: int, images: bool) -> float:
    """Random-action steps/s of a :class:`RobosuiteEnv` (TorchRL ``rollout``, resets included)."""
    kwargs = {"image_keys": IMAGE_KEYS, "from_pixels": True} if images else {}
    env = RobosuiteEnv(task, **kwargs)
    env.set_seed(0)
    env.rollout(10, break_when_any_done=False)  # warm-up (numba, renderer)
    t0 = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(ROBOSUITE_TASKS), choices=ROBOSUITE_TASKS)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--speed-steps", type=int, default=400, help="0 skips the steps/s measurement")
    parser.add_argument("--images", action="store_true", help="also measure steps/s with the two cameras")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for task in args.tasks:
        t0 = time.perf_counter()
        data, summary = record_demos(task, args.episodes, seed=args.seed, only_successful=False,
                                     max_attempts=args.episodes)
        elapsed = time.perf_counter() - t0
        success = data["next", "success"].reshape(-1)
        ends = torch.cat([data["episode"][1:] != data["episode"][:-1], torch.tensor([True])])
        lengths = np.asarray(summary["episode_lengths"])
        ok = np.zeros(len(lengths), bool)
        for e in range(len(lengths)):
            ok[e] = bool(success[data["episode"] == e].any())
        line = (f"{task}: {summary['successes']}/{summary['attempts']} successes "
                f"({100 * summary['success_rate']:.0f}%), successful episodes' length "
                f"{lengths[ok].mean():.0f} [{lengths[ok].min()}, {lengths[ok].max()}], "
                f"demonstrator {int(ends.sum())} episodes at {len(data) / elapsed:.0f} steps/s")
        if args.speed_steps:
            line += f"; env {env_speed(task, args.speed_steps, False):.0f} steps/s low-dim"
            if args.images:
                line += f", {env_speed(task, args.speed_steps, True):.0f} steps/s with 2x84x84 images"
        print(line, flush=True)


if __name__ == "__main__":
    main()
