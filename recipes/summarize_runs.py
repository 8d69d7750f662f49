"""Summarise vfo_offline runs (their results.json) as a markdown table, grouped over seeds.

    python recipes/summarize_runs.py outputs/vfo_offline/*            # one row per run
    python recipes/summarize_runs.py --group outputs/vfo_offline/*    # mean ± std over seeds
    python recipes/summarize_runs.py --group --last 4 --plot curves.png outputs/vfo_offline/*

A run is grouped with the others of the same config apart from ``env.seed``. ``--last K`` adds
the mean of each run's last K evaluations during training (a steadier number than the final
checkpoint's, since returns swing from one checkpoint to the next). Runs whose final evaluation
also measured the policy's mode (``eval.final_deterministic``) get a column for it. ``--plot`` draws every run's
learning curve, one colour per group, with the background and expert returns.
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import yaml

KEYS = ("loss.reward", "loss.temperature", "loss.max_weight", "loss.weight_normalization",
        "network.head", "network.encoder", "optim.steps", "optim.actor_ema", "data.bc_demos", "env.task")
# what may differ between the seeds of one group (the rest of the config must match)
NOT_GROUPED = ("env.seed", "env.seeds", "output", "logger", "hydra", "threads")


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
        runs.append({"name": path.name, "seed": r["seed"], **{k: _get(c, k) for k in KEYS}, **r,
                     "_config": _grouping(c)})
    return runs


def _grouping(cfg: dict) -> str:
    """The config apart from :data:`NOT_GROUPED`, as canonical JSON: runs that share it are seeds
    of one group."""
    cfg = json.loads(json.dumps(cfg, default=str))
    for dotted in NOT_GROUPED:
        *parents, last = dotted.split(".")
        node = cfg
        for part in parents:
            node = node.get(part, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            node.pop(last, None)
    return json.dumps(cfg, sort_keys=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--group", action="store_true")
    parser.add_argument("--last", type=int, default=0, metavar="K",
                        help="add the mean of each run's last K training evaluations")
    parser.add_argument("--plot", default=None, metavar="PNG", help="save the learning curves here")
    args = parser.parse_args()
    if args.last < 0:
        raise SystemExit(f"--last must be >= 0, got {args.last}.")
    runs = load_runs(args.runs)
    if not runs:
        raise SystemExit("No finished run (results.json + config.yaml) among the given paths.")
    cols = [k.split(".")[-1] for k in KEYS]
    extra = [f"last {args.last} evals"] if args.last else []
    with_mode = any("deterministic_return_mean" in r for r in runs)
    if with_mode:
        extra.append("policy mode (improvement)")
    print("| " + " | ".join([*cols, "seeds", "return (mean ± std)", *extra, "background", "improvement"]) + " |")
    print("|" + "---|" * (len(cols) + 4 + len(extra)))
    groups: dict[tuple, list[dict]] = {}
    for run in runs:
        key = (*(run[k] for k in KEYS), run["_config"]) if args.group else (run["name"],)
        groups.setdefault(key, []).append(run)
    for members in groups.values():
        rets = [m["return_mean"] for m in members]
        imps = [m["improvement"] for m in members]
        cells = [str(members[0][k]) for k in KEYS]
        seeds = ",".join(str(m["seed"]) for m in members)
        if len(rets) > 1:  # the spread over seeds
            spread = f"{statistics.mean(rets):.0f} ± {statistics.pstdev(rets):.0f}"
        else:  # one run: its episodes' spread, said so in a group
            spread = f"{rets[0]:.0f} ± {members[0]['return_std']:.0f}" + (" (episodes)" if args.group else "")
        cells += [seeds, spread]
        if args.last:
            lasts = [statistics.mean(h["return_mean"] for h in m["history"][-args.last:])
                     for m in members if m.get("history")]
            cells.append(f"{statistics.mean(lasts):.0f}" if lasts else "n/a")
        if with_mode:
            modes = [m["deterministic_return_mean"] for m in members if "deterministic_return_mean" in m]
            if len(modes) == len(members):
                mode = statistics.mean(modes)
                cells.append(f"{mode:.0f} ({mode - members[0]['background_return']:+.0f})")
            else:
                cells.append("n/a")
        cells += [f"{members[0]['background_return']:.0f}", f"{statistics.mean(imps):+.0f}"]
        print("| " + " | ".join(cells) + " |")
    if args.plot:
        from torchrl_vfo.evaluation import plot_runs

        varying = [i for i in range(len(KEYS)) if len({k[i] for k in groups}) > 1] if args.group else []

        def label(key, members):
            if not args.group:
                return members[0]["name"]
            return ", ".join(f"{cols[i]}={key[i]}" for i in varying) or str(members[0]["loss.reward"])

        first = runs[0]
        path = plot_runs(
            {label(k, m): [r.get("history", []) for r in m] for k, m in groups.items()}, args.plot,
            background_return=first.get("background_return"), expert_return=first.get("expert_return"),
            title=f"{first.get('task', '')} (background: BC on {first.get('bc_demos', '?')} demos)",
        )
        print(f"\nlearning curves: {path}")


if __name__ == "__main__":
    main()
