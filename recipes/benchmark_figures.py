"""Tables and figures of the benchmark, regenerated from ``runs.csv`` alone.

    python recipes/benchmark_figures.py results/cpu_small/runs.csv [--out results/cpu_small]

Writes, per data kind (sibench / bimodal): ``<data>_improvement.png`` (the paper's Figures 2
and 4: improvement over the background return, per task, one curve per algorithm, mean ± std
over seeds), ``<data>_absolute.png`` (Appendix E) and, where the table holds runs of one
algorithm at several temperatures or mixing ratios, ``ablation_temperature_<algo>.png`` and
``ablation_alpha_<algo>.png`` (Appendix D). Prints a markdown table of the aggregated runs,
and writes the paper's findings checked on them (``findings.md``, or ``findings_steps<N>.md`` per
budget; ``--findings`` prints them too: :mod:`torchrl_vfo.evaluation.findings`, each statement reproduced / not reproduced /
reversed / not measured, with the improvements and standard errors behind it).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from torchrl_vfo.evaluation import plot_benchmark
from torchrl_vfo.evaluation.findings import check_findings, findings_markdown, is_default_run
from torchrl_vfo.evaluation.results import (
    aggregate,
    latest_evaluations,
    one_setting_per_cell,
    read_runs,
    success_scored_tasks,
)
from torchrl_vfo.trainers import ALGORITHMS

LABELS = {name: spec.label for name, spec in ALGORITHMS.items()}


def _g(value) -> str:
    return "—" if value in ("", None) else f"{value:g}"


def markdown(rows: list[dict]) -> str:
    """One line per (task, data, level, algorithm, temperature, alpha, steps, settings), mean ±
    std over seeds (numpy's, ``ddof=0``), so that ablation runs, other budgets and other settings
    never merge with the main runs; the mode's improvement beside it where the rows have it
    (λ "—": an algorithm that has no temperature). A task scored by success
    (:func:`~torchrl_vfo.evaluation.results.success_scored`) reads in percent and percentage
    points ("pts")."""
    lines = ["| task | data | level | algorithm | λ | α | steps | seeds | background | return (mean ± std over seeds, "
             "ddof 0) | improvement | mode improvement |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    by = ("task", "data", "algorithm", "level", "temperature", "alpha", "steps", "settings")
    success = success_scored_tasks(rows)  # their return is the success rate: percent and percentage points
    for s in aggregate([{"settings": "", **r} for r in rows], by=by):
        # success rates to a tenth of a point (a 100-episode rate moves in steps of 1)
        k, pct, pts, f = (100.0, "%", " pts", ".1f") if s["task"] in success else (1.0, "", "", ".0f")
        mode = (f"{k * s['mode_improvement_mean']:+{f}} ± {k * s['mode_improvement_std']:{f}}{pts}"
                if "mode_improvement_mean" in s else "—")
        lines.append(
            f"| {s['task']} | {s['data']} | {s['level']:g} | {LABELS.get(s['algorithm'], s['algorithm'])} | "
            f"{_g(s['temperature'])} | {s['alpha']:g} | {s['steps']:g} | {s['seeds']} | "
            f"{k * s['background_return_mean']:{f}}{pct} | "
            f"{k * s['return_mean_mean']:{f}} ± {k * s['return_mean_std']:{f}}{pct} | "
            f"{k * s['improvement_mean']:+{f}} ± {k * s['improvement_std']:{f}}{pts} | {mode} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs_csv")
    parser.add_argument("--out", default=None, help="figure directory (default: beside the table)")
    parser.add_argument("--findings", action="store_true", help="also print the findings tables")
    args = parser.parse_args()
    rows = latest_evaluations(read_runs(args.runs_csv))  # a run evaluated again counts once
    if not rows:
        raise SystemExit(f"{args.runs_csv} holds no runs.")
    out = Path(args.out) if args.out else Path(args.runs_csv).parent
    written = []
    for data in sorted({r["data"] for r in rows}):
        subset = [r for r in rows if r["data"] == data]
        # the main figures compare algorithms at their default temperature (the paper's on the
        # task) and mixing ratio
        main_rows = [r for r in subset if is_default_run(r)]
        one_setting_per_cell(main_rows)  # a figure's point pools a cell's seeds: one experiment each
        if not main_rows:
            print(f"{data}: no run at its algorithm's default temperature and mixing ratio: no main figure.")
        for steps, runs, suffix in by_budget(main_rows):
            for relative, name in ((True, "improvement"), (False, "absolute")):
                written.append(plot_benchmark(runs, out / f"{data}_{name}{suffix}.png", relative=relative,
                                              labels=LABELS, title=f"{data}: {name}, {steps:g} updates"))
        for param in ("temperature", "alpha"):
            for algo in sorted({r["algorithm"] for r in subset}):
                for steps, same, suffix in by_budget(ablation_runs(subset, algo, param)):
                    if len({r[param] for r in same}) > 1:
                        written.append(plot_benchmark(
                            same, out / f"ablation_{param}_{algo}_{data}{suffix}.png", group=param,
                            title=f"{LABELS.get(algo, algo)}: {param} ({data}, {steps:g} updates)"))
    print(markdown(rows))
    for path in written:
        print(f"figure: {path}")
    budgets = sorted({float(r["steps"]) for r in rows if is_default_run(r)})
    for steps in budgets:
        name = "findings.md" if len(budgets) == 1 else f"findings_steps{steps:g}.md"
        table = findings_markdown(check_findings([r for r in rows if float(r["steps"]) == steps]))
        (out / name).write_text(f"# The paper's findings at {steps:g} updates ({args.runs_csv})\n\n{table}\n")
        if args.findings:
            print(f"\n## The paper's findings at {steps:g} updates\n\n{table}")
        print(f"findings: {out / name}")


def by_budget(rows: list[dict]):
    """``(steps, rows of that budget, file-name suffix)`` per training budget, in order: one
    figure each, so that two budgets' seeds never merge into one point (the suffix is empty
    when there is one budget)."""
    budgets = sorted({float(r["steps"]) for r in rows})
    for steps in budgets:
        yield steps, [r for r in rows if float(r["steps"]) == steps], "" if len(budgets) == 1 else f"_steps{steps:g}"


def ablation_runs(rows: list[dict], algorithm: str, param: str) -> list[dict]:
    """The runs of ``algorithm`` for an ablation of ``param`` (``"temperature"`` or ``"alpha"``):
    one knob at a time, the other one at the algorithm's default, on the tasks where ``param``
    was varied."""
    runs = [r for r in rows if r["algorithm"] == algorithm and is_default_run(r, ignore=param)]
    varied = {r["task"] for r in runs if not is_default_run(r)}
    return [r for r in runs if r["task"] in varied]


if __name__ == "__main__":
    main()
