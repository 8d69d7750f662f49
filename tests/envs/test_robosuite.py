"""robosuite as a TorchRL env (specs, horizon, seeding, images, ParallelEnv, Collector), the
gymnasium adapter and the task registry, the scripted demonstrators, the robomimic writer."""
from __future__ import annotations

import functools
import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_vfo.envs import ROBOSUITE_TASKS, task_spec

ROBOSUITE_REASON = "robosuite is an optional extra: pip install 'robosuite==1.5.1' (mujoco<3.10)"


@pytest.fixture(scope="module")
def robosuite():
    return pytest.importorskip("robosuite", reason=ROBOSUITE_REASON)


def test_task_registry_needs_no_robosuite():
    dims = {"Lift": 19, "PickPlaceCan": 23, "NutAssemblySquare": 23}
    for task in ROBOSUITE_TASKS:
        spec = task_spec(task)
        assert (spec.obs_dim, spec.action_dim, spec.max_episode_steps, spec.terminates) == (
            dims[task], 7, 400, True)
    assert task_spec("HalfCheetah-v5").obs_dim == 17
    with pytest.raises(ValueError, match="Unknown task"):
        task_spec("NutAssembly")


# ------------------------------------------------------------------------------------ TorchRL env
@pytest.mark.parametrize("task", ROBOSUITE_TASKS)
def test_specs_and_step(robosuite, task):
    from torchrl.envs.utils import check_env_specs

    from torchrl_vfo.envs.robosuite import LOW_DIM_KEYS, RobosuiteEnv

    env = RobosuiteEnv(task)
    check_env_specs(env)
    spec = env.observation_spec
    assert spec["observation"].shape == (task_spec(task).obs_dim,)
    assert all(spec[k].dtype == torch.float32 for k in (*LOW_DIM_KEYS, "observation"))
    assert env.action_spec.shape == (7,)
    assert env.action_spec.space.low.eq(-1).all() and env.action_spec.space.high.eq(1).all()
    td = env.rand_step(env.reset())
    # "observation" is the individual keys concatenated in LOW_DIM_KEYS order
    parts = torch.cat([td["next", k] for k in LOW_DIM_KEYS])
    assert torch.equal(td["next", "observation"], parts)
    assert td["next", "success"].dtype == torch.bool and td["next", "reward"].shape == (1,)
    env.close()


def test_horizon_truncates_success_terminates(robosuite):
    from torchrl_vfo.envs.robosuite import RobosuiteEnv

    env = RobosuiteEnv("Lift", max_episode_steps=6)
    td = env.rollout(20)
    assert td.shape == (6,)
    assert td["next", "truncated"].reshape(-1).tolist() == [False] * 5 + [True]
    assert not td["next", "terminated"].any()
    assert td["next", "done"].reshape(-1).tolist() == [False] * 5 + [True]
    # a success state terminates: the sparse reward and the flags agree
    from torchrl_vfo.envs.robosuite_demos import make_demonstrator

    env = RobosuiteEnv("Lift")
    demo = make_demonstrator(env)
    env.set_seed(1)
    td = env.reset()
    demo.reset(env._env._get_observations(), np.random.default_rng(1))
    for _ in range(200):
        td["action"] = torch.as_tensor(demo(env._env._get_observations()), dtype=torch.float32)
        td = env.step(td)["next"]
        if td["done"]:
            break
    assert td["terminated"] and td["success"] and not td["truncated"] and td["reward"].item() == 1.0


def test_seeding_reproducible_and_private(robosuite):
    from torchrl_vfo.envs.robosuite import RobosuiteEnv

    env = RobosuiteEnv("PickPlaceCan", max_episode_steps=3)

    def first(seed):
        env.set_seed(seed)
        return env.reset()["observation"]

    np.random.seed(123)
    expected = np.random.rand()
    np.random.seed(123)
    a, b, c = first(0), first(0), first(1)
    assert np.random.rand() == expected  # the global numpy stream is untouched
    assert torch.equal(a, b) and not torch.equal(a, c)
    torch.manual_seed(0)
    env.set_seed(5)
    r1 = env.rollout(3)
    torch.manual_seed(0)
    env.set_seed(5)
    r2 = env.rollout(3)
    assert torch.equal(r1["next", "observation"], r2["next", "observation"])


def test_seed_edge_cases(robosuite):
    """``set_seed(None)`` keeps the seeded stream (TorchRL's wrappers' contract); seeds outside
    numpy's [0, 2**32) are taken modulo 2**32, so seeds in range keep their stream."""
    from torchrl_vfo.envs.robosuite import RobosuiteEnv

    env = RobosuiteEnv("Lift", max_episode_steps=3)
    env.set_seed(0)
    a = env.reset()["observation"]
    env.set_seed(0)
    env._set_seed(None)
    assert torch.equal(env.reset()["observation"], a)
    env.set_seed(2**32)  # numpy alone refuses this seed
    b = env.reset()["observation"]
    env._set_seed(0)
    assert torch.equal(env.reset()["observation"], b)
    env._set_seed(-1)  # TorchRL's own seed_generator refuses negative seeds; the env does not
    env.close()


def test_private_rng_is_thread_safe():
    """Two threads swapping numpy's global RNG at once must each keep their own stream and
    leave the caller's alone (TorchRL's AsyncEnvPool steps envs from threads)."""
    import threading

    from torchrl_vfo.envs.robosuite import _private_numpy_rng

    def draws(state, out, n=300):
        for _ in range(n):
            with _private_numpy_rng(state):
                x = np.random.rand()
                for _ in range(20):  # widen the window in which another thread could swap
                    np.random.rand()
                out.append(x)

    reference = []
    draws(np.random.RandomState(0), reference)
    np.random.seed(99)
    expected = np.random.rand()
    np.random.seed(99)
    outs = [[], []]
    threads = [threading.Thread(target=draws, args=(np.random.RandomState(0), outs[i]))
               for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert outs[0] == reference and outs[1] == reference
    assert np.random.rand() == expected


def test_robosuite_own_done_is_a_truncation(robosuite):
    """A robosuite env built without ``ignore_done`` ends at its own horizon: the wrapper reports
    it as a truncation instead of stepping a finished episode (robosuite raises then)."""
    from torchrl_vfo.envs.robosuite import RobosuiteGymEnv, RobosuiteWrapper

    raw = robosuite.make("Lift", robots="Panda", has_renderer=False, has_offscreen_renderer=False,
                         use_camera_obs=False, ignore_done=False, horizon=3)
    env = RobosuiteWrapper(raw, max_episode_steps=5)
    td = env.rollout(10)
    assert td.shape == (3,)
    assert td["next", "truncated"].reshape(-1).tolist() == [False, False, True]
    assert not td["next", "terminated"].any()
    env.close()
    gym_env = RobosuiteGymEnv("Lift", ignore_done=False, horizon=2)
    gym_env.reset(seed=0)
    truncated = [gym_env.step(gym_env.action_space.sample())[3] for _ in range(2)]
    assert truncated == [False, True]
    gym_env.close()


def test_bad_arguments_are_named(robosuite):
    from torchrl_vfo.envs.robosuite import RobosuiteEnv, RobosuiteGymEnv

    with pytest.raises(ValueError, match="Unknown robosuite environment 'Lifts'.*PickPlaceCan"):
        RobosuiteEnv("Lifts")
    with pytest.raises(ValueError, match="Unknown robosuite environment"):
        RobosuiteGymEnv("NutAssembly_")
    with pytest.raises(ValueError, match=r"env_kwargs holds \['robots'\].*RobosuiteEnv\(\.\.\., robots="):
        RobosuiteEnv("Lift", env_kwargs={"robots": "Sawyer"})
    with pytest.raises(TypeError, match=r"\['reward_shaping'\].*env_kwargs"):
        RobosuiteEnv("Lift", reward_shaping=True)
    # the cameras are the image keys: the message names the keyword that exists
    with pytest.raises(ValueError, match=r"\['cameras'\].*RobosuiteEnv\(\.\.\., image_keys="):
        RobosuiteEnv("Lift", env_kwargs={"cameras": ["agentview"]})
    from torchrl_vfo.envs.robosuite import RobosuiteWrapper

    with pytest.raises(TypeError, match="wraps a robosuite environment.*got str 'Lift'.*RobosuiteEnv"):
        RobosuiteWrapper("Lift")
    for bad in ((), "robot0_eef_pos"):
        with pytest.raises(ValueError, match="low_dim_keys must be a non-empty sequence"):
            RobosuiteEnv("Lift", low_dim_keys=bad)
        with pytest.raises(ValueError, match="low_dim_keys must be a non-empty sequence"):
            RobosuiteGymEnv("Lift", low_dim_keys=bad)
    with pytest.raises(ValueError, match="max_episode_steps must be a positive integer, got 0"):
        RobosuiteGymEnv("Lift", max_episode_steps=0)


def test_gym_adapter_passes_gymnasium_checks(robosuite):
    from gymnasium.utils.env_checker import check_env

    from torchrl_vfo.envs.robosuite import RobosuiteGymEnv

    env = RobosuiteGymEnv("Lift", max_episode_steps=5)
    check_env(env, skip_render_check=True)
    env.close()


def test_failed_construction_closes_the_simulation(robosuite, monkeypatch):
    from torchrl_vfo.envs import robosuite as wrapper

    closed = []
    make = wrapper._make_robosuite

    def tracked(*args, **kwargs):
        env = make(*args, **kwargs)
        close = env.close
        env.close = lambda: (closed.append(True), close())
        return env

    monkeypatch.setattr(wrapper, "_make_robosuite", tracked)
    with pytest.raises(KeyError, match="not_an_entry"):
        wrapper.RobosuiteEnv("Lift", low_dim_keys=("not_an_entry",))
    assert closed == [True]


def test_an_episode_does_not_depend_on_which_env_runs_it(robosuite):
    """robosuite draws Lift's cube size from numpy's global RNG when it builds the model: envs
    built at different points of the caller's stream still give the same episodes."""
    from torchrl_vfo.envs.robosuite import RobosuiteGymEnv

    np.random.seed(7)
    first = RobosuiteGymEnv("Lift")
    expected = np.random.rand()
    np.random.seed(7)
    np.random.rand(1000)
    second = RobosuiteGymEnv("Lift")
    np.random.seed(7)
    RobosuiteGymEnv("Lift").close()
    assert np.random.rand() == expected  # building an env leaves the global stream alone
    a, _ = first.reset(seed=0)
    b, _ = second.reset(seed=0)
    np.testing.assert_array_equal(a, b)
    first.close()
    second.close()


def test_images(robosuite):
    from torchrl.envs.utils import check_env_specs

    from torchrl_vfo.envs.robosuite import IMAGE_KEYS, RobosuiteEnv

    env = RobosuiteEnv("Lift", from_pixels=True, image_keys=IMAGE_KEYS)
    check_env_specs(env)
    td = env.reset()
    for key in (*IMAGE_KEYS, "pixels"):
        assert td[key].shape == (84, 84, 3) and td[key].dtype == torch.uint8
    assert torch.equal(td["pixels"], td["agentview_image"])
    assert td["agentview_image"].float().std() > 1  # something was rendered
    with pytest.raises(ValueError, match="_image"):
        RobosuiteEnv("Lift", image_keys=["agentview"])
    # upright: robosuite's default (OpenGL) frames are bottom-up and are flipped; flip_images=False
    # gives them as rendered, and under robosuite's "opencv" convention nothing is flipped
    env.set_seed(0)
    upright = env.reset()["agentview_image"]
    raw_env = RobosuiteEnv("Lift", image_keys=IMAGE_KEYS[:1], flip_images=False)
    raw_env.set_seed(0)
    assert env.flip_images and torch.equal(raw_env.reset()["agentview_image"].flip(0), upright)
    from robosuite import macros

    from torchrl_vfo.envs.robosuite import _flip_images

    convention = macros.IMAGE_CONVENTION
    try:
        macros.IMAGE_CONVENTION = "opencv"
        assert _flip_images(None) is False and _flip_images(True) is True
    finally:
        macros.IMAGE_CONVENTION = convention
    raw_env.close()
    env.close()


def test_transforms_parallel_env_and_collector(robosuite):
    from torchrl.collectors import Collector
    from torchrl.envs import ParallelEnv, RewardSum, StepCounter, TransformedEnv
    from torchrl.envs.utils import check_env_specs

    from torchrl_vfo.envs.robosuite import RobosuiteEnv

    make = functools.partial(RobosuiteEnv, "Lift", max_episode_steps=4)
    env = TransformedEnv(make(), RewardSum())
    env.append_transform(StepCounter())
    check_env_specs(env)
    penv = ParallelEnv(2, make)
    try:
        penv.set_seed(0)
        td = penv.rollout(5, break_when_any_done=False)
        assert td.shape == (2, 5)
        assert td["next", "truncated"][:, 3].all() and not td["next", "terminated"].any()
        assert not torch.equal(td[0]["observation"], td[1]["observation"])  # workers seeded apart
        penv.set_seed(3)
        first = penv.reset()["observation"]
        penv.set_seed(3)
        assert torch.equal(penv.reset()["observation"], first)  # the same seed, the same start states
    finally:
        penv.close()
    collector = Collector(make(), policy=None, frames_per_batch=6, total_frames=12)
    try:
        batches = [b for b in collector]
    finally:
        collector.shutdown()
    assert len(batches) == 2 and batches[0]["next", "observation"].shape == (6, 19)


# ---------------------------------------------------------------------------- gymnasium adapter
def test_gym_adapter_in_the_rollout_builder(robosuite):
    from torchrl_vfo.data.rollout import rollout_episodes
    from torchrl_vfo.envs import make_env, make_gym_factory

    env = make_gym_factory("Lift", max_episode_steps=7)()
    obs, info = env.reset(seed=0)
    assert obs.shape == (19,) and obs.dtype == np.float32 and info["success"] is False
    out = env.step(env.action_space.sample())
    assert len(out) == 5 and out[4]["success"] is False
    assert np.array_equal(env.reset(seed=0)[0], obs)
    env.close()
    data, returns = rollout_episodes("Lift", None, 1, num_envs=1)
    assert data.batch_size == (400,) and bool(data["next", "truncated"][-1])
    assert not data["next", "terminated"].any()
    assert make_env("Lift").rollout(2)["next", "episode_reward"].shape == (2, 1)


# ---------------------------------------------------------------------------------------- demos
def test_scripted_lift_succeeds(robosuite):
    from torchrl_vfo.envs.robosuite_demos import record_demos

    data, summary = record_demos("Lift", 3, seed=0)
    assert summary["successes"] == 3 and summary["attempts"] == 3
    assert data["episode"].unique().tolist() == [0, 1, 2]
    ends = data["next", "done"].reshape(-1).nonzero().reshape(-1)
    assert len(ends) == 3 and data["next", "terminated"][ends].all()
    assert data["next", "reward"].sum() == 3 and data["action"].abs().max() <= 1
    # episodes differ in timing (human-like variation)
    assert len(set(summary["episode_lengths"])) > 1
    # consecutive rows chain: next observation == observation of the next step
    same = data["episode"][1:] == data["episode"][:-1]
    assert torch.equal(data["next", "observation"][:-1][same], data["observation"][1:][same])


def test_a_replay_of_the_recorded_actions_is_the_recorded_episode(robosuite):
    """The demonstrator steps the float32 actions it stores: replaying them from the episode's
    seed gives the recorded observations exactly (privileged baselines learn the actions that
    were applied)."""
    from torchrl_vfo.envs.robosuite import RobosuiteGymEnv
    from torchrl_vfo.envs.robosuite_demos import record_demos

    data, summary = record_demos("PickPlaceCan", 1, seed=0, max_attempts=3)
    env = RobosuiteGymEnv("PickPlaceCan")
    obs, _ = env.reset(seed=summary["attempt_seeds"][0])
    replayed = []
    for action in data["action"].double().numpy():
        obs, *_ = env.step(action)
        replayed.append(obs)
    env.close()
    np.testing.assert_array_equal(np.stack(replayed), data["next", "observation"].numpy())


# ------------------------------------------------------------------------------ robomimic writer
def _synthetic(n_episodes=3, length=5):
    from torchrl_vfo.envs.robosuite import LOW_DIM_KEYS

    sizes = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
    n = n_episodes * length
    td = TensorDict({
        "action": torch.rand(n, 7) * 2 - 1,
        "episode": torch.arange(n_episodes).repeat_interleave(length),
        "step": torch.arange(length).repeat(n_episodes),
        ("next", "reward"): torch.zeros(n, 1),
        ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        ("next", "truncated"): torch.zeros(n, 1, dtype=torch.bool),
    }, [n])
    for key in LOW_DIM_KEYS:
        td[key] = torch.randn(n, sizes[key])
        td["next", key] = torch.randn(n, sizes[key])
    td["observation"] = torch.cat([td[k] for k in LOW_DIM_KEYS], -1)
    td["next", "observation"] = torch.cat([td["next", k] for k in LOW_DIM_KEYS], -1)
    td["next", "terminated"][length - 1] = True  # episode 0 succeeds
    td["next", "reward"][length - 1] = 1.0
    td["next", "truncated"][2 * length - 1:: length] = True  # the others hit the horizon
    td["next", "done"] = td["next", "terminated"] | td["next", "truncated"]
    td["agentview_image"] = torch.randint(0, 255, (n, 8, 8, 3), dtype=torch.uint8)
    return td


def test_robomimic_round_trip(tmp_path):
    h5py = pytest.importorskip("h5py")

    from torchrl_vfo.data.interop import read_robomimic, write_robomimic
    from torchrl_vfo.envs.robosuite import LOW_DIM_KEYS

    data = _synthetic()
    path = write_robomimic(data, tmp_path / "low_dim.hdf5", env_name="Lift", env_kwargs={"control_freq": 20})
    with h5py.File(path, "r") as f:
        assert sorted(f["data"]) == ["demo_0", "demo_1", "demo_2"]
        assert f["data"].attrs["total"] == 15
        assert json.loads(f["data"].attrs["env_args"]) == {
            "env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}}
        demo = f["data/demo_0"]
        assert demo.attrs["num_samples"] == 5
        assert sorted(demo["obs"]) == sorted([*LOW_DIM_KEYS, "agentview_image"])
        assert demo["obs/agentview_image"].dtype == np.uint8 and demo["obs/agentview_image"].shape == (5, 8, 8, 3)
        assert demo["dones"][()].tolist() == [0, 0, 0, 0, 1] and demo["actions"].shape == (5, 7)
    for keys in (None, LOW_DIM_KEYS):  # the default and the explicit robomimic key order agree
        back = read_robomimic(path, obs_keys=keys)
        for key in ("observation", "action", "episode", "step", ("next", "observation"),
                    ("next", "reward"), ("next", "terminated"), ("next", "truncated"), ("next", "done")):
            torch.testing.assert_close(back[key], data[key], msg=str(key))
    with pytest.raises(FileExistsError):
        write_robomimic(data, path)
    with pytest.raises(KeyError, match="action"):
        write_robomimic(data.exclude("action"), tmp_path / "x.hdf5")


def test_robomimic_round_trip_of_demos(robosuite, tmp_path):
    pytest.importorskip("h5py")
    from torchrl_vfo.data.interop import read_robomimic, write_robomimic
    from torchrl_vfo.envs.robosuite_demos import record_demos

    data, _ = record_demos("Lift", 1, seed=3)
    back = read_robomimic(write_robomimic(data, tmp_path / "lift.hdf5", env_name="Lift"))
    torch.testing.assert_close(back["observation"], data["observation"])
    torch.testing.assert_close(back["next", "observation"], data["next", "observation"])
    assert back["next", "terminated"].reshape(-1).tolist() == data["next", "terminated"].reshape(-1).tolist()


# ----------------------------------------------------------------------------- the store recipe
def test_scripted_demos_into_the_store(robosuite, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from torchrl_vfo.data.generation import build_scripted_demos, load_demos, scripted_demos_path
    from torchrl_vfo.data.store import load_dataset

    paths = build_scripted_demos(tmp_path, "Lift", 2, chunk_episodes=1)
    obs, card = load_dataset(paths["observations"])
    act, act_card = load_dataset(paths["actions"], required_keys=("action",))
    assert "action" not in obs.keys() and ("next", "reward") not in obs.keys(True)
    assert card["kind"] == "expert" and act_card["kind"] == "expert_actions"
    assert card["episodes"] == 2 and card["attempt_seeds"] == [0, 100_000] and card["return_mean"] == 1.0
    assert card["env"]["horizon"] == 400 and card["env"]["controller"] == "OSC_POSE"
    assert load_demos(paths)["action"].shape == (len(obs), 7)
    assert build_scripted_demos(tmp_path, "Lift", 2, chunk_episodes=1) == paths  # cached
    # the recipe wires the same builder (reusing the cache) and writes robomimic's HDF5
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, str(root / "recipes" / "robosuite_demos.py"), "tasks=[Lift]", "episodes=2",
         "chunk_episodes=1", f"root={tmp_path}", "robomimic_hdf5=true", f"hydra.run.dir={tmp_path / 'hydra'}"],
        capture_output=True, text=True, check=True, timeout=300,
    ).stdout.strip().splitlines()
    assert out[-1].startswith("Lift: 2 demonstrations from 2 attempts")
    hdf5 = scripted_demos_path(tmp_path, "Lift", 2) / "demo.hdf5"
    # robomimic builds the env from the file: create_env(env_name=..., **env_kwargs) -> robosuite.make
    import h5py

    with h5py.File(hdf5, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        assert json.loads(f["data"].attrs["torchrl_vfo_card"])["episodes"] == 2
    env = robosuite.make(env_args["env_name"], **env_args["env_kwargs"])
    env.reset()
    obs, *_ = env.step(np.zeros(7))
    assert obs["robot0_eef_pos"].shape == (3,)
    env.close()
