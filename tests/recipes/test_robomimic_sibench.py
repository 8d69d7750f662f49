"""robomimic's real demonstrations as SIBench's and the benchmark's expert set: recipes/sibench.py
demos.source=robomimic:<file> with the env's observation keys, and the benchmark's
datasets.demos_source (in a file of its own: it is one of the suite's slowest)."""
from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_vfo.data.interop import expert_demos_from_source
from torchrl_vfo.data.sibench import cell_datasets
from torchrl_vfo.data.store import DatasetError, load_dataset
from torchrl_vfo.evaluation.results import read_runs

ROOT = Path(__file__).resolve().parents[2]
needs_robosuite = pytest.mark.skipif(importlib.util.find_spec("robosuite") is None,
                                     reason="robosuite is not installed (pip install robosuite==1.5.1)")


@needs_robosuite
def test_a_ladder_and_its_cells_from_a_robomimic_file(tmp_path):
    """robomimic's real demonstrations swap in with one setting: recipes/sibench.py
    demos.source=robomimic:<file> (and the keys the env's observation is made of) builds the
    ladder on them, the benchmark finds the same demos with datasets.demos_source, and the main
    job takes them with data.expert_source."""
    pytest.importorskip("h5py")
    import torch

    from torchrl_vfo.data.interop import write_robomimic
    from torchrl_vfo.envs.robosuite import LOW_DIM_KEYS
    from torchrl_vfo.envs.robosuite_demos import record_demos

    data, _ = record_demos("Lift", 3, seed=5)
    # robomimic's files hold more keys than the env's observation: one more here
    data["robot0_joint_pos"] = torch.randn(data.shape[0], 7)
    data["next", "robot0_joint_pos"] = torch.randn(data.shape[0], 7)
    hdf5 = write_robomimic(data, tmp_path / "low_dim.hdf5", env_name="Lift", obs_keys=[*LOW_DIM_KEYS, "robot0_joint_pos"])
    root, keys = tmp_path / "data", f"[{','.join(LOW_DIM_KEYS)}]"
    env = {**__import__("os").environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}

    def sibench(*overrides):
        return subprocess.run([sys.executable, str(ROOT / "recipes" / "sibench.py"), f"root={root}",
                               f"hydra.run.dir={tmp_path / 'hydra'}", "task=Lift", f"demos.source=robomimic:{hdf5}",
                               "demos.episodes=3", "ladder.levels=[1]", "ladder.episodes=2", "ladder.bc_steps=3",
                               "ladder.num_cells=[8]", "bimodal.enabled=false", "num_envs=2", "chunk_episodes=1",
                               "threads=1", *overrides], capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)

    # every low-dimensional key, sorted: 19 + 7 dimensions, not the env's 19 (what the recipe calls)
    with pytest.raises(DatasetError, match="observations have 26 dimensions, the task expects 19"):
        expert_demos_from_source(f"robomimic:{hdf5}", root, 19, 3)
    out = sibench(f"demos.robomimic_obs_keys={keys}")
    assert out.returncode == 0, out.stderr[-3000:]
    paths = cell_datasets(root, "Lift", "sibench", 1, demos_episodes=3, ladder_episodes=2,
                          demos_source=f"robomimic:{hdf5}", demos_robomimic_obs_keys=list(LOW_DIM_KEYS))
    demos, card = load_dataset(paths["observations"], check_values=False)
    torch.testing.assert_close(demos["observation"], data["observation"])
    assert card["source_policy"] == f"robomimic:{hdf5}" and card["episodes"] == 3
    assert card["obs_keys"] == list(LOW_DIM_KEYS)
    _, rung = load_dataset(paths["background"], check_values=False)
    assert rung["num_demos"] == 1 and rung["demonstrations"]["obs_keys"] == list(LOW_DIM_KEYS)
    with pytest.raises(FileNotFoundError, match=r"demos.source=robomimic:.*'demos.robomimic_obs_keys=\[object,"):
        cell_datasets(root, "Lift", "sibench", 1, demos_episodes=3, ladder_episodes=5,
                      demos_source=f"robomimic:{hdf5}", demos_robomimic_obs_keys=list(LOW_DIM_KEYS))
    results = tmp_path / "results"
    cell = subprocess.run([sys.executable, str(ROOT / "recipes" / "benchmark.py"), f"root={root}",
                           f"results_dir={results}", "task=Lift", "algorithm=bc", "level=1", "network.num_cells=[8]",
                           f"datasets.demos_source=robomimic:{hdf5}", f"datasets.demos_robomimic_obs_keys={keys}",
                           "datasets.demos_episodes=3", "datasets.ladder_episodes=2", "optim.steps=2",
                           "optim.batch_size=8", "eval.every=1000", "eval.final_episodes=1", "eval.mode_episodes=0",
                           "eval.num_envs=1", "checkpoint.every=1000"],
                          capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert cell.returncode == 0, cell.stderr[-3000:]
    assert [r["algorithm"] for r in read_runs(results / "runs.csv")] == ["bc"]
    # the main job takes the same file and keys as its expert set (data.expert_source)
    main = subprocess.run([sys.executable, str(ROOT / "recipes" / "vfo_offline.py"), "env.task=Lift",
                           f"data.root={tmp_path / 'main_data'}", f"data.expert_source=robomimic:{hdf5}",
                           f"data.robomimic_obs_keys={keys}", "data.expert_episodes=3", "data.bc_demos=1",
                           "data.bc_steps=3", "data.background_episodes=1", "data.num_envs=1", "network.num_cells=[8]",
                           "optim.steps=2", "optim.batch_size=8", "eval.every=1000", "eval.final_episodes=1",
                           "eval.final_deterministic=false", "eval.num_envs=1", "checkpoint.every=1000", "threads=1",
                           f"output_dir={tmp_path / 'main'}"],
                          capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert main.returncode == 0, main.stderr[-3000:]
    _, rung = load_dataset(tmp_path / "main_data" / "Lift" / "background_bc1_discrete_n1_s0", check_values=False)
    assert rung["demonstrations"]["source_policy"] == f"robomimic:{hdf5}"
    assert rung["demonstrations"]["obs_keys"] == list(LOW_DIM_KEYS)
