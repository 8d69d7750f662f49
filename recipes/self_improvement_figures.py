"""The self-improvement figure and table from an ``iterations.csv`` (recipes/self_improvement.py):

    python recipes/self_improvement_figures.py results/self_improvement/iterations.csv [out.png]

Policy return against iteration per algorithm (mean ± std over seeds), with the seed data's and
the expert's returns as lines; prints the mean return per algorithm and iteration, and per
algorithm the seed data's return, the SIBench improvement at the seed rung (iteration 0 minus
``D_0``: the paper's proxy) and the self-improvement (the last iteration every seed finished,
minus ``D_0``), mean ± standard error over seeds.
"""
from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from torchrl_vfo.evaluation.plots import plot_self_improvement
from torchrl_vfo.trainers import ALGORITHMS
from torchrl_vfo.trainers.self_improvement import IterationTable, summarize_iterations


def main(argv: list[str]) -> None:
    if not argv:
        raise SystemExit(__doc__)
    table = Path(argv[0])
    rows = IterationTable(table).rows()
    if not rows:
        raise SystemExit(f"{table} holds no rows.")
    out = Path(argv[1]) if len(argv) > 1 else table.with_name("self_improvement.png")
    plot_self_improvement(rows, out, labels={k: v.label for k, v in ALGORITHMS.items()})
    groups = defaultdict(list)
    for r in rows:
        groups[(r["task"], r["algorithm"], r.get("seed_data", ""), r.get("init", ""), int(r["iteration"]))].append(
            r["policy_return_mean"])
    print("| task | algorithm | seed data | init | iteration | seeds | policy return |\n|---|---|---|---|---|---|---|")
    for (task, algorithm, seed_data, init, k), values in sorted(groups.items()):
        print(f"| {task} | {algorithm} | {seed_data} | {init} | {k} | {len(values)} | "
              f"{np.mean(values):.1f} ± {np.std(values):.1f} |")
    print("\n| task | algorithm | seeds | seed data return | iteration 0 − data (proxy) | last iteration | "
          "last − data | best iteration |\n|---|---|---|---|---|---|---|---|")
    def pm(mean, se):  # one seed has no spread over seeds
        return f"{mean:+.1f} ± {se:.1f}" if np.isfinite(se) else f"{mean:+.1f} (1 seed)"

    for g in summarize_iterations(rows):
        print(f"| {g['task']} | {g['algorithm']} | {g['seeds']} | {g['seed_data_return']:.1f} | "
              f"{pm(g['proxy_mean'], g['proxy_se'])} | {g['last']} | {pm(g['improvement_mean'], g['improvement_se'])} | "
              f"{g['best_iteration']} ({g['best_return']:.1f}) |")
    print(f"figure: {out}")


if __name__ == "__main__":
    main(sys.argv[1:])
