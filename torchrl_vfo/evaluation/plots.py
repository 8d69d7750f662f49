"""Figures people look at: learning curves and dataset return distributions (PNG)."""
from __future__ import annotations

import math
from pathlib import Path

from torchrl_vfo.checkpoint import atomic_write


def _save(fig, path) -> Path:
    """Saves a figure atomically (a unique temporary file renamed onto ``path``)."""
    path = Path(path)
    fmt = path.suffix.lstrip(".") or "png"
    return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format=fmt))


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish_returns_figure(plt, fig, ax, path: Path, background_return, expert_return, title) -> Path:
    """Reference lines, labels and legend of a return-vs-steps figure; saves it as a PNG."""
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
    path = _save(fig, path)
    plt.close(fig)
    return path


def _task_panels(plt, path, tasks: list, width: float):
    """``(path, fig, axes)``: a row of one panel per task (one empty panel without tasks), each
    ``width`` wide, for a figure saved at ``path`` (its folder made)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = max(len(tasks), 1)
    fig, axes = plt.subplots(1, n, figsize=(width * n, 3.8), squeeze=False)
    return path, fig, axes


def _label_panel(ax, title: str, xlabel: str, ylabel: str) -> None:
    """A task panel's title, axis labels, grid and (small) legend."""
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")


def _finish_panels(plt, fig, path: Path, title: str) -> Path:
    """The suptitle of a figure of panels; saves it as a PNG and closes it."""
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = _save(fig, path)
    plt.close(fig)
    return path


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
    return _finish_returns_figure(plt, fig, ax, path, background_return, expert_return, title)


def plot_runs(
    runs: dict[str, list[dict]],
    path: str | Path,
    *,
    background_return: float | None = None,
    expert_return: float | None = None,
    title: str = "",
) -> Path:
    """Learning curves of several runs (e.g. the seeds of two settings) on one figure.

    ``runs`` maps a label to a list of runs, each a list of evaluations (``step``,
    ``return_mean``); every run is a thin line and each label's mean over runs, at the steps
    all of its runs evaluated, a thick one. The background and expert returns are reference
    lines. Saved as a PNG.

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.evaluation import plot_runs
        >>> run = lambda r: [{"step": 1, "return_mean": r}, {"step": 2, "return_mean": r + 1}]
        >>> plot_runs({"VfO-bin": [run(1.0), run(2.0)]}, tempfile.mkdtemp() + "/r.png").suffix
        '.png'
    """
    import numpy as np

    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, (label, members) in enumerate(runs.items()):
        color = f"C{i}"
        for history in members:
            ax.plot([h["step"] for h in history], [h["return_mean"] for h in history],
                    color=color, alpha=0.35, lw=1)
        common = sorted(set.intersection(*(set(h["step"] for h in m) for m in members)))
        if common:
            at = [{h["step"]: h["return_mean"] for h in m} for m in members]
            ax.plot(common, [np.mean([a[s] for a in at]) for s in common], color=color, lw=2.5,
                    marker="o", label=f"{label} (mean of {len(members)})")
    return _finish_returns_figure(plt, fig, ax, path, background_return, expert_return, title)


def success_rate(outcomes) -> tuple[float, float]:
    """The success rate of 0/1 ``outcomes`` and the half-width of its 95% interval (normal
    approximation to the binomial, ``1.96 * sqrt(p (1 - p) / n)``).

    Examples:
        >>> from torchrl_vfo.evaluation.plots import success_rate
        >>> rate, half = success_rate([1.0] * 41 + [0.0] * 9)
        >>> round(rate, 2), round(half, 3)
        (0.82, 0.106)
        >>> success_rate([])
        Traceback (most recent call last):
        ...
        ValueError: success_rate of no episodes
    """
    outcomes = [float(x) for x in outcomes]
    if not outcomes:
        raise ValueError("success_rate of no episodes")
    p = sum(outcomes) / len(outcomes)
    return p, 1.96 * math.sqrt(p * (1 - p) / len(outcomes))


def plot_return_distributions(
    panels: dict[str, list[dict]],
    path: str | Path,
    *,
    expert_returns: dict[str, float] | None = None,
    level_name: str = "BC demonstrations d",
    title: str = "",
    success: bool | None = None,
) -> Path:
    """The paper's Figure 1: the episode-return distribution of every dataset of a ladder (or
    bimodal sweep), one violin per level, one panel per task, with the expert's return as a
    reference line. ``panels`` maps a panel title (task) to rows with ``level`` and
    ``episode_returns`` (what :func:`~torchrl_vfo.data.sibench.build_ladder` returns).

    A panel whose returns are all 0 or 1 (a sparse success reward that ends the episode, as on
    the robosuite tasks) is drawn as the success rate per level with its 95% binomial interval
    (normal approximation) instead: a violin of two values shows little but its kernel's width.
    ``success=True`` / ``False`` forces either drawing for every panel.

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.evaluation import plot_return_distributions
        >>> rows = [{"level": 1, "episode_returns": [0.0, 1.0]}, {"level": 2, "episode_returns": [2.0, 3.0]}]
        >>> plot_return_distributions({"task": rows}, tempfile.mkdtemp() + "/f.png").suffix
        '.png'
        >>> lift = [{"level": d, "episode_returns": [0.0, 1.0, 1.0]} for d in (1, 2)]  # success rates
        >>> plot_return_distributions({"Lift": lift}, tempfile.mkdtemp() + "/s.png").suffix
        '.png'
    """
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.8), squeeze=False)
    for ax, (name, rows) in zip(axes[0], panels.items()):
        positions = list(range(len(rows)))
        data = [[float(x) for x in r["episode_returns"]] for r in rows]
        binary = success if success is not None else all(x in (0.0, 1.0) for d in data for x in d)
        if binary:
            rates, half = zip(*(success_rate(d) for d in data))
            ax.bar(positions, rates, color="tab:blue", alpha=0.35)
            ax.errorbar(positions, rates, yerr=half, fmt="o", color="tab:blue", capsize=3)
            ax.set_ylim(-0.02, 1.05)
        else:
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
        ax.set_ylabel("success rate (95% interval)" if binary else "episode return")
        ax.grid(alpha=0.3)
    return _finish_panels(plt, fig, path, title)


def plot_benchmark(
    rows: list[dict],
    path: str | Path,
    *,
    relative: bool = True,
    group: str = "algorithm",
    labels: dict | None = None,
    title: str = "",
) -> Path:
    """The paper's Figures 2 and 4 (``relative=True``: improvement over the background return)
    or their absolute versions (Appendix E), from benchmark rows (:mod:`~torchrl_vfo.evaluation.results`):
    one panel per task, x = the background data's return, one curve per ``group`` value (an
    algorithm, or a temperature / mixing ratio for the ablations), mean ± std over seeds. A task
    scored by success (:func:`~torchrl_vfo.evaluation.results.success_scored`) is drawn in
    percent and percentage points.

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.evaluation import plot_benchmark
        >>> rows = [{"task": "T", "data": "sibench", "algorithm": "bc", "level": d, "seed": s,
        ...          "return_mean": d + s, "improvement": s, "background_return": d} for d in (1, 2) for s in (0, 1)]
        >>> plot_benchmark(rows, tempfile.mkdtemp() + "/b.png").suffix
        '.png'
    """
    from torchrl_vfo.evaluation.results import aggregate, success_scored_tasks

    plt = _pyplot()
    tasks = sorted({r["task"] for r in rows})
    scored = success_scored_tasks(rows)
    path, fig, axes = _task_panels(plt, path, tasks, 4.5)
    metric = "improvement" if relative else "return_mean"
    for ax, task in zip(axes[0], tasks):
        mine = [r for r in rows if r["task"] == task]
        success = task in scored  # its return is the success rate: read in % and points
        k = 100.0 if success else 1.0
        stats = [{**s, **{c: k * s[c] for c in s if c.startswith(("return_mean_", "improvement_", "background_"))}}
                 for s in aggregate(mine, by=(group, "level"))]
        # numbers (temperatures, mixing ratios) in numeric order, names alphabetically
        for value in sorted({s[group] for s in stats}, key=lambda v: (isinstance(v, str), v)):
            line = sorted((s for s in stats if s[group] == value), key=lambda s: s["background_return_mean"])
            x = [s["background_return_mean"] for s in line]
            y = [s[f"{metric}_mean"] for s in line]
            e = [s[f"{metric}_std"] for s in line]
            seeds = sorted({s["seeds"] for s in line})
            n = f"{seeds[0]}" if len(seeds) == 1 else f"{seeds[0]}–{seeds[-1]}"
            name = f"{(labels or {}).get(value, str(value))} (n={n})"
            ax.errorbar(x, y, yerr=e, marker="o", capsize=3, label=name)
        if relative:
            ax.axhline(0.0, color="k", lw=0.8)
        else:
            lo = min(s["background_return_mean"] for s in stats) if stats else 0
            hi = max(s["background_return_mean"] for s in stats) if stats else 1
            ax.plot([lo, hi], [lo, hi], color="k", lw=0.8, ls="--", label="background data")
        if success:
            _label_panel(ax, task, "background data success (%)",
                         "success improvement over the data (points)" if relative else "success (%)")
        else:
            _label_panel(ax, task, "background data return", "improvement over the data" if relative else "return")
    bars = "error bars: std over seeds (ddof 0)"
    return _finish_panels(plt, fig, path, f"{title} ({bars})" if title else bars)


def plot_self_improvement(
    rows: list[dict],
    path: str | Path,
    *,
    labels: dict | None = None,
    title: str = "",
) -> Path:
    """The paper's Figures 6 and 7: policy return against self-improvement iteration, one panel
    per task, one curve per loop (algorithm, seed data, init; mean ± std over seeds), with each
    seed dataset's return (dashed) and the expert's (dotted) as reference lines; from the rows of a self-improvement
    table (:class:`~torchrl_vfo.trainers.self_improvement.IterationTable`: ``task``,
    ``algorithm``, ``seed``, ``iteration``, ``policy_return_mean``, ``dataset_return``,
    ``expert_return``; ``seed_data`` and ``init`` where given). Saved as a PNG.

    A curve is one (algorithm, seed data, init) loop over the seeds that reached its furthest
    iteration (:func:`~torchrl_vfo.trainers.self_improvement.self_improvement_curves`), so that every
    point averages the same seeds; a seed still under way is drawn thin and dashed beside it and
    counted apart in the legend.

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.evaluation.plots import plot_self_improvement
        >>> rows = [{"task": "Hopper-v5", "algorithm": "vfo_bin", "seed": s, "iteration": k,
        ...          "policy_return_mean": 100.0 * k + s, "dataset_return": 50.0 * k, "expert_return": 2000.0}
        ...         for s in (0, 1) for k in (0, 1, 2)]
        >>> plot_self_improvement(rows, tempfile.mkdtemp() + "/si.png").suffix
        '.png'
    """
    import numpy as np

    from torchrl_vfo.trainers.self_improvement import self_improvement_curves

    plt = _pyplot()
    tasks = sorted({r["task"] for r in rows})
    path, fig, axes = _task_panels(plt, path, tasks, 4.8)
    for ax, task in zip(axes[0], tasks):
        mine = [r for r in rows if r["task"] == task]
        curves = self_improvement_curves(mine)
        several = len(curves) > len({c["algorithm"] for c in curves})  # one algorithm from two seed datasets or inits
        for i, c in enumerate(curves):
            label = (labels or {}).get(c["algorithm"], c["algorithm"])
            tag = ", ".join(x for x in (c["seed_data"], c["init"]) if x)
            if several and tag:
                label += f" [{tag}]"
            n = len(c["seeds"])
            label += f" ({n} seed{'s' * (n != 1)}" + (f"; {len(c['running'])} under way)" if c["running"] else ")")
            if n:
                mean, std = np.array(c["mean"]), np.array(c["std"])
                ax.plot(c["iterations"], mean, marker="o", color=f"C{i}", label=label)
                ax.fill_between(c["iterations"], mean - std, mean + std, color=f"C{i}", alpha=0.2)
            for j, its in enumerate(c["running"]):  # a seed under way: its own thin line
                ks = sorted(its)
                ax.plot(ks, [its[k] for k in ks], color=f"C{i}", lw=0.8, ls="--", marker=".",
                        label=None if n or j else label)
        seed_data: dict = {}  # one line per seed dataset
        for r in mine:
            if int(float(r["iteration"])) == 0:
                seed_data.setdefault(r.get("seed_data", ""), []).append(float(r["dataset_return"]))
        experts = [float(r["expert_return"]) for r in mine if r.get("expert_return") not in (None, "")]
        for j, (name, returns) in enumerate(sorted(seed_data.items())):
            ax.axhline(float(np.mean(returns)), color="tab:gray", ls=("--", "-.", ":")[j % 3],
                       label="seed data" + (f" [{name}]" if len(seed_data) > 1 and name else ""))
        if experts:
            ax.axhline(float(np.mean(experts)), color="tab:green", ls=":", label="expert")
        _label_panel(ax, task, "self-improvement iteration", "policy return")
    return _finish_panels(plt, fig, path, title)


def _curve_knobs() -> tuple[str, ...]:
    """What tells two learning curves of one algorithm apart: curve_summary's groups but the
    task, data, level and algorithm."""
    from torchrl_vfo.evaluation.results import CURVE_GROUP

    return tuple(k for k in CURVE_GROUP if k not in ("task", "data", "level", "algorithm"))


def _curve_variant(c: dict) -> tuple:
    return (c["algorithm"], *(c.get(k) for k in _curve_knobs()))


def curve_labels(curves: list[dict], labels: dict | None = None, *, among: list[dict] | None = None) -> list[str]:
    """A legend label per curve: the algorithm's name, and where ``among`` (default: ``curves``)
    holds several curves of that algorithm, the knobs that differ between them (a sweep, two
    budgets, evaluation protocols or settings digests).

    Examples:
        >>> from torchrl_vfo.evaluation.plots import curve_labels
        >>> curve_labels([{"algorithm": "bc", "steps": 10.0, "settings": "a"},
        ...               {"algorithm": "bc", "steps": 20.0, "settings": "a"}, {"algorithm": "awr"}])
        ['bc (steps=10)', 'bc (steps=20)', 'awr']
    """
    def short(value):
        if value in (None, ""):
            return "—"
        return f"{value:g}" if isinstance(value, (int, float)) else str(value)[:8]

    knobs = _curve_knobs()
    variants = sorted({_curve_variant(c) for c in (among if among is not None else curves)}, key=str)
    out = []
    for c in curves:
        label = (labels or {}).get(c["algorithm"], c["algorithm"])
        same = [v for v in variants if v[0] == c["algorithm"]]
        varying = [i for i in range(len(knobs)) if len({str(v[i + 1]) for v in same}) > 1]
        if varying:
            label += " (" + ", ".join(f"{knobs[i]}={short(c.get(knobs[i]))}" for i in varying) + ")"
        out.append(label)
    return out


def plot_benchmark_curves(
    curves: list[dict],
    path: str | Path,
    *,
    labels: dict | None = None,
    title: str = "",
    ylabel: str = "return (mean ± s.e. over seeds)",
) -> Path:
    """Learning curves of benchmark runs: one panel per level, one curve per algorithm (the mean
    over seeds ± one standard error, from :func:`~torchrl_vfo.evaluation.results.curve_summary`),
    the level's background return dashed (where the curves carry it) and each curve's plateau
    step marked. Saved as a PNG. ``ylabel``: what the curves are (another column's curves, e.g.
    a training diagnostic's, carry no background return or plateau).

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.evaluation.plots import plot_benchmark_curves
        >>> curves = [{"level": 2.0, "algorithm": "bc", "seeds": 3, "steps_evaluated": [10, 20],
        ...            "mean": [1.0, 2.0], "se": [0.1, 0.2], "plateau_step": 20, "background_return": 1.5}]
        >>> plot_benchmark_curves(curves, tempfile.mkdtemp() + "/curves.png").suffix
        '.png'
    """
    import numpy as np

    plt = _pyplot()
    levels = sorted({float(c["level"]) for c in curves})
    path, fig, axes = _task_panels(plt, path, levels, 4.8)
    variants = sorted({_curve_variant(c) for c in curves}, key=str)
    for ax, level in zip(axes[0], levels):
        mine = sorted((c for c in curves if float(c["level"]) == level), key=lambda c: str(_curve_variant(c)))
        for c, label in zip(mine, curve_labels(mine, labels, among=curves)):
            color = f"C{variants.index(_curve_variant(c)) % 10}"
            steps, mean = np.array(c["steps_evaluated"]), np.array(c["mean"])
            se = np.nan_to_num(np.array(c["se"], dtype=float))
            ax.plot(steps, mean, marker=".", color=color,
                    label=f"{label} ({c['seeds']} seed{'s' * (c['seeds'] > 1)})")
            ax.fill_between(steps, mean - se, mean + se, color=color, alpha=0.2)
            if c.get("plateau_step") is not None:
                ax.axvline(c["plateau_step"], color=color, ls=":", lw=0.8)
        backgrounds = [c["background_return"] for c in mine if c.get("background_return") is not None]
        if backgrounds:
            ax.axhline(float(np.mean(backgrounds)), color="tab:gray", ls="--", label="background data")
        _label_panel(ax, f"level {level:g}", "gradient steps", ylabel)
    return _finish_panels(plt, fig, path, title)
