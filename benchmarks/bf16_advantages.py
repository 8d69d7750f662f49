"""How much bf16 autocast moves a trained VfO cell's advantages and AWR weights.

    TORCHRL_VFO_DATA=<root> python benchmarks/bf16_advantages.py <run dir> [<run dir> ...]

Loads each finished benchmark cell (a run directory under ``results/<grid>/runs/`` with its
``result.json`` and single-run ``checkpoint.pt``; the preset is read from its ``config.yaml``),
evaluates its value network on the cell's background rows in fp32 and under
``torch.autocast("cpu", dtype=torch.bfloat16)`` (what ``precision=bf16`` runs the forward passes
under), and prints how far the advantage in units of the temperature, ``A / λ`` with
``A = γ v(s') − v(s)`` (VfO-bin's background reward is 0; the AWR oracle's true reward is added
for it), and the clipped weight ``min(exp(A / λ), max_weight)`` move: median, 95th percentile
and largest change, and the share of rows whose weight changes by more than 10%. Read-only.
The weights of a bf16 run would differ further (its networks train on these rounded numbers);
this isolates the rounding of one forward pass.
"""
from __future__ import annotations

import sys
from pathlib import Path

import torch

from torchrl_vfo.objectives import advantage_weights

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))


def main() -> None:
    import benchmark

    cells = benchmark.finished_cells_from_command_line(__doc__.splitlines()[0])
    print("| cell | rows | A/λ: median Δ | 95th pct Δ | max Δ | weight: rows changed > 10% | clipped (fp32 / bf16) |")
    print("|---|---|---|---|---|---|---|")
    for name, cfg, result, data, updater in cells:
        lam, clip = float(cfg.loss.temperature), cfg.loss.max_weight
        full = benchmark.background_advantages(cfg, result, data, updater)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = benchmark.background_advantages(cfg, result, data, updater)
        delta = (low - full).abs() / lam
        (w_full, c_full), (w_low, c_low) = (advantage_weights(a, lam, clip) for a in (full, low))
        changed = ((w_low - w_full).abs() > 0.1 * w_full).float().mean()
        clipped = [float(c.float().mean()) for c in (c_full, c_low)]
        q = torch.quantile(delta, torch.tensor([0.5, 0.95]))
        print(f"| {name} | {len(delta)} | {q[0]:.3f} | {q[1]:.3f} | {delta.max():.3f} | {changed:.1%} | "
              f"{clipped[0]:.1%} / {clipped[1]:.1%} |")


if __name__ == "__main__":
    main()
