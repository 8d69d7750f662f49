"""Learning curves of the benchmark, from its ``curves.csv`` alone: how many updates each
algorithm needs before its return stops rising.

    python recipes/benchmark_curves.py results/<name>/curves.csv [--out results/<name>]

``curves.csv`` holds every finished run's evaluations during training (``recipes/benchmark.py``
appends them; ``eval.every`` and ``eval.episodes`` set the points). Writes one figure per task and
data kind, ``curves_<task>_<data>.png`` (a panel per level, a curve per algorithm: mean over
seeds ± one standard error, the plateau step dotted), and prints a markdown table with each
curve's plateau step (:func:`torchrl_vfo.evaluation.results.plateau_step`: the first evaluation
no later one exceeds by more than two standard errors).

``--diagnostics [COLUMN ...]`` also draws the training diagnostics the runs recorded beside their
evaluations (``train_*`` columns: advantage, AWR weights, clipped fraction, TD error, value,
policy entropy, ...; none named: every one the table holds), one figure per task, data kind and
column, ``diagnostics_<task>_<data>_<column>.png``, the same panels and curves.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from torchrl_vfo.data.sibench import is_success_task
from torchrl_vfo.evaluation import plot_benchmark_curves
from torchrl_vfo.evaluation.results import DIAGNOSTIC_COLUMNS, curve_summary, read_runs
from torchrl_vfo.trainers import ALGORITHMS

LABELS = {name: spec.label for name, spec in ALGORITHMS.items()}


def _g(value) -> str:
    return "—" if value in ("", None) else f"{float(value):g}"


def in_percent(curves: list[dict]) -> list[dict]:
    """The curves of a task whose return is its success (a sparse reward that success ends: the
    robosuite tasks, :func:`~torchrl_vfo.data.sibench.is_success_task`) in percent."""
    return [{**c, "mean": [100 * m for m in c["mean"]], "se": [100 * e for e in c["se"]], "percent": True}
            if is_success_task(c["task"]) else c for c in curves]


def markdown(curves: list[dict]) -> str:
    """One line per curve (returns; success rates in % on the success-scored tasks), with what
    tells two curves of one algorithm apart: the budget, the episodes per evaluation and the
    settings digest."""
    curves = in_percent(curves)
    lines = ["| task | data | level | algorithm | λ | α | budget | episodes | settings | seeds | "
             "evaluations (first–last step) | last: mean ± s.e. | best: mean (step) | plateau step |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in curves:
        steps, mean, se = c["steps_evaluated"], c["mean"], c["se"]
        if not steps:
            continue
        best = max(range(len(mean)), key=mean.__getitem__)
        plateau = "not reached" if c["plateau_step"] is None else f"{c['plateau_step']:,}"
        pct = "%" if c.get("percent") else ""
        lines.append(
            f"| {c['task']} | {c['data']} | {float(c['level']):g} | {LABELS.get(c['algorithm'], c['algorithm'])} | "
            f"{_g(c['temperature'])} | {float(c['alpha']):g} | {_g(c.get('steps'))} | {_g(c.get('eval_episodes'))} | "
            f"{str(c.get('settings') or '—')[:8]} | {c['seeds']} | {len(steps)} ({steps[0]:,}–{steps[-1]:,}) | "
            f"{mean[-1]:.0f}{pct}{'' if c['seeds'] < 2 else f' ± {se[-1]:.0f}{pct}'} | {mean[best]:.0f}{pct} "
            f"({steps[best]:,}) | {plateau} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("curves_csv")
    parser.add_argument("--out", default=None, help="figure directory (default: beside the table)")
    parser.add_argument("--diagnostics", nargs="*", default=None, metavar="COLUMN",
                        help="also draw these training-diagnostic columns (none named: all the table holds)")
    args = parser.parse_args()
    rows = read_runs(args.curves_csv)
    if not rows:
        raise SystemExit(f"{args.curves_csv} holds no learning curves.")
    out = Path(args.out) if args.out else Path(args.curves_csv).parent
    curves = curve_summary(rows)
    print(markdown(curves))
    for task, data in sorted({(c["task"], c["data"]) for c in curves}):
        mine = in_percent([c for c in curves if (c["task"], c["data"]) == (task, data)])
        ylabel = ("success rate, % (mean ± s.e. over seeds)" if is_success_task(task)
                  else "return (mean ± s.e. over seeds)")
        path = plot_benchmark_curves(mine, out / f"curves_{task}_{data}.png", labels=LABELS, title=f"{task}, {data}",
                                     ylabel=ylabel)
        print(f"figure: {path}")
    if args.diagnostics is not None:
        for column in diagnostic_columns(rows, args.diagnostics):
            for task, data in sorted({(c["task"], c["data"]) for c in curves}):
                mine = curve_summary([r for r in rows if (r["task"], r["data"]) == (task, data)], column)
                if mine:
                    path = plot_benchmark_curves(mine, out / f"diagnostics_{task}_{data}_{column}.png", labels=LABELS,
                                                 title=f"{task}, {data}: {column}", ylabel=f"{column} (mean ± s.e.)")
                    print(f"figure: {path}")


def diagnostic_columns(rows: list[dict], asked: list[str]) -> list[str]:
    """The diagnostic columns to draw: those ``asked`` (each checked against the table's
    columns), or every one with a value in ``rows``."""
    unknown = [c for c in asked if c not in DIAGNOSTIC_COLUMNS]
    if unknown:
        raise SystemExit(f"--diagnostics: unknown column(s) {unknown}; the table's diagnostics are "
                         f"{list(DIAGNOSTIC_COLUMNS)}")
    present = [c for c in DIAGNOSTIC_COLUMNS if any(r.get(c) not in (None, "") for r in rows)]
    if not present:
        raise SystemExit("--diagnostics: the table holds no training diagnostics (runs made with "
                         "eval.diagnostics_every=0, or before they were recorded)")
    return asked or present


if __name__ == "__main__":
    main()
