"""recipes/validation.py: every recipe's config is checked before any work, each error naming
the key, its value and what is allowed."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "recipes"))
import validation  # noqa: E402


def cfg_with(name, *overrides):
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        return compose(name, overrides=list(overrides))


CHECKS = {
    "vfo_offline": validation.check_vfo_offline,
    "benchmark": validation.check_benchmark,
    "sibench": validation.check_sibench,
    "train_expert": validation.check_train_expert,
}


@pytest.mark.parametrize("name", list(CHECKS))
def test_the_default_configs_are_valid(name):
    CHECKS[name](cfg_with(name))


# (recipe, override, the key=value the error must show, what it must say is allowed)
BAD = [
    ("vfo_offline", "checkpoint.every=0", "checkpoint.every=0", "an integer >= 1"),
    ("vfo_offline", "eval.every=0", "eval.every=0", "an integer >= 1"),
    ("vfo_offline", "logger.log_every=0", "logger.log_every=0", "an integer >= 1"),
    ("vfo_offline", "logger.log_every=-3", "logger.log_every=-3", "an integer >= 1"),
    ("vfo_offline", "eval.episodes=-1", "eval.episodes=-1", "an integer >= 1"),
    ("vfo_offline", "eval.exploration=greedy", "eval.exploration='greedy'", "one of 'random', 'deterministic'"),
    ("vfo_offline", "eval.final_episodes=0", "eval.final_episodes=0", "an integer >= 1"),
    ("vfo_offline", "network.num_cells=[]", "network.num_cells=[]", "a non-empty list of integers >= 1"),
    ("vfo_offline", "network.num_cells=[16,0]", "network.num_cells=[16, 0]", "a non-empty list of integers >= 1"),
    ("vfo_offline", "optim.steps=abc", "optim.steps='abc'", "an integer >= 1"),
    ("vfo_offline", "optim.steps=1.5", "optim.steps=1.5", "an integer >= 1"),
    ("vfo_offline", "optim.steps=true", "optim.steps=True", "an integer >= 1"),
    ("vfo_offline", "optim.lr=0", "optim.lr=0", "a finite number > 0"),
    ("vfo_offline", "optim.batch_size=0", "optim.batch_size=0", "an integer >= 1"),
    ("vfo_offline", "optim.actor_ema=1.0", "optim.actor_ema=1.0", "a finite number > 0 and < 1, or null"),
    ("vfo_offline", "loss.reward=gail", "loss.reward='gail'", "one of 'bin', 'disc', 'env'"),
    ("vfo_offline", "loss.alpha=1.5", "loss.alpha=1.5", "a finite number >= 0 and <= 1"),
    ("vfo_offline", "loss.gamma=1.0", "loss.gamma=1.0", "a finite number >= 0 and < 1"),
    ("vfo_offline", "loss.temperature=nan", "loss.temperature=nan", "a finite number > 0"),
    ("vfo_offline", "loss.target_update_interval=0", "loss.target_update_interval=0", "an integer >= 1"),
    ("vfo_offline", "loss.weight_normalization=softmax", "loss.weight_normalization='softmax'", "'batch_mean'"),
    ("vfo_offline", "network.head=gaussian", "network.head='gaussian'", "one of 'discrete', 'tanh_normal'"),
    ("vfo_offline", "network.encoder=cnn", "network.encoder='cnn'", "one of 'none', 'multiscale'"),
    ("vfo_offline", "data.storage=disk", "data.storage='disk'", "one of 'tensor', 'memmap', 'inplace'"),
    ("vfo_offline", "data.bc_head=foo", "data.bc_head='foo'", "one of 'discrete', 'tanh_normal'"),
    ("vfo_offline", "data.bc_demos=100", "data.bc_demos=100", "at most data.expert_episodes=50"),
    ("vfo_offline", "env.task=Pong-v5", "env.task='Pong-v5'", "a known task, one of 'HalfCheetah-v5'"),
    ("vfo_offline", "logger.backend=mlflow", "logger.backend='mlflow'", "one of 'csv', 'wandb', 'tensorboard'"),
    ("vfo_offline", "threads=-1", "threads=-1", "an integer >= 0"),
    ("vfo_offline", "resume=maybe", "resume='maybe'", "true or false"),
    ("benchmark", "checkpoint.every=0", "checkpoint.every=0", "an integer >= 1"),
    ("benchmark", "eval.every=0", "eval.every=0", "an integer >= 1"),
    ("benchmark", "eval.exploration=greedy", "eval.exploration='greedy'", "one of 'random', 'deterministic'"),
    ("benchmark", "eval.final_episodes=0", "eval.final_episodes=0", "an integer >= 1"),
    ("benchmark", "network.num_cells=[]", "network.num_cells=[]", "a non-empty list"),
    ("benchmark", "optim.steps=abc", "optim.steps='abc'", "an integer >= 1"),
    ("benchmark", "algorithm=gail", "algorithm='gail'", "one of the benchmark's algorithms"),
    ("benchmark", "data=d4rl", "data='d4rl'", "one of 'sibench', 'bimodal'"),
    ("benchmark", "loss.alpha=-0.1", "loss.alpha=-0.1", "a finite number >= 0 and <= 1, or null"),
    ("benchmark", "algorithm=bco bco.pretrain_steps=30000", "bco.pretrain_steps=30000", "never trained"),
    ("sibench", "ladder.head=foo", "ladder.head='foo'", "one of 'discrete', 'tanh_normal'"),
    ("sibench", "ladder.levels=[]", "ladder.levels=[]", "a non-empty list of integers >= 1"),
    ("sibench", "ladder.levels=[1,500]", "ladder.levels=[1, 500]", "exceed demos.episodes=100"),
    ("sibench", "ladder.seeds=[]", "ladder.seeds=[]", "a non-empty list of integers >= 0"),
    ("sibench", "ladder.exploration=greedy", "ladder.exploration='greedy'", "one of 'random', 'deterministic'"),
    ("sibench", "bimodal.points=1", "bimodal.points=1", "an integer >= 2"),
    ("sibench", "chunk_episodes=0", "chunk_episodes=0", "an integer >= 1"),
    ("sibench", "num_envs=abc", "num_envs='abc'", "an integer >= 1"),
    ("sibench", "task=Pong-v5", "task='Pong-v5'", "'all', or a list of them"),
    ("sibench", "figure=out.pdf", "figure='out.pdf'", "a path ending in .png"),
    ("train_expert", "collector.total_frames=0", "collector.total_frames=0", "an integer >= 1"),
    ("train_expert", "eval.every_frames=0", "eval.every_frames=0", "an integer >= 1"),
    ("train_expert", "eval.final_episodes=0", "eval.final_episodes=0", "an integer >= 1"),
    ("train_expert", "network.num_cells=[]", "network.num_cells=[]", "a non-empty list"),
    ("train_expert", "optim.lr=abc", "optim.lr='abc'", "a finite number > 0"),
    ("train_expert", "loss.target_update_polyak=1.0", "loss.target_update_polyak=1.0", "< 1"),
    ("train_expert", "threads=-2", "threads=-2", "an integer >= 0"),
    ("train_expert", "checkpoint.every_frames=0", "checkpoint.every_frames=0", "an integer >= 1"),
    ("train_expert", "eval.exploration=greedy", "eval.exploration='greedy'", "one of 'random', 'deterministic'"),
    ("train_expert", "resume=maybe", "resume='maybe'", "true or false"),
    ("train_expert", "collector.init_random_frames=200000", "collector.init_random_frames=200000",
     "fewer than collector.total_frames=120000"),
    ("train_expert", "collector.total_frames=125000", "collector.total_frames=125000",
     "a multiple of checkpoint.every_frames=10000"),
    ("train_expert", "eval.final_seed=10002", "eval.final_seed=10002", "overlap the training evaluations' seeds"),
    ("train_expert", "eval.final_seed=30010", "eval.final_seed=30010", "overlap the validation episodes' seeds"),
    ("train_expert", "eval.validation_seed=10004", "eval.validation_seed=10004",
     "overlap the training evaluations' seeds 10000..10004"),
    ("train_expert", "checkpoint.candidates=0", "checkpoint.candidates=0", "an integer >= 1"),
    ("train_expert", "output.policy=median", "output.policy='median'", "one of 'best', 'last', 'validated'"),
    ("vfo_offline", "loss.alpha=0", "loss.alpha=0.0", "expected 0 < alpha < 1"),
    ("vfo_offline", "loss.alpha=1", "loss.alpha=1.0", "expected 0 < alpha < 1"),
    ("vfo_offline", "optim.batch_size=1", "optim.batch_size=1", "expected at least one of each"),
]


def test_a_kernel_width_of_zero_is_the_plain_head():
    validation.check_vfo_offline(cfg_with("vfo_offline", "network.kernel_width=0"))


@pytest.mark.parametrize("name,override,shown,allowed", BAD, ids=[f"{b[0]}:{b[1]}" for b in BAD])
def test_a_bad_setting_is_refused_naming_key_value_and_allowed(name, override, shown, allowed):
    with pytest.raises(validation.ConfigError) as err:
        CHECKS[name](cfg_with(name, *override.split()))
    message = str(err.value)
    line = next((ln for ln in message.splitlines() if shown in ln), None)
    assert line is not None, message
    assert allowed in line, message


def test_every_bad_setting_is_reported_at_once():
    with pytest.raises(validation.ConfigError, match=r"\(3 settings\)") as err:
        validation.check_vfo_offline(cfg_with("vfo_offline", "checkpoint.every=0", "eval.every=0", "optim.steps=abc"))
    assert all(k in str(err.value) for k in ("checkpoint.every=0", "eval.every=0", "optim.steps='abc'"))


def test_the_allowed_values_are_the_librarys():
    """The schema's choices are those the library accepts (no list drifts from the code)."""
    from torchrl_vfo.data.rollout import _EXPLORATION
    from torchrl_vfo.objectives.common import WEIGHT_NORMALIZATIONS

    assert set(validation.EXPLORATIONS) == set(_EXPLORATION)
    assert set(validation.WEIGHT_NORMALIZATIONS) == set(WEIGHT_NORMALIZATIONS)


def test_wrong_observation_width_is_refused_naming_the_dataset():
    import torch
    from tensordict import TensorDict

    good = TensorDict({"observation": torch.zeros(4, 17), ("next", "observation"): torch.zeros(4, 17)}, [4])
    bad = TensorDict({"observation": torch.zeros(4, 11), ("next", "observation"): torch.zeros(4, 11)}, [4])
    validation.check_observation_width({"expert": good, "background": good}, "HalfCheetah-v5", 17)
    with pytest.raises(validation.ConfigError, match=r"HalfCheetah-v5 observations are 17 wide, but the "
                                                     r"background dataset: 'observation' is 11 wide"):
        validation.check_observation_width({"expert": good, "background": bad}, "HalfCheetah-v5", 17)


# the recipes run the checks before any work: nothing is built, written or trained
RECIPE_RUNS = [
    ("vfo_offline.py", ["checkpoint.every=0"], "checkpoint.every=0"),
    ("vfo_offline.py", ["eval.exploration=greedy"], "eval.exploration='greedy'"),
    ("benchmark.py", ["eval.final_episodes=0"], "eval.final_episodes=0"),
    ("sibench.py", ["ladder.head=foo"], "ladder.head='foo'"),
    ("train_expert.py", ["network.num_cells=[]"], "network.num_cells=[]"),
]


@pytest.mark.parametrize("script,overrides,shown", RECIPE_RUNS, ids=[r[0] + ":" + r[2] for r in RECIPE_RUNS])
def test_the_recipes_refuse_before_any_work(tmp_path, script, overrides, shown):
    data, out = tmp_path / "data", tmp_path / "out"
    where = {"vfo_offline.py": [f"data.root={data}", f"output_dir={out}"],
             "benchmark.py": [f"root={data}", f"results_dir={out}"],
             "sibench.py": [f"root={data}", f"hydra.run.dir={tmp_path / 'hydra'}"],
             "train_expert.py": [f"output.dir={out}", f"hydra.run.dir={tmp_path / 'hydra'}"]}[script]
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / script), *where, *overrides],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode != 0
    assert re.search(re.escape(shown) + ": expected", proc.stderr), proc.stderr[-2000:]
    assert not data.exists()
    assert not out.exists() or {p.name for p in out.iterdir()} <= {".hydra", "hydra", "vfo_offline.log"}  # Hydra's own


def test_resuming_without_the_weight_average_says_it_is_dropped(tmp_path):
    import utils
    from omegaconf import OmegaConf

    previous = cfg_with("vfo_offline", "optim.actor_ema=0.999")
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(previous, resolve=True))
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    with pytest.warns(UserWarning, match=r"optim.actor_ema=0.999: resumed without it"):
        utils.check_resumable(cfg_with("vfo_offline"), tmp_path / "config.yaml")
