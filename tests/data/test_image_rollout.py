"""Image rollouts of the robosuite tasks (torchrl_vfo.data.image_rollout): the TED layout plus
uint8 camera images, the seeding contract, next-image alignment, the dataset store, the
scripted demonstrations and the SIBench builders with cameras.

Rendering costs ~150 ms per step on a CPU, so every rollout here is 1-2 episodes of 3 steps."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_vfo.data import rollout_episodes, rollout_image_episodes
from torchrl_vfo.data.image_rollout import check_image_keys, image_rollout, image_settings
from torchrl_vfo.data.store import load_dataset, save_dataset
from torchrl_vfo.envs.robosuite import IMAGE_KEYS, LOW_DIM_KEYS, image_tag

ROBOSUITE_REASON = "robosuite is an optional extra: pip install 'robosuite==1.5.1' (mujoco<3.10)"
HORIZON = 3
LOW_DIM_ENTRIES = {"observation", "action", "episode", "step", ("next", "observation"), ("next", "reward"),
                   ("next", "done"), ("next", "terminated"), ("next", "truncated")}
IMAGE_ENTRIES = {*IMAGE_KEYS, *(("next", k) for k in IMAGE_KEYS)}


@pytest.fixture(scope="module")
def rendering():
    """Skips the module's rendering tests where robosuite or offscreen rendering is missing."""
    pytest.importorskip("robosuite", reason=ROBOSUITE_REASON)
    from torchrl_vfo.envs.robosuite import RobosuiteGymEnv

    try:
        env = RobosuiteGymEnv("Lift", image_keys=IMAGE_KEYS[:1], max_episode_steps=1)
        env.reset(seed=0)
        env.close()
    except Exception as err:  # noqa: BLE001 - any failure to render means no offscreen GL here
        pytest.skip(f"offscreen rendering is unavailable (MUJOCO_GL=egl needs libEGL, e.g. Debian "
                    f"libegl1 libegl-mesa0; or MUJOCO_GL=osmesa with libosmesa6): {type(err).__name__}: {err}")


def _act(obs: torch.Tensor, agentview: torch.Tensor) -> torch.Tensor:
    """A deterministic policy of the state and of the image (it moves the arm, so that the
    images change from step to step)."""
    action = torch.zeros(obs.shape[0], 7)
    action[:, 0] = torch.tanh(10 * obs[:, 0])
    action[:, 1] = agentview.float().mean((1, 2, 3)) / 255 - 0.5
    action[:, 2] = 0.8
    action[:, 6] = 1.0
    return action


class _Recorder:
    """A callable policy that remembers what it was given."""

    def __init__(self):
        self.seen = []

    def __call__(self, td):
        self.seen.append({k: (v.dtype, tuple(v.shape)) for k, v in td.items()})
        return _act(td["observation"], td["agentview_image"])


@pytest.fixture(scope="module")
def rollouts(rendering):
    module = TensorDictModule(_act, in_keys=["observation", "agentview_image"], out_keys=["action"])
    kw = {"max_episode_steps": HORIZON, "exploration": "deterministic"}
    two_envs = rollout_image_episodes("Lift", module, 2, num_envs=2, seed=0, progress=True, **kw)
    recorder = _Recorder()
    one_env = rollout_image_episodes("Lift", recorder, 2, num_envs=1, seed=0, **kw)
    seed_one = rollout_image_episodes("Lift", recorder, 1, num_envs=1, seed=1, **kw)
    return {"two_envs": two_envs, "one_env": one_env, "seed_one": seed_one, "seen": recorder.seen}


def test_layout_dtypes_and_shapes(rollouts):
    data, returns = rollouts["two_envs"]
    assert set(data.keys(True, True)) == LOW_DIM_ENTRIES | IMAGE_ENTRIES
    assert data.batch_size == (2 * HORIZON,) and returns.shape == (2,)
    for key in IMAGE_ENTRIES:
        assert data[key].dtype == torch.uint8 and data[key].shape == (2 * HORIZON, 84, 84, 3)
        assert data[key].float().std() > 1  # something was rendered
    assert data["observation"].dtype == data["action"].dtype == torch.float32
    assert data["observation"].shape == (2 * HORIZON, 19)
    assert data["step"].tolist() == [0, 1, 2, 0, 1, 2] and data["episode"].tolist() == [0, 0, 0, 1, 1, 1]
    assert data["next", "truncated"].reshape(-1).tolist() == [False, False, True] * 2
    assert not data["next", "terminated"].any()
    np.testing.assert_allclose(returns, [0.0, 0.0])


def test_next_images_are_the_following_steps_images(rollouts):
    data, _ = rollouts["two_envs"]
    for ep in range(2):
        rows = data[data["episode"] == ep]
        for key in (*IMAGE_KEYS, "observation"):
            assert torch.equal(rows["next", key][:-1], rows[key][1:]), key
        for key in IMAGE_KEYS:  # the arm moved: consecutive images differ, so the check has teeth
            assert not torch.equal(rows[key][0], rows["next", key][0]), key


def test_seeding_contract(rollouts):
    from torchrl_vfo.envs.robosuite import RobosuiteGymEnv

    two_envs, _ = rollouts["two_envs"]
    one_env, _ = rollouts["one_env"]
    # independent of num_envs (and a TorchRL module acts as the equivalent callable does)
    assert (two_envs == one_env).all()
    # episode i is reset with seed + i
    seed_one, _ = rollouts["seed_one"]
    assert (two_envs[two_envs["episode"] == 1].exclude("episode") == seed_one.exclude("episode")).all()
    assert not torch.equal(two_envs["observation"][0], seed_one["observation"][0])
    # rendering leaves the simulation alone: replaying the actions without cameras gives the states
    env = RobosuiteGymEnv("Lift", max_episode_steps=HORIZON)
    obs, _ = env.reset(seed=1)
    states = [obs]
    for action in seed_one["action"].numpy():
        states.append(env.step(action)[0])
    env.close()
    np.testing.assert_array_equal(np.stack(states[:-1]), seed_one["observation"].numpy())
    np.testing.assert_array_equal(np.stack(states[1:]), seed_one["next", "observation"].numpy())


def test_the_policy_gets_the_observation_and_the_images(rollouts):
    seen = rollouts["seen"]
    assert len(seen) == 3 * HORIZON  # one call per step of the one-env rollouts
    first = seen[0]
    assert first["observation"] == (torch.float32, (1, 19))
    assert all(first[k] == (torch.uint8, (1, 84, 84, 3)) for k in IMAGE_KEYS)


def test_images_match_the_torchrl_env(rendering):
    from torchrl_vfo.envs.robosuite import RobosuiteEnv, RobosuiteGymEnv

    gym_env = RobosuiteGymEnv("Lift", image_keys=IMAGE_KEYS)
    _, info = gym_env.reset(seed=3)
    env = RobosuiteEnv("Lift", image_keys=IMAGE_KEYS)
    env.set_seed(3)
    td = env.reset()
    for key in IMAGE_KEYS:  # the same upright images as RobosuiteEnv's (robomimic's orientation)
        assert torch.equal(torch.from_numpy(info["images"][key]), td[key])
    gym_env.close()
    env.close()


def test_store_round_trip_keeps_uint8_on_disk(rollouts, tmp_path):
    data, returns = rollouts["two_envs"]
    path = save_dataset(data, tmp_path / "images", {"episode_returns": returns.tolist()})
    back, card = load_dataset(path)
    assert (back == data).all()
    for key in IMAGE_ENTRIES:
        assert back[key].dtype == torch.uint8 and card["entries"][str(key)]["dtype"] == "torch.uint8"
    files = {rel: entry["bytes"] for rel, entry in card["files"].items() if rel.endswith(".memmap")}
    image_bytes = len(data) * 84 * 84 * 3
    assert files["agentview_image.memmap"] == files["next/robot0_eye_in_hand_image.memmap"] == image_bytes
    total = sum(p.stat().st_size for p in (path / "data").rglob("*.memmap"))
    assert total == sum(v.numel() * v.element_size() for v in data.values(True, True))
    assert total < 1.05 * 4 * image_bytes  # the images at one byte per value (float32 would be 4x)


def test_errors(rendering, monkeypatch):
    with pytest.raises(ValueError, match="num_episodes must be positive"):
        rollout_image_episodes("Lift", None, 0)
    with pytest.raises(ValueError, match="robosuite task"):
        rollout_image_episodes("Hopper-v5", None, 1)
    with pytest.raises(ValueError, match="_image"):
        rollout_image_episodes("Lift", None, 1, image_keys=["agentview"])
    with pytest.raises(ValueError, match="repeat"):
        check_image_keys(["agentview_image", "agentview_image"])
    with pytest.raises(ValueError, match="at least one"):
        check_image_keys([])
    with pytest.raises(ValueError, match=r"Unknown camera image key\(s\) \['sideview_image'\] for PickPlaceCan") as err:
        rollout_image_episodes("PickPlaceCan", None, 1, image_keys=["sideview_image"], max_episode_steps=1)
    assert "agentview_image" in str(err.value)  # the cameras it has
    monkeypatch.setattr("torchrl_vfo.envs.robosuite._has_robosuite", False)
    with pytest.raises(ImportError, match="robosuite is not installed"):
        rollout_image_episodes("Lift", None, 1)


def test_low_dim_rollouts_are_unchanged():
    """The shared stepping loop without cameras: no image entry, the layout it always had."""
    data, _ = rollout_episodes("Hopper-v5", None, 1, seed=0)
    assert set(data.keys(True, True)) == LOW_DIM_ENTRIES
    assert image_rollout(()) is None and image_settings(()) == {} and image_tag(()) == ""


# ------------------------------------------------------------------ scripted demonstrations
def test_scripted_demos_with_images(rendering):
    from torchrl_vfo.envs.robosuite import RobosuiteGymEnv
    from torchrl_vfo.envs.robosuite_demos import record_demos

    env = RobosuiteGymEnv("Lift", image_keys=IMAGE_KEYS, max_episode_steps=HORIZON)
    kw = {"seed": 4, "only_successful": False, "max_attempts": 1}
    data, _ = record_demos("Lift", 1, env=env, **kw)
    with pytest.raises(ValueError, match="renders"):
        record_demos("Lift", 1, env=env, image_keys=IMAGE_KEYS[:1], **kw)
    env.close()
    for key in IMAGE_KEYS:
        assert data[key].dtype == torch.uint8 and data[key].shape == (HORIZON, 84, 84, 3)
        assert torch.equal(data["next", key][:-1], data[key][1:])
    assert data["next", "success"].dtype == torch.bool  # kept, as without images
    plain_env = RobosuiteGymEnv("Lift", max_episode_steps=HORIZON)
    plain, _ = record_demos("Lift", 1, env=plain_env, **kw)
    plain_env.close()
    # the demonstrator reads the state only: the episode is the one recorded without cameras
    assert set(data.keys(True, True)) == set(plain.keys(True, True)) | IMAGE_ENTRIES
    assert (data.exclude(*IMAGE_ENTRIES) == plain).all()


# ------------------------------------------------------------------------- SIBench builders
@pytest.fixture
def short_lift(monkeypatch):
    """Lift with a 3-step horizon, so that the builders' failing episodes render 3 frames."""
    from torchrl_vfo.envs import robosuite as rs

    monkeypatch.setitem(rs._TASKS, "Lift", rs.RobosuiteTask("Lift", "lift", object_dim=10, horizon=HORIZON))


def test_sibench_builds_image_datasets_apart(rendering, short_lift, tmp_path):
    from torchrl_vfo.data.generation import EXPERT_KEYS
    from torchrl_vfo.data.sibench import build_bimodal, build_ladder, build_rollouts

    kw = {"num_envs": 1, "chunk_episodes": 1, "image_keys": IMAGE_KEYS}
    rows = build_bimodal(tmp_path, "Lift", [0.0, 0.5, 1.0], 2, **kw)
    tag = image_tag(IMAGE_KEYS)
    assert [r["path"].endswith(f"_n2_s0{tag}") for r in rows] == [True] * 3
    half, card = load_dataset(rows[1]["path"])
    assert card["expert_episodes"] == 1 and card["image_keys"] == list(IMAGE_KEYS) and card["image_size"] == 84
    assert set(half.keys(True, True)) == LOW_DIM_ENTRIES | IMAGE_ENTRIES
    assert all(half[k].dtype == torch.uint8 for k in IMAGE_ENTRIES)
    expert, expert_card = load_dataset(tmp_path / "Lift" / f"rollouts_expert_n2_s0{tag}")
    assert expert_card["source_policy"].startswith("scripted demonstrator") and expert[IMAGE_KEYS[0]].dtype == torch.uint8
    assert not (tmp_path / "Lift" / "rollouts_random_n2_s0").exists()  # the low-dim datasets are apart

    # a ladder rung from (here: failed, 3-step) demonstrations with images
    demos = {"observations": tmp_path / "demos" / "observations", "actions": tmp_path / "demos" / "actions"}
    card = {"episodes": 2, "episode_returns": expert_card["episode_returns"], "return_mean": 0.0}
    save_dataset(expert.select(*EXPERT_KEYS, *IMAGE_ENTRIES).to_tensordict(), demos["observations"], card)
    save_dataset(expert.select("action", "episode", "step", ("next", "reward")).to_tensordict(),
                 demos["actions"], card)
    ladder = build_ladder(tmp_path, "Lift", demos, [1], 1, bc_steps=2, num_cells=(8,), **kw)
    background, bg_card = load_dataset(ladder[0]["path"], required_keys=("action",))
    assert ladder[0]["path"].endswith(f"background_bc1_discrete_n1_s0{tag}") and bg_card["image_keys"] == list(IMAGE_KEYS)
    assert background[("next", IMAGE_KEYS[1])].dtype == torch.uint8 and len(background) == HORIZON
    assert (tmp_path / "Lift" / f"ladder_s0{tag}.json").exists()
    with pytest.raises(ValueError, match="robosuite tasks"):
        build_rollouts(tmp_path, "Hopper-v5", "random", 1, image_keys=IMAGE_KEYS)


def test_rollout_into_a_sharded_build_keeps_uint8(rendering, tmp_path):
    from torchrl_vfo.data.generation import rollout_into
    from torchrl_vfo.data.store import ShardedBuild

    build = ShardedBuild(tmp_path / "ds", {"episodes": 2})
    rollout = functools.partial(image_rollout(IMAGE_KEYS[:1]), max_episode_steps=2)
    returns = rollout_into(build, "Lift", None, 2, seed=0, exploration="random", num_envs=1,
                           chunk_episodes=1, rollout=rollout)
    data, card = load_dataset(build.finalize({"episode_returns": returns}))
    assert data["agentview_image"].dtype == torch.uint8 and data["episode"].tolist() == [0, 0, 1, 1]
    assert card["files"]["agentview_image.memmap"]["bytes"] == 4 * 84 * 84 * 3
    assert LOW_DIM_KEYS[0] not in data.keys()  # the rollout layout: the flat observation only
