"""Where a finished cell's AWR weights go: the background's successful episodes or the others.

    TORCHRL_VFO_DATA=<root> python results/robomimic/weights_by_outcome.py <run dir> [<run dir> ...]

For each finished VfO-bin or AWR-oracle cell (a run directory under ``results/robomimic/runs/``,
read with ``recipes/benchmark.py``'s ``finished_cell``), the weight ``min(exp(A / λ),
max_weight)`` of every background row (``A = r + γ v(s') − v(s)``, the trained value network,
the algorithm's own reward: 0 for VfO-bin's background, the sparse success for the oracle), and
how it splits between the rows of the rung's successful episodes (return > 0) and the others:
their share of the rows, their share of the summed weight, their mean weight, and the share of
each group's rows at the clip. A policy that improves on its data by weighted regression needs
the successful episodes' actions to weigh more than their share of the rows. Read-only.
"""
from __future__ import annotations

import sys
from pathlib import Path

import torch

from torchrl_vfo.objectives import advantage_weights

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "recipes"))


def main() -> None:
    import benchmark

    cells = benchmark.finished_cells_from_command_line(__doc__.splitlines()[0])
    print("| cell | successful episodes | their rows | their weight | mean weight: success / other | "
          "at the clip: success / other |")
    print("|---|---|---|---|---|---|")
    for name, cfg, result, data, updater in cells:
        weight, at_clip = advantage_weights(
            benchmark.background_advantages(cfg, result, data, updater), float(cfg.loss.temperature),
            cfg.loss.max_weight,
        )
        episode = data["background"]["episode"].reshape(-1).long()
        reward = data["background"]["next", "reward"].reshape(-1).float()
        returns = torch.zeros(int(episode.max()) + 1).index_add_(0, episode, reward)
        success = returns[episode] > 0
        if not bool(success.any()):
            print(f"| {name} | 0 of {len(returns)} | — | — | — / {weight.mean():.2f} | — / {at_clip.float().mean():.1%} |")
            continue
        print(f"| {name} | {int((returns > 0).sum())} of {len(returns)} | {success.float().mean():.1%} | "
              f"{weight[success].sum() / weight.sum():.1%} | {weight[success].mean():.2f} / {weight[~success].mean():.2f} | "
              f"{at_clip[success].float().mean():.1%} / {at_clip[~success].float().mean():.1%} |")


if __name__ == "__main__":
    main()
