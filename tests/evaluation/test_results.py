"""torchrl_vfo.evaluation.results: the table's header migration, run keys and aggregation."""
from __future__ import annotations

import csv
import math

import pytest

from torchrl_vfo.evaluation.results import (
    COLUMNS,
    aggregate,
    append_run,
    has_run,
    read_runs,
    run_key,
)

OLD_COLUMNS = COLUMNS[:COLUMNS.index("mode_return_mean")]  # the table before the mode and settings columns


def _row(seed, value, **kw):
    return {"task": "Hopper-v5", "data": "sibench", "level": 1, "algorithm": "vfo_bin", "seed": seed,
            "return_mean": value, "return_std": 1.0, "background_return": 10.0, "expert_return": 100.0,
            "improvement": value - 10.0, "temperature": 1.0, "alpha": 0.5, "steps": 1000, **kw}


def test_a_table_with_the_older_header_is_rewritten_with_the_new_one(tmp_path):
    path = tmp_path / "runs.csv"
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=OLD_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerow(_row(0, 12.5))
    assert append_run(path, _row(1, 20.0, settings="abc", mode_return_mean=30.0))
    with path.open(newline="") as f:
        assert tuple(next(csv.reader(f))) == COLUMNS
    rows = read_runs(path)
    assert [r["return_mean"] for r in rows] == [12.5, 20.0]
    assert rows[0]["settings"] == "" and rows[1]["settings"] == "abc" and rows[1]["mode_return_mean"] == 30.0
    # an old row is another cell than a new one with settings
    assert has_run(path, _row(0, 0.0)) and not has_run(path, _row(0, 0.0, settings="abc"))


def test_a_table_of_other_columns_is_refused(tmp_path):
    path = tmp_path / "runs.csv"
    path.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="not this version's"):
        append_run(path, _row(0, 1.0))
    assert path.read_text() == "a,b\n1,2\n"  # left as it was


def test_run_keys_tell_large_budgets_apart():
    assert run_key(_row(0, 0.0, steps=1_000_000)) != run_key(_row(0, 0.0, steps=1_000_001))
    assert run_key(_row(0, 0.0, steps=2)) == run_key(_row(0, 0.0, steps="2.0"))


def test_aggregate_leaves_failed_runs_out_and_gives_standard_errors():
    rows = [_row(0, 20.0, mode_improvement=5.0), _row(1, 40.0, mode_improvement=7.0),
            _row(2, 1e6, failed="update 500: the loss is not finite")]
    with pytest.warns(UserWarning, match="1 failed run"):
        (s,) = aggregate(rows)
    assert s["seeds"] == 2 and s["failed"] == 1
    assert s["return_mean_mean"] == 30.0 and s["return_mean_std"] == 10.0  # numpy's ddof=0
    assert s["return_mean_se"] == pytest.approx(10.0)  # sample std (14.14) / sqrt(2)
    assert s["mode_improvement_mean"] == 6.0
    (one,) = aggregate(rows[:1])
    assert math.isnan(one["return_mean_se"])
    # the mode columns only where every member has them
    assert "mode_improvement_mean" not in aggregate([_row(0, 1.0), _row(1, 2.0, mode_improvement=1.0)])[0]


def test_a_partial_last_line_is_cut_before_the_next_row(tmp_path):
    path = tmp_path / "runs.csv"
    append_run(path, _row(0, 1.0))
    with path.open("a") as f:
        f.write("Hopper-v5,sibench,1,vfo_bin,1,99")  # a writer that died mid-line
    with pytest.warns(UserWarning, match="partial last line"):
        assert append_run(path, _row(1, 2.0))
    rows = read_runs(path)
    assert [(r["seed"], r["return_mean"]) for r in rows] == [(0.0, 1.0), (1.0, 2.0)]


def test_success_scored_tables_are_those_whose_return_is_the_success():
    from torchrl_vfo.evaluation.results import success_scored

    lift = [{"return_mean": 0.3, "success_rate": 0.3}, {"return_mean": "", "success_rate": "", "failed": "nan loss"}]
    assert success_scored(lift)  # the failed row is left out
    assert not success_scored([{"return_mean": 0.3, "success_rate": 0.2}])  # a return that is not the success
    assert not success_scored([{"return_mean": 310.0, "success_rate": ""}]) and not success_scored([])


def test_a_damaged_table_is_refused_by_line_and_digests_stay_text(tmp_path):
    """A row with more (or fewer) fields than the header is named by its line; a half-written
    last line is left out with a warning; a digest that looks like a number stays the text it is,
    so "1e5" and "100000" are two runs."""
    from torchrl_vfo.evaluation.results import read_runs, run_key

    path = tmp_path / "runs.csv"
    path.write_text("task,level,settings\nLift,1,1e5\nLift,5,100000\nLift,20,7,extra\n")
    with pytest.raises(ValueError, match=r"line 4: 4 fields where the header has 3"):
        read_runs(path)
    path.write_text("task,level,settings\nLift,1,1e5\nLift,5,100000\nLift,2")
    with pytest.warns(UserWarning, match="partial last record"):
        rows = read_runs(path)
    assert [r["settings"] for r in rows] == ["1e5", "100000"] and rows[0]["level"] == 1.0
    assert run_key({**rows[0], "level": 5.0}) != run_key(rows[1])


def test_aggregate_sorts_levels_as_numbers_and_refuses_a_non_finite_run():
    from torchrl_vfo.evaluation.results import aggregate

    rows = [{"task": "T", "data": "sibench", "algorithm": "bc", "level": lv, "return_mean": 1.0,
             "improvement": 0.0, "background_return": 1.0} for lv in (100.0, 20.0, 5.0, 1.0)]
    assert [s["level"] for s in aggregate(rows)] == [1.0, 5.0, 20.0, 100.0]
    with pytest.raises(ValueError, match="non-finite improvement"):
        aggregate(rows + [{**rows[0], "improvement": float("nan")}])
    with pytest.warns(UserWarning, match="1 failed run"):  # a failed run's NaN is why it failed
        assert len(aggregate(rows + [{**rows[0], "improvement": float("nan"), "failed": "loss nan"}])) == 4
