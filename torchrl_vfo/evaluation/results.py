"""The benchmark's results table: one CSV row per finished run, appended safely by parallel jobs."""
from __future__ import annotations

import csv
import fcntl
import os
from collections import defaultdict
from pathlib import Path

import numpy as np

# the columns every row has (issue contract), then the run's settings and diagnostics
COLUMNS = (
    "task", "data", "level", "algorithm", "seed", "return_mean", "return_std",
    "background_return", "expert_return", "improvement", "success_rate",
    "temperature", "alpha", "steps", "eval_episodes", "wall_time_s",
)
# what identifies a run: a second run with the same values is skipped
KEY_COLUMNS = ("task", "data", "level", "algorithm", "seed", "temperature", "alpha", "steps")


def run_key(row: dict) -> tuple:
    """The identity of a run, normalised so that ``2`` and ``"2.0"`` match."""
    def norm(v):
        try:
            return f"{float(v):.6g}"
        except (TypeError, ValueError):
            return str(v)

    return tuple(norm(row.get(k)) for k in KEY_COLUMNS)


def read_runs(path: str | Path) -> list[dict]:
    """All rows of a ``runs.csv`` (an empty list when it does not exist yet); numeric columns as floats."""
    path = Path(path)
    if not path.exists():
        return []
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        for key, value in row.items():
            if key not in ("task", "data", "algorithm") and value not in ("", None):
                try:
                    row[key] = float(value)
                except ValueError:
                    pass
    return rows


def has_run(path: str | Path, row: dict) -> bool:
    """Whether ``runs.csv`` already holds a run with ``row``'s identity (:data:`KEY_COLUMNS`)."""
    key = run_key(row)
    return any(run_key(r) == key for r in read_runs(path))


def append_run(path: str | Path, row: dict) -> bool:
    """Appends ``row`` under an exclusive file lock (parallel jobs may finish together); returns
    ``False`` without writing when an identical run is already there. Missing columns are blank."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if has_run(path, row):
            return False
        new = not path.exists() or path.stat().st_size == 0
        with path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow({k: row.get(k, "") for k in COLUMNS})
            f.flush()
            os.fsync(f.fileno())
    return True


def aggregate(rows: list[dict], by=("task", "data", "algorithm", "level")) -> list[dict]:
    """Mean and std over seeds of ``return_mean``, ``improvement`` and ``background_return``,
    one entry per ``by`` group, sorted by it."""
    groups = defaultdict(list)
    for row in rows:
        groups[tuple(row[k] for k in by)].append(row)
    out = []
    for key in sorted(groups, key=lambda k: tuple(str(x) for x in k)):
        members = groups[key]
        entry = dict(zip(by, key))
        entry["seeds"] = len(members)
        for col in ("return_mean", "improvement", "background_return"):
            values = np.array([float(m[col]) for m in members])
            entry[f"{col}_mean"] = float(values.mean())
            entry[f"{col}_std"] = float(values.std())
        out.append(entry)
    return out
