"""recipes/benchmark.py: a tiny grid through Hydra's joblib launcher, resume/skip, figures, bad grids."""
from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_vfo.evaluation.results import COLUMNS, append_run, read_runs

ROOT = Path(__file__).resolve().parents[2]
TINY_DATA = ["task=Hopper-v5", "demos.episodes=3", "ladder.levels=[1,2]", "ladder.episodes=3",
             "ladder.bc_steps=3", "ladder.num_cells=[8]", "bimodal.episodes=2", "bimodal.points=2",
             "num_envs=2"]


def tiny_run_overrides() -> list[str]:
    return ["task=Hopper-v5", "datasets.demos_episodes=3", "datasets.ladder_episodes=3", "datasets.bimodal_episodes=2",
            "network.num_cells=[8]", "optim.steps=6", "optim.batch_size=8", "eval.every=3", "eval.episodes=2",
            "eval.final_episodes=2", "eval.num_envs=2", "discriminator.steps=2", "bco.pretrain_steps=2",
            "checkpoint.every=3"]


def tiny_run(root, results, *overrides, multirun=True):
    cmd = [sys.executable, str(ROOT / "recipes" / "benchmark.py"), *(["-m"] if multirun else []),
           f"root={root}", f"results_dir={results}", *tiny_run_overrides(), *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory, tiny_experts):
    root = tmp_path_factory.mktemp("bench_data")
    out = subprocess.run([sys.executable, str(ROOT / "recipes" / "sibench.py"), f"root={root}",
                          f"expert_dir={tiny_experts}", f"hydra.run.dir={root / 'hydra'}", *TINY_DATA],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    return root


def test_grid_runs_in_parallel_skips_finished_cells_and_draws_figures(tmp_path, data_root):
    results = tmp_path / "results"
    out = tiny_run(data_root, results, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
                   "algorithm=vfo_bin,dilo,smodice,bco", "level=1,2", "eval.diagnostics_every=1")
    assert out.returncode == 0, out.stderr[-4000:]
    rows = read_runs(results / "runs.csv")
    assert len(rows) == 8
    assert set(COLUMNS[:9]) <= set(rows[0])
    assert {(r["algorithm"], r["level"]) for r in rows} == {(a, float(lv)) for a in ("vfo_bin", "dilo", "smodice", "bco") for lv in (1, 2)}
    again = tiny_run(data_root, results, "algorithm=vfo_bin,dilo", "level=1,2")
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("skipped") == 4 and len(read_runs(results / "runs.csv")) == 8
    figs = subprocess.run([sys.executable, str(ROOT / "recipes" / "benchmark_figures.py"), str(results / "runs.csv")],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert figs.returncode == 0, figs.stderr[-3000:]
    assert "| Hopper-v5 | sibench | 1 | VfO-bin | 1 | 0.5 | 6 | 1 |" in figs.stdout
    assert (results / "sibench_improvement.png").stat().st_size > 0 and (results / "sibench_absolute.png").exists()
    # the paper's findings on the table (Hopper's only here: every other one is not measured)
    findings = (results / "findings.md").read_text()
    assert findings.startswith("# The paper's findings at 6 updates") and f"findings: {results / 'findings.md'}" in figs.stdout
    unmeasured = findings.split("Not measured (no cells, or one seed each): ")[1]  # one seed per cell here
    assert "Hopper: no method improves" in unmeasured and "HalfCheetah: vfo_bin improves" in unmeasured
    # the runs' evaluations during training (steps 3 and 6), once each whatever the re-runs
    curves = read_runs(results / "curves.csv")
    assert len(curves) == 16 and {r["step"] for r in curves} == {3.0, 6.0}
    # beside each evaluation, the interval means of the updates' diagnostics and the policy's entropy
    # (stacked over the two levels, each run's own)
    for r in curves:
        assert 0 < r["train_policy_entropy"] <= 3 * math.log(101) + 1e-4, r
    by_alg = {a: [r for r in curves if r["algorithm"] == a] for a in ("vfo_bin", "dilo", "smodice", "bco")}
    assert all(isinstance(r["train_advantage"], float) and r["train_weight_mean"] > 0 for r in by_alg["vfo_bin"])
    assert all(isinstance(r["train_expert_value"], float) for r in by_alg["dilo"])
    assert all(isinstance(r["train_residual"], float) for r in by_alg["smodice"])
    assert all(isinstance(r["train_loss_actor"], float) for r in by_alg["bco"])
    for level in (1.0, 2.0):  # one mean per interval (the tiny ladder's two rungs hold the same data)
        assert len({r["train_advantage"] for r in by_alg["vfo_bin"] if r["level"] == level}) == 2
    drawn = subprocess.run([sys.executable, str(ROOT / "recipes" / "benchmark_curves.py"), str(results / "curves.csv")],
                           capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert drawn.returncode == 0, drawn.stderr[-3000:]
    # budget 6, the evaluations' episodes and the settings digest, then 1 seed, 2 evaluations
    assert re.search(r"\| Hopper-v5 \| sibench \| 1 \| VfO-bin \| 1 \| 0.5 \| 6 \| \d+ \| \w{8} \| 1 \| 2 \(3–6\) \|",
                     drawn.stdout), drawn.stdout
    assert (results / "curves_Hopper-v5_sibench.png").stat().st_size > 0
    drawn = subprocess.run([sys.executable, str(ROOT / "recipes" / "benchmark_curves.py"), str(results / "curves.csv"),
                            "--diagnostics", "train_advantage", "train_policy_entropy"],
                           capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert drawn.returncode == 0, drawn.stderr[-3000:]
    for column in ("train_advantage", "train_policy_entropy"):
        assert (results / f"diagnostics_Hopper-v5_sibench_{column}.png").stat().st_size > 0
    bad = subprocess.run([sys.executable, str(ROOT / "recipes" / "benchmark_curves.py"), str(results / "curves.csv"),
                          "--diagnostics", "train_nope"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert bad.returncode != 0 and "unknown column(s) ['train_nope']" in bad.stderr


def test_other_algorithms_and_bimodal(tmp_path, data_root):
    results = tmp_path / "results"
    out = tiny_run(data_root, results, "algorithm=vfo_disc,bc,awr,sqil", "data=bimodal", "level=0.0,1.0")
    assert out.returncode == 0, out.stderr[-4000:]
    rows = read_runs(results / "runs.csv")
    assert len(rows) == 8 and {r["data"] for r in rows} == {"bimodal"}
    assert {r["alpha"] for r in rows if r["algorithm"] == "sqil"} == {0.9}
    # another table over the same runs: finished cells are re-evaluated from their checkpoints,
    # with no training step
    # (the cells' checkpoints; the level sweep's stacked jobs keep theirs under level=0.0-1.0)
    checkpoints = {p: p.stat().st_mtime_ns for p in (results / "runs").glob("*/checkpoint.pt")
                   if "level=0.0-1.0" not in p.parent.name}
    assert len(checkpoints) == 8
    again = tiny_run(data_root, results, "algorithm=vfo_disc,bc,awr,sqil", "data=bimodal", "level=0.0,1.0",
                     f"runs_csv={results / 'deterministic.csv'}", "eval.exploration=deterministic")
    assert again.returncode == 0, again.stderr[-4000:]
    assert len(read_runs(results / "deterministic.csv")) == 8 and len(read_runs(results / "runs.csv")) == 8
    assert {p: p.stat().st_mtime_ns for p in checkpoints} == checkpoints


def test_rows_carry_the_mode_and_other_settings_are_other_cells(tmp_path, data_root):
    """A row holds the mode's evaluation beside the stochastic one; a cell trained with another
    learning rate is another cell (its own row and run directory), not skipped as the first; BC,
    which has no temperature, records none."""
    results = tmp_path / "results"
    first = tiny_run(data_root, results, "algorithm=bc", "level=1", multirun=False)
    assert first.returncode == 0, first.stderr[-4000:]
    (row,) = read_runs(results / "runs.csv")
    assert row["temperature"] == "" and len(row["settings"]) == 12 and row["failed"] == ""
    assert isinstance(row["mode_return_mean"], float)
    assert row["mode_improvement"] == pytest.approx(row["mode_return_mean"] - row["background_return"])
    other = tiny_run(data_root, results, "algorithm=bc", "level=1", "optim.lr=1e-3", multirun=False)
    assert other.returncode == 0, other.stderr[-4000:]
    rows = read_runs(results / "runs.csv")
    assert len(rows) == 2 and rows[0]["settings"] != rows[1]["settings"]
    assert len(list((results / "runs").glob("*/checkpoint.pt"))) == 2
    again = tiny_run(data_root, results, "algorithm=bc", "level=1", multirun=False)
    assert again.returncode == 0 and "skipped" in again.stdout and len(read_runs(results / "runs.csv")) == 2


def test_a_killed_cell_continues_on_another_machine_from_its_carry(tmp_path, data_root):
    """SIGKILL during training; the run directory is lost (runs/ is not committed), the carry
    travelled: the same command continues at the carried step with the carried discriminator,
    records the row and removes the carry."""
    import shutil
    import signal
    import time

    import torch

    results = tmp_path / "results"
    carry = results / "carry"
    args = ["algorithm=vfo_disc", "level=1", "optim.steps=3000", "checkpoint.every=50", "eval.every=3000",
            f"carry_dir={carry}"]
    cmd = [sys.executable, str(ROOT / "recipes" / "benchmark.py"), f"root={data_root}", f"results_dir={results}",
           "task=Hopper-v5", "datasets.demos_episodes=3", "datasets.ladder_episodes=3", "datasets.bimodal_episodes=2",
           "network.num_cells=[8]", "optim.batch_size=8", "eval.episodes=2", "eval.final_episodes=2",
           "eval.num_envs=2", "discriminator.steps=2", *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    deadline = time.time() + 300
    while not list(carry.glob("*/checkpoint.pt")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    (carried,) = carry.glob("*/checkpoint.pt")
    assert (carried.parent / "discriminator.pt").exists()
    step = torch.load(carried, weights_only=True)["step"]
    assert 0 < step < 3000
    disc = torch.load(carried.parent / "discriminator.pt", weights_only=True)
    shutil.rmtree(results / "runs")  # another machine: the committed carry, no run directory
    # the row's wall time counts the training time of the start that wrote the carry: made long
    # here (an hour) so that it shows in the row
    from torchrl_vfo.checkpoint import load_checkpoint, save_checkpoint

    state = load_checkpoint(carried)
    assert 0 < state["train_time_s"] < 300
    save_checkpoint(carried, {**state, "train_time_s": 3600.0})
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-4000:]
    assert "continued from its carry" in out.stdout and f"{step}/3000" in out.stderr
    [row] = read_runs(results / "runs.csv")
    assert 3600 < row["wall_time_s"] < 3600 + 600 and not list(carry.glob("*"))
    (run_dir,) = (results / "runs").iterdir()
    kept = torch.load(run_dir / "discriminator.pt", weights_only=True)
    assert all(torch.equal(kept[k], v) for k, v in disc.items() if isinstance(v, torch.Tensor))


def test_processes_running_one_grid_share_it(tmp_path, data_root):
    """The same grid command in two processes: a job another process holds is skipped (its
    holder named), the others are trained; skip_locked=false refuses it instead."""
    from torchrl_vfo.checkpoint import exclusive_lock

    probe, results = tmp_path / "probe", tmp_path / "results"
    out = tiny_run(data_root, probe, "algorithm=bc", "level=1")  # where bc's run directory is
    assert out.returncode == 0, out.stderr[-3000:]
    (name,) = [d.name for d in (probe / "runs").iterdir()]
    with exclusive_lock(results / "runs" / name):  # "another process" trains bc
        out = tiny_run(data_root, results, "algorithm=bc,awr", "level=1")
        assert out.returncode == 0, out.stderr[-3000:]
        assert f"another process trains it, PID {__import__('os').getpid()}" in out.stdout and name in out.stdout
        assert [r["algorithm"] for r in read_runs(results / "runs.csv")] == ["awr"]
        # skip_locked is not a setting of the cell (its digest): this is the same run directory
        refused = tiny_run(data_root, results, "algorithm=bc", "level=1", "skip_locked=false")
        assert refused.returncode != 0 and "is in use by another process" in refused.stderr, refused.stdout[-3000:]
    again = tiny_run(data_root, results, "algorithm=bc,awr", "level=1")  # released: bc is trained now
    assert again.returncode == 0 and sorted(r["algorithm"] for r in read_runs(results / "runs.csv")) == ["awr", "bc"]


def test_a_job_finished_by_another_process_while_waiting_is_not_trained_again(tmp_path):
    sys.path.insert(0, str(ROOT / "recipes"))
    import benchmark
    from omegaconf import OmegaConf

    row = {"task": "Hopper-v5", "data": "sibench", "level": 1.0, "algorithm": "bc", "seed": 0}
    cfg = OmegaConf.create({"runs_csv": str(tmp_path / "runs.csv"), "skip_locked": True})
    with benchmark.held(cfg, tmp_path / "job", [row]) as mine:
        assert mine
    append_run(tmp_path / "runs.csv", {c: row.get(c, "") for c in COLUMNS} | {"return_mean": 1.0})
    with benchmark.held(cfg, tmp_path / "job", [row]) as mine:
        assert not mine


def test_bf16_advantages_measures_a_finished_cell(tmp_path, data_root):
    """benchmarks/bf16_advantages.py on a finished cell: one row per run directory, and the bf16
    forward pass does round (a nonzero largest change)."""
    results = tmp_path / "results"
    assert tiny_run(data_root, results, "algorithm=vfo_bin", "level=1").returncode == 0
    (run_dir,) = (results / "runs").iterdir()
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bf16_advantages.py"), str(run_dir)],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    (row,) = [line for line in out.stdout.splitlines() if line.startswith("| Hopper-v5 d=1 vfo_bin s0 |")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    median, p95, largest = map(float, cells[2:5])
    assert int(cells[1]) > 0 and 0 <= median <= p95 <= largest and largest > 0
    assert 0 <= float(cells[5].rstrip("%")) <= 100
    # the same cell read by results/robomimic/weights_by_outcome.py (Hopper's dense positive
    # reward: every episode has a positive return, so all the rows and weight are "successful")
    out = subprocess.run([sys.executable, str(ROOT / "results" / "robomimic" / "weights_by_outcome.py"), str(run_dir)],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    (row,) = [line for line in out.stdout.splitlines() if line.startswith("| Hopper-v5 d=1 vfo_bin s0 |")]
    assert [c.strip() for c in row.strip("|").split("|")][1:4] == ["3 of 3", "100.0%", "100.0%"]


BAD_GRIDS = [
    ("algorithm=vfo_bin,gail", "algorithm='gail': expected one of the benchmark's algorithms"),
    ("level=1,7", "missing datasets"),
    ("task=Pong-v5", "task='Pong-v5': expected a known task"),
    ("data=d4rl", "data='d4rl': expected one of 'sibench', 'bimodal'"),
    ("eval.every=0", "eval.every=0: expected an integer >= 1"),
    ("algorithm=bco bco.pretrain_steps=100000", "policy is never trained"),
    ("precision=bf16 seed=0,1 stack=false", "precision=bf16 is the stacked jobs' precision"),
    ("datasets.demos_robomimic_obs_keys=[object]", "observation keys are chosen for a robomimic:<file> source only"),
    ("datasets.demos_source=robomimic:x.hdf5", "missing datasets"),
]


def test_a_bad_grid_fails_before_any_run(tmp_path, data_root):
    """The command itself: a grid with a bad cell exits naming it, and nothing is written."""
    results = tmp_path / "results"
    out = tiny_run(data_root, results, "level=1,7")
    assert out.returncode != 0 and "missing datasets" in out.stderr and "nothing was run" in out.stderr
    # the missing rung is named, with the command that builds it
    assert "Hopper-v5/sibench/7" in out.stderr and "'ladder.levels=[7]'" in out.stderr
    assert not (results / "runs.csv").exists() and not (results / "runs").exists()


@pytest.mark.parametrize("override,message", BAD_GRIDS)
def test_bad_grids_are_refused_by_the_launching_checks(tmp_path, data_root, override, message):
    """Each kind of bad grid, through the checks recipes/benchmark.py's ``__main__`` runs before
    Hydra launches a job (in this process: the command above shows they are what it runs)."""
    sys.path.insert(0, str(ROOT / "recipes"))
    import utils

    argv = ["-m", f"root={data_root}", f"results_dir={tmp_path / 'results'}", *tiny_run_overrides(), *override.split()]
    with pytest.raises(SystemExit) as refused:
        utils.check_benchmark_grid(utils.group_seed_sweep(argv), ROOT / "recipes" / "config")
    assert message in str(refused.value) and "nothing was run" in str(refused.value)


def test_cluster_launcher_runs_locally(tmp_path, data_root):
    """The submitit launcher (SLURM on a cluster) in its local mode: jobs run in fresh processes."""
    results = tmp_path / "results"
    out = tiny_run(data_root, results, "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10",
                   "algorithm=bc", "level=1,2")
    assert out.returncode == 0, out.stderr[-3000:]
    assert len(read_runs(results / "runs.csv")) == 2


def test_figures_draw_one_knob_ablations_from_the_table_alone(tmp_path):
    """Appendix D figures: a temperature ablation holds the runs at the default mixing ratio
    only, an alpha ablation those at temperature 1, and both come from runs.csv alone."""
    runs = tmp_path / "runs.csv"
    for seed in (0, 1):
        for temperature, alpha in ((0.3, 0.5), (1.0, 0.5), (3.0, 0.5), (1.0, 0.25), (1.0, 0.75)):
            append_run(runs, {"task": "Hopper-v5", "data": "sibench", "level": 5, "algorithm": "vfo_bin",
                              "seed": seed, "return_mean": 100.0 * temperature + alpha + seed, "return_std": 1.0,
                              "background_return": 90.0, "expert_return": 1000.0, "improvement": 10.0,
                              "temperature": temperature, "alpha": alpha, "steps": 10})
    sys.path.insert(0, str(ROOT / "recipes"))
    import benchmark_figures

    rows = read_runs(runs)
    assert {(r["temperature"], r["alpha"]) for r in benchmark_figures.ablation_runs(rows, "vfo_bin", "temperature")} \
        == {(0.3, 0.5), (1.0, 0.5), (3.0, 0.5)}
    assert {(r["temperature"], r["alpha"]) for r in benchmark_figures.ablation_runs(rows, "vfo_bin", "alpha")} \
        == {(1.0, 0.25), (1.0, 0.5), (1.0, 0.75)}
    out = subprocess.run([sys.executable, str(ROOT / "recipes" / "benchmark_figures.py"), str(runs)],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    for name in ("ablation_temperature_vfo_bin_sibench.png", "ablation_alpha_vfo_bin_sibench.png",
                 "sibench_improvement.png"):
        assert (tmp_path / name).stat().st_size > 0
    # one table line per setting, mean over its two seeds
    assert "| Hopper-v5 | sibench | 5 | VfO-bin | 1 | 0.5 | 10 | 2 | 90 | 101 ± 0 |" in out.stdout
    assert "| Hopper-v5 | sibench | 5 | VfO-bin | 0.3 | 0.5 | 10 | 2 |" in out.stdout


def test_datasets_of_another_task_are_refused_before_any_network(tmp_path, data_root):
    """Hopper's datasets (11-wide observations) where HalfCheetah's (17) are expected: refused
    naming the datasets and widths, not a matrix-shape error inside a network."""
    import shutil

    root = tmp_path / "root"
    shutil.copytree(data_root / "Hopper-v5", root / "HalfCheetah-v5")
    results = tmp_path / "results"
    out = tiny_run(root, results, "task=HalfCheetah-v5", "algorithm=vfo_bin", "level=1", multirun=False)
    assert out.returncode != 0
    assert "HalfCheetah-v5 observations are 17 wide, but the expert (" in out.stderr, out.stderr[-3000:]
    assert "dataset: 'observation' is 11 wide" in out.stderr
    assert not list(results.rglob("checkpoint.pt"))


def test_a_seed_sweep_becomes_stacked_jobs_with_one_row_per_cell(tmp_path, data_root):
    """-m seed=0,1 (stack=true): one stacked job per algorithm, one runs.csv row and one cell
    directory (result.json + a single-run checkpoint) per seed; a re-run skips every cell, and
    an added seed trains only the new cell's job."""
    from torchrl_vfo.checkpoint import load_checkpoint

    results = tmp_path / "results"
    algorithms = ("vfo_disc", "bco", "smodice", "dilo", "sqil", "bc", "awr")
    out = tiny_run(data_root, results, f"algorithm={','.join(algorithms)}",
                   "seed=0,1", "level=1")
    assert out.returncode == 0, out.stderr[-4000:]
    rows = read_runs(results / "runs.csv")
    assert sorted((r["algorithm"], r["seed"]) for r in rows) == sorted((a, s) for a in algorithms for s in (0, 1))
    for algorithm in algorithms:
        assert len(list((results / "runs").glob(f"*algorithm={algorithm}_seed=0-1_*"))) == 1, "one job"
        for seed in (0, 1):
            cell = next((results / "runs").glob(f"*algorithm={algorithm}_seed={seed}_*"))
            assert load_checkpoint(cell / "checkpoint.pt")["step"] == 6
            assert (cell / "result.json").exists()
    by = {(r["algorithm"], r["seed"]): r["return_mean"] for r in rows}
    assert any(by[(a, 0)] != by[(a, 1)] for a in algorithms), "two seeds, two policies"
    # each run's own evaluations during training, split out of the stacked job's
    import json

    curves = read_runs(results / "curves.csv")
    for algorithm in algorithms:
        for seed in (0, 1):
            cell = next((results / "runs").glob(f"*algorithm={algorithm}_seed={seed}_*"))
            history = json.loads((cell / "result.json").read_text())["history"]
            mine = [(r["step"], r["return_mean"]) for r in curves if (r["algorithm"], r["seed"]) == (algorithm, seed)]
            assert mine == [(float(h["step"]), h["return_mean"]) for h in history] and len(mine) == 2
    again = tiny_run(data_root, results, f"algorithm={','.join(algorithms)}", "seed=0,1", "level=1")
    assert again.returncode == 0 and again.stdout.count("skipped") == 2 * len(algorithms)


def test_stacked_and_unstacked_seed_sweeps_give_the_same_cells(tmp_path, data_root):
    """stack=false keeps one job per seed; the cells' identities are the same either way."""
    a, b = tmp_path / "a", tmp_path / "b"
    assert tiny_run(data_root, a, "algorithm=vfo_bin", "seed=0,1", "level=2", "eval.diagnostics_every=1").returncode == 0
    assert tiny_run(data_root, b, "algorithm=vfo_bin", "seed=0,1", "level=2", "stack=false",
                    "eval.diagnostics_every=1").returncode == 0
    key = lambda r: (r["algorithm"], r["seed"], r["level"], r["steps"])  # noqa: E731
    assert sorted(map(key, read_runs(a / "runs.csv"))) == sorted(map(key, read_runs(b / "runs.csv")))
    # a stacked run is its one-cell run (same weights and batches): so are its training diagnostics
    curves = {name: {(r["seed"], r["step"]): r for r in read_runs(d / "curves.csv")} for name, d in (("a", a), ("b", b))}
    assert len(curves["a"]) == 4 and curves["a"].keys() == curves["b"].keys()
    for point, stacked in curves["a"].items():
        for column in ("train_value", "train_advantage", "train_weight_mean", "train_log_prob", "train_policy_entropy"):
            assert stacked[column] == pytest.approx(curves["b"][point][column], rel=1e-4, abs=1e-5), (point, column)
    assert not list((b / "runs").glob("*seed=0-1*")) and list((a / "runs").glob("*seed=0-1*"))
    # each seed's final episodes are its own (benchmark.final_seed), stacked or not: the policy's
    # mode, deterministic, returns the same on them either way; the two seeds' episodes differ
    modes = {name: {r["seed"]: r["mode_return_mean"] for r in read_runs(d / "runs.csv")} for name, d in (("a", a), ("b", b))}
    assert modes["a"] == pytest.approx(modes["b"], rel=1e-3)
    sys.path.insert(0, str(ROOT / "recipes"))
    import benchmark

    assert benchmark.final_seed(1) - benchmark.final_seed(0) >= 100_000  # more than any final evaluation's episodes
    # the data's standard error beside its return, from the background card's episodes
    assert all(r["background_se"] > 0 for r in read_runs(a / "runs.csv"))


def test_a_level_and_seed_sweep_becomes_one_stacked_job_per_algorithm(tmp_path, data_root):
    """-m level=1,2 seed=0,1: one stacked job per algorithm whose runs train on their own level's
    datasets, one row and one cell directory per (level, seed); stack=seeds keeps one job per
    level; a re-run skips every cell."""
    from torchrl_vfo.checkpoint import load_checkpoint

    results = tmp_path / "results"
    algorithms = ("vfo_bin", "smodice")
    out = tiny_run(data_root, results, f"algorithm={','.join(algorithms)}", "level=1,2", "seed=0,1")
    assert out.returncode == 0, out.stderr[-4000:]
    rows = read_runs(results / "runs.csv")
    assert sorted((r["algorithm"], r["level"], r["seed"]) for r in rows) == sorted(
        (a, float(lv), s) for a in algorithms for lv in (1, 2) for s in (0, 1))
    for algorithm in algorithms:
        assert len(list((results / "runs").glob(f"*level=1-2_algorithm={algorithm}_seed=0-1_*"))) == 1
        for level in (1, 2):
            for seed in (0, 1):
                cell = next((results / "runs").glob(f"*level={level}_algorithm={algorithm}_seed={seed}_*"))
                assert load_checkpoint(cell / "checkpoint.pt")["step"] == 6
    # each row is its own level's cell: its background return is that level's dataset's
    import json

    for r in rows:
        card = next(data_root.glob(f"Hopper-v5/background_bc{int(r['level'])}_*/card.json"))
        assert r["background_return"] == pytest.approx(json.loads(card.read_text())["return_mean"])
    again = tiny_run(data_root, results, f"algorithm={','.join(algorithms)}", "level=1,2", "seed=0,1")
    assert again.returncode == 0 and again.stdout.count("skipped") == 8
    per_level = tmp_path / "per_level"
    out = tiny_run(data_root, per_level, "algorithm=vfo_bin", "level=1,2", "seed=0,1", "stack=seeds")
    assert out.returncode == 0, out.stderr[-4000:]
    assert len(read_runs(per_level / "runs.csv")) == 4
    assert len(list((per_level / "runs").glob("*_seed=0-1_*"))) == 2
    assert not list((per_level / "runs").glob("*level=1-2*"))


def test_grid_cost_times_the_stacked_jobs_the_grid_runs(data_root):
    """benchmarks/grid_cost.py builds each algorithm's job as the recipe does (here: two levels x
    two seeds, one buffer per run) and prints its cost; nothing is written."""
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "grid_cost.py"), "--algorithms", "vfo_disc,bc",
                          "--runs", "2", "--updates", "2", "--warmup", "1", "--disc-steps-timed", "2", "--cells", "3",
                          "--", f"root={data_root}", "task=Hopper-v5", "levels=[1,2]", "datasets.demos_episodes=3",
                          "datasets.ladder_episodes=3", "network.num_cells=[8]", "optim.steps=10", "eval.every=4",
                          "eval.episodes=2", "eval.final_episodes=2", "eval.num_envs=2", "optim.batch_size=8"],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = [line for line in out.stdout.splitlines() if line.split(":")[0] in ("vfo_disc", "bc", "total")]
    assert [line.split(":")[0] for line in lines] == ["vfo_disc", "bc", "total"]
    assert all("jobs of 4 runs" in line and "(training" in line for line in lines[:2])
    assert "discriminator" in lines[0] and "discriminator" not in lines[1]
    assert "10 episodes" in lines[0]  # ceil(10 / 4) = 3 evaluations of 2, the final 2 and the mode's 2


def test_an_unset_demos_source_leaves_the_cells_digests_as_before(data_root):
    """datasets.demos_source and its keys came after tables were written: while null they are
    left out of a cell's digest, so those tables' cells are still found (skipped, resumed)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf, open_dict

    sys.path.insert(0, str(ROOT / "recipes"))
    import benchmark
    import utils

    from torchrl_vfo.trainers import algorithm_spec

    overrides = [f"root={data_root}", "task=Hopper-v5", "datasets.demos_episodes=3", "datasets.ladder_episodes=3",
                 "level=1", "algorithm=vfo_bin"]
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose("benchmark", overrides=overrides)
    paths = utils.benchmark_paths(cfg)[1]
    spec = algorithm_spec("vfo_bin")
    before = OmegaConf.create(OmegaConf.to_container(cfg))
    with open_dict(before):
        for key in benchmark.ADDED_DATASET_KEYS:
            del before.datasets[key]
    assert benchmark.cell_settings(cfg, spec, paths) == benchmark.cell_settings(before, spec, paths)
    other = OmegaConf.merge(cfg, {"datasets": {"demos_source": "robomimic:lift.hdf5"}})
    assert benchmark.cell_settings(other, spec, paths)[0] != benchmark.cell_settings(cfg, spec, paths)[0]


def test_success_terminations_make_other_cells_for_the_terminal_bootstrap_only(data_root, monkeypatch):
    """On a task whose terminations are successes (robosuite) VfO's targets bootstrap through them
    (make_sampler): its cells get another digest, so cells trained with the terminal rule are not
    resumed or skipped for them; the AWR oracle's and BC's cells, whose targets do not change, keep theirs."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    sys.path.insert(0, str(ROOT / "recipes"))
    import benchmark
    import utils

    from torchrl_vfo.trainers import algorithm_spec

    overrides = [f"root={data_root}", "task=Hopper-v5", "datasets.demos_episodes=3", "datasets.ladder_episodes=3",
                 "level=1"]
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose("benchmark", overrides=overrides)
    paths = utils.benchmark_paths(cfg)[1]
    before = {name: benchmark.cell_settings(cfg, algorithm_spec(name), paths) for name in ("vfo_bin", "awr", "bc")}
    monkeypatch.setattr(benchmark, "is_success_task", lambda task: True)
    after = {name: benchmark.cell_settings(cfg, algorithm_spec(name), paths) for name in ("vfo_bin", "awr", "bc")}
    assert after["vfo_bin"][0] != before["vfo_bin"][0] and after["vfo_bin"][1] == before["vfo_bin"][1]
    assert after["awr"] == before["awr"] and after["bc"] == before["bc"]
    # and a stacked job's batches (the grid's path) carry the truncations for VfO, not for the oracle
    data = benchmark.load_cell_data(cfg, paths)
    assert bool(data["background"]["next", "terminated"].any()), "tiny Hopper falls: terminations to convert"
    for name, kept in (("vfo_bin", False), ("awr", True)):
        rows = [{"level": 1, "seed": 0, "alpha": 0.5 if name == "vfo_bin" else 1.0}]
        sampler = benchmark.stacked_sampler(OmegaConf.merge(cfg, {"optim": {"batch_size": 512}}),
                                            algorithm_spec(name), rows, {1: data}, [None])
        batch = sampler.sample()
        assert bool(batch["next", "terminated"].any()) is kept, name
    monkeypatch.setattr(utils, "is_success_task", lambda task: True)
    vfo_cfg = OmegaConf.create({"loss": {"reward": "bin", "terminal_bootstrap": "auto", "alpha": 0.5},
                                "env": {"task": "Hopper-v5"}, "optim": {"batch_size": 512},
                                "data": {"storage": "tensor"}, "output_dir": str(data_root)})
    rb = utils.make_replay_buffer(vfo_cfg, data)
    assert not bool(rb.sample()["next", "terminated"].any())


def test_figures_of_a_success_scored_task_read_in_percent_at_the_papers_temperature(tmp_path):
    """robosuite cells (return = success, λ = 0.1, the paper's robomimic temperature): the table
    reads in % and points, and the findings count them as main runs (not as an ablation)."""
    runs = tmp_path / "runs.csv"
    for seed in (0, 1, 2):
        for algorithm, temperature, success in (("vfo_bin", 0.1, 0.30), ("awr", 0.1, 0.20), ("bc", "", 0.10)):
            rate = success + 0.01 * seed
            append_run(runs, {"task": "Lift", "data": "sibench", "level": 1, "algorithm": algorithm, "seed": seed,
                              "return_mean": rate, "return_std": 0.4, "background_return": 0.1,
                              "expert_return": 1.0, "improvement": rate - 0.1, "success_rate": rate,
                              "temperature": temperature, "alpha": 0.5 if algorithm == "vfo_bin" else 1.0,
                              "steps": 10})
    out = subprocess.run([sys.executable, str(ROOT / "recipes" / "benchmark_figures.py"), str(runs)],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "| Lift | sibench | 1 | VfO-bin | 0.1 | 0.5 | 10 | 3 | 10.0% | 31.0 ± 0.8% | +21.0 ± 0.8 pts | — |" in out.stdout
    findings = (tmp_path / "findings.md").read_text()
    assert "| Lift: vfo_bin on par with or better than AWR | **reproduced** | vfo_bin − awr: 1: +10 ± 1 |" in findings
    assert (tmp_path / "sibench_improvement.png").stat().st_size > 0


def test_curves_of_a_success_task_read_in_percent(tmp_path):
    """A robosuite task's curves (return = success) print and draw in %, a locomotion one's in return."""
    sys.path.insert(0, str(ROOT / "recipes"))
    import benchmark_curves

    from torchrl_vfo.evaluation.results import curve_summary

    rows = [{"task": task, "data": "sibench", "level": 1.0, "algorithm": "vfo_bin", "seed": s, "temperature": 0.1,
             "alpha": 0.5, "steps": 10.0, "step": float(step), "return_mean": base * (0.1 + 0.1 * step + 0.02 * s),
             "settings": "x", "eval_settings": "y"}
            for task, base in (("Lift", 1.0), ("Hopper-v5", 1000.0)) for s in (0, 1) for step in (1, 2)]
    table = benchmark_curves.markdown(curve_summary(rows))
    # budget 10, no episode count in these rows, settings "x", then 2 seeds
    assert "| Lift | sibench | 1 | VfO-bin | 0.1 | 0.5 | 10 | — | x | 2 | 2 (1–2) | 31% ± 1% | 31% (2) |" in table
    assert "| Hopper-v5 | sibench | 1 | VfO-bin | 0.1 | 0.5 | 10 | — | x | 2 | 2 (1–2) | 310 ± 10 | 310 (2) |" in table
