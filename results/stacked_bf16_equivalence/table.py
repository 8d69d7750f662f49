"""The learning-equivalence table: stacked bf16 / stacked fp32 (this study) against the
separate fp32 runs of results/vfo_offline_fidelity (the main job's settings, same data, same
1000 evaluation episodes), and separate fp32 runs of the current code (``--separate DIR``:
``DIR/seed_<s>/results.json``, one single-run job per seed).
Usage: python table.py <stacked_bf16 dir> [<stacked_fp32 dir>] [--separate DIR]"""
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
arms = {"separate fp32 runs (results/vfo_offline_fidelity)": [
    json.loads((ROOT / f"results/vfo_offline_fidelity/clip10_multiscale_s{s}/results.json").read_text())
    for s in (0, 1, 2)]}
args = sys.argv[1:]
separate = None
if "--separate" in args:
    i = args.index("--separate")
    separate = Path(args[i + 1])
    del args[i:i + 2]
for arg in args:
    group = json.loads((Path(arg) / "results.json").read_text())
    arms[f"stacked {group['runs'][0]['precision']}, K = {len(group['runs'])}"] = group["runs"]
if separate is not None:
    arms["separate fp32 runs, current code"] = [
        json.loads((separate / f"seed_{s}" / "results.json").read_text()) for s in (0, 1, 2)]
print("| arm | stochastic: seeds 0 / 1 / 2 | mean ± std (improvement) | mode: seeds 0 / 1 / 2 | mean ± std (improvement) | updates/s |")
print("|---|---|---|---|---|---|")
for name, runs in arms.items():
    cells = []
    for key in ("return_mean", "deterministic_return_mean"):
        if key not in runs[0]:  # that arm evaluated the stochastic policy only
            cells += ["—", "—"]
            continue
        v = np.array([r[key] for r in runs])
        imp = v.mean() - runs[0]["background_return"]
        cells += [" / ".join(f"{x:.0f}" for x in v), f"{v.mean():.0f} ± {v.std(ddof=1):.0f} ({imp:+.0f})"]
    ups = runs[0]["updates_per_s"]
    rate = f"{ups:.1f}" + (f" x {len(runs)} = {ups * len(runs):.1f}" if "stacked" in name else " each")
    print(f"| {name} | " + " | ".join(cells) + f" | {rate} |")
names = [n for n in arms if n.startswith("stacked")]
if len(names) >= 2:  # paired by seed: same initial weights and batch streams in both stacked arms
    for key in ("return_mean", "deterministic_return_mean"):
        if any(key not in r for r in arms[names[0]] + arms[names[1]]):
            continue
        d = np.array([a[key] - b[key] for a, b in zip(arms[names[0]], arms[names[1]])])
        print(f"paired difference {names[0]} - {names[1]} ({key}): {d.mean():+.0f} ± {d.std(ddof=1) / math.sqrt(len(d)):.0f} (mean ± s.e.)")
current = arms.get("separate fp32 runs, current code")
if current is not None:  # the same seeds' initial weights and batch streams as the stacked runs
    for name in [n for n in arms if n.startswith("stacked")]:
        d = np.array([a["return_mean"] - b["return_mean"] for a, b in zip(arms[name], current)])
        print(f"paired difference {name} - separate fp32 (current code) (return_mean): "
              f"{d.mean():+.0f} ± {d.std(ddof=1) / math.sqrt(len(d)):.0f} (mean ± s.e.)")
