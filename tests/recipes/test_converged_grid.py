"""benchmarks/converged_grid.py: the converged grid's plan (stages, order, overrides, run counts,
the floor) and a tiny task's data and stage run for real, twice (in a file of its own: the
suite's workers balance by file)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from torchrl_vfo.evaluation.results import read_runs

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).parent))
from test_benchmark_recipe import TINY_DATA  # noqa: E402


def test_converged_grid_plans_the_headline_first_and_resumes(tmp_path, tiny_experts):
    script = ROOT / "benchmarks" / "converged_grid.py"

    def grid(*args):
        return subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, timeout=900, cwd=ROOT)

    plan = grid("--steps", "300000", "--dry-run")
    assert plan.returncode == 0, plan.stderr[-3000:]
    names = [line.split("] ")[1].split(":")[0] for line in plan.stdout.splitlines() if line.startswith("[")]
    assert names[:6] == ["data_halfcheetah", "hc_sibench", "hc_bimodal", "hc_sqil", "data_hopper", "hopper_sibench"]
    assert len(names) == 15 and names[-2:] == ["walker_others", "ant_others"]
    headline = plan.stdout.split("hc_sibench:")[1].splitlines()[1]
    for part in ("algorithm=vfo_bin,vfo_disc,awr,bc,bco,smodice,dilo", "level=1,2,5,20,100", "seed=0,1,2,3,4",
                 "optim.steps=300000", "eval.every=37500", "eval.final_episodes=1000", "name=converged",
                 "carry_dir=${results_dir}/carry", "stack=seeds"):
        assert part in headline, part
    assert "ladder.policy_carry=results/converged/ladder_carry" in plan.stdout.split("data_hopper:")[1].splitlines()[1]
    assert "loss.temperature=0.1,0.3,3,10" in plan.stdout and "level=0,0.25,0.5,0.75" in plan.stdout
    # 7 x 5 x 5 per ladder, 7 x 4 x 5 per bimodal sweep, SQIL 25, 4 x 5 x 5 twice, 2 x 4 x 3 x 5, 3 x 5 x 5 twice
    assert "hc_sibench: HalfCheetah SIBench, seven methods (the headline) (175 runs)" in plan.stdout
    assert plan.stdout.startswith(f"15 stages, {2 * 175 + 2 * 140 + 25 + 2 * 100 + 2 * 60 + 2 * 75} runs of 300000")
    floor = grid("--steps", "20000", "--dry-run")
    assert floor.returncode != 0 and "runs at least 100000 updates, 3 seeds and 8 evaluations" in floor.stderr
    assert "unknown; the stages are" in grid("--steps", "300000", "--stage", "nope", "--dry-run").stderr
    # a task's data and its stage for real (tiny), twice: the second run skips every cell
    results = tmp_path / "results"
    data = [f"sibench:{o}" for o in TINY_DATA if not o.startswith(("task=", "ladder.levels="))]
    tiny = ["--below-floor", "--steps", "4", "--seeds", "1", "--evaluations", "2", "--levels", "1", "2",
            "--ablation-levels", "2", "--stage", "data_hopper", "--stage", "hopper_sibench",
            "--algorithms", "bc", "vfo_bin", "--", f"root={tmp_path / 'data'}", *data,
            f"sibench:expert_dir={tiny_experts}", f"sibench:hydra.run.dir={tmp_path / 'hydra'}",
            f"sibench:ladder.policy_carry={tmp_path / 'ladder_carry'}",
            f"results_dir={results}", "datasets.demos_episodes=3", "datasets.ladder_episodes=3",
            "network.num_cells=[8]", "optim.batch_size=8", "eval.episodes=2", "eval.final_episodes=2",
            "eval.num_envs=2", "discriminator.steps=2", "bco.pretrain_steps=2"]
    first = grid(*tiny)
    assert first.returncode == 0, first.stderr[-4000:]
    rows = read_runs(results / "runs.csv")
    assert sorted((r["algorithm"], r["level"]) for r in rows) == [("bc", 1.0), ("bc", 2.0), ("vfo_bin", 1.0), ("vfo_bin", 2.0)]
    assert {r["steps"] for r in rows} == {4.0}
    assert len(list((tmp_path / "ladder_carry" / "Hopper-v5").glob("*.pt"))) == 2  # the two rungs' BC policies
    again = grid(*tiny)
    assert again.returncode == 0 and again.stdout.count("skipped") == 4 and len(read_runs(results / "runs.csv")) == 4
