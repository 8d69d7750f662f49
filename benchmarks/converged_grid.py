"""The converged grid (docs/benchmark.md), stage by stage, in the order that finishes the
headline first: HalfCheetah (its data, then the SIBench ladder, the bimodal sweep, offline
SQIL), then Hopper, then Walker2d and Ant with the four methods the paper's claims there
concern, the Appendix D ablations, and the other baselines on Walker2d and Ant.

Every stage is one ``recipes/benchmark.py -m`` sweep (or ``recipes/sibench.py`` for the data)
into one results directory, so re-running the same command skips every finished cell and
resumes the unfinished ones from their checkpoints (or, with the default ``carry_dir``, from
the committed carry on another machine); commit ``results/<name>/`` as it grows. Once a
stage's data are built, its sweep can run in several processes at once (one per core, or per
machine sharing the results directory on a local file system): each skips the jobs another
holds (``skip_locked``).

    python benchmarks/converged_grid.py --steps 300000 --dry-run           # the commands, in order
    python benchmarks/converged_grid.py --steps 300000 --stage hc_sibench --stage hc_bimodal \\
        -- hydra/launcher=torchrl_vfo_ray hydra.launcher.address=auto       # on a Ray cluster
    python benchmarks/converged_grid.py --steps 300000 -- hydra/launcher=submitit_slurm

``--steps``: the budget the budget study settled (never below 100k updates: the grid's floor,
this project's plan). Everything after ``--`` goes to every benchmark sweep (a launcher, a data
root, ``precision=bf16`` on CPUs with AMX), but ``sibench:<override>`` goes to the data stages
alone (``root=`` goes to both). Evaluation follows the paper's protocol: the
final 1000 episodes of the stochastic policy (the mode on the same episodes beside them), and
``--evaluations`` evaluations of 100 episodes during training for the learning curves.
"""
from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FLOOR = 100_000  # the grid's smallest budget (docs/benchmark.md)

SEVEN = ("vfo_bin", "vfo_disc", "awr", "bc", "bco", "smodice", "dilo")
FOUR = ("vfo_bin", "vfo_disc", "awr", "bc")  # the paper's Walker2d and Ant claims concern these
OTHERS = ("bco", "smodice", "dilo")
LEVELS = (1, 2, 5, 20, 100)  # 5 rungs spanning the default ladder (1 ... 100 demonstrations)
BIMODAL = (0.0, 0.25, 0.5, 0.75)  # 4 mixture points below the all-expert one
ABLATION_LEVELS = (2, 20, 100)
TEMPERATURES = (0.1, 0.3, 3.0, 10.0)  # Appendix D's, besides the default 1
ALPHAS = (0.1, 0.25, 0.75, 0.9)  # Appendix D's, besides the default 0.5


@dataclass(frozen=True)
class Stage:
    name: str
    what: str
    args: tuple[str, ...]  # the recipe and its overrides
    sweep: bool = True  # a benchmark -m sweep (takes the grid's common overrides)


def _join(values) -> str:
    return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values)


def stages(levels=LEVELS, bimodal=BIMODAL, ablation_levels=ABLATION_LEVELS) -> list[Stage]:
    """The grid's stages, in the order they run."""
    lv, ab, bi = _join(levels), _join(ablation_levels), _join(bimodal)
    ladder = f"ladder.levels=[{_join(sorted(set(levels) | set(ablation_levels)))}]"

    def sweep(name, what, task, data, algorithms, level, *extra):
        return Stage(name, what, ("recipes/benchmark.py", "-m", f"task={task}", f"data={data}",
                                  f"algorithm={','.join(algorithms)}", f"level={level}", *extra))

    def data(task):
        return Stage(f"data_{task.split('-')[0].lower()}", f"{task}: demonstrations, the ladder's rungs, the bimodal sweep",
                     ("recipes/sibench.py", f"task={task}", ladder, "bimodal.points=5"), sweep=False)

    # each task's data just before its cells (a rung at 50,000 BC steps takes ~20 min of a core)
    out = [
        data("HalfCheetah-v5"),
        sweep("hc_sibench", "HalfCheetah SIBench, seven methods (the headline)", "HalfCheetah-v5", "sibench", SEVEN, lv),
        sweep("hc_bimodal", "HalfCheetah bimodal, seven methods", "HalfCheetah-v5", "bimodal", SEVEN, bi),
        sweep("hc_sqil", "HalfCheetah SIBench, offline SQIL with the expert actions", "HalfCheetah-v5", "sibench",
              ("sqil",), lv),
        data("Hopper-v5"),
        sweep("hopper_sibench", "Hopper SIBench, seven methods", "Hopper-v5", "sibench", SEVEN, lv),
        sweep("hopper_bimodal", "Hopper bimodal, seven methods", "Hopper-v5", "bimodal", SEVEN, bi),
        data("Walker2d-v5"),
        sweep("walker_sibench", "Walker2d SIBench, VfO-bin, VfO-disc, AWR, BC", "Walker2d-v5", "sibench", FOUR, lv),
        data("Ant-v5"),
        sweep("ant_sibench", "Ant SIBench, VfO-bin, VfO-disc, AWR, BC", "Ant-v5", "sibench", FOUR, lv),
        sweep("ablation_temperature", "HalfCheetah VfO-bin, temperature (Appendix D)", "HalfCheetah-v5", "sibench",
              ("vfo_bin",), ab, f"loss.temperature={_join(TEMPERATURES)}"),
        sweep("ablation_alpha", "HalfCheetah VfO-bin, mixing parameter alpha (Appendix D)", "HalfCheetah-v5",
              "sibench", ("vfo_bin",), ab, f"loss.alpha={_join(ALPHAS)}"),
        sweep("walker_others", "Walker2d SIBench, BCO, SMODICE, DILO", "Walker2d-v5", "sibench", OTHERS, lv),
        sweep("ant_others", "Ant SIBench, BCO, SMODICE, DILO", "Ant-v5", "sibench", OTHERS, lv),
    ]
    return out


def common(name: str, steps: int, seeds: int, evaluations: int) -> list[str]:
    """What every benchmark sweep of the grid shares: its table, the budget, the paper's
    evaluation protocol, the carry that lets another machine continue."""
    every = -(-steps // evaluations)  # ceil: at least `evaluations` points during training
    return [f"name={name}", f"seed={_join(range(seeds))}", f"optim.steps={steps}", f"eval.every={every}",
            "eval.episodes=100", "eval.final_episodes=1000", "eval.num_envs=50",
            f"checkpoint.every={min(every, 25_000)}", "carry_dir=${results_dir}/carry", "stack=seeds"]


def commands(args, passthrough: list[str]) -> list[tuple[Stage, list[str]]]:
    chosen = stages(tuple(args.levels), tuple(args.bimodal), tuple(args.ablation_levels))
    names = [s.name for s in chosen]
    unknown = sorted(set(args.stage) - set(names))
    if unknown:
        raise SystemExit(f"--stage {unknown}: unknown; the stages are {names}")
    if args.stage:
        chosen = [s for s in chosen if s.name in args.stage]
    if args.algorithms:  # each sweep's algorithms, restricted to these (a stage left with none is dropped)
        kept = []
        for stage in chosen:
            if not stage.sweep:
                kept.append(stage)
                continue
            i = next(i for i, a in enumerate(stage.args) if a.startswith("algorithm="))
            mine = [a for a in stage.args[i].split("=", 1)[1].split(",") if a in args.algorithms]
            if mine:
                kept.append(Stage(stage.name, stage.what, (*stage.args[:i], f"algorithm={','.join(mine)}",
                                                           *stage.args[i + 1:])))
        chosen = kept
    shared = common(args.name, args.steps, args.seeds, args.evaluations)
    sweeps = [a for a in passthrough if not a.startswith("sibench:")]
    data = [a for a in passthrough if a.split("=")[0] == "root"] + [
        a[len("sibench:"):] for a in passthrough if a.startswith("sibench:")]
    out = []
    for stage in chosen:
        # the data stages keep each rung's BC policy in the results (committed with the carries):
        # another machine rolls the rungs out again instead of training BC for ~20 min a rung
        carry = [] if any(a.startswith("ladder.policy_carry=") for a in data) else [
            f"ladder.policy_carry=results/{args.name}/ladder_carry"]
        extra = [*shared, *sweeps] if stage.sweep else [*carry, *data]
        out.append((stage, [sys.executable, *stage.args, *extra]))
    return out


def runs(stage: Stage, seeds: int) -> int:
    """How many runs (cells x seeds) a sweep stage trains: the product of its swept values."""
    if not stage.sweep:
        return 0
    count = seeds
    for arg in stage.args:
        key, _, value = arg.partition("=")
        if key in ("algorithm", "level", "loss.temperature", "loss.alpha"):
            count *= len(value.split(","))
    return count


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    passthrough = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, required=True, help="updates per run (>= 100k: the grid's floor)")
    parser.add_argument("--seeds", type=int, default=5, help="seeds per cell (the paper's 5; never fewer than 3)")
    parser.add_argument("--evaluations", type=int, default=8, help="evaluations during training (>= 8)")
    parser.add_argument("--name", default="converged", help="results/<name>/: runs.csv, curves.csv, carry/")
    parser.add_argument("--stage", action="append", default=[], help="run only these stages (repeatable)")
    parser.add_argument("--algorithms", nargs="+", default=[], help="run only these algorithms of each stage")
    parser.add_argument("--levels", type=int, nargs="+", default=list(LEVELS))
    parser.add_argument("--bimodal", type=float, nargs="+", default=list(BIMODAL))
    parser.add_argument("--ablation-levels", type=int, nargs="+", default=list(ABLATION_LEVELS))
    parser.add_argument("--below-floor", action="store_true",
                        help="allow fewer than 100k updates or 3 seeds (a smoke run, not the grid)")
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    args = parser.parse_args(own)
    if not args.below_floor and (args.steps < FLOOR or args.seeds < 3 or args.evaluations < 8):
        parser.error(f"--steps {args.steps} --seeds {args.seeds} --evaluations {args.evaluations}: the converged "
                     f"grid runs at least {FLOOR} updates, 3 seeds and 8 evaluations (--below-floor for a smoke run)")
    if args.steps < 1 or args.seeds < 1 or args.evaluations < 1:
        parser.error("--steps, --seeds and --evaluations must be positive")
    plan = commands(args, passthrough)
    total = sum(runs(stage, args.seeds) for stage, _ in plan)
    print(f"{len(plan)} stages, {total} runs of {args.steps} updates "
          "(python benchmarks/grid_cost.py measures the core-hours per run)", flush=True)
    for i, (stage, cmd) in enumerate(plan, 1):
        shown = shlex.join(["python", *cmd[1:]])
        n = runs(stage, args.seeds)
        print(f"[{i}/{len(plan)}] {stage.name}: {stage.what}{f' ({n} runs)' if n else ''}\n    {shown}", flush=True)
        if args.dry_run:
            continue
        done = subprocess.run(cmd, cwd=ROOT)
        if done.returncode != 0:
            print(f"stage {stage.name} failed (exit {done.returncode}); the same command resumes it", file=sys.stderr)
            return done.returncode
    if not args.dry_run:
        print(f"figures: python recipes/benchmark_figures.py results/{args.name}/runs.csv; "
              f"python recipes/benchmark_curves.py results/{args.name}/curves.csv --diagnostics")
    return 0


if __name__ == "__main__":
    sys.exit(main())
