"""The learning-curves table: what curve_summary keeps, drops and reports."""
from __future__ import annotations

import pytest

from torchrl_vfo.evaluation.results import append_curve, curve_summary, read_runs

RUN = {"task": "Hopper-v5", "data": "sibench", "algorithm": "vfo_bin", "temperature": 1.0, "alpha": 0.5,
       "steps": 30, "background_return": 100.0}


def history(values, steps=(10, 20, 30), episodes=5):
    return [{"step": t, "return_mean": v, "return_std": 1.0, "num_episodes": episodes} for t, v in zip(steps, values)]


def test_curves_group_runs_by_their_identity_and_sort_levels_as_numbers(tmp_path):
    path = tmp_path / "curves.csv"
    for level in (10, 2):
        for seed, offset in ((0, 0.0), (1, 2.0), (2, 4.0)):
            assert append_curve(path, {**RUN, "level": level, "seed": seed}, history([100 + offset, 200 + offset, 201 + offset]))
    curves = curve_summary(read_runs(path))
    assert [c["level"] for c in curves] == [2.0, 10.0]
    c = curves[0]
    assert c["seeds"] == 3 and c["steps_evaluated"] == [10, 20, 30] and c["mean"] == [102.0, 202.0, 203.0]
    assert c["se"][0] == pytest.approx(2 / 3 ** 0.5)  # std over seeds (ddof 1) / sqrt(3)
    assert c["plateau_step"] == 20 and c["background_return"] == 100.0 and c["dropped_points"] == 0


def test_a_curve_still_rising_has_no_plateau_and_one_seed_has_no_error(tmp_path):
    path = tmp_path / "curves.csv"
    append_curve(path, {**RUN, "level": 2, "seed": 0}, history([100, 200, 300]))
    (c,) = curve_summary(read_runs(path))
    assert c["plateau_step"] is None and c["seeds"] == 1 and all(x != x for x in c["se"])  # NaN


def test_steps_not_every_seed_reached_are_left_out_with_a_warning(tmp_path):
    path = tmp_path / "curves.csv"
    append_curve(path, {**RUN, "level": 2, "seed": 0}, history([1, 2, 3]))
    append_curve(path, {**RUN, "level": 2, "seed": 1}, history([1, 2, 3, 4], steps=(10, 20, 30, 40)))
    with pytest.warns(UserWarning, match="1 evaluations at steps not every seed reached"):
        (c,) = curve_summary(read_runs(path))
    assert c["steps_evaluated"] == [10, 20, 30] and c["dropped_points"] == 1


def test_runs_evaluated_on_other_episode_counts_are_other_curves(tmp_path):
    path = tmp_path / "curves.csv"
    append_curve(path, {**RUN, "level": 2, "seed": 0}, history([1, 2, 3], episodes=5))
    append_curve(path, {**RUN, "level": 2, "seed": 1, "steps": 31}, history([1, 2, 3], episodes=100))
    assert len(curve_summary(read_runs(path))) == 2



def test_curves_of_one_algorithm_are_labelled_by_what_differs():
    """Two curves of BC that differ only in their settings digest and evaluation episodes (BC has
    no temperature: a blank) are labelled by those two, and nothing else."""
    from torchrl_vfo.evaluation.plots import curve_labels

    base = {"level": 2.0, "algorithm": "bc", "temperature": "", "alpha": 1.0, "steps": 20.0}
    curves = [{**base, "settings": "aaaaaaaaaaaa", "eval_episodes": 10.0},
              {**base, "settings": "bbbbbbbbbbbb", "eval_episodes": 100.0}, {**base, "algorithm": "awr"}]
    assert curve_labels(curves, {"bc": "BC"}) == ["BC (eval_episodes=10, settings=aaaaaaaa)",
                                                  "BC (eval_episodes=100, settings=bbbbbbbb)", "awr"]
