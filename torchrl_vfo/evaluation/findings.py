"""The VfO paper's benchmark findings, checked against a ``runs.csv``.

Bloesch et al. (2025), "Value from Observations", Sections 4.3 to 4.5
(https://arxiv.org/abs/2507.06701), state what the SIBench and bimodal grids show on the D4RL
tasks, and what SIBench shows on the robomimic tasks, with low-dimensional and image
observations. :data:`FINDINGS` holds those statements in the paper's words, each with a check over
the table's cells at their algorithm's default settings (the paper's temperature, the default
mixing ratio) and one budget; :func:`check_findings` gives each a verdict and the numbers behind
it. On tasks scored by success (:func:`~torchrl_vfo.evaluation.results.success_scored`: the
robosuite tasks, whose return is the success), improvements read in percentage points.

How a statement becomes a verdict is this project's reading, not the paper's (which states
them from its figures): per cell (task, data, level, algorithm), the improvement over the
background's return, mean over seeds with its standard error (the sample std over
sqrt(seeds); for a claim against the data, combined in quadrature with the background return's
own standard error, ``runs.csv``'s ``background_se``, where the table records it). A difference
is *significant* when it exceeds the Student-t critical value, at the two-sided level of two
normal standard errors (p = 0.0455), times its standard error, on Welch-Satterthwaite's degrees
of freedom (seeds - 1 for the seeds' part, background episodes - 1 for the background's): with
3 seeds a lone cell needs 4.5 standard errors, with 2 seeds 14, with many seeds or a background
that dominates, 2 (a difference of two 2-seed cells has 1 to 2 degrees of freedom: 6 to 14). On a
success-scored task each part's s.e. is at least the Agresti-Coull s.e. of its pooled rate (all
the seeds' evaluation episodes; the background's episodes), so that a 0% rung or identical seeds
never read as an exact number; the floor keeps the part's degrees of freedom. The difference of two algorithms on a
rung combines their seeds' s.e. (the background is the same for both). A claim about a task's
rungs is **reproduced** when it holds significantly on a majority of the measured rungs and is
significantly contradicted on none, **reversed** when it is significantly contradicted on a
majority, **not reproduced** otherwise, and **not measured** when the table lacks the cells (or
has one seed, which gives no standard error). "Close to" and "on par" read as *not
significantly below*: an absence of evidence against the claim, not a test of equivalence. A
claim over tasks (:func:`most_tasks`) counts a task it has no cells for as not reproduced once a
majority of the tasks are measured.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from statistics import NormalDist

from torchrl_vfo.evaluation.results import (
    aggregate,
    latest_evaluations,
    one_setting_per_cell,
    success_scored_tasks,
)

REPRODUCED, NOT_REPRODUCED, REVERSED, NOT_MEASURED = "reproduced", "not reproduced", "reversed", "not measured"
Z = 2.0  # the normal standard errors whose two-sided level a significant difference reaches
LEVEL = 2.0 * (1.0 - NormalDist().cdf(Z))  # 0.0455
ROBOMIMIC = ("Lift", "PickPlaceCan", "NutAssemblySquare")


def paper_temperature(task: str) -> float:
    """The paper's temperature λ on ``task``: 0.1 on the robomimic tasks, 1 on the others (its
    Appendix B: "we set the temperature parameter λ to 1 on the D4RL tasks and to 0.1 on the
    Robomimic tasks")."""
    return 0.1 if task in ROBOMIMIC else 1.0


def is_default_run(row: dict, ignore: str | None = None) -> bool:
    """Whether a run used its algorithm's default mixing ratio and the paper's temperature on
    its task (:func:`paper_temperature`; ``ignore``: the one of the two that an ablation
    varies); an unknown algorithm counts as default."""
    from torchrl_vfo.trainers import ALGORITHMS

    spec = ALGORITHMS.get(row["algorithm"])
    if spec is None:
        return True
    alpha = 1.0 if spec.background_only else spec.default_alpha
    ok_alpha = ignore == "alpha" or abs(float(row["alpha"]) - alpha) < 1e-9
    # a blank temperature: an algorithm that has none (runs.csv since the settings column)
    ok_temperature = (ignore == "temperature" or row["temperature"] in ("", None)
                      or abs(float(row["temperature"]) - paper_temperature(row["task"])) < 1e-9)
    return ok_alpha and ok_temperature


def critical_value(df: float) -> float:
    """The Student-t critical value at the two-sided level :data:`LEVEL` on ``df`` degrees of
    freedom (:data:`Z` for infinitely many).

    Examples:
        >>> from torchrl_vfo.evaluation.findings import critical_value
        >>> [round(critical_value(df), 2) for df in (1, 2, 4, float("inf"))]
        [13.97, 4.53, 2.87, 2.0]
    """
    if math.isinf(df):
        return Z
    if not df > 0:
        raise ValueError(f"degrees of freedom must be positive, got {df}.")
    from scipy.stats import t

    return float(t.ppf(1.0 - LEVEL / 2.0, df))


def welch_df(terms: Sequence[tuple[float, float]]) -> float:
    """Welch-Satterthwaite's degrees of freedom of a sum of independent estimates, given as
    ``(standard error, degrees of freedom)`` pairs (``inf``: a part known exactly enough)."""
    total = sum(se ** 2 for se, _ in terms) ** 2
    spread = sum(se ** 4 / df for se, df in terms if se > 0 and not math.isinf(df))
    return math.inf if spread == 0 else total / spread


def agresti_coull_se(rate: float, n: float) -> float:
    """The Agresti-Coull standard error of a success rate (a fraction) over ``n`` episodes: that
    of ``(successes + 2) / (n + 4)``, which is not 0 at 0% or 100%."""
    p = (rate * n + 2.0) / (n + 4.0)
    return math.sqrt(p * (1.0 - p) / (n + 4.0))


@dataclass(frozen=True)
class Cell:
    """One (task, data, level, algorithm) of the table: the improvement's mean and s.e. over
    seeds, the policy's and background's returns, and the background's own s.e. (``0`` where
    the table does not record it). On a success-scored task (``success``; values in percent and
    points) ``episodes`` (per seed) and ``background_episodes`` floor each s.e. at the
    Agresti-Coull s.e. of its rate (:func:`agresti_coull_se`)."""

    level: float
    improvement: float
    se: float
    seeds: int
    ret: float
    background: float
    background_se: float = 0.0
    success: bool = False
    episodes: float = 0.0
    background_episodes: float = 0.0

    def _part(self, se: float, rate: float, n: float, df: float) -> tuple[float, float]:
        # the floor only raises the s.e.: the degrees of freedom stay the estimate's own (a
        # few seeds that agree are still a few seeds)
        if self.success and n > 0:
            se = max(se, 100.0 * agresti_coull_se(rate / 100.0, n))
        return se, df

    @property
    def policy_part(self) -> tuple[float, float]:
        """``(s.e., degrees of freedom)`` of the policies' mean return over seeds."""
        return self._part(self.se, self.ret, self.episodes * self.seeds, self.seeds - 1.0)

    @property
    def background_part(self) -> tuple[float, float]:
        """``(s.e., degrees of freedom)`` of the background's return (``inf`` where the table
        does not say how many episodes it has)."""
        n = self.background_episodes
        return self._part(self.background_se, self.background, n, n - 1.0 if n > 1 else math.inf)

    @property
    def se_vs_data(self) -> float:
        """The s.e. of the improvement as a claim about the data: the seeds' and the background
        estimate's (one for every seed and algorithm of the rung) in quadrature. Comparisons of
        two algorithms on a rung use :attr:`policy_part`, the background cancelling out."""
        return math.hypot(self.policy_part[0], self.background_part[0])

    @property
    def df_vs_data(self) -> float:
        return welch_df([self.policy_part, self.background_part])


class Cells:
    """The table's default-setting cells, ``cells(task, data, algorithm)`` -> by level (on a
    success-scored task, in percent and percentage points; each run at its latest evaluation,
    :func:`~torchrl_vfo.evaluation.results.latest_evaluations`). A cell whose runs were trained
    under several ``settings`` digests is refused (their seeds would pool two experiments); one
    whose runs were evaluated under several ``eval_settings`` is counted with a warning."""

    def __init__(self, rows: Sequence[dict]):
        self._by: dict[tuple, dict[float, Cell]] = {}
        rows = latest_evaluations([r for r in rows if is_default_run(r)])
        one_setting_per_cell(rows)
        success = success_scored_tasks(rows)
        for s in aggregate(rows, by=("task", "data", "algorithm", "level")):
            ok = s["task"] in success
            k = 100.0 if ok else 1.0
            cell = Cell(float(s["level"]), k * s["improvement_mean"], k * s["improvement_se"], s["seeds"],
                        k * s["return_mean_mean"], k * s["background_return_mean"],
                        k * s.get("background_se_mean", 0.0), success=ok, episodes=s.get("eval_episodes_mean", 0.0),
                        background_episodes=s.get("background_episodes_mean", 0.0))
            self._by.setdefault((s["task"], s["data"], s["algorithm"]), {})[cell.level] = cell

    def __call__(self, task: str, data: str, algorithm: str) -> dict[float, Cell]:
        return self._by.get((task, data, algorithm), {})


def _measured(cell: Cell | None) -> bool:
    return cell is not None and cell.seeds > 1 and not math.isnan(cell.se)


def _tally(signs: list[int]) -> str:
    """+1 significantly for the claim, -1 significantly against it, 0 neither, one per rung."""
    if not signs:
        return NOT_MEASURED
    majority = len(signs) // 2 + 1
    if signs.count(1) >= majority and -1 not in signs:
        return REPRODUCED
    if signs.count(-1) >= majority:
        return REVERSED
    return NOT_REPRODUCED


def _sign(value: float, se: float, df: float = math.inf) -> int:
    """+1 / -1 when ``value`` is significantly above / below 0 (:func:`critical_value` on ``df``
    times ``se``), else 0."""
    bound = critical_value(df) * se
    return 1 if value > bound else (-1 if value < -bound else 0)


def _fmt(level: float, value: float, se: float) -> str:
    return f"{level:g}: {value:+.0f} ± {se:.0f}"


def _difference(a: Cell, b: Cell) -> tuple[float, float, float]:
    """``a``'s improvement minus ``b``'s on one rung, its s.e. and degrees of freedom."""
    parts = [a.policy_part, b.policy_part]
    return a.improvement - b.improvement, math.hypot(parts[0][0], parts[1][0]), welch_df(parts)


def _differences(ca: dict[float, Cell], cb: dict[float, Cell]):
    """``(level, a's improvement - b's, its s.e., its degrees of freedom)`` on the rungs both measured."""
    for lv in sorted(set(ca) & set(cb)):
        if _measured(ca[lv]) and _measured(cb[lv]):
            yield lv, *_difference(ca[lv], cb[lv])


def _vs_data(c: Cell) -> int:
    return _sign(c.improvement, c.se_vs_data, c.df_vs_data)


def _measured_rungs(cells: Cells, task: str, data: str, algorithm: str) -> dict[float, Cell]:
    """The algorithm's cells on the task's rungs that have a standard error, by level."""
    return {lv: c for lv, c in cells(task, data, algorithm).items() if _measured(c)}


def _vs_data_evidence(mine: dict[float, Cell]) -> str:
    """``level: improvement ± its s.e. against the data`` for each rung, in level order."""
    return "; ".join(_fmt(lv, c.improvement, c.se_vs_data) for lv, c in sorted(mine.items()))


def improves(task: str, data: str, algorithm: str) -> Callable[[Cells], tuple[str, str]]:
    """``algorithm`` improves significantly on its background on the task's rungs."""
    def check(cells: Cells):
        mine = _measured_rungs(cells, task, data, algorithm)
        signs = [_vs_data(c) for c in mine.values()]
        return _tally(signs), _vs_data_evidence(mine)
    return check


def compares(task: str, data: str, a: str, b: str, relation: str) -> Callable[[Cells], tuple[str, str]]:
    """``a``'s improvement against ``b``'s, rung by rung: ``relation`` ``"better"`` (a > b),
    ``"not_worse"`` (a not significantly below b: "close to", "on par") or ``"worse"`` (a < b)."""
    def check(cells: Cells):
        signs, parts = [], []
        for lv, diff, se, df in _differences(cells(task, data, a), cells(task, data, b)):
            s = _sign(diff, se, df)
            if relation == "better":
                signs.append(s)
            elif relation == "worse":
                signs.append(-s)
            else:  # not_worse: for the claim unless significantly below
                signs.append(-1 if s < 0 else 1)
            parts.append(_fmt(lv, diff, se))
        return _tally(signs), f"{a} − {b}: " + "; ".join(parts) if parts else ""
    return check


def at_most_scattered(task: str, data: str, algorithm: str) -> Callable[[Cells], tuple[str, str]]:
    """``algorithm`` improves significantly on at most a third of the rungs ("only improving
    on the data on scattered occasions"); reversed when it does on a majority."""
    def check(cells: Cells):
        mine = _measured_rungs(cells, task, data, algorithm)
        if not mine:
            return NOT_MEASURED, ""
        ups = sum(_vs_data(c) > 0 for c in mine.values())
        verdict = (REPRODUCED if ups <= len(mine) / 3 else REVERSED if ups > len(mine) / 2 else NOT_REPRODUCED)
        return verdict, f"{ups} of {len(mine)} rungs significantly above the data: " + _vs_data_evidence(mine)
    return check


def none_improves(task: str, data: str, algorithms: Sequence[str]) -> Callable[[Cells], tuple[str, str]]:
    """No algorithm improves significantly on a majority of the task's rungs ("all methods
    underperform", read as *not significantly above the data*): **reversed** when one does,
    **not reproduced** when one does on some rungs (a minority), **reproduced** when none does
    on any rung."""
    def check(cells: Cells):
        ups, parts = [], []
        for algorithm in algorithms:
            mine = _measured_rungs(cells, task, data, algorithm)
            if not mine:
                continue
            up = sum(_vs_data(c) > 0 for c in mine.values())
            ups.append((up, len(mine)))
            parts.append(f"{algorithm}: {up} of {len(mine)} rungs significantly above the data "
                         f"({_vs_data_evidence(mine)})")
        if not ups:
            return NOT_MEASURED, ""
        if any(up > n / 2 for up, n in ups):
            return REVERSED, " | ".join(parts)
        return (NOT_REPRODUCED if any(up for up, _ in ups) else REPRODUCED), " | ".join(parts)
    return check


def low_fraction_gain(task: str, a: Sequence[str], b: Sequence[str]) -> Callable[[Cells], tuple[str, str]]:
    """On the bimodal sweep's lowest expert fractions above 0 (the lower half of the points),
    every algorithm of ``a`` improves significantly more than every one of ``b`` (``b`` empty:
    significantly above the data)."""
    def check(cells: Cells):
        levels = sorted({lv for alg in a for lv in cells(task, "bimodal", alg) if 0 < lv < 1})
        low = levels[: max(1, (len(levels) + 1) // 2)]
        signs, parts = [], []
        for lv in low:
            for alg in a:
                ca = cells(task, "bimodal", alg).get(lv)
                if not _measured(ca):
                    continue
                if not b:
                    signs.append(_vs_data(ca))
                    parts.append(f"{alg} {_fmt(lv, ca.improvement, ca.se_vs_data)}")
                for other in b:
                    cb = cells(task, "bimodal", other).get(lv)
                    if _measured(cb):
                        diff, se, df = _difference(ca, cb)
                        signs.append(_sign(diff, se, df))
                        parts.append(f"{alg} − {other} {_fmt(lv, diff, se)}")
        return _tally(signs), "; ".join(parts)
    return check


def improves_somewhere(task: str, data: str, algorithm: str) -> Callable[[Cells], tuple[str, str]]:
    """``algorithm`` improves significantly on at least one rung ("some improvement") and is
    significantly below the data on none; reversed when it is below on a majority."""
    def check(cells: Cells):
        mine = _measured_rungs(cells, task, data, algorithm)
        if not mine:
            return NOT_MEASURED, ""
        signs = [_vs_data(c) for c in mine.values()]
        verdict = (REVERSED if signs.count(-1) > len(signs) / 2
                   else REPRODUCED if 1 in signs and -1 not in signs else NOT_REPRODUCED)
        return verdict, _vs_data_evidence(mine)
    return check


def most_tasks(checks: dict[str, Callable[[Cells], tuple[str, str]]]) -> Callable[[Cells], tuple[str, str]]:
    """A claim "across most tasks": each task's check reproduced on a majority of the tasks and
    reversed on none (``checks``: ``{task: check}``); not measured while fewer than a majority
    of the tasks are."""
    def check(cells: Cells):
        signs, parts = [], []
        for task, one in checks.items():
            verdict, evidence = one(cells)
            if verdict == NOT_MEASURED or not evidence:
                continue
            signs.append(1 if verdict == REPRODUCED else -1 if verdict == REVERSED else 0)
            parts.append(f"{task}: {verdict} ({evidence})")
        if not parts:
            return NOT_MEASURED, ""
        evidence = f"{len(parts)} of {len(checks)} tasks measured: " + "; ".join(parts)
        if len(parts) < len(checks) // 2 + 1:
            return NOT_MEASURED, evidence
        return _tally(signs + [0] * (len(checks) - len(parts))), evidence
    return check


@dataclass(frozen=True)
class Finding:
    """One statement of the paper, in its words, with the check that reads it off the table."""

    key: str
    paper: str
    check: Callable[[Cells], tuple[str, str]]


LOCOMOTION = ("HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "Ant-v5")
SEVEN = ("vfo_bin", "vfo_disc", "awr", "bc", "bco", "smodice", "dilo")
_SIBENCH_CLAIM = ("Both VfO-bin and VfO-disc perform well on the Ant and HalfCheetah tasks, getting close to "
                  "the oracle AWR performance across the full spectrum of background data.")
# the benchmark's data name of the image cells (recipes/benchmark.py: "sibench" + the cameras' tag)
ROBOMIMIC_IMAGES = "sibench_images-agentview-robot0_eye_in_hand"
_ROBOMIMIC_CLAIM = ("Nevertheless, VfO-bin is able to yield positive improvement across most tasks and performs "
                    "on par or better than AWR, while VfO-disc, SMODICE, and DILO perform worse.")
_IMAGES_CLAIM = ("In this difficult setup, with images and human operator based demonstrations, VfO-bin and AWR "
                 "manage to achieve some improvement on Lift.")


def _findings() -> tuple[Finding, ...]:
    out = []
    for task in ("HalfCheetah-v5", "Ant-v5"):
        short = task.split("-")[0]
        for algo in ("vfo_bin", "vfo_disc"):
            out.append(Finding(f"{short}: {algo} improves", _SIBENCH_CLAIM, improves(task, "sibench", algo)))
            out.append(Finding(f"{short}: {algo} close to AWR", _SIBENCH_CLAIM,
                               compares(task, "sibench", algo, "awr", "not_worse")))
    out += [
        Finding("Hopper: no method improves", "All methods underperform on the Hopper task.",
                none_improves("Hopper-v5", "sibench", SEVEN)),
        Finding("Walker2d: vfo_disc on par with AWR", "On Walker2D, VfO-disc performs on par with AWR and better "
                "than VfO-bin.", compares("Walker2d-v5", "sibench", "vfo_disc", "awr", "not_worse")),
        Finding("Walker2d: vfo_disc better than vfo_bin", "On Walker2D, VfO-disc performs on par with AWR and "
                "better than VfO-bin.", compares("Walker2d-v5", "sibench", "vfo_disc", "vfo_bin", "better")),
    ]
    for task in LOCOMOTION:
        for algo in ("smodice", "dilo"):
            out.append(Finding(f"{task.split('-')[0]}: {algo} improves at most on scattered rungs",
                               "SMODICE and DILO perform poorly in comparison on all tasks, only improving on the "
                               "data on scattered occasions.", at_most_scattered(task, "sibench", algo)))
    for task in ("HalfCheetah-v5", "Hopper-v5"):
        short = task.split("-")[0]
        out.append(Finding(f"{short} bimodal: smodice and dilo improve with few expert episodes",
                           "DILO and SMODICE exhibit strong improvement, particularly when the data is composed of "
                           "relatively few expert demonstrations.", low_fraction_gain(task, ("smodice", "dilo"), ())))
        out.append(Finding(f"{short} bimodal: BC above VfO-bin and VfO-disc",
                           "VfO-bin and VfO-disc underperform when compared to BC.",
                           compares_all(task, "bimodal", "bc", ("vfo_bin", "vfo_disc"))))
    # robomimic (success rates: a sparse reward that success ends, so the return is the success)
    out.append(Finding("robomimic: vfo_bin improves on most tasks", _ROBOMIMIC_CLAIM,
                       most_tasks({task: improves(task, "sibench", "vfo_bin") for task in ROBOMIMIC})))
    for task in ROBOMIMIC:
        out.append(Finding(f"{task}: vfo_bin on par with or better than AWR", _ROBOMIMIC_CLAIM,
                           compares(task, "sibench", "vfo_bin", "awr", "not_worse")))
        for algo in ("vfo_disc", "smodice", "dilo"):
            out.append(Finding(f"{task}: {algo} worse than vfo_bin", _ROBOMIMIC_CLAIM,
                               compares(task, "sibench", algo, "vfo_bin", "worse")))
    for algo in ("vfo_bin", "awr"):
        out.append(Finding(f"Lift images: {algo} improves somewhere", _IMAGES_CLAIM,
                           improves_somewhere("Lift", ROBOMIMIC_IMAGES, algo)))
    return tuple(out)


def compares_all(task: str, data: str, a: str, others: Sequence[str]) -> Callable[[Cells], tuple[str, str]]:
    """``a`` significantly better than each of ``others``, tallied over every (rung, other) pair."""
    def check(cells: Cells):
        signs, parts = [], []
        for other in others:
            shown = []
            for lv, diff, se, df in _differences(cells(task, data, a), cells(task, data, other)):
                signs.append(_sign(diff, se, df))
                shown.append(_fmt(lv, diff, se))
            if shown:
                parts.append(f"{a} − {other}: " + "; ".join(shown))
        return _tally(signs), " | ".join(parts)
    return check


FINDINGS = _findings()


def check_findings(rows: Sequence[dict], findings: Sequence[Finding] = FINDINGS) -> list[dict]:
    """Each finding's verdict on ``rows`` (a ``runs.csv``'s, one budget: rows of several
    ``steps`` are refused) with its evidence: ``{"finding", "paper", "verdict", "evidence"}``.

    Examples:
        >>> from torchrl_vfo.evaluation.findings import check_findings
        >>> rows = [{"task": "HalfCheetah-v5", "data": "sibench", "algorithm": a, "level": float(d), "seed": s,
        ...          "temperature": 1.0, "alpha": 0.5 if a == "vfo_bin" else 1.0, "steps": 1000.0,
        ...          "return_mean": 100.0 + gain + s, "background_return": 100.0, "improvement": gain + s}
        ...         for a, gain in (("vfo_bin", 300.0), ("awr", 320.0)) for d in (1, 5, 20) for s in (0, 1, 2)]
        >>> [(f["finding"], f["verdict"]) for f in check_findings(rows)][:2]
        [('HalfCheetah: vfo_bin improves', 'reproduced'), ('HalfCheetah: vfo_bin close to AWR', 'reversed')]
    """
    budgets = {float(r["steps"]) for r in rows if is_default_run(r)}
    if len(budgets) > 1:
        raise ValueError(f"The table holds runs of {sorted(budgets)} updates: check one budget at a time.")
    cells = Cells(rows)
    out = []
    for f in findings:
        verdict, evidence = f.check(cells)
        out.append({"finding": f.key, "paper": f.paper, "verdict": verdict if evidence else NOT_MEASURED,
                    "evidence": evidence})
    return out


def findings_markdown(results: Sequence[dict]) -> str:
    """The findings as a markdown table (the paper's words once per statement), the measured
    ones only; the findings the table has no cells for (or one seed of each) follow it in one line, so that a grid of
    one benchmark does not list the other benchmark's statements one by one."""
    lines = ["| finding | verdict | improvement ± s.e. by level (or the difference; in percentage points on the "
             "success-scored tasks) | the paper |", "|---|---|---|---|"]
    seen, unmeasured = set(), []
    for r in results:
        if r["verdict"] == NOT_MEASURED and not r["evidence"]:
            unmeasured.append(r["finding"])
            continue
        paper = "〃" if r["paper"] in seen else r["paper"]
        seen.add(r["paper"])
        lines.append(f"| {r['finding']} | **{r['verdict']}** | {r['evidence'] or '—'} | {paper} |")
    if unmeasured:
        lines.append(f"\nNot measured (no cells, or one seed each): {'; '.join(unmeasured)}.")
    return "\n".join(lines)
