"""recipes/self_improvement.py: the loop end to end (every algorithm, 2 iterations), kill and
resume, bad input refused before any work, the figure, and the Ray launcher and collector."""
from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_vfo.data.store import load_dataset
from torchrl_vfo.trainers.self_improvement import (
    ITERATION_COLUMNS,
    IterationTable,
    summarize_iterations,
)

ROOT = Path(__file__).resolve().parents[2]
RUN = "Hopper-v5_{}_sibench_bc1_scratch_s{}"


def _seed_bc_steps(overrides):
    """The tiny seed rung's BC steps (ladder.bc_steps=3 below), unless the test sets its own."""
    return [] if any(o.startswith("seed_bc_steps=") for o in overrides) else ["seed_bc_steps=3"]


def tiny_cmd(root, results, *overrides):
    return [sys.executable, str(ROOT / "recipes" / "self_improvement.py"), f"root={root}", f"results_dir={results}",
           "task=Hopper-v5", "datasets.demos_episodes=3", "datasets.ladder_episodes=3", "network.num_cells=[8]",
           "updates=4", "optim.batch_size=8", "eval.episodes=2", "eval.num_envs=2", "episodes=3",
           "collect.num_envs=2", "collect.chunk_episodes=2", "discriminator.steps=2", "bco.pretrain_steps=2",
           "checkpoint.every=2", "iterations=2", *_seed_bc_steps(overrides), *overrides]


def tiny_loop(root, results, *overrides, timeout=600):
    return subprocess.run(tiny_cmd(root, results, *overrides), capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory, tiny_experts):
    root = tmp_path_factory.mktemp("si_data")
    out = subprocess.run([sys.executable, str(ROOT / "recipes" / "sibench.py"), f"root={root}",
                          f"expert_dir={tiny_experts}", f"hydra.run.dir={root / 'hydra'}", "task=Hopper-v5",
                          "demos.episodes=3", "ladder.levels=[1]", "ladder.episodes=3", "ladder.bc_steps=3",
                          "ladder.num_cells=[8]", "bimodal.enabled=false", "num_envs=2"],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    return root


def test_every_algorithm_two_iterations_table_cards_figure(tmp_path, data_root):
    results = tmp_path / "results"
    algorithms = ["vfo_bin", "vfo_disc", "awr", "bc", "bco", "smodice", "dilo"]
    out = tiny_loop(data_root, results, f"algorithm=[{','.join(algorithms)}]")
    assert out.returncode == 0, out.stderr[-4000:]
    rows = IterationTable(results / "iterations.csv").rows()
    assert len(rows) == 2 * len(algorithms) and list(rows[0]) == list(ITERATION_COLUMNS)
    assert {(r["algorithm"], r["iteration"]) for r in rows} == {(a, k) for a in algorithms for k in (0.0, 1.0)}
    seed_return = load_dataset(data_root / "Hopper-v5" / "background_bc1_discrete_n3_s0")[1]["return_mean"]
    for algorithm in algorithms:
        run = results / "runs" / RUN.format(algorithm, 0)
        first, second = sorted((r for r in rows if r["algorithm"] == algorithm), key=lambda r: r["iteration"])
        assert first["dataset_return"] == pytest.approx(seed_return)  # D_0: the seed rung
        assert first["updates"] == 4 and first["episodes"] == 3 and first["init"] == "scratch"
        data, card = load_dataset(run / "iter_001" / "data", required_keys=("action", ("next", "imitation_reward")))
        assert card["kind"] == "self_collected" and card["iteration"] == 1 and card["episodes"] == 3
        assert card["collector"] == "rollout" and card["algorithm"] == algorithm
        assert second["dataset_return"] == pytest.approx(card["return_mean"])  # D_1: what pi_0 collected
        assert (run / "iter_000" / "evaluation.json").exists() and (run / "iter_001" / "checkpoint.pt").exists()
        assert not (run / "iter_002").exists()  # the last iteration collects nothing
        if algorithm in ("vfo_disc", "smodice"):  # the env transform gave d(s') of iteration 0's discriminator
            assert (run / "iter_000" / "discriminator.pt").exists() and data["next", "imitation_reward"].ne(0).all()
        else:
            assert data["next", "imitation_reward"].abs().sum() == 0
    assert (results / "self_improvement.png").stat().st_size > 0
    figs = subprocess.run([sys.executable, str(ROOT / "recipes" / "self_improvement_figures.py"),
                           str(results / "iterations.csv"), str(tmp_path / "again.png")],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert figs.returncode == 0, figs.stderr[-3000:]
    assert (tmp_path / "again.png").stat().st_size > 0 and "| vfo_bin | sibench_bc1 | scratch | 0 |" in figs.stdout
    assert "last − data" in figs.stdout and "| Hopper-v5 | vfo_bin | 1 |" in figs.stdout


def test_stopped_loop_resumes_without_redoing_iterations(tmp_path, data_root):
    results = tmp_path / "results"
    args = ("algorithm=vfo_bin", "collector=torchrl", "iterations=3")
    out = tiny_loop(data_root, results, *args, "stop_after=0")
    assert out.returncode == 0, out.stderr[-4000:]
    table = IterationTable(results / "iterations.csv")
    assert [r["iteration"] for r in table.rows()] == [0.0]
    run = results / "runs" / RUN.format("vfo_bin", 0)
    kept = {p: p.stat().st_mtime_ns for p in [run / "iter_000" / "checkpoint.pt", run / "iter_000" / "evaluation.json",
                                                run / "iter_001" / "data" / "card.json"]}
    assert load_dataset(run / "iter_001" / "data")[1]["collector"] == "torchrl"
    out = tiny_loop(data_root, results, *args)
    assert out.returncode == 0, out.stderr[-4000:]
    assert [r["iteration"] for r in table.rows()] == [0.0, 1.0, 2.0]
    assert {p: p.stat().st_mtime_ns for p in kept} == kept  # iteration 0 and D_1 were not redone
    again = tiny_loop(data_root, results, *args)
    assert again.returncode == 0 and len(table.rows()) == 3  # no duplicate rows
    assert "iteration 0" not in again.stderr  # nothing trained (fit's progress bar names the iteration)

    # the table travelled, the run directory did not: a finished loop stays finished
    import shutil

    shutil.rmtree(results / "runs")
    moved = tiny_loop(data_root, results, *args)
    assert moved.returncode == 0, moved.stderr[-3000:]
    assert len(table.rows()) == 3 and not list((results / "runs").glob("*/iter_*"))
    # a loop whose rows outlived its files is refused, not silently trained again
    rows = table.rows()
    table.path.write_text(table.path.read_text().splitlines()[0] + "\n" + "\n".join(
        table.path.read_text().splitlines()[1:3]) + "\n")  # iterations 0 and 1 of 3
    lost = tiny_loop(data_root, results, *args)
    assert lost.returncode != 0 and "holds iteration 1 of the vfo_bin seed 0 loop" in lost.stderr
    assert "remove this loop's rows from the table" in lost.stderr and len(table.rows()) == 2 < len(rows)


def test_killed_loop_continues_at_its_step(tmp_path, data_root):
    """SIGKILL during iteration 0's training; the same command run again resumes from the
    checkpoint's step (not from 0) and finishes the loop."""
    import signal
    import time

    import torch

    results = tmp_path / "results"
    updates = 3000  # a few seconds of 8-unit BC: the kill lands long before the iteration ends
    overrides = ("algorithm=bc", f"updates={updates}", "checkpoint.every=50")
    proc = subprocess.Popen(tiny_cmd(data_root, results, *overrides), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, cwd=ROOT)
    checkpoint = results / "runs" / RUN.format("bc", 0) / "iter_000" / "checkpoint.pt"
    deadline = time.time() + 120
    while not checkpoint.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert checkpoint.exists()
    step = torch.load(checkpoint, weights_only=True)["step"]
    assert 0 < step < updates
    assert not (results / "iterations.csv").exists() or not IterationTable(results / "iterations.csv").rows()
    out = tiny_loop(data_root, results, *overrides)  # the same command
    assert out.returncode == 0, out.stderr[-4000:]
    assert [r["updates"] for r in IterationTable(results / "iterations.csv").rows()] == [updates] * 2
    assert f"{step}/{updates}" in out.stderr  # iteration 0 continued from its step


def cfg_with(root, results, *overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        return compose("self_improvement", overrides=[f"root={root}", f"results_dir={results}",
                                                      "datasets.demos_episodes=3", "datasets.ladder_episodes=3",
                                                      "iterations=2", *_seed_bc_steps(overrides), *overrides])


@pytest.mark.parametrize("override,error,message", [
    ("algorithm=gail", "ConfigError", "algorithm='gail': expected a registered algorithm"),
    ("algorithm=[vfo_bin,vfo_bin]", "ConfigError", "or a list of distinct ones"),
    ("iterations=0", "ConfigError", "iterations=0: expected an integer >= 1"),
    ("seed_level=7", "FileNotFoundError", "missing datasets"),
    ("seed_bc_steps=5000", "ValueError", "was built with 3 BC steps"),
    ("seed_bc_steps=0", "ConfigError", "seed_bc_steps=0: expected an integer >= 1"),
    ("collector=gym", "ConfigError", "collector='gym': expected one of"),
    ("init=warm", "ConfigError", "init='warm': expected one of 'scratch', 'previous'"),
    ("stop_after=2", "ConfigError", "stop_after=2: expected fewer than iterations=2"),
])
def test_bad_input_is_refused_before_any_work(tmp_path, data_root, override, error, message):
    sys.path.insert(0, str(ROOT / "recipes"))
    import self_improvement

    with pytest.raises(Exception, match=re.escape(message)) as info:
        self_improvement.check(cfg_with(data_root, tmp_path / "results", override))
    assert type(info.value).__name__ == error
    assert not (tmp_path / "results").exists()


def test_defaults_are_valid_and_the_command_refuses_bad_input(tmp_path, data_root):
    sys.path.insert(0, str(ROOT / "recipes"))
    import validation

    validation.check_self_improvement(cfg_with(data_root, tmp_path / "results"))
    out = tiny_loop(data_root, tmp_path / "results", "seed_level=7")  # the real command, before any work
    assert out.returncode != 0 and "missing datasets" in out.stderr, out.stderr[-3000:]
    assert not (tmp_path / "results" / "runs").exists()  # (Hydra's own log directory is there)


def test_rows_without_a_settings_record_are_not_mixed_with(tmp_path, data_root):
    """A loop whose rows are in the table but whose settings are not recorded is refused (what
    those rows ran with is unknown); the record written, the same settings go on and others are
    refused, naming them."""
    import json

    sys.path.insert(0, str(ROOT / "recipes"))
    import self_improvement

    results = tmp_path / "results"
    cfg = cfg_with(data_root, results, "algorithm=bc")
    loop = self_improvement.make_loop(cfg, "bc", 0)
    loop.table.append({**loop.row_of(0), "dataset_return": 1.0, "policy_return_mean": 2.0})
    with pytest.raises(ValueError, match=r"has 1 row\(s\) in .*iterations.csv but no record of the settings"):
        self_improvement.check(cfg)
    record = results / "loops" / f"{RUN.format('bc', 0)}.json"
    record.parent.mkdir(parents=True)
    record.write_text(json.dumps(self_improvement.loop_settings(cfg)))
    self_improvement.check(cfg)
    with pytest.raises(ValueError, match=f"updates: {cfg.updates} there, 5 here"):
        self_improvement.check(cfg_with(data_root, results, "algorithm=bc", "updates=5"))


def test_corrupt_iteration_checkpoint_is_refused(tmp_path, data_root):
    sys.path.insert(0, str(ROOT / "recipes"))
    import self_improvement

    from torchrl_vfo.checkpoint import CheckpointError

    results = tmp_path / "results"
    run = results / "runs" / RUN.format("bc", 0)
    (run / "iter_001").mkdir(parents=True)
    (run / "iter_001" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="iter_001/checkpoint.pt is corrupt"):
        self_improvement.check(cfg_with(data_root, results, "algorithm=bc"))
    assert not (run / "iter_000").exists() and not (results / "iterations.csv").exists()


def test_ray_launcher_and_collector(tmp_path, data_root):
    pytest.importorskip("ray", reason="ray is not installed (pip install 'ray[default]')")
    results = tmp_path / "results"
    out = tiny_loop(data_root, results, "algorithm=bc", "seed=[0,1]", "launcher=ray", "collector=ray",
                    "ray.num_cpus=2", "ray.cpus_per_task=0.5", "collect.ray_workers=1", "collect.ray_worker_cpus=0.5",
                    "collect.num_envs=1")
    assert out.returncode == 0, out.stderr[-4000:]
    rows = IterationTable(results / "iterations.csv").rows()
    assert sorted((r["seed"], r["iteration"]) for r in rows) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    for seed in (0, 1):
        card = load_dataset(results / "runs" / RUN.format("bc", seed) / "iter_001" / "data")[1]
        assert card["collector"] == "ray" and card["episodes"] == 3


def test_a_carried_loop_continues_without_its_run_directory(tmp_path, data_root):
    import shutil

    # VfO-disc: the carry must hold the discriminator too (D_1's reward is iteration 0's d(s'))
    reference, moved = tmp_path / "reference", tmp_path / "moved"
    args, carry, name = ("algorithm=vfo_disc",), moved / "carry", RUN.format("vfo_disc", 0)
    assert tiny_loop(data_root, reference, *args).returncode == 0
    first = tiny_loop(data_root, moved, *args, f"carry_dir={carry}", "stop_after=0")
    assert first.returncode == 0, first.stderr[-4000:]
    assert sorted(p.name for p in (carry / name).iterdir()) == ["iter_000"]
    assert {p.name for p in (carry / name / "iter_000").iterdir()} == {"checkpoint.pt", "evaluation.json",
                                                                       "discriminator.pt"}
    shutil.rmtree(moved / "runs")  # another machine: the table and the carry travelled, the datasets did not
    again = tiny_loop(data_root, moved, *args, f"carry_dir={carry}")
    assert again.returncode == 0, again.stderr[-4000:]
    assert "iteration 0" not in again.stderr and "iteration 0 restored from" in again.stdout + again.stderr
    want, got = (IterationTable(d / "iterations.csv").rows() for d in (reference, moved))
    assert [r["policy_return_mean"] for r in got] == [r["policy_return_mean"] for r in want] and len(got) == 2
    assert got[1]["dataset_return"] == want[1]["dataset_return"]  # D_1 again: the same episodes on this CPU
    assert not (carry / name).exists()  # a finished loop needs no carry


def test_previous_init_starts_from_the_last_iteration(tmp_path, data_root):
    import torch

    results = tmp_path / "results"
    out = tiny_loop(data_root, results, "algorithm=bc", "init=previous")
    assert out.returncode == 0, out.stderr[-4000:]
    run = results / "runs" / "Hopper-v5_bc_sibench_bc1_previous_s0"
    counts = [torch.load(run / f"iter_{k:03d}" / "checkpoint.pt", weights_only=True)["updater"]["step_count"]
              for k in (0, 1)]
    # iteration 1 continued iteration 0's weights and optimiser; its schedule started again (BCO
    # refits its inverse model on D_1 before training the policy)
    assert counts == [4, 4]
    first, second = (torch.load(run / f"iter_{k:03d}" / "checkpoint.pt", weights_only=True)["updater"]
                     for k in (0, 1))
    adam = [next(iter(next(iter(u["optimizers"].values()))["state"].values()))["step"] for u in (first, second)]
    assert [float(a) for a in adam] == [4.0, 8.0]
    assert {r["init"] for r in IterationTable(results / "iterations.csv").rows()} == {"previous"}


def test_settings_are_recorded_and_a_loop_with_others_is_refused(tmp_path, data_root):
    """A loop's settings are recorded beside its table: running it again with other updates is
    refused before any work, more iterations extend it, fewer keep its later carry; collection
    follows collect.exploration, evaluation eval.exploration; a deleted evaluation is redone."""
    import json

    results, carry = tmp_path / "results", tmp_path / "results" / "carry"
    name = RUN.format("bc", 0)
    args = ("algorithm=bc", f"carry_dir={carry}", "collect.exploration=deterministic")
    out = tiny_loop(data_root, results, *args, "stop_after=0")
    assert out.returncode == 0, out.stderr[-4000:]
    record = json.loads((results / "loops" / f"{name}.json").read_text())
    assert record["updates"] == 4 and record["network"]["num_cells"] == [8]
    assert record["collect"] == {"exploration": "deterministic"} and record["eval"]["exploration"] == "random"
    card = load_dataset(results / "runs" / name / "iter_001" / "data")[1]
    assert card["exploration"] == "deterministic"
    table = IterationTable(results / "iterations.csv")
    other = tiny_loop(data_root, results, *args, "updates=6")
    assert other.returncode != 0 and "updates: 4 there, 6 here" in other.stderr, other.stderr[-3000:]
    assert len(table.rows()) == 1 and not (results / "runs" / name / "iter_001" / "checkpoint.pt").exists()
    (results / "runs" / name / "iter_000" / "evaluation.json").unlink()  # redone from the checkpoint
    longer = tiny_loop(data_root, results, *args, "iterations=3", "stop_after=1")
    assert longer.returncode == 0, longer.stderr[-4000:]
    assert [r["iteration"] for r in table.rows()] == [0.0, 1.0]
    assert (results / "runs" / name / "iter_000" / "evaluation.json").exists()
    shorter = tiny_loop(data_root, results, *args, "iterations=1")
    assert shorter.returncode == 0, shorter.stderr[-4000:]
    assert sorted(p.name for p in (carry / name).iterdir()) == ["iter_001"]  # iteration 1 can still go on


def test_summary_counts_only_iterations_every_seed_finished():
    def row(seed, k, policy, data=50.0):
        return {"task": "Hopper-v5", "algorithm": "vfo_bin", "seed": float(seed), "seed_data": "bc1",
                "init": "scratch", "iteration": float(k), "dataset_return": data if k == 0 else 999.0,
                "policy_return_mean": policy}

    rows = [row(0, 0, 60.0), row(0, 1, 80.0), row(0, 2, 90.0),  # seed 0 is at iteration 2
            row(1, 0, 40.0), row(1, 1, 100.0),                 # seed 1 still at iteration 1
            {**row(2, 1, 500.0), "algorithm": "bc"}]           # no iteration 0: no D_0 to compare with
    (summary,) = summarize_iterations(rows)
    assert summary["algorithm"] == "vfo_bin" and summary["last"] == 1 and summary["seeds"] == 2
    assert summary["seed_data_return"] == 50.0  # iteration 0's dataset, not the self-collected ones
    assert summary["proxy_mean"] == pytest.approx(0.0) and summary["proxy_se"] == pytest.approx(10.0)
    assert summary["improvement_mean"] == pytest.approx(40.0) and summary["improvement_se"] == pytest.approx(10.0)
    assert summary["best_iteration"] == 1 and summary["best_return"] == pytest.approx(90.0)
    (alone,) = summarize_iterations(rows[:3])
    assert alone["last"] == 2 and alone["improvement_mean"] == pytest.approx(40.0) and math.isnan(alone["improvement_se"])


def test_the_committed_loops_keep_their_recorded_settings():
    """The loops of results/self_improvement/ (their README's command) still compose to the settings
    recorded beside their table, so the same command continues them after a setting is added
    (datasets.demos_episodes=null stands for the task's 100, weight_decay=0 is not recorded)."""
    import json

    from hydra import compose, initialize_config_dir

    sys.path.insert(0, str(ROOT / "recipes"))
    import self_improvement

    records = sorted((ROOT / "results" / "self_improvement" / "loops").glob("*.json"))
    assert records
    for record in records:
        task, algorithm = record.stem.split("_sibench")[0].split("_", 1)
        with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
            cfg = compose("self_improvement", overrides=[
                f"task={task}", f"algorithm={algorithm}", "iterations=10", "episodes=200", "updates=10000",
                "network.num_cells=[256,256]", "eval.episodes=100", "bco.pretrain_steps=5000", "root=x"])
        assert json.loads(json.dumps(self_improvement.loop_settings(cfg))) == json.loads(record.read_text()), record.name
