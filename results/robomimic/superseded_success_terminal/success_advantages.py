"""What VfO-bin's value says about the background's successful steps, under a terminal rule.

    python results/robomimic/superseded_success_terminal/success_advantages.py <run dir> [--root <data root>]

Loads a finished VfO-bin Lift cell (its run directory under ``results/robomimic/runs/``, with
its ``checkpoint.pt``), the rung's background dataset and the demonstrations, and prints, for
the background rows that end an episode in a success (terminated), for the last steps of the
horizon-truncated episodes and for the other rows: the value v(s), the TD target under the
paper's terminal rule (v(s') = r / (1 - gamma), VfO-bin's background reward r = 0) and under the
truncation rule (gamma * v(s')), the advantage target - v(s) and the AWR weight
exp(A / lambda) clipped at the cell's max_weight. Read-only: nothing is written.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "recipes"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--root", default=None, help="data root (default: $TORCHRL_VFO_DATA)")
    args = parser.parse_args()
    import benchmark
    import utils
    from hydra import compose, initialize_config_dir

    from torchrl_vfo.checkpoint import load_checkpoint

    result = json.loads((Path(args.run_dir) / "result.json").read_text())
    overrides = ["+preset=robomimic", f"task={result['task']}", f"level={int(result['level'])}",
                 f"algorithm={result['algorithm']}", f"seed={int(result['seed'])}"]
    if args.root:
        overrides.append(f"root={args.root}")
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose("benchmark", overrides=overrides)
    paths = utils.benchmark_paths(cfg)[1]
    data = benchmark.load_cell_data(cfg, paths)
    updater, _ = benchmark.build_cell(cfg, int(result["seed"]), data)
    updater.load_state_dict(load_checkpoint(Path(args.run_dir) / "checkpoint.pt")["updater"])
    loss = updater.value_loss
    bg = data["background"].to_tensordict()
    gamma, lam, clip = cfg.loss.gamma, cfg.loss.temperature, cfg.loss.max_weight
    with torch.no_grad():
        v = loss.value_network(bg.select("observation").clone())["state_value"].reshape(-1)
        nxt = bg["next"].select("observation").clone()
        v_next = loss.value_network(nxt)["state_value"].reshape(-1)
    terminated = bg["next", "terminated"].reshape(-1)
    truncated = bg["next", "truncated"].reshape(-1)
    terminal_rule = torch.where(terminated, torch.zeros_like(v), gamma * v_next)  # r = 0 on the background
    truncation_rule = gamma * v_next
    print(f"{result['task']} d={int(result['level'])} seed {int(result['seed'])} (step "
          f"{load_checkpoint(Path(args.run_dir) / 'checkpoint.pt')['step']}; λ {lam}, clip {clip}, γ {gamma}): "
          f"{len(v)} background rows, {int(terminated.sum())} success-terminated, {int(truncated.sum())} truncated")
    print("| rows | n | v(s) | target, terminal rule | A, terminal rule | weight | target, truncation rule | "
          "A, truncation rule | weight |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, mask in (("success (terminated)", terminated), ("horizon (truncated)", truncated),
                       ("the others", ~(terminated | truncated))):
        if not bool(mask.any()):
            continue
        cells = [f"{name}", f"{int(mask.sum())}", f"{v[mask].mean():.1f}"]
        for target in (terminal_rule, truncation_rule):
            a = target[mask] - v[mask]
            w = torch.exp(a / lam)
            w = w.clamp(max=clip) if clip is not None else w
            cells += [f"{target[mask].mean():.1f}", f"{a.mean():+.2f}", f"{w.mean():.3g}"]
        print("| " + " | ".join(cells) + " |")
    rows = torch.nonzero(terminated).reshape(-1)
    print("\nthe success-terminated rows, one by one: v(s), v(s'), A under the terminal rule, A under the truncation rule")
    for i in rows.tolist():
        print(f"  row {i}: v(s) {v[i]:.2f}, v(s') {v_next[i]:.2f}, A {terminal_rule[i] - v[i]:+.2f}, "
              f"A {truncation_rule[i] - v[i]:+.2f}")


if __name__ == "__main__":
    main()
