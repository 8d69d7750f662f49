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
    check_findings,
    findings_markdown,
)

DEFAULT_ALPHA = {"vfo_bin": 0.5, "vfo_disc": 0.5, "smodice": 0.5, "dilo": 0.5, "bco": 1.0, "bc": 1.0, "awr": 1.0}


def rows_of(task, data, algorithm, gains, seeds=3, spread=1.0, steps=1000.0):
    """Rows whose improvement at level lv is gains[lv] + spread * (seed - 1): mean gains[lv],
    standard error spread / sqrt(3) over 3 seeds."""
    return [{"task": task, "data": data, "algorithm": algorithm, "level": float(lv), "seed": s,
             "temperature": "" if algorithm in ("bc", "bco") else 1.0, "alpha": DEFAULT_ALPHA[algorithm],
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
    assert table.count("\n") == len(FINDINGS) + 1 and "**reversed**" in table and "1: -50 ± 1" in table
