"""The learning-equivalence table: the separate fp32 runs of results/vfo_offline_fidelity (the
main job's settings, same data, same 1000 evaluation episodes) and the arms given on the
command line, each ``LABEL=DIR``: a stacked job's output directory (``DIR/results.json``;
``DIR1+DIR2`` pools several jobs' runs), or,
with ``--separate LABEL=DIR``, one single-run job per seed (``DIR/seed_<s>/results.json``, seeds
0, 1, 2). Then the paired differences of the first two stacked arms (same seeds), each stacked
arm against the first separate one, and a Welch t statistic of every arm against the pooled
separate runs.

Usage: python table.py "stacked bf16=DIR" "stacked fp32=DIR" --separate "separate fp32=DIR" ...
"""
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
arms = {"separate fp32 runs, older code (results/vfo_offline_fidelity)": [
    json.loads((ROOT / f"results/vfo_offline_fidelity/clip10_multiscale_s{s}/results.json").read_text())
    for s in (0, 1, 2)]}
separate_names = [next(iter(arms))]
stacked_names = []
args = sys.argv[1:]
while args:
    arg = args.pop(0)
    separate = arg == "--separate"
    if separate:
        arg = args.pop(0)
    label, _, path = arg.rpartition("=")
    path = Path(path)
    if separate:
        arms[label] = [json.loads((path / f"seed_{s}" / "results.json").read_text()) for s in (0, 1, 2)]
        separate_names.append(label)
    else:
        # DIR1+DIR2: the runs of several stacked jobs as one arm
        arms[label] = [r for part in str(path).split("+") for r in json.loads((Path(part) / "results.json").read_text())["runs"]]
        stacked_names.append(label)

print("| arm | seeds | stochastic, per seed | mean ± std (improvement) | updates/s |")
print("|---|---|---|---|---|")
for name, runs in arms.items():
    v = np.array([r["return_mean"] for r in runs])
    imp = v.mean() - runs[0]["background_return"]
    ups = runs[0]["updates_per_s"]
    stacked = runs[0].get("stacked_runs")
    rate = f"{ups:.1f}" + (f" x {stacked} = {ups * stacked:.1f}" if stacked else " each")
    print(f"| {name} | {', '.join(str(r['seed']) for r in runs)} | {' / '.join(f'{x:.0f}' for x in v)} | "
          f"{v.mean():.0f} ± {v.std(ddof=1):.0f} ({imp:+.0f}) | {rate} |")


def paired(a: str, b: str) -> None:
    d = np.array([x["return_mean"] - y["return_mean"] for x, y in zip(arms[a], arms[b])])
    print(f"paired by seed, {a} - {b}: {d.mean():+.0f} ± {d.std(ddof=1) / math.sqrt(len(d)):.0f} (mean ± s.e.)")


if len(stacked_names) >= 2 and [r["seed"] for r in arms[stacked_names[0]]] == [r["seed"] for r in arms[stacked_names[1]]]:
    paired(stacked_names[0], stacked_names[1])
if len(separate_names) >= 2:
    for name in stacked_names[:2]:
        paired(name, separate_names[1])
pooled = np.array([r["return_mean"] for n in separate_names for r in arms[n]])
for name in stacked_names:
    v = np.array([r["return_mean"] for r in arms[name]])
    se = math.sqrt(v.var(ddof=1) / len(v) + pooled.var(ddof=1) / len(pooled))
    print(f"{name} - pooled separate ({len(pooled)} runs, {pooled.mean():.0f}): {v.mean() - pooled.mean():+.0f} "
          f"± {se:.0f} (Welch t = {(v.mean() - pooled.mean()) / se:+.2f})")
