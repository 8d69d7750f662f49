"""Summarise vfo_offline runs (their results.json) as a markdown table, grouped over seeds.

    python recipes/summarize_runs.py outputs/vfo_offline/*            # one row per run
    python recipes/summarize_runs.py --group outputs/vfo_offline/*    # mean ± std over seeds

A run is grouped with the others of the same config apart from ``env.seed``.
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import yaml

KEYS = ("loss.reward", "loss.temperature", "loss.max_weight", "loss.weight_normalization",
        "network.head", "network.encoder", "optim.steps", "data.bc_demos")


def _get(cfg: dict, dotted: str):
    for part in dotted.split("."):
        cfg = cfg.get(part, {}) if isinstance(cfg, dict) else {}
    return cfg if cfg != {} else None


def load_runs(paths) -> list[dict]:
    runs = []
    for path in map(Path, paths):
        res, cfg = path / "results.json", path / "config.yaml"
        if not (res.exists() and cfg.exists()):
            continue
        r = json.loads(res.read_text())
        c = yaml.safe_load(cfg.read_text())
        runs.append({"name": path.name, "seed": r["seed"], **{k: _get(c, k) for k in KEYS}, **r})
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--group", action="store_true")
    args = parser.parse_args()
    runs = load_runs(args.runs)
    if not runs:
        raise SystemExit("No finished run (results.json + config.yaml) among the given paths.")
    cols = [k.split(".")[-1] for k in KEYS]
    print("| " + " | ".join([*cols, "seeds", "return (mean ± std)", "background", "improvement"]) + " |")
    print("|" + "---|" * (len(cols) + 4))
    groups: dict[tuple, list[dict]] = {}
    for run in runs:
        key = tuple(run[k] for k in KEYS) if args.group else (run["name"],)
        groups.setdefault(key, []).append(run)
    for members in groups.values():
        rets = [m["return_mean"] for m in members]
        imps = [m["improvement"] for m in members]
        spread = statistics.pstdev(rets) if len(rets) > 1 else members[0]["return_std"]
        cells = [str(members[0][k]) for k in KEYS]
        seeds = ",".join(str(m["seed"]) for m in members)
        print(f"| {' | '.join(cells)} | {seeds} | {statistics.mean(rets):.0f} ± {spread:.0f} | "
              f"{members[0]['background_return']:.0f} | {statistics.mean(imps):+.0f} |")


if __name__ == "__main__":
    main()
