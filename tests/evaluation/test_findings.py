"""The paper's findings read off a runs table (torchrl_vfo.evaluation.findings): each kind of
check's verdicts on synthetic cells whose answer is known."""
from __future__ import annotations

import pytest

from torchrl_vfo.evaluation.findings import (
    FINDINGS,
    NOT_MEASURED,
    NOT_REPRODUCED,
    REPRODUCED,
    REVERSED,
    Cells,
    check_findings,
    findings_markdown,
    is_default_run,
    paper_temperature,
)

DEFAULT_ALPHA = {"vfo_bin": 0.5, "vfo_disc": 0.5, "smodice": 0.5, "dilo": 0.5, "bco": 1.0, "bc": 1.0, "awr": 1.0}


def rows_of(task, data, algorithm, gains, seeds=3, spread=1.0, steps=1000.0):
    """Rows whose improvement at level lv is gains[lv] + spread * (seed - 1): mean gains[lv],
    standard error spread / sqrt(3) over 3 seeds."""
    return [{"task": task, "data": data, "algorithm": algorithm, "level": float(lv), "seed": s,
             "temperature": "" if algorithm in ("bc", "bco") else paper_temperature(task),
             "alpha": DEFAULT_ALPHA[algorithm],
             "steps": steps, "background_return": 100.0, "return_mean": 100.0 + g + spread * (s - 1),
             "improvement": g + spread * (s - 1)}
            for lv, g in gains.items() for s in range(seeds)]


def verdicts(rows):
    return {f["finding"]: f["verdict"] for f in check_findings(rows)}


def test_improvement_claims_are_tallied_over_the_rungs():
    up = {1: 50.0, 5: 40.0, 20: 30.0}
    v = verdicts(rows_of("HalfCheetah-v5", "sibench", "vfo_bin", up))
    assert v["HalfCheetah: vfo_bin improves"] == REPRODUCED
    assert v["HalfCheetah: vfo_disc improves"] == NOT_MEASURED and v["Ant: vfo_bin improves"] == NOT_MEASURED
    v = verdicts(rows_of("HalfCheetah-v5", "sibench", "vfo_bin", {1: 50.0, 5: -40.0, 20: 30.0}))
    assert v["HalfCheetah: vfo_bin improves"] == NOT_REPRODUCED  # one rung significantly below
    v = verdicts(rows_of("HalfCheetah-v5", "sibench", "vfo_bin", {1: -50.0, 5: -40.0, 20: 0.0}))
    assert v["HalfCheetah: vfo_bin improves"] == REVERSED
    v = verdicts(rows_of("HalfCheetah-v5", "sibench", "vfo_bin", {1: 0.5, 5: 0.2, 20: -0.3}))
    assert v["HalfCheetah: vfo_bin improves"] == NOT_REPRODUCED  # within two standard errors of 0
    one_seed = rows_of("HalfCheetah-v5", "sibench", "vfo_bin", up, seeds=1)
    assert verdicts(one_seed)["HalfCheetah: vfo_bin improves"] == NOT_MEASURED  # no standard error


def test_comparisons_between_algorithms():
    awr = rows_of("Ant-v5", "sibench", "awr", {1: 100.0, 5: 100.0, 20: 100.0})
    close = rows_of("Ant-v5", "sibench", "vfo_bin", {1: 99.5, 5: 100.5, 20: 99.0})
    far = rows_of("Ant-v5", "sibench", "vfo_bin", {1: 10.0, 5: 20.0, 20: 99.0})
    assert verdicts(awr + close)["Ant: vfo_bin close to AWR"] == REPRODUCED
    assert verdicts(awr + far)["Ant: vfo_bin close to AWR"] == REVERSED
    walker = [*rows_of("Walker2d-v5", "sibench", "vfo_disc", {1: 80.0, 5: 80.0}),
              *rows_of("Walker2d-v5", "sibench", "vfo_bin", {1: 20.0, 5: 90.0}),
              *rows_of("Walker2d-v5", "sibench", "awr", {1: 80.0, 5: 80.5})]
    v = verdicts(walker)
    assert v["Walker2d: vfo_disc on par with AWR"] == REPRODUCED
    # better on one rung, worse on the other
    assert v["Walker2d: vfo_disc better than vfo_bin"] == NOT_REPRODUCED


def test_scattered_none_improves_and_the_bimodal_claims():
    v = verdicts(rows_of("Hopper-v5", "sibench", "dilo", {1: 30.0, 2: -5.0, 5: 0.0, 10: -20.0}))
    assert v["Hopper: dilo improves at most on scattered rungs"] == REPRODUCED  # 1 of 4
    v = verdicts(rows_of("Hopper-v5", "sibench", "dilo", {1: 30.0, 2: 40.0, 5: 50.0}))
    assert v["Hopper: dilo improves at most on scattered rungs"] == REVERSED
    assert v["Hopper: no method improves"] == REVERSED  # DILO does
    bimodal = [*rows_of("Hopper-v5", "bimodal", "smodice", {0.25: 900.0, 0.5: 400.0, 0.75: 0.0}),
               *rows_of("Hopper-v5", "bimodal", "dilo", {0.25: 1000.0, 0.5: 500.0, 0.75: 10.0}),
               *rows_of("Hopper-v5", "bimodal", "bc", {0.25: 300.0, 0.5: 200.0, 0.75: 100.0}),
               *rows_of("Hopper-v5", "bimodal", "vfo_bin", {0.25: 100.0, 0.5: 100.0, 0.75: 100.0}),
               *rows_of("Hopper-v5", "bimodal", "vfo_disc", {0.25: 50.0, 0.5: 50.0, 0.75: 50.0})]
    v = verdicts(bimodal)
    assert v["Hopper bimodal: smodice and dilo improve with few expert episodes"] == REPRODUCED
    # BC above VfO-bin at 0.25 and 0.5, equal at 0.75, above VfO-disc everywhere: 5 of 6 pairs
    assert v["Hopper bimodal: BC above VfO-bin and VfO-disc"] == REPRODUCED


def test_ablation_runs_are_left_out_and_budgets_are_not_mixed():
    rows = rows_of("HalfCheetah-v5", "sibench", "vfo_bin", {1: -50.0, 5: -40.0, 20: -30.0})
    ablation = [{**r, "temperature": 0.1, "improvement": 500.0} for r in
                rows_of("HalfCheetah-v5", "sibench", "vfo_bin", {1: 0.0, 5: 0.0, 20: 0.0})]
    assert verdicts(rows + ablation)["HalfCheetah: vfo_bin improves"] == REVERSED  # λ = 0.1 runs ignored
    longer = rows_of("HalfCheetah-v5", "sibench", "vfo_bin", {1: 50.0}, steps=2000.0)
    with pytest.raises(ValueError, match=r"runs of \[1000.0, 2000.0\] updates"):
        check_findings(rows + longer)
    table = findings_markdown(check_findings(rows))
    head, _, tail = table.partition("\n\nNot measured (no cells, or one seed each): ")
    assert head.count("\n") == 2 and "**reversed**" in head and "1: -50 ± 1" in head  # the one measured finding
    assert tail.count("; ") == len(FINDINGS) - 2 and "HalfCheetah: vfo_bin close to AWR" in tail


def test_robomimic_findings():
    """§4.3's robomimic statement (VfO-bin improves across most tasks, on par with or better than
    AWR, VfO-disc, SMODICE and DILO worse) and §4.5's (some improvement on Lift's images)."""
    from torchrl_vfo.envs.robosuite import IMAGE_KEYS, image_tag
    from torchrl_vfo.evaluation.findings import ROBOMIMIC_IMAGES

    assert ROBOMIMIC_IMAGES == "sibench" + image_tag(IMAGE_KEYS)  # the benchmark's data name of image cells
    up, flat = {1: 20.0, 5: 15.0, 20: 10.0}, {1: 0.0, 5: 0.5, 20: -0.5}
    rows = [*rows_of("Lift", "sibench", "vfo_bin", up), *rows_of("PickPlaceCan", "sibench", "vfo_bin", up),
            *rows_of("NutAssemblySquare", "sibench", "vfo_bin", flat),
            *rows_of("Lift", "sibench", "awr", {1: 20.5, 5: 14.0, 20: 10.0}),
            *rows_of("Lift", "sibench", "vfo_disc", flat), *rows_of("Lift", "sibench", "dilo", up)]
    v = verdicts(rows)
    assert v["robomimic: vfo_bin improves on most tasks"] == REPRODUCED  # two of three, none reversed
    assert v["Lift: vfo_bin on par with or better than AWR"] == REPRODUCED
    assert v["Lift: vfo_disc worse than vfo_bin"] == REPRODUCED
    assert v["Lift: dilo worse than vfo_bin"] == NOT_REPRODUCED  # level with it
    assert v["PickPlaceCan: vfo_bin on par with or better than AWR"] == NOT_MEASURED
    down = rows_of("NutAssemblySquare", "sibench", "vfo_bin", {1: -20.0, 5: -15.0, 20: -10.0})
    v = verdicts([*rows_of("Lift", "sibench", "vfo_bin", up), *down])
    assert v["robomimic: vfo_bin improves on most tasks"] == NOT_REPRODUCED  # one of two, one reversed
    alone = verdicts(rows_of("Lift", "sibench", "vfo_bin", up))  # one task of three: not "most tasks" yet
    assert alone["robomimic: vfo_bin improves on most tasks"] == NOT_MEASURED
    # "some improvement" on the image ladder: one significant rung suffices, one below does not
    images = [*rows_of("Lift", ROBOMIMIC_IMAGES, "vfo_bin", {1: 0.0, 5: 12.0, 20: 0.5}),
              *rows_of("Lift", ROBOMIMIC_IMAGES, "awr", {1: 10.0, 5: -12.0, 20: 0.5})]
    v = verdicts(images)
    assert v["Lift images: vfo_bin improves somewhere"] == REPRODUCED
    assert v["Lift images: awr improves somewhere"] == NOT_REPRODUCED
    below = rows_of("Lift", ROBOMIMIC_IMAGES, "awr", {1: -10.0, 5: -12.0, 20: 0.5})
    assert verdicts(below)["Lift images: awr improves somewhere"] == REVERSED
    assert verdicts(below)["Lift images: vfo_bin improves somewhere"] == NOT_MEASURED


def test_robomimic_cells_count_at_the_papers_temperature_and_read_in_points():
    """The paper's λ is 0.1 on robomimic and 1 on D4RL (Appendix B): a Lift run at λ = 0.1 is a
    main run, one at λ = 1 an ablation; a success-scored task's evidence is in percentage points."""
    lift = {"task": "Lift", "algorithm": "vfo_bin", "alpha": 0.5}
    assert is_default_run({**lift, "temperature": 0.1}) and not is_default_run({**lift, "temperature": 1.0})
    cheetah = {**lift, "task": "HalfCheetah-v5"}
    assert is_default_run({**cheetah, "temperature": 1.0}) and not is_default_run({**cheetah, "temperature": 0.1})
    # success rates 0.10 (data) -> 0.30 +- 0.01 per seed: +20 points
    rows = [{**r, "background_return": 0.1, "return_mean": 0.3 + 0.01 * (r["seed"] - 1),
             "improvement": 0.2 + 0.01 * (r["seed"] - 1), "success_rate": 0.3 + 0.01 * (r["seed"] - 1)}
            for r in rows_of("Lift", "sibench", "vfo_bin", {1: 0.0, 5: 0.0, 20: 0.0})]
    evidence = {f["finding"]: f["evidence"] for f in check_findings(
        rows + [{**r, "task": "PickPlaceCan"} for r in rows])}
    assert "Lift: reproduced (1: +20 ± 1; 5: +20 ± 1; 20: +20 ± 1)" in evidence["robomimic: vfo_bin improves on most tasks"]
    assert evidence["Lift: vfo_disc worse than vfo_bin"] == ""  # not measured
    cell = Cells(rows)("Lift", "sibench", "vfo_bin")[1.0]
    assert cell.improvement == pytest.approx(20.0) and cell.background == pytest.approx(10.0)
    assert cell.se == pytest.approx(100 * 0.01 / 3 ** 0.5)
    # the same rows at λ = 1 are an ablation on Lift: no main cell
    assert not Cells([{**r, "temperature": 1.0} for r in rows])("Lift", "sibench", "vfo_bin")


def test_a_claim_against_the_data_counts_the_backgrounds_own_standard_error():
    """+10 over the data with a seed s.e. of 0.6 is significant, but not when the data's return
    is itself known to ±6 (its 50 episodes): the background_se column widens the claims against
    the data only; two algorithms on the same rung still compare on their seeds' s.e."""
    gains = {1: 10.0, 5: 10.0, 20: 10.0}
    rows = rows_of("HalfCheetah-v5", "sibench", "vfo_bin", gains) + rows_of("HalfCheetah-v5", "sibench", "awr",
                                                                             {1: 0.0, 5: 0.0, 20: 0.0})
    assert verdicts(rows)["HalfCheetah: vfo_bin improves"] == REPRODUCED
    noisy = [{**r, "background_se": 6.0} for r in rows]
    v = verdicts(noisy)
    assert v["HalfCheetah: vfo_bin improves"] == NOT_REPRODUCED
    assert v["HalfCheetah: vfo_bin close to AWR"] == REPRODUCED  # +10 over AWR: the background cancels
    (evidence,) = [f["evidence"] for f in check_findings(noisy) if f["finding"] == "HalfCheetah: vfo_bin improves"]
    assert evidence.startswith("1: +10 ± 6")


def test_a_run_evaluated_twice_counts_once_and_older_rows_keep_the_rungs_background_se():
    """A grid re-run under another evaluation protocol appends a second row per run: the
    findings count each run once, at its latest evaluation; a background_se recorded by some
    rows of a rung only is the rung's."""
    old = [{**r, "eval_settings": "old", "improvement": -50.0} for r in
           rows_of("HalfCheetah-v5", "sibench", "vfo_bin", {1: 0.0, 5: 0.0, 20: 0.0})]
    new = [{**r, "eval_settings": "new", "background_se": 0.1} for r in
           rows_of("HalfCheetah-v5", "sibench", "vfo_bin", {1: 10.0, 5: 10.0, 20: 10.0})]
    with pytest.warns(UserWarning, match="9 row.* earlier evaluations"):
        cell = Cells(old + new)("HalfCheetah-v5", "sibench", "vfo_bin")[1.0]
    assert cell.seeds == 3 and cell.improvement == pytest.approx(10.0) and cell.background_se == pytest.approx(0.1)
    from torchrl_vfo.evaluation.results import aggregate

    mixed = [{**r, "background_se": ""} for r in old[:3]] + new[:3]
    assert aggregate(mixed)[0]["background_se_mean"] == pytest.approx(0.1)


def test_significance_uses_the_t_critical_value_of_the_seeds():
    """+3 over the data with a seed s.e. of 0.58 (3 seeds, 2 degrees of freedom) is 5.2 s.e.:
    above the t critical value 4.53; +2 (3.5 s.e.) is not, though it is above 2 normal s.e.; with
    2 seeds (1 degree of freedom) a 10 s.e. gain is still below 13.97."""
    from torchrl_vfo.evaluation.findings import critical_value, welch_df

    assert critical_value(float("inf")) == 2.0 and critical_value(2) == pytest.approx(4.53, abs=0.01)
    assert welch_df([(1.0, 2.0), (1.0, float("inf"))]) == pytest.approx(8.0)  # (1 + 1)^2 / (1 / 2)
    task = "HalfCheetah-v5"
    assert verdicts(rows_of(task, "sibench", "vfo_bin", {1: 3.0, 5: 3.0, 20: 3.0}))[
        "HalfCheetah: vfo_bin improves"] == REPRODUCED
    assert verdicts(rows_of(task, "sibench", "vfo_bin", {1: 2.0, 5: 2.0, 20: 2.0}))[
        "HalfCheetah: vfo_bin improves"] == NOT_REPRODUCED
    two = [r for r in rows_of(task, "sibench", "vfo_bin", {1: 5.0, 5: 5.0, 20: 5.0}) if r["seed"] < 2]
    assert Cells(two)(task, "sibench", "vfo_bin")[1.0].se == pytest.approx(0.5)  # +5 = 10 s.e.
    assert verdicts(two)["HalfCheetah: vfo_bin improves"] == NOT_REPRODUCED


def test_no_method_improves_is_reversed_by_a_majority_of_rungs_even_with_one_below():
    """+301, +301 and -299 (s.e. 0.6): VfO-bin improves on two of three rungs, so "all methods
    underperform" is reversed; one rung of three above the data makes it not reproduced."""
    v = verdicts(rows_of("Hopper-v5", "sibench", "vfo_bin", {1: 301.0, 5: 301.0, 20: -299.0}))
    assert v["Hopper: no method improves"] == REVERSED
    v = verdicts(rows_of("Hopper-v5", "sibench", "vfo_bin", {1: 301.0, 5: -299.0, 20: -299.0}))
    assert v["Hopper: no method improves"] == NOT_REPRODUCED
    v = verdicts(rows_of("Hopper-v5", "sibench", "vfo_bin", {1: -30.0, 5: 0.0, 20: -299.0}))
    assert v["Hopper: no method improves"] == REPRODUCED


def test_a_success_rate_is_never_an_exact_number():
    """Three seeds at exactly 1% (100 episodes each) against a 0% rung of 50 episodes: the seeds'
    s.e. and the rung's Wald s.e. are both 0, but 3 successes in 300 episodes against 0 in 50 is
    no evidence of an improvement; 30% against 0% is."""
    def success_rows(rate):
        return [{**r, "background_return": 0.0, "return_mean": rate, "success_rate": rate, "improvement": rate,
                 "background_se": 0.0, "background_episodes": 50.0, "eval_episodes": 100.0}
                for r in rows_of("Lift", "sibench", "vfo_bin", {1: 0.0, 5: 0.0, 20: 0.0})]

    cell = Cells(success_rows(0.01))("Lift", "sibench", "vfo_bin")[1.0]
    assert cell.se == 0.0 and cell.policy_part[0] > 0.5 and cell.background_part[0] > 2.5  # points
    assert verdicts(success_rows(0.01))["robomimic: vfo_bin improves on most tasks"] == NOT_MEASURED  # 1 task
    evidence = {f["finding"]: f for f in check_findings(success_rows(0.01) + [
        {**r, "task": "PickPlaceCan"} for r in success_rows(0.01)])}
    assert evidence["robomimic: vfo_bin improves on most tasks"]["verdict"] == NOT_REPRODUCED
    evidence = {f["finding"]: f for f in check_findings(success_rows(0.3) + [
        {**r, "task": "PickPlaceCan"} for r in success_rows(0.3)])}
    assert evidence["robomimic: vfo_bin improves on most tasks"]["verdict"] == REPRODUCED


def test_a_one_episode_background_and_agreeing_seeds_keep_their_degrees_of_freedom():
    """The floor raises a success rate's s.e. but keeps its degrees of freedom: two seeds that
    agree (18% and 22%) are still two seeds: +10 points over a 10% rung (s.e. 3 over 100
    episodes) is 2.4 s.e. on ~4.5 degrees of freedom, not significant (on the 199 of the pooled
    episodes it would be); a background of one episode (blank s.e.) does not break the check."""
    rows = [{**r, "background_return": 0.1, "return_mean": rate, "success_rate": rate, "improvement": rate - 0.1,
             "background_se": 0.03, "background_episodes": 100.0, "eval_episodes": 100.0}
            for r, rate in zip(rows_of("Lift", "sibench", "vfo_bin", {1: 0.0}, seeds=2), (0.18, 0.22))]
    cell = Cells(rows)("Lift", "sibench", "vfo_bin")[1.0]
    assert cell.policy_part[1] == 1.0 and cell.policy_part[0] > cell.se
    assert 4.0 < cell.df_vs_data < 5.0 and _sign_vs_data(cell) == 0
    one = [{**r, "background_se": "", "background_episodes": 1.0} for r in rows]
    assert Cells(one)("Lift", "sibench", "vfo_bin")[1.0].background_part[1] == float("inf")
    check_findings(one)


def _sign_vs_data(cell):
    from torchrl_vfo.evaluation.findings import _vs_data

    return _vs_data(cell)


def test_a_cell_of_two_experiments_is_refused_and_one_of_two_protocols_is_warned_about():
    rows = rows_of("HalfCheetah-v5", "sibench", "vfo_bin", {1: 50.0})
    mixed = [{**r, "settings": "a" if r["seed"] else "b"} for r in rows]
    with pytest.raises(ValueError, match=r"HalfCheetah-v5 sibench vfo_bin level 1, 1000 updates: .* 2 settings digests"):
        Cells(mixed)
    protocols = [{**r, "settings": "a", "eval_settings": "x" if r["seed"] else "y"} for r in rows]
    with pytest.warns(UserWarning, match="evaluated under 2 protocols"):
        Cells(protocols)
