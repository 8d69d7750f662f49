"""Figures people look at: learning curves and dataset return distributions (PNG)."""
from __future__ import annotations

from pathlib import Path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_learning_curve(
    history: list[dict],
    path: str | Path,
    *,
    background_return: float | None = None,
    expert_return: float | None = None,
    final: dict | None = None,
    title: str = "",
) -> Path:
    """Evaluated return (mean ± std) against gradient steps, with the background and expert
    returns as reference lines and, optionally, the final evaluation (``final``: ``step``,
    ``return_mean``, ``return_std``, ``num_episodes``) as an error bar; saved as a PNG.

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.evaluation import plot_learning_curve
        >>> h = [{"step": 1, "return_mean": 1.0, "return_std": 0.5}, {"step": 2, "return_mean": 2.0, "return_std": 0.5}]
        >>> plot_learning_curve(h, tempfile.mkdtemp() + "/c.png", background_return=1.5).suffix
        '.png'
    """
    import numpy as np

    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4))
    if history:
        steps = np.array([h["step"] for h in history])
        mean = np.array([h["return_mean"] for h in history])
        std = np.array([h.get("return_std", 0.0) for h in history])
        ax.plot(steps, mean, marker="o", label="trained policy")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
    if final is not None:
        ax.errorbar(
            [final["step"]], [final["return_mean"]], yerr=[final.get("return_std", 0.0)],
            fmt="s", color="tab:red", capsize=4,
            label=f"final ({final.get('num_episodes', '?')} episodes)",
        )
    if background_return is not None:
        ax.axhline(background_return, color="tab:gray", ls="--", label="background data")
    if expert_return is not None:
        ax.axhline(expert_return, color="tab:green", ls=":", label="expert")
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_return_distributions(
    panels: dict[str, list[dict]],
    path: str | Path,
    *,
    expert_returns: dict[str, float] | None = None,
    level_name: str = "BC demonstrations d",
    title: str = "",
) -> Path:
    """The paper's Figure 1: the episode-return distribution of every dataset of a ladder (or
    bimodal sweep), one violin per level, one panel per task, with the expert's return as a
    reference line. ``panels`` maps a panel title (task) to rows with ``level`` and
    ``episode_returns`` (what :func:`~torchrl_vfo.data.sibench.build_ladder` returns).

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.evaluation import plot_return_distributions
        >>> rows = [{"level": 1, "episode_returns": [0.0, 1.0]}, {"level": 2, "episode_returns": [2.0, 3.0]}]
        >>> plot_return_distributions({"task": rows}, tempfile.mkdtemp() + "/f.png").suffix
        '.png'
    """
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.8), squeeze=False)
    for ax, (name, rows) in zip(axes[0], panels.items()):
        positions = list(range(len(rows)))
        data = [r["episode_returns"] for r in rows]
        ax.violinplot(data, positions=positions, showmeans=True, showextrema=True)
        ax.set_xticks(positions)
        ax.set_xticklabels(
            [f"{r['level']:.2f}" if isinstance(r["level"], float) else str(r["level"]) for r in rows]
        )
        if expert_returns and name in expert_returns:
            ax.axhline(expert_returns[name], color="tab:green", ls=":", label="expert demos")
            ax.legend(loc="best")
        ax.set_title(name)
        ax.set_xlabel(level_name)
        ax.set_ylabel("episode return")
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
