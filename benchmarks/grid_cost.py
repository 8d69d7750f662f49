"""The CPU cost of a benchmark grid, measured on its own cells before it is launched.

The grid is described by the benchmark's own overrides (after ``--``): its task, level (or
``levels=[...]``: one stacked job over those rungs, one buffer per run, as the recipe stacks a
``-m level=...`` sweep), networks, precision, ``optim.steps``, ``eval.every``, ``eval.episodes``,
``eval.final_episodes``, ``eval.mode_episodes``, ``eval.num_envs``, ``discriminator.steps``. For
each algorithm, one stacked job of ``--runs`` seeds per level is built as ``recipes/benchmark.py``
builds it (the same thread, denormal and allocator settings) and timed: ``--updates`` updates
after ``--warmup``, and, for VfO-disc and SMODICE, ``--disc-steps-timed`` steps of one run's
discriminator pre-training. The batched evaluation is timed once (every algorithm's policy is the
same network): one call of ``eval.num_envs`` episodes per run and one of twice as many give the
cost per episode and per call (the environments' construction). The timings are scaled to the
job's ``optim.steps`` updates and its evaluations (``ceil(steps / eval.every)`` during training,
the final one and the mode's), then to ``--cells`` runs per algorithm.

    python benchmarks/grid_cost.py --runs 3 --cells 6 -- task=HalfCheetah-v5 level=1 root=<data root> \\
        precision=bf16 optim.steps=300000 eval.every=37500 eval.episodes=100 eval.final_episodes=1000 eval.num_envs=50

Prints one line per algorithm (measured speeds, core-hours per run, core-hours for the cells)
and the total. A grid runs one job per core, so time it with the other core as busy as the grid
will keep it. An episode that ends early (a falling Hopper) costs less than the full horizon the
evaluation timing sees on HalfCheetah; the estimate is an upper bound there.
"""
from __future__ import annotations

import argparse
import importlib.util
import math
import sys
import tempfile
import time
from pathlib import Path

import torch

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def _recipe(name: str):
    sys.path.insert(0, str(RECIPES))
    spec = importlib.util.spec_from_file_location(f"_grid_cost_{name}", RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def compose(overrides: list[str]):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(str(RECIPES / "config"), version_base=None):
        return hydra_compose("benchmark", overrides=overrides)


def build_job(bench, cfg, runs: int):
    """``(job, data of the first level, runs in the job)``: the stacked job of ``runs`` seeds per
    level of ``cfg``, built with the recipe's own ``stacked_engine`` and ``stacked_sampler`` (a
    fresh discriminator per run where the algorithm has one: a pre-trained one costs the same
    per update). Raises ``NotImplementedError`` for an algorithm without a stacked engine."""
    from torchrl_vfo.modules import make_discriminator
    from torchrl_vfo.trainers import algorithm_spec
    from torchrl_vfo.trainers.multirun import StackedRuns

    spec = algorithm_spec(cfg.algorithm)
    levels = [cfg.level] if cfg.get("levels") is None else list(cfg.levels)
    paths = bench._recipe_module("utils").benchmark_paths(cfg)
    datas = {level: bench.load_cell_data(cfg, paths[level]) for level in levels}
    alpha = bench.cell_row(cfg, spec)["alpha"]
    rows = [{"level": level, "seed": seed, "alpha": alpha} for level in levels for seed in range(runs)]
    engine = bench.stacked_engine(cfg, spec, [bench.build_cell(cfg, row["seed"])[0] for row in rows],
                                  [row["seed"] for row in rows])
    discs = [None] * len(rows)
    if spec.reward in ("disc", "log_ratio"):
        obs_dim = datas[levels[0]]["obs_dim"]
        discs = [make_discriminator(obs_dim, tuple(cfg.network.num_cells), encoder=cfg.network.encoder)
                 .requires_grad_(False) for _ in rows]
    job = StackedRuns(engine, bench.stacked_sampler(cfg, spec, rows, datas, discs))
    return job, datas[levels[0]], len(rows)


def time_discriminator(cfg, data, steps: int) -> float:
    """Seconds per step of one run's discriminator pre-training."""
    from torchrl_vfo.modules import make_discriminator
    from torchrl_vfo.trainers import algorithm_spec, train_discriminator
    from torchrl_vfo.trainers.algorithms import make_sampler

    disc = make_discriminator(data["obs_dim"], tuple(cfg.network.num_cells), encoder=cfg.network.encoder)
    plain = make_sampler(algorithm_spec("vfo_disc"), data["expert"], data["background"], alpha=0.5,
                         batch_size=cfg.optim.batch_size)
    t = time.perf_counter()
    train_discriminator(disc, plain.sample, steps, lr=cfg.optim.lr)
    return (time.perf_counter() - t) / steps


def time_evaluation(cfg, job) -> tuple[float, float]:
    """``(seconds per episode, seconds per call)`` of the job's batched evaluation (all runs at
    once), from one call of ``eval.num_envs`` episodes per run and one of twice as many."""
    times = []
    for episodes in (cfg.eval.num_envs, 2 * cfg.eval.num_envs):
        t = time.perf_counter()
        job.evaluate(cfg.task, episodes, seed=10_000, num_envs=cfg.eval.num_envs, exploration="random",
                     max_episode_steps=cfg.eval.max_episode_steps)
        times.append(time.perf_counter() - t)
    if times[1] <= times[0]:  # noise on a busy machine: no per-call share measurable, all of it per episode
        return times[1] / (2 * cfg.eval.num_envs), 0.0
    per_episode = (times[1] - times[0]) / cfg.eval.num_envs
    return per_episode, max(times[0] - per_episode * cfg.eval.num_envs, 0.0)


def main() -> None:
    argv = sys.argv[1:]
    overrides = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithms", default="vfo_bin,vfo_disc,awr,bc,bco,smodice,dilo")
    parser.add_argument("--runs", type=int, default=3, help="seeds per level in a stacked job")
    parser.add_argument("--updates", type=int, default=200, help="timed updates per algorithm")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--disc-steps-timed", type=int, default=200)
    parser.add_argument("--cells", type=int, default=1, help="runs (cells) of each algorithm in the grid")
    args = parser.parse_args(argv)
    if min(args.runs, args.updates, args.disc_steps_timed, args.cells) < 1 or args.warmup < 0:
        parser.error("--runs, --updates, --disc-steps-timed and --cells must be >= 1, --warmup >= 0")
    from torchrl_vfo.allocator import keep_freed_memory
    from torchrl_vfo.threads import configure_threads
    from torchrl_vfo.trainers import algorithm_spec

    bench = _recipe("benchmark")
    total, evaluation = 0.0, None
    with tempfile.TemporaryDirectory() as tmp:
        for algorithm in args.algorithms.split(","):
            cfg = compose([f"results_dir={tmp}", f"seeds=[{','.join(map(str, range(args.runs)))}]",
                           f"algorithm={algorithm}", *overrides])
            configure_threads(int(cfg.threads))  # what start_job sets for a job
            torch.set_flush_denormal(True)
            keep_freed_memory()
            try:
                job, data, k = build_job(bench, cfg, args.runs)
            except NotImplementedError as err:
                print(f"{algorithm}: no stacked engine ({err}); not timed", flush=True)
                continue
            for _ in range(args.warmup):
                job.update(job.sample())
            t = time.perf_counter()
            for _ in range(args.updates):
                job.update(job.sample())
            s_update = (time.perf_counter() - t) / args.updates
            if evaluation is None:
                evaluation = time_evaluation(cfg, job)
            per_episode, per_call = evaluation
            calls = math.ceil(cfg.optim.steps / cfg.eval.every)  # fit also evaluates at the last step
            mode = bench.mode_episodes(cfg)
            episodes = calls * cfg.eval.episodes + cfg.eval.final_episodes + mode
            eval_s = episodes * per_episode + (calls + 1 + bool(mode)) * per_call
            disc = ""
            disc_s = 0.0
            if algorithm_spec(algorithm).reward in ("disc", "log_ratio"):
                s_disc = time_discriminator(cfg, data, args.disc_steps_timed)
                disc_s = k * cfg.discriminator.steps * s_disc
                disc = f", discriminator {1 / s_disc:.0f} steps/s"
            per_run = (cfg.optim.steps * s_update + eval_s + disc_s) / k
            hours = per_run * args.cells / 3600
            total += hours
            print(f"{algorithm}: jobs of {k} runs, {k / s_update:.1f} updates/s aggregate{disc}; "
                  f"evaluation {k / per_episode:.2f} episodes/s aggregate + {per_call:.1f} s per call; "
                  f"{per_run / 3600:.2f} core-hours per run (training {cfg.optim.steps * s_update / k / 3600:.2f}, "
                  f"evaluation {eval_s / k / 3600:.2f}, {episodes} episodes); "
                  f"{args.cells} cells: {hours:.1f} core-hours", flush=True)
    print(f"total: {total:.1f} core-hours ({' '.join(overrides) or 'the config defaults'})")


if __name__ == "__main__":
    main()
