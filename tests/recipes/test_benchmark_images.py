"""recipes/benchmark.py on camera images (images.enabled=true network.encoder=conv): a tiny Lift
cell of VfO-bin and BC trained and evaluated on uint8 image datasets, and the checks that need
no robosuite (settings, dataset paths, missing or wrong images)."""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from torchrl_vfo.data.generation import ladder_path
from torchrl_vfo.data.sibench import cell_datasets
from torchrl_vfo.evaluation.results import read_runs

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "recipes"))
import utils  # noqa: E402
import validation  # noqa: E402

KEYS = ("agentview_image", "robot0_eye_in_hand_image")
TAG = "_images-agentview-robot0_eye_in_hand"
needs_robosuite = pytest.mark.skipif(importlib.util.find_spec("robosuite") is None,
                                     reason="robosuite is not installed (pip install robosuite==1.5.1)")
# a 32x32 camera needs a smaller stack than the default Nature-DQN one (>= 36x36)
TINY_NETWORK = ["network.num_cells=[8]", "network.conv.num_cells=[4]", "network.conv.kernel_sizes=[3]",
                "network.conv.strides=[2]", "network.conv.out_features=8"]


def bench_cfg(*overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        return compose("benchmark", overrides=list(overrides))


IMAGES = ["task=Lift", "images.enabled=true", "network.encoder=conv"]


def test_image_settings_are_checked_before_any_work():
    validation.check_benchmark(bench_cfg(*IMAGES))
    validation.check_benchmark(bench_cfg(*IMAGES, "algorithm=bco", "data=bimodal", "level=0.5"))
    refused = {
        ("images.enabled=true", "network.encoder=conv"): "images.enabled=true with task=HalfCheetah-v5: camera "
                                                         "images are recorded on the robosuite tasks only",
        ("task=Lift", "network.encoder=conv"): "network.encoder=conv reads camera images: set images.enabled=true",
        ("task=Lift", "images.enabled=true"): "images.enabled=true with network.encoder=multiscale: the "
                                              "'multiscale' networks read the low-dimensional observation only",
        (*IMAGES, "algorithm=sqil"): "algorithm=sqil with images.enabled=true: OfflineSQILLoss reads Q(s, a)",
        (*IMAGES, "algorithm=smodice"): "algorithm=smodice with images.enabled=true: SMODICELoss",
        (*IMAGES, "algorithm=dilo"): "algorithm=dilo with images.enabled=true: DILO's pair value",
        (*IMAGES, "precision=bf16", "seeds=[0,1]"): "precision=bf16 with images.enabled=true: image cells train "
                                                    "one at a time",
        ("images.cameras=[agentview_image]",): "images.cameras=['agentview_image']: expected a non-empty list",
        ("network.conv.strides=[1]",): "network.conv: num_cells has 3, kernel_sizes 3 and strides 1 entries",
        ("eval.max_episode_steps=0",): "eval.max_episode_steps=0: expected an integer >= 1, or null",
    }
    for overrides, message in refused.items():
        with pytest.raises(validation.ConfigError) as err:
            validation.check_benchmark(bench_cfg(*overrides))
        assert message in str(err.value), (overrides, str(err.value))
    with pytest.raises(validation.ConfigError, match="the algorithms that train on images are "
                                                     "vfo_bin, vfo_disc, awr, bc, bco"):
        validation.check_benchmark(bench_cfg(*IMAGES, "algorithm=dilo"))


def test_the_image_datasets_are_found_or_their_build_command_given(tmp_path):
    assert utils.image_keys(bench_cfg()) == () and utils.image_keys(bench_cfg(*IMAGES)) == KEYS
    with pytest.raises(FileNotFoundError) as err:
        utils.benchmark_paths(bench_cfg(*IMAGES, f"root={tmp_path}", "level=5"))
    message = str(err.value)
    assert f"scripted_n200_s0{TAG}/observations" in message and f"background_bc5_discrete_n50_s0{TAG}" in message
    assert message.split("Build them with: ")[1] == (
        f"MUJOCO_GL=egl python recipes/sibench.py task=Lift root={tmp_path} 'ladder.levels=[5]' ladder.episodes=50 "
        "demos.episodes=200 images.enabled=true 'images.cameras=[agentview,robot0_eye_in_hand]' chunk_episodes=10")
    with pytest.raises(FileNotFoundError, match=f"bimodal_e050_n50_s0{TAG}"):
        cell_datasets(tmp_path, "Lift", "bimodal", 0.5, image_keys=KEYS)
    with pytest.raises(ValueError, match="Camera images are recorded on the robosuite tasks"):
        cell_datasets(tmp_path, "Hopper-v5", "sibench", 5, image_keys=KEYS)
    # the low-dimensional datasets are never taken for the image ones
    with pytest.raises(FileNotFoundError, match="scripted_n200_s0/observations"):
        cell_datasets(tmp_path, "Lift", "sibench", 5)


def frames(n, size=32):
    return torch.randint(0, 256, (n, size, size, 3), dtype=torch.uint8)


def test_image_entries_are_checked_naming_the_dataset():
    both = TensorDict({"observation": torch.zeros(4, 19), KEYS[0]: frames(4), ("next", KEYS[0]): frames(4)}, [4])
    assert validation.check_image_entries({"expert": both, "background": both}, KEYS[:1]) == (32, 32, 3)
    no_next = TensorDict({"observation": torch.zeros(4, 19), KEYS[0]: frames(4)}, [4])
    with pytest.raises(validation.ConfigError, match=r"the background dataset has no 'next/agentview_image'"):
        validation.check_image_entries({"expert": both, "background": no_next}, KEYS[:1])
    floats = TensorDict({KEYS[0]: frames(4).float(), ("next", KEYS[0]): frames(4)}, [4])
    with pytest.raises(validation.ConfigError, match=r"'agentview_image' is float32 \[32, 32, 3\], expected uint8"):
        validation.check_image_entries({"expert": floats}, KEYS[:1])
    small = TensorDict({KEYS[0]: frames(4, 16), ("next", KEYS[0]): frames(4, 16)}, [4])
    with pytest.raises(validation.ConfigError, match=r"the images differ in size \(\[32, 32, 3\]: expert"):
        validation.check_image_entries({"expert": both, "background": small}, KEYS[:1])


def save_tiny_image_data(root: Path, size: int = 32, steps: int = 6) -> None:
    """One expert episode and a two-episode rung d = 1 of uniform-random Lift steps with both
    cameras at ``size`` x ``size``, ``steps`` steps each, where recipes/sibench.py images.enabled=true
    puts them (the pipeline, not the data quality, is under test: 84x84 400-step episodes take minutes)."""
    from torchrl_vfo.data import rollout_image_episodes
    from torchrl_vfo.data.generation import scripted_demos_path
    from torchrl_vfo.data.store import return_stats, save_dataset

    def rollout(n, seed):
        return rollout_image_episodes("Lift", None, n, image_keys=KEYS, camera_size=size, num_envs=1, seed=seed,
                                      max_episode_steps=steps)

    expert, returns = rollout(1, 0)
    demos = scripted_demos_path(root, "Lift", 1, 0, KEYS)
    card = {"kind": "expert", "task": "Lift", "episodes": 1, **return_stats(returns), "episode_returns": list(returns)}
    save_dataset(expert.exclude("action", ("next", "reward")), demos / "observations", card)
    save_dataset(expert.select("action", "episode", "step", ("next", "reward")), demos / "actions",
                 {**card, "kind": "expert_actions"})
    background, returns = rollout(2, 100)
    save_dataset(background, ladder_path(root, "Lift", 1, 2, 0, "discrete", KEYS),
                 {"kind": "background", "task": "Lift", "episodes": 2, **return_stats(returns),
                  "episode_returns": list(returns)})


def require_rendering() -> None:
    """Skips where robosuite's cameras cannot be rendered offscreen."""
    from torchrl_vfo.envs.robosuite import RobosuiteGymEnv

    try:
        env = RobosuiteGymEnv("Lift", image_keys=KEYS[:1], camera_size=16, max_episode_steps=1)
        env.reset(seed=0)
        env.close()
    except Exception as err:  # noqa: BLE001 - any failure to render means no offscreen GL here
        pytest.skip(f"offscreen rendering is unavailable (MUJOCO_GL=egl needs libEGL, e.g. Debian "
                    f"libegl1 libegl-mesa0; or MUJOCO_GL=osmesa with libosmesa6): {type(err).__name__}: {err}")


@needs_robosuite
def test_vfo_bin_and_bc_train_and_evaluate_on_camera_images(tmp_path):
    require_rendering()
    data, results = tmp_path / "data", tmp_path / "results"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    save_tiny_image_data(data)
    # seed=0,1 becomes one job per algorithm (seeds=[0,1]), whose image cells train one after the other
    cmd = [sys.executable, str(ROOT / "recipes" / "benchmark.py"), "-m", f"root={data}", f"results_dir={results}",
           *IMAGES, *TINY_NETWORK, "datasets.demos_episodes=1", "datasets.ladder_episodes=2", "optim.steps=3",
           "optim.batch_size=8", "eval.every=1000", "eval.episodes=1", "eval.final_episodes=1", "eval.num_envs=1",
           "eval.max_episode_steps=3", "checkpoint.every=1000", "algorithm=vfo_bin,bc", "level=1", "seed=0,1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr[-4000:]
    assert out.stdout.count("image cells do not stack") == 2
    rows = read_runs(results / "runs.csv")
    assert sorted((r["algorithm"], r["seed"]) for r in rows) == [("bc", 0), ("bc", 1), ("vfo_bin", 0), ("vfo_bin", 1)]
    for r in rows:
        assert r["task"] == "Lift" and r["data"] == "sibench" + TAG and r["level"] == 1.0
        assert r["eval_episodes"] == 1 and r["success_rate"] == r["return_mean"] == 0.0  # 3 random-ish steps
    # each cell in its own directory, its checkpoint holding a convolution per camera in the
    # policy and in the value network
    run = next((results / "runs").glob(f"*data=sibench{TAG}*algorithm=vfo_bin*seed=1*"))
    config = OmegaConf.load(run / "config.yaml")
    assert config.images.enabled and config.network.encoder == "conv"
    convs = [k for k in _flat_keys(torch.load(run / "checkpoint.pt", weights_only=False)) if k.endswith("conv.0.weight")]
    for network in ("actor_loss.actor_network_params", "value_loss.value_network_params"):
        assert sorted(k.split("images.")[1][0] for k in convs if network in k) == ["0", "1"], convs
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert again.returncode == 0 and again.stdout.count("skipped") == 4, again.stderr[-3000:]


@needs_robosuite
def test_a_cell_learns_from_the_images_of_a_robomimic_file(tmp_path):
    """datasets.demos_source=robomimic:<image file> with images.enabled=true: the expert set is
    the file's frames, imported under the data root with its cameras' tag."""
    pytest.importorskip("h5py")
    require_rendering()
    import shutil

    from torchrl_vfo.data import rollout_image_episodes
    from torchrl_vfo.data.generation import scripted_demos_path
    from torchrl_vfo.data.interop import (
        import_dataset,
        imported_path,
        split_expert_dataset,
        write_robomimic,
    )
    from torchrl_vfo.data.store import load_dataset

    data, results = tmp_path / "data", tmp_path / "results"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    save_tiny_image_data(data)  # the rung d = 1 with both cameras (and scripted demos, unused here)
    expert, _ = rollout_image_episodes("Lift", None, 1, image_keys=KEYS, camera_size=32, num_envs=1, seed=7,
                                       max_episode_steps=6)
    hdf5 = write_robomimic(expert, tmp_path / "image.hdf5", env_name="Lift")
    source = f"robomimic:{hdf5}"
    # imported as the recipe would (its 84x84 check aside: these tiny frames are 32x32)
    split_expert_dataset(import_dataset(source, data, obs_dim=19, image_keys=list(KEYS)), 1)
    shutil.rmtree(scripted_demos_path(data, "Lift", 1, 0, KEYS))  # a cell on them would fail: missing datasets
    cmd = [sys.executable, str(ROOT / "recipes" / "benchmark.py"), f"root={data}", f"results_dir={results}",
           *IMAGES, *TINY_NETWORK, f"datasets.demos_source={source}", "datasets.demos_episodes=1",
           "datasets.ladder_episodes=2", "optim.steps=2", "optim.batch_size=8", "eval.every=1000",
           "eval.final_episodes=1", "eval.mode_episodes=0", "eval.num_envs=1", "eval.max_episode_steps=2",
           "checkpoint.every=1000", "algorithm=vfo_bin", "level=1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr[-4000:]
    [row] = read_runs(results / "runs.csv")
    assert row["algorithm"] == "vfo_bin" and row["data"] == "sibench" + TAG
    run = next((results / "runs").glob("*algorithm=vfo_bin*"))
    assert OmegaConf.load(run / "config.yaml").datasets.demos_source == source
    imported = load_dataset(imported_path(source, data, image_keys=KEYS), check_values=False)[1]
    assert imported["image_keys"] == list(KEYS) and row["expert_return"] == imported["return_mean"]


@needs_robosuite
def test_a_robomimic_image_import_mixes_with_rendered_rollouts(tmp_path):
    """A bimodal point concatenates the source's expert half and rendered random episodes: an
    image import holds the entries, dtypes and shapes the image rollouts hold."""
    pytest.importorskip("h5py")
    require_rendering()
    from torchrl_vfo.data import rollout_image_episodes
    from torchrl_vfo.data.interop import import_dataset, source_episodes, write_robomimic
    from torchrl_vfo.data.store import load_dataset

    def rollout(n, seed):
        return rollout_image_episodes("Lift", None, n, image_keys=KEYS[:1], camera_size=6, num_envs=1, seed=seed,
                                      max_episode_steps=2)[0]

    hdf5 = write_robomimic(rollout(3, 1), tmp_path / "image.hdf5", env_name="Lift")
    imported = import_dataset(f"robomimic:{hdf5}", tmp_path, image_keys=list(KEYS[:1]))
    half = load_dataset(source_episodes(imported, 1, 2), check_values=False)[0].to_tensordict()
    rendered = rollout(1, 2)
    entries = {k: (v.dtype, tuple(v.shape[1:])) for k, v in rendered.items(True, True)}
    assert {k: (v.dtype, tuple(v.shape[1:])) for k, v in half.items(True, True)} == entries
    assert torch.cat([half, rendered]).batch_size == (half.shape[0] + rendered.shape[0],)


def _flat_keys(state, prefix="") -> list[str]:
    if isinstance(state, dict):
        return [k for key, value in state.items() for k in _flat_keys(value, f"{prefix}{key}.")]
    if hasattr(state, "keys") and hasattr(state, "items") and not isinstance(state, torch.Tensor):
        return [k for key, value in state.items() for k in _flat_keys(value, f"{prefix}{key}.")]
    return [prefix.rstrip(".")]
