"""The CPU cost of a benchmark grid, measured on its own cells before it is launched.

For each algorithm, one stacked job of ``--runs`` seeds is built exactly as
``recipes/benchmark.py`` builds it (the benchmark's config, composed with the Hydra overrides
given after ``--``), then timed: its updates (``--updates`` after ``--warmup``), its batched
evaluation (``--eval-episodes`` episodes per run of the stochastic policy) and, for VfO-disc and
SMODICE, the discriminator's pre-training (``--disc-steps-timed`` steps, one run's). The timings
are scaled to a run of ``--steps`` updates evaluated every ``--eval-every`` updates on
``--curve-episodes`` episodes plus ``--final-episodes`` (the stochastic policy) and
``--mode-episodes`` (its mode), then to ``--cells`` runs per algorithm.

    python benchmarks/grid_cost.py --algorithms vfo_bin,vfo_disc,awr,bc,bco,smodice,dilo --runs 3 \\
        --steps 300000 --eval-every 37500 --cells 42 -- task=HalfCheetah-v5 level=2 root=<data root> precision=bf16

Prints one line per algorithm (measured speeds, core-seconds per run, core-hours for the cells)
and the total. One job per core is what a grid runs, so time it with the other core as busy as
the grid will keep it. An episode that ends early (a falling Hopper) costs less than the full
horizon the evaluation timing sees on HalfCheetah; the estimate is an upper bound there.
"""
from __future__ import annotations

import argparse
import importlib.util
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


def time_job(bench, cfg, algorithm: str, runs: int, updates: int, warmup: int, eval_episodes: int,
             disc_steps: int) -> dict:
    """Seconds per update of a ``runs``-seed stacked job, per evaluation episode (all runs at
    once) and per discriminator pre-training step (one run)."""
    from torchrl_vfo.modules import make_discriminator
    from torchrl_vfo.trainers import algorithm_spec, train_discriminator
    from torchrl_vfo.trainers.algorithms import make_sampler
    from torchrl_vfo.trainers.multirun import StackedRuns, stack_frozen
    from torchrl_vfo.trainers.stacked_baselines import StackedBaselineSampler, stack_updaters

    spec = algorithm_spec(algorithm)
    paths = bench._recipe_module("utils").benchmark_paths(cfg)[cfg.level]
    data = bench.load_cell_data(cfg, paths)
    seeds = list(range(runs))
    alpha = bench.cell_row(cfg, spec)["alpha"]
    engine = stack_updaters([bench.build_cell(cfg, s)[0] for s in seeds], precision=cfg.precision,
                            **({"seeds": seeds} if spec.name == "sqil" else {}))
    out = {}
    discriminator = None
    if spec.reward in ("disc", "log_ratio"):
        discs = [make_discriminator(data["obs_dim"], tuple(cfg.network.num_cells), encoder=cfg.network.encoder)
                 for _ in seeds]
        plain = make_sampler(algorithm_spec("vfo_disc"), data["expert"], data["background"], alpha=0.5,
                             batch_size=cfg.optim.batch_size)
        t = time.perf_counter()
        train_discriminator(discs[0], plain.sample, disc_steps, lr=cfg.optim.lr)
        out["disc_s_per_step"] = (time.perf_counter() - t) / disc_steps
        for d in discs:
            d.eval().requires_grad_(False)
        discriminator = stack_frozen(discs)
    rb = make_sampler(spec, data["expert"], data["background"], discriminator=discriminator, alpha=alpha,
                      batch_size=cfg.optim.batch_size, expert_actions=data["actions"])
    job = StackedRuns(engine, StackedBaselineSampler(rb, seeds=seeds))
    for _ in range(warmup):
        job.update(job.sample())
    t = time.perf_counter()
    for _ in range(updates):
        job.update(job.sample())
    out["s_per_update"] = (time.perf_counter() - t) / updates
    t = time.perf_counter()
    job.evaluate(cfg.task, eval_episodes, seed=10_000, num_envs=cfg.eval.num_envs, exploration="random",
                 max_episode_steps=cfg.eval.max_episode_steps)
    out["s_per_eval_episode"] = (time.perf_counter() - t) / eval_episodes
    return out


def main() -> None:
    argv = sys.argv[1:]
    overrides = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithms", default="vfo_bin,vfo_disc,awr,bc,bco,smodice,dilo")
    parser.add_argument("--runs", type=int, default=3, help="seeds per stacked job (K)")
    parser.add_argument("--updates", type=int, default=200, help="timed updates per algorithm")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--eval-episodes", type=int, default=10, help="timed evaluation episodes per run")
    parser.add_argument("--disc-steps-timed", type=int, default=200)
    parser.add_argument("--steps", type=int, default=300_000, help="updates of one run of the grid")
    parser.add_argument("--eval-every", type=int, default=37_500)
    parser.add_argument("--curve-episodes", type=int, default=100)
    parser.add_argument("--final-episodes", type=int, default=1000)
    parser.add_argument("--mode-episodes", type=int, default=None, help="default: --final-episodes")
    parser.add_argument("--disc-steps", type=int, default=None, help="default: the config's discriminator.steps")
    parser.add_argument("--cells", type=int, default=1, help="runs (cells) of each algorithm in the grid")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if min(args.runs, args.updates, args.eval_episodes, args.steps, args.eval_every, args.cells) < 1:
        parser.error("--runs, --updates, --eval-episodes, --steps, --eval-every and --cells must be >= 1")
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    bench = _recipe("benchmark")
    mode = args.final_episodes if args.mode_episodes is None else args.mode_episodes
    episodes = (args.steps // args.eval_every) * args.curve_episodes + args.final_episodes + mode
    print(f"a run: {args.steps} updates, {episodes} evaluation episodes; {args.cells} cells per algorithm; "
          f"jobs of {args.runs} runs; overrides: {' '.join(overrides) or '(none)'}")
    total = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for algorithm in args.algorithms.split(","):
            seeds = ",".join(map(str, range(args.runs)))
            cfg = compose([f"results_dir={tmp}", f"seeds=[{seeds}]", f"algorithm={algorithm}", *overrides])
            disc_steps = cfg.discriminator.steps if args.disc_steps is None else args.disc_steps
            m = time_job(bench, cfg, algorithm, args.runs, args.updates, args.warmup, args.eval_episodes,
                         args.disc_steps_timed)
            job_s = (args.steps * m["s_per_update"] + episodes * m["s_per_eval_episode"]
                     + args.runs * disc_steps * m.get("disc_s_per_step", 0.0))
            per_run = job_s / args.runs
            hours = per_run * args.cells / 3600
            total += hours
            disc = f", discriminator {1 / m['disc_s_per_step']:.0f} steps/s" if "disc_s_per_step" in m else ""
            print(f"{algorithm}: {args.runs / m['s_per_update']:.1f} updates/s aggregate, "
                  f"{args.runs / m['s_per_eval_episode']:.2f} evaluation episodes/s aggregate{disc}; "
                  f"{per_run / 3600:.2f} core-hours per run "
                  f"(training {args.steps * m['s_per_update'] / args.runs / 3600:.2f}, "
                  f"evaluation {episodes * m['s_per_eval_episode'] / args.runs / 3600:.2f}); "
                  f"{args.cells} cells: {hours:.1f} core-hours", flush=True)
    print(f"total: {total:.1f} core-hours")


if __name__ == "__main__":
    main()
