"""SIBench on the robosuite tasks: a tiny Lift ladder from scripted demonstrations
(recipes/sibench.py) and benchmark cells on it (recipes/benchmark.py), plus the pieces that
need no robosuite (task defaults, success tables, dataset paths, config checks)."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from torchrl_vfo.data.generation import success_stats
from torchrl_vfo.data.sibench import (
    DEFAULT_BC_STEPS,
    ROBOMIMIC_LEVELS,
    SUCCESS_NOTE,
    TASK_BC_STEPS,
    cell_datasets,
    default_bc_steps,
    default_demos_episodes,
    default_levels,
    format_table,
    resolve_tasks,
)
from torchrl_vfo.data.store import load_dataset
from torchrl_vfo.evaluation.results import read_runs

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "recipes"))
import validation  # noqa: E402

needs_robosuite = pytest.mark.skipif(importlib.util.find_spec("robosuite") is None,
                                     reason="robosuite is not installed (pip install robosuite==1.5.1)")
# 3 scripted demos, d in {1, 2}, 2 background episodes per rung, 8-unit BC policies
TINY = ["task=Lift", "demos.episodes=3", "ladder.levels=[1,2]", "ladder.episodes=2", "ladder.bc_steps=3",
        "ladder.num_cells=[8]", "bimodal.episodes=2", "bimodal.points=2", "num_envs=2", "chunk_episodes=1",
        "threads=1"]


def test_task_defaults_and_groups():
    assert default_demos_episodes("Lift") == 200 and default_levels("NutAssemblySquare") == list(ROBOMIMIC_LEVELS)
    assert default_demos_episodes("Hopper-v5") == 100 and default_levels("Hopper-v5") == [1, 2, 5, 10, 20, 50, 100]
    assert resolve_tasks("robomimic") == ["Lift", "PickPlaceCan", "NutAssemblySquare"]
    assert success_stats("PickPlaceCan", [0.0, 1.0, 1.0, 1.0]) == {"success_rate": 0.75}
    assert success_stats("Hopper-v5", [1.0]) == {}


def test_bc_steps_default_per_task_and_override():
    import sibench as recipe

    assert default_bc_steps("Hopper-v5") == default_bc_steps("PickPlaceCan") == DEFAULT_BC_STEPS == 50_000
    assert default_bc_steps("NutAssemblySquare") == DEFAULT_BC_STEPS
    assert default_bc_steps("Lift") == TASK_BC_STEPS["Lift"] == 5_000
    with pytest.raises(ValueError, match="Unknown task 'Pong'"):
        default_bc_steps("Pong")
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "sibench.yaml")
    assert cfg.ladder.bc_steps is None  # the recipe's default is the task's
    assert recipe.task_settings(cfg, "PickPlaceCan") == (200, list(ROBOMIMIC_LEVELS), DEFAULT_BC_STEPS)
    assert recipe.task_settings(cfg, "Hopper-v5")[2] == DEFAULT_BC_STEPS
    assert recipe.task_settings(cfg, "Lift")[2] == TASK_BC_STEPS["Lift"]
    cfg.ladder.bc_steps = 7
    assert recipe.task_settings(cfg, "PickPlaceCan")[2] == 7
    for bad in (0, -3, 2.5, "many"):
        with pytest.raises(validation.ConfigError, match="ladder.bc_steps"):
            validation.check_sibench(OmegaConf.merge(cfg, {"ladder": {"bc_steps": bad}, "root": "x", "figure": "x.png"}))


def test_importing_the_library_does_not_import_robosuite():
    # robosuite is an optional extra: the data builders import the scripted demonstrators'
    # module at load time, which must not load robosuite itself
    code = ("import sys, torchrl_vfo, torchrl_vfo.data, torchrl_vfo.data.sibench, torchrl_vfo.evaluation, "
            "torchrl_vfo.trainers; print('robosuite' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"


def test_success_table_and_locomotion_table_unchanged():
    row = {"level": 2, "episodes": 4, "num_transitions": 1000, "return_mean": 0.5, "return_std": 0.5,
           "return_min": 0.0, "return_max": 1.0}
    table = format_table([{**row, "success_rate": 0.5}], expert_return=1.0)
    assert "| success rate |" in table and "| 2 | 4 | 1000 | 50% | 0.50 ± 0.50 | 0.00 | 1.00 |" in table
    assert "| expert demos | | | 100% | 1.00 | | |" in table and SUCCESS_NOTE in table
    plain = format_table([row])
    assert "success" not in plain and "| 2 | 4 | 1000 | 0 ± 0 | 0 | 1 |" in plain


def test_cell_datasets_reads_the_scripted_demos(tmp_path):
    with pytest.raises(FileNotFoundError) as err:
        cell_datasets(tmp_path, "Lift", "sibench", 5)
    assert "scripted_n200_s0/observations" in str(err.value) and "demos.episodes=200" in str(err.value)
    with pytest.raises(FileNotFoundError) as err:
        cell_datasets(tmp_path, "Hopper-v5", "sibench", 5)
    assert "expert_n100_s0_deterministic" in str(err.value)


def test_configs_accept_robosuite_tasks_and_the_robomimic_preset():
    sibench = OmegaConf.load(ROOT / "recipes" / "config" / "sibench.yaml")
    for task in ("Lift", "robomimic", ["PickPlaceCan", "Hopper-v5"]):
        validation.check_sibench(OmegaConf.merge(sibench, {"task": task, "root": "x", "figure": "x.png"}))
    with pytest.raises(validation.ConfigError, match="task='Pong'"):
        validation.check_sibench(OmegaConf.merge(sibench, {"task": "Pong", "root": "x", "figure": "x.png"}))
    preset = OmegaConf.load(ROOT / "recipes" / "config" / "preset" / "robomimic.yaml")
    assert OmegaConf.to_container(preset) == {"network": {"num_cells": [1024, 1024]}, "loss": {"temperature": 0.1},
                                              "optim": {"weight_decay": 0.1}}
    bench = OmegaConf.load(ROOT / "recipes" / "config" / "benchmark.yaml")
    assert bench.optim.weight_decay == 0.0 and bench.datasets.demos_episodes is None


def test_image_settings_are_checked_before_any_build():
    sibench = OmegaConf.merge(OmegaConf.load(ROOT / "recipes" / "config" / "sibench.yaml"),
                              {"root": "x", "figure": "x.png"})
    assert sibench.images.enabled is False  # the low-dimensional datasets by default
    validation.check_sibench(OmegaConf.merge(sibench, {"task": "robomimic", "images": {"enabled": True}}))
    with pytest.raises(validation.ConfigError, match=r"images.enabled=true with task \['Hopper-v5'\]"):
        validation.check_sibench(OmegaConf.merge(sibench, {"task": ["Lift", "Hopper-v5"], "images": {"enabled": True}}))
    with pytest.raises(validation.ConfigError, match="demos.source=minari:x"):
        validation.check_sibench(OmegaConf.merge(sibench, {"task": "Lift", "images": {"enabled": True},
                                                           "demos": {"source": "minari:x"}}))
    with pytest.raises(validation.ConfigError, match=r"images.cameras=\['agentview_image'\]: expected a non-empty"):
        validation.check_sibench(OmegaConf.merge(sibench, {"task": "Lift", "images": {"cameras": ["agentview_image"]}}))
    import robosuite_demos
    import sibench as sibench_recipe

    assert sibench_recipe.image_keys(sibench) == ()
    assert sibench_recipe.image_keys(OmegaConf.merge(sibench, {"images": {"enabled": True}})) == (
        "agentview_image", "robot0_eye_in_hand_image")
    demos = OmegaConf.merge(OmegaConf.load(ROOT / "recipes" / "config" / "robosuite_demos.yaml"), {"root": "x"})
    assert robosuite_demos.image_keys(demos) == ()
    assert robosuite_demos.image_keys(OmegaConf.merge(demos, {"images": {"enabled": True}}))[1] == "robot0_eye_in_hand_image"
    with pytest.raises(ValueError, match="expected camera names"):
        robosuite_demos.check_config(OmegaConf.merge(demos, {"images": {"enabled": True, "cameras": ["agentview_image"]}}))


@pytest.fixture(scope="module")
def lift_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("lift")
    out = subprocess.run([sys.executable, str(ROOT / "recipes" / "sibench.py"), f"root={root / 'data'}",
                          f"hydra.run.dir={root / 'hydra'}", *TINY],
                         capture_output=True, text=True, timeout=600, cwd=ROOT,
                         env={**__import__("os").environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"})
    assert out.returncode == 0, out.stderr[-3000:]
    return root, out.stdout


@needs_robosuite
def test_lift_ladder_from_scripted_demos(lift_root):
    root, stdout = lift_root
    data = root / "data" / "Lift"
    assert "## Lift ladder, seed 0" in stdout and "## Lift bimodal sweep" in stdout
    table = stdout.split("## Lift ladder, seed 0")[1].split("## Lift bimodal")[0]
    assert "| success rate |" in table and "| 1 | 2 |" in table and "| 2 | 2 |" in table
    assert "| expert demos | | | 100% | 1.00 |" in table and SUCCESS_NOTE in table
    _, demo_card = load_dataset(data / "scripted_n3_s0" / "observations", check_values=False)
    assert demo_card["source_policy"].startswith("scripted demonstrator") and demo_card["episodes"] == 3
    for d in (1, 2):
        background, card = load_dataset(data / f"background_bc{d}_discrete_n2_s0", required_keys=("action",))
        assert card["num_demos"] == d and card["episodes"] == 2 and background["observation"].shape[-1] == 19
        assert card["success_rate"] == sum(r > 0 for r in card["episode_returns"]) / 2 == card["return_mean"]
    index = json.loads((data / "ladder_s0.json").read_text())
    assert [lv["level"] for lv in index["levels"]] == [1, 2] and "success_rate" in index["levels"][0]
    _, expert_half = load_dataset(data / "bimodal_e100_n2_s0", check_values=False)
    assert expert_half["expert_episodes"] == 2 and expert_half["expert_exploration"] == "scripted"
    assert "success_rate" in expert_half
    _, rollouts = load_dataset(data / "rollouts_expert_n2_s0", check_values=False)
    assert rollouts["source_policy"].startswith("scripted demonstrator")


@needs_robosuite
def test_benchmark_cells_on_the_lift_ladder(lift_root):
    root, _ = lift_root
    results = root / "results"
    cmd = [sys.executable, str(ROOT / "recipes" / "benchmark.py"), "-m", f"root={root / 'data'}",
           f"results_dir={results}", "task=Lift", "+preset=robomimic", "network.num_cells=[8]",
           "datasets.demos_episodes=3", "datasets.ladder_episodes=2", "datasets.bimodal_episodes=2",
           "optim.steps=4", "optim.batch_size=8", "eval.every=1000", "eval.episodes=1", "eval.final_episodes=1",
           "eval.num_envs=1", "checkpoint.every=1000", "algorithm=vfo_bin,bc", "level=1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT,
                         env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-4000:]
    rows = read_runs(results / "runs.csv")
    assert sorted(r["algorithm"] for r in rows) == ["bc", "vfo_bin"]
    for r in rows:
        # the preset's λ = 0.1 (BC has no temperature: blank)
        assert r["task"] == "Lift" and r["temperature"] == (0.1 if r["algorithm"] == "vfo_bin" else "")
        assert r["expert_return"] == 1.0
        assert r["success_rate"] == r["return_mean"] and 0.0 <= r["success_rate"] <= 1.0
    config = OmegaConf.load(next((results / "runs").glob("*algorithm=vfo_bin*")) / "config.yaml")
    assert config.optim.weight_decay == 0.1 and list(config.network.num_cells) == [8]
    assert "success rate" in out.stdout


@needs_robosuite
def test_the_main_job_on_lift(lift_root, tmp_path):
    """recipes/vfo_offline.py env.task=Lift: the scripted demonstrations are the expert set (the
    ladder's 3, copied into a fresh data root so that the BC background is built there), a
    success rate is reported, and a stacked two-seed AWR-oracle job runs the same way (a robomimic
    file as its expert set: tests/recipes/test_robomimic_sibench.py)."""
    import shutil

    root, _ = lift_root
    data = tmp_path / "data"
    shutil.copytree(root / "data" / "Lift" / "scripted_n3_s0", data / "Lift" / "scripted_n3_s0")
    base = [sys.executable, str(ROOT / "recipes" / "vfo_offline.py"), "env.task=Lift", "+preset=robomimic",
            "data.bc_demos=1", "data.bc_steps=3",
            "data.background_episodes=2", "data.num_envs=2", "network.num_cells=[8]", "discriminator.num_cells=[8]",
            "optim.steps=4", "optim.batch_size=8", "eval.every=1000", "eval.episodes=1", "eval.final_episodes=1",
            "eval.num_envs=1", "checkpoint.every=1000", "threads=1", "logger.backend=csv"]
    env = {**__import__("os").environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    scripted = [f"data.root={data}", "data.expert_episodes=3"]
    out = subprocess.run([*base, *scripted, f"output_dir={tmp_path / 'one'}"], capture_output=True, text=True,
                         timeout=600, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr[-4000:]
    assert "Lift vfo-bin seed 0 after 4 steps" in out.stdout and "(success rate):" in out.stdout
    result = json.loads((tmp_path / "one" / "results.json").read_text())
    assert result["task"] == "Lift" and result["expert_return"] == 1.0 and 0.0 <= result["return_mean"] <= 1.0
    _, card = load_dataset(data / "Lift" / "background_bc1_discrete_n2_s0", check_values=False)
    assert card["episodes"] == 2 and card["num_demos"] == 1
    # the copied demonstrations were the expert set: nothing recorded again beside them
    assert sorted(p.name for p in (data / "Lift").iterdir()) == ["background_bc1_discrete_n2_s0", "scripted_n3_s0"]
    out = subprocess.run([*base, *scripted, "loss.reward=env", "env.seeds=[0,1]", "eval.final_deterministic=false",
                          f"output_dir={tmp_path / 'two'}"],
                         capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr[-4000:]
    assert json.loads((tmp_path / "two" / "results.json").read_text())["seeds"] == [0, 1]


@needs_robosuite
def test_self_improvement_on_the_lift_ladder(lift_root):
    """Two iterations of the VfO-bin loop on Lift's d = 1 rung with the paper's robomimic preset:
    the policy collects robosuite episodes through TorchRL's Collector (over the project's
    RobosuiteEnv: robosuite has no gymnasium id, and a success ends the episode), every return
    column is a success rate, and the preset's weight decay reaches the optimiser."""
    root, _ = lift_root
    results = root / "si_results"
    cmd = [sys.executable, str(ROOT / "recipes" / "self_improvement.py"), f"root={root / 'data'}",
           f"results_dir={results}", "task=Lift", "+preset=robomimic", "network.num_cells=[8]",
           "datasets.demos_episodes=3", "datasets.ladder_episodes=2", "seed_bc_steps=3", "updates=4",
           "optim.batch_size=8", "eval.episodes=1", "eval.num_envs=1", "episodes=2", "collect.num_envs=2",
           "collect.chunk_episodes=1", "collector=torchrl", "checkpoint.every=2", "iterations=2", "threads=1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT,
                         env={**__import__("os").environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"})
    assert out.returncode == 0, out.stderr[-4000:]
    import csv

    rows = list(csv.DictReader((results / "iterations.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [0, 1]
    for r in rows:
        assert r["task"] == "Lift" and float(r["expert_return"]) == 1.0
        for key in ("dataset_return", "policy_return_mean"):
            assert 0.0 <= float(r[key]) <= 1.0
    _, card = load_dataset(next(results.glob("runs/*/iter_001/data")), check_values=False)
    assert card["task"] == "Lift" and card["episodes"] == 2 and card["collector"] == "torchrl"
    assert all(x in (0.0, 1.0) for x in card["episode_returns"])
    assert card["success_rate"] == sum(x > 0 for x in card["episode_returns"]) / 2
    # the Collector's env ends an episode at its first success, as the ladder's rollouts do
    from torchrl_vfo.data.collect import make_collection_env

    env = make_collection_env("Lift")
    assert env.base_env.terminate_on_success
    env.close()
    (record,) = (results / "loops").glob("*.json")
    settings = json.loads(record.read_text())
    assert settings["optim"]["weight_decay"] == 0.1 and settings["loss"]["temperature"] == 0.1
    assert settings["datasets"]["demos_episodes"] == 3
    import torch

    state = torch.load(next(results.glob("runs/*/iter_000/checkpoint.pt")), weights_only=False)["updater"]
    assert [g["weight_decay"] for name in ("value_optim", "actor_optim") for g in state[name]["param_groups"]] == [0.1, 0.1]


def test_robosuite_settings_of_the_main_job_and_the_loop():
    """No robosuite needed: the self-improvement loop on Lift records the task's 200 scripted
    demonstrations for datasets.demos_episodes=null, and the main job refuses the expert-policy
    settings a robosuite task has no use for, by name."""
    import self_improvement
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        loop = compose("self_improvement", overrides=["task=Lift", "+preset=robomimic", "root=x"])
        main = compose("vfo_offline", overrides=["env.task=Lift", "+preset=robomimic"])
    validation.check_self_improvement(loop)
    settings = self_improvement.loop_settings(loop)
    assert settings["datasets"]["demos_episodes"] == 200 and settings["optim"]["weight_decay"] == 0.1
    validation.check_vfo_offline(main)
    with pytest.raises(validation.ConfigError, match="data.expert_dir=/x with env.task=Lift: a robosuite task has no "
                                                     "expert policy"):
        validation.check_vfo_offline(OmegaConf.merge(main, {"data": {"expert_dir": "/x"}}))
    with pytest.raises(validation.ConfigError, match="data.expert_exploration=random with env.task=Lift"):
        validation.check_vfo_offline(OmegaConf.merge(main, {"data": {"expert_exploration": "random"}}))
    # an external expert set takes the place of the scripted demonstrations: no refusal
    validation.check_vfo_offline(OmegaConf.merge(main, {"data": {"expert_source": "robomimic:x.hdf5",
                                                                 "expert_dir": "/x"}}))


def test_robomimic_keys_need_a_robomimic_source():
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "sibench.yaml")
    cfg = OmegaConf.merge(cfg, {"root": "x", "figure": "x.png", "task": "Lift",
                                "demos": {"source": "minari:mujoco/halfcheetah/expert-v0",
                                          "robomimic_obs_keys": ["object"]}})
    with pytest.raises(validation.ConfigError, match="robomimic:<file> source only"):
        validation.check_sibench(cfg)
    with pytest.raises(validation.ConfigError, match=r"demos.robomimic_obs_keys=\[\]: expected a non-empty list"):
        validation.check_sibench(OmegaConf.merge(cfg, {"demos": {"source": None, "robomimic_obs_keys": []}}))


def test_images_from_an_external_expert_set_come_from_a_robomimic_file_only():
    """robomimic's image datasets hold the cameras' frames; a Minari or D4RL set holds none."""
    from hydra import compose, initialize_config_dir

    images = ["task=Lift", "images.enabled=true", "network.encoder=conv"]
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        good = compose("benchmark", overrides=[*images, "datasets.demos_source=robomimic:lift/image.hdf5"])
        bad = compose("benchmark", overrides=[*images, "datasets.demos_source=minari:mujoco/halfcheetah/expert-v0"])
    validation.check_benchmark(good)
    with pytest.raises(validation.ConfigError, match="images.enabled=true with datasets.demos_source=minari:mujoco/"
                                                     "halfcheetah/expert-v0: an external expert set's images are "
                                                     "read from a robomimic:<file>"):
        validation.check_benchmark(bad)
    cfg = OmegaConf.merge(OmegaConf.load(ROOT / "recipes" / "config" / "sibench.yaml"),
                          {"root": "x", "figure": "x.png", "task": "Lift", "images": {"enabled": True}})
    validation.check_sibench(OmegaConf.merge(cfg, {"demos": {"source": "robomimic:lift/image.hdf5"}}))
    with pytest.raises(validation.ConfigError, match="images.enabled=true with demos.source=d4rl:x.hdf5"):
        validation.check_sibench(OmegaConf.merge(cfg, {"demos": {"source": "d4rl:x.hdf5"}}))
