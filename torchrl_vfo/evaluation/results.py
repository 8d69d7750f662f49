"""The benchmark's results table: one CSV row per finished run, appended safely by parallel jobs."""
from __future__ import annotations

import csv
import fcntl
import io
import os
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

from torchrl_vfo.checkpoint import atomic_write

# the columns every row has (issue contract), then the run's settings and diagnostics; columns
# are only ever added at the end (a table with an older header is rewritten with the new one)
COLUMNS = (
    "task", "data", "level", "algorithm", "seed", "return_mean", "return_std",
    "background_return", "expert_return", "improvement", "success_rate",
    "temperature", "alpha", "steps", "eval_episodes", "wall_time_s",
    # the policy's mode on the same episodes (the paper's protocol is the stochastic policy above)
    "mode_return_mean", "mode_return_std", "mode_improvement",
    # why a stacked member stopped early (a non-finite loss), blank for a run that trained to the end
    "failed",
    # digests of every other setting that shapes the trained policy, and of its data; and of
    # how it is finally evaluated (recipes/benchmark.py's cell_settings)
    "settings", "eval_settings",
    # the standard error of background_return (the data card's episodes: their std, ddof 1, over
    # sqrt(episodes)), one estimate shared by every run of the rung
    "background_se",
    # how many episodes that estimate has (for a success rate at 0% or 100%, whose std is 0)
    "background_episodes",
)
# the columns that hold text (names, digests, reasons), never read as numbers: a digest such as
# "1234e5678" is not a float
TEXT_COLUMNS = ("task", "data", "algorithm", "settings", "eval_settings", "failed")
# what identifies a run: a second run with the same values is skipped
KEY_COLUMNS = ("task", "data", "level", "algorithm", "seed", "temperature", "alpha", "steps", "settings",
               "eval_settings")


def run_key(row: dict) -> tuple:
    """The identity of a run, normalised so that ``2`` and ``"2.0"`` match (and ``1000000`` and
    ``1000001`` do not)."""
    def norm(key, v):
        if key not in TEXT_COLUMNS:
            try:
                return f"{float(v):.12g}"
            except (TypeError, ValueError):
                pass
        return "" if v is None else str(v)

    return tuple(norm(k, row.get(k)) for k in KEY_COLUMNS)


def latest_evaluations(rows: list[dict]) -> list[dict]:
    """One row per trained run (its key columns but ``eval_settings``): the last the table holds,
    i.e. the latest evaluation of that run, with a warning naming how many earlier ones are left
    out. A grid re-run under another evaluation protocol appends a second row per run; tables
    and findings must not count its seeds twice.

    Examples:
        >>> import warnings
        >>> from torchrl_vfo.evaluation.results import latest_evaluations
        >>> row = {"task": "T", "data": "sibench", "level": 1.0, "algorithm": "bc", "seed": 0.0,
        ...        "temperature": "", "alpha": 1.0, "steps": 10.0, "settings": "a"}
        >>> with warnings.catch_warnings(record=True):
        ...     kept = latest_evaluations([{**row, "eval_settings": "old", "return_mean": 1.0},
        ...                                {**row, "eval_settings": "new", "return_mean": 2.0}])
        >>> [r["return_mean"] for r in kept]
        [2.0]
    """
    training = tuple(k for k in KEY_COLUMNS if k != "eval_settings")
    last = {}
    for i, row in enumerate(rows):
        last[run_key({k: row.get(k) for k in training})] = i
    kept = sorted(last.values())
    if len(kept) < len(rows):
        warnings.warn(f"{len(rows) - len(kept)} row(s) are earlier evaluations of runs the table evaluated "
                      "again (another eval_settings): only each run's latest is counted.", stacklevel=2)
    return [rows[i] for i in kept]


def _append_block(path: Path, text: str) -> None:
    """Appends ``text`` (whole lines) in one ``write`` and syncs it to the disk."""
    data = text.encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        written = os.write(fd, data)
        while written < len(data):  # a short write (rare on local files): the rest
            written += os.write(fd, data[written:])
        os.fsync(fd)
    finally:
        os.close(fd)


def _mend_tail(path: Path) -> None:
    """Cuts a last line without its newline (a writer that died mid-line, on a machine that
    crashed before the block reached the disk), so that no half row counts and the next row
    does not join it."""
    with path.open("rb+") as f:
        data = f.read()
        if data and not data.endswith(b"\n"):
            keep = data.rfind(b"\n") + 1
            f.truncate(keep)
            warnings.warn(f"{path}: cut a partial last line ({len(data) - keep} bytes).", stacklevel=3)


def _header(path: Path, columns: tuple) -> None:
    """Brings the table at ``path`` to ``columns``: a table written with an older header (the
    same columns, fewer at the end) is rewritten with the new one, its rows blank in the new
    columns; any other header is refused. Called under the table's lock."""
    if not path.exists() or path.stat().st_size == 0:
        return
    _mend_tail(path)
    with path.open(newline="") as f:
        header = next(csv.reader(f), [])
    if tuple(header) == columns:
        return
    if tuple(header) != columns[:len(header)]:
        raise ValueError(f"{path} has the columns {header}, which are not this version's {list(columns)} "
                         "(nor a start of them): write to another table.")
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))  # the text as written, not read_runs' floats
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=columns, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: row.get(k) or "" for k in columns})
    text = out.getvalue()
    atomic_write(path, lambda tmp: tmp.write_text(text, newline=""))


def read_runs(path: str | Path) -> list[dict]:
    """All rows of a ``runs.csv`` (an empty list when it does not exist yet); numeric columns as
    floats, :data:`TEXT_COLUMNS` as text.

    A last line without its newline (a writer that died mid-line) is left out with a warning;
    any other row whose number of fields is not the header's is refused, naming its line.

    Examples:
        >>> import tempfile, warnings
        >>> from pathlib import Path
        >>> from torchrl_vfo.evaluation.results import read_runs
        >>> path = Path(tempfile.mkdtemp()) / "runs.csv"
        >>> _ = path.write_text("task,level,settings\\nLift,1,1234e5678\\nLift,5,00")
        >>> with warnings.catch_warnings(record=True):
        ...     read_runs(path)
        [{'task': 'Lift', 'level': 1.0, 'settings': '1234e5678'}]
    """
    path = Path(path)
    if not path.exists():
        return []
    with path.open(newline="") as f:
        text = f.read()
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, [])
    records = [(reader.line_num, fields) for fields in reader if fields]  # blank lines are none
    if records and not text.endswith(("\n", "\r")):  # a writer that died mid-record
        warnings.warn(f"{path}: left out a partial last record (line {records[-1][0]}, no newline).", stacklevel=2)
        records.pop()
    rows = []
    for line, fields in records:
        if len(fields) != len(header):
            raise ValueError(f"{path}, line {line}: {len(fields)} fields where the header has "
                             f"{len(header)}: the table is damaged (mend or remove that line).")
        row = dict(zip(header, fields))
        for key, value in row.items():
            if key not in TEXT_COLUMNS and value != "":
                try:
                    row[key] = float(value)
                except ValueError:
                    pass
        rows.append(row)
    return rows


def has_run(path: str | Path, row: dict) -> bool:
    """Whether ``runs.csv`` already holds a run with ``row``'s identity (:data:`KEY_COLUMNS`)."""
    key = run_key(row)
    return any(run_key(r) == key for r in read_runs(path))


def append_run(path: str | Path, row: dict) -> bool:
    """Appends ``row`` under an exclusive file lock (parallel jobs may finish together); returns
    ``False`` without writing when an identical run is already there. Missing columns are blank."""
    return _locked_append(path, COLUMNS, row, [{k: row.get(k, "") for k in COLUMNS}])


def _locked_append(path: str | Path, columns: tuple, row: dict, lines: list[dict]) -> bool:
    """Appends ``lines`` to the table ``path`` under an exclusive ``flock`` on its ``.lock``
    file, unless the run ``row`` is already there (``False``): the header brought to
    ``columns`` first (:func:`_header`), then the lines in one block (:func:`_append_block`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        _header(path, columns)
        if has_run(path, row):
            return False
        new = not path.exists() or path.stat().st_size == 0
        block = io.StringIO()
        writer = csv.DictWriter(block, fieldnames=columns, extrasaction="ignore")
        if new:
            writer.writeheader()
        writer.writerows(lines)
        _append_block(path, block.getvalue())
    return True


# a learning curve: one row per evaluation during training of a run (the run's identity first)
# the training diagnostics beside each evaluation (torchrl_vfo.evaluation.diagnostics): the interval
# means of what every algorithm's update returns, and the policy's entropy on fixed data rows
DIAGNOSTIC_COLUMNS = tuple("train_" + name for name in (
    "value", "target_value", "td_error", "advantage", "weight_mean", "weight_max", "clip_fraction", "log_prob",
    "loss_value", "loss_actor", "loss_bc", "loss_inverse", "label_error", "initial_value", "residual",
    "background_value", "expert_value", "loss_qvalue", "qvalue", "policy_entropy"))
CURVE_COLUMNS = ("task", "data", "level", "algorithm", "seed", "temperature", "alpha", "steps", "step", "return_mean",
                 "return_std", "eval_episodes", "background_return", "settings", "eval_settings", *DIAGNOSTIC_COLUMNS)
assert set(KEY_COLUMNS) <= set(CURVE_COLUMNS)


def append_curve(path: str | Path, row: dict, history: list[dict]) -> bool:
    """Appends the evaluation history of the finished run ``row`` to the curves table ``path``,
    one line per evaluation (``step``, ``return_mean``, ``return_std``, ``eval_episodes``), under
    the same lock discipline as :func:`append_run`, with the entries' training diagnostics
    (:data:`DIAGNOSTIC_COLUMNS`, blank where an entry has none); returns ``False`` without writing when that
    run's curve is already there, or when ``history`` is empty.

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.evaluation.results import append_curve, read_runs
        >>> path = tempfile.mkdtemp() + "/curves.csv"
        >>> run = {"task": "Hopper-v5", "data": "sibench", "level": 2, "algorithm": "bc", "seed": 0,
        ...        "temperature": 1.0, "alpha": 0.5, "steps": 20, "background_return": 50.0}
        >>> history = [{"step": 10, "return_mean": 10.0, "return_std": 1.0, "num_episodes": 5},
        ...            {"step": 20, "return_mean": 12.0, "return_std": 1.5, "num_episodes": 5}]
        >>> append_curve(path, run, history), append_curve(path, run, history)
        (True, False)
        >>> [(r["step"], r["return_mean"]) for r in read_runs(path)]
        [(10.0, 10.0), (20.0, 12.0)]
    """
    if not history:
        return False
    def blank(value):
        return "" if value is None else value

    lines = [{**{k: row.get(k, "") for k in CURVE_COLUMNS}, "step": entry["step"],
              "return_mean": entry["return_mean"], "return_std": entry.get("return_std", ""),
              "eval_episodes": entry.get("num_episodes", ""),
              **{k: blank(entry.get(k)) for k in DIAGNOSTIC_COLUMNS}} for entry in history]
    return _locked_append(path, CURVE_COLUMNS, row, lines)


def one_setting_per_cell(rows: list[dict]) -> None:
    """Refuses a cell (task, data, algorithm, level, steps) whose runs were trained under several
    ``settings`` digests (its seeds would pool two experiments), naming it; warns about one
    evaluated under several ``eval_settings``. For the findings and the figures, which group
    runs by cell; the markdown table keeps settings apart instead.

    Examples:
        >>> from torchrl_vfo.evaluation.results import one_setting_per_cell
        >>> row = {"task": "T", "data": "sibench", "algorithm": "bc", "level": 1.0, "steps": 10.0}
        >>> one_setting_per_cell([{**row, "settings": "a"}, {**row, "settings": "b"}])
        Traceback (most recent call last):
        ...
        ValueError: T sibench bc level 1, 10 updates: its runs were trained under 2 settings digests (['a', 'b']); keep one experiment per table (move the other rows to another runs.csv).
    """
    digests: dict[tuple, dict[str, set]] = {}
    for r in rows:
        key = (r["task"], r["data"], r["algorithm"], float(r["level"]), float(r["steps"]))
        for col in ("settings", "eval_settings"):
            digests.setdefault(key, {}).setdefault(col, set()).add(str(r.get(col) or ""))
    for key, cols in digests.items():
        name = "{} {} {} level {:g}, {:g} updates".format(*key)
        if len(cols["settings"]) > 1:
            raise ValueError(f"{name}: its runs were trained under {len(cols['settings'])} settings digests "
                             f"({sorted(cols['settings'])}); keep one experiment per table (move the other "
                             "rows to another runs.csv).")
        if len(cols["eval_settings"]) > 1:
            warnings.warn(f"{name}: its runs were evaluated under {len(cols['eval_settings'])} protocols "
                          f"({sorted(cols['eval_settings'])}); their seeds are counted together.", stacklevel=2)


def success_scored(rows: list[dict]) -> bool:
    """Whether the rows' return *is* their success rate: every row that did not fail reports a
    ``success_rate`` equal to its ``return_mean`` (a sparse reward of 1 that success ends, as on
    the robosuite tasks). Their tables and figures then read in percent (returns) and percentage
    points (improvements) instead of return units.

    Examples:
        >>> from torchrl_vfo.evaluation.results import success_scored
        >>> success_scored([{"return_mean": 0.3, "success_rate": 0.3}]), success_scored([{"return_mean": 310.0}])
        (True, False)
    """
    rows = [r for r in rows if r.get("failed") in (None, "")]
    return bool(rows) and all(
        r.get("success_rate") not in (None, "") and abs(float(r["success_rate"]) - float(r["return_mean"])) < 1e-6
        for r in rows)


def success_scored_tasks(rows: list[dict]) -> set[str]:
    """The tasks of ``rows`` whose rows are :func:`success_scored` (their tables and figures read
    in percent and points).

    Examples:
        >>> from torchrl_vfo.evaluation.results import success_scored_tasks
        >>> success_scored_tasks([{"task": "Lift", "return_mean": 0.3, "success_rate": 0.3},
        ...                       {"task": "Hopper-v5", "return_mean": 310.0, "success_rate": ""}])
        {'Lift'}
    """
    return {t for t in {r["task"] for r in rows} if success_scored([r for r in rows if r["task"] == t])}


# what aggregate averages where the rows record it: the background's s.e. and its episodes (one
# estimate per rung) and the evaluation's episodes
_OPTIONAL = ("background_se", "background_episodes", "eval_episodes")


def _sort_key(key: tuple) -> tuple:
    """Numbers as numbers (levels 2, 10, 20 in that order), then text."""
    return tuple((0, x, "") if isinstance(x, (int, float)) else (1, 0.0, str(x)) for x in key)


def aggregate(rows: list[dict], by=("task", "data", "algorithm", "level")) -> list[dict]:
    """Mean over seeds of ``return_mean``, ``improvement`` and ``background_return`` (and of the
    mode's ``mode_return_mean`` and ``mode_improvement`` where every member has them, and of
    ``background_se``, ``background_episodes`` and ``eval_episodes`` over the members that record
    them), with their std over seeds (``_std``: numpy's population std, ``ddof=0``, what the
    tables print) and standard error (``_se``: the sample std over ``sqrt(seeds)``; NaN for one
    seed), one entry per ``by`` group, sorted by it (numbers as numbers). Rows of runs that
    ``failed`` (a stacked member stopped by a non-finite loss) are left out, with a warning, and
    counted in ``failed``; a non-finite value in a run that did not fail is refused.

    Examples:
        >>> from torchrl_vfo.evaluation.results import aggregate
        >>> rows = [{"task": "T", "data": "sibench", "algorithm": "bc", "level": 1.0, "return_mean": r,
        ...          "improvement": r - 1.0, "background_return": 1.0} for r in (2.0, 4.0)]
        >>> (s,) = aggregate(rows)
        >>> s["seeds"], s["return_mean_mean"], s["return_mean_std"], round(s["return_mean_se"], 3)
        (2, 3.0, 1.0, 1.0)
    """
    groups = defaultdict(list)
    for row in rows:
        groups[tuple(row[k] for k in by)].append(row)
    out = []
    for key in sorted(groups, key=_sort_key):
        failed = [m for m in groups[key] if m.get("failed") not in (None, "")]
        members = [m for m in groups[key] if m.get("failed") in (None, "")]
        if failed:
            warnings.warn(f"{dict(zip(by, key))}: {len(failed)} failed run(s) left out ("
                          f"{'; '.join(str(m['failed']) for m in failed)}).", stacklevel=2)
        if not members:
            continue
        entry = dict(zip(by, key))
        entry["seeds"], entry["failed"] = len(members), len(failed)
        for col in ("return_mean", "improvement", "background_return", "mode_return_mean", "mode_improvement",
                    *_OPTIONAL):
            raw = [m.get(col) for m in members]
            if col in _OPTIONAL:  # from the rows that record them (older ones do not)
                raw = [v for v in raw if v not in (None, "")]
                if not raw:
                    continue
            elif col.startswith("mode_") and any(v in (None, "") for v in raw):
                continue
            values = np.array([float(v) for v in raw])
            if not np.isfinite(values).all():
                raise ValueError(f"{dict(zip(by, key))}: a run that did not fail has a non-finite {col} "
                                 f"({[float(v) for v in raw]}): mark it failed or remove its row.")
            entry[f"{col}_mean"] = float(values.mean())
            entry[f"{col}_std"] = float(values.std())
            entry[f"{col}_se"] = float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else float("nan")
        out.append(entry)
    return out


# what one learning curve is: the runs (seeds) that share these
CURVE_GROUP = ("task", "data", "level", "algorithm", "temperature", "alpha", "steps", "eval_episodes", "settings")


def curve_summary(rows: list[dict], column: str = "return_mean") -> list[dict]:
    """Learning curves of a curves table (:func:`append_curve`), one entry per (task, data,
    level, algorithm, temperature, alpha, steps, eval_episodes, settings), sorted by them (numbers as
    numbers): the evaluation steps every seed reached (others are left out, with a warning, and
    counted in ``dropped_points``), the mean over seeds at each, its standard error (std over
    seeds / sqrt(seeds); NaN for one seed) and the :func:`plateau_step`.

    ``column``: the curve of another column of the table, e.g. a training diagnostic
    (:data:`DIAGNOSTIC_COLUMNS`); its blank entries are not points (a group with none is left
    out), and ``plateau_step`` is ``None`` (a plateau is the return's notion).

    Examples:
        >>> from torchrl_vfo.evaluation.results import curve_summary
        >>> rows = [{"task": "T", "data": "sibench", "level": 2.0, "algorithm": "bc", "seed": s,
        ...          "temperature": 1.0, "alpha": 0.5, "steps": 30.0, "step": t, "return_mean": r + s,
        ...          "background_return": 5.0}
        ...         for s in (0, 1) for t, r in ((10, 1.0), (20, 5.0), (30, 5.5))]
        >>> c = curve_summary(rows)[0]
        >>> c["steps_evaluated"], c["mean"], c["seeds"], c["plateau_step"]
        ([10, 20, 30], [1.5, 5.5, 6.0], 2, 20)
    """
    by = CURVE_GROUP
    groups = defaultdict(list)
    for row in rows:
        groups[tuple(row.get(k) or "" if k == "settings" else row.get(k) for k in by)].append(row)
    out = []
    for key in sorted(groups, key=_sort_key):
        members = groups[key]
        per_seed = defaultdict(dict)
        for r in members:
            if r.get(column) not in (None, ""):
                per_seed[r["seed"]][int(float(r["step"]))] = float(r[column])
        if not per_seed:
            continue
        steps = sorted(set.intersection(*(set(c) for c in per_seed.values())))
        dropped = sum(len(c) for c in per_seed.values()) - len(steps) * len(per_seed)
        if dropped and column == "return_mean":
            warnings.warn(f"{dict(zip(by, key))}: {dropped} evaluations at steps not every seed reached "
                          "were left out of the curve.", stacklevel=2)
        values = np.array([[per_seed[seed][t] for t in steps] for seed in sorted(per_seed)])
        n = len(per_seed)
        mean = values.mean(0)
        se = values.std(0, ddof=1) / np.sqrt(n) if n > 1 else np.full(len(steps), np.nan)
        background = [float(r["background_return"]) for r in members if r.get("background_return") not in (None, "")]
        out.append({**dict(zip(by, key)), "seeds": n, "steps_evaluated": steps, "mean": mean.round(6).tolist(),
                    "se": se.round(6).tolist(),
                    "plateau_step": plateau_step(steps, mean, se) if column == "return_mean" else None,
                    "background_return": float(np.mean(background)) if background else None,
                    "dropped_points": dropped})
    return out


def plateau_step(steps, mean, se, z: float = 2.0):
    """The first evaluation step from which the curve stops rising: the first step ``s`` that no
    later point exceeds by more than ``z`` standard errors of their difference
    (``mean[t] - mean[s] <= z * sqrt(se[s]**2 + se[t]**2)`` for every later ``t``); ``None``
    when only the last evaluation qualifies (nothing after it shows the curve has stopped). This
    project's rule (the paper gives none). Without standard errors (one seed), any rise counts.
    Each later point is tested on its own, so on a noisy curve the step comes out late rather
    than early.

    Examples:
        >>> from torchrl_vfo.evaluation.results import plateau_step
        >>> plateau_step([1, 2, 3, 4], [0.0, 5.0, 9.0, 9.5], [1.0, 1.0, 1.0, 1.0])
        3
        >>> plateau_step([1, 2, 3], [0.0, 1.0, 2.0], [5.0, 5.0, 5.0])  # all within noise
        1
        >>> plateau_step([1, 2, 3], [0.0, 5.0, 10.0], [1.0, 1.0, 1.0]) is None  # still rising
        True
    """
    mean, se = np.asarray(mean, dtype=float), np.nan_to_num(np.asarray(se, dtype=float))
    for i, step in enumerate(steps[:-1]):
        later = slice(i + 1, None)
        if np.all(mean[later] - mean[i] <= z * np.sqrt(se[i] ** 2 + se[later] ** 2)):
            return int(step)
    return None
