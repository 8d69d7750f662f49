"""Interop: Minari export/import round trips, D4RL memmaps and HDF5, robomimic HDF5, import cache."""
from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from conftest import plant_pickle
from tensordict import TensorDict

from torchrl_vfo.data.interop import (
    episode_returns,
    import_dataset,
    parse_source,
    read_d4rl,
    read_minari,
    read_robomimic,
    split_expert_dataset,
    ted_from_arrays,
    write_minari,
)
from torchrl_vfo.data.rollout import rollout_episodes
from torchrl_vfo.data.store import DatasetError, load_dataset


@pytest.fixture(scope="module")
def hopper_data():
    data, returns = rollout_episodes("Hopper-v5", None, 4, num_envs=2, seed=3)
    return data, returns


def test_ted_from_arrays_numbers_episodes_and_steps():
    o = np.arange(10, dtype=np.float64).reshape(5, 2)
    td = ted_from_arrays(o, np.zeros((5, 1)), np.arange(5), [0, 1, 0, 0, 0], [0, 0, 0, 1, 0], o + 1)
    assert td["episode"].tolist() == [0, 0, 1, 1, 2] and td["step"].tolist() == [0, 1, 0, 1, 0]
    assert td["observation"].dtype == torch.float32 and td["next", "done"].squeeze(-1).tolist() == [0, 1, 0, 1, 0]
    assert episode_returns(td) == [1.0, 5.0, 4.0]
    with pytest.raises(DatasetError, match="'action' has 4 rows, expected 5"):
        ted_from_arrays(o, np.zeros((4, 1)), np.arange(5), [0] * 5, [0] * 5, o)
    with pytest.raises(DatasetError, match="no transitions"):
        ted_from_arrays(np.zeros((0, 2)), None, [], [], [], np.zeros((0, 2)))


def test_minari_round_trip(tmp_path, hopper_data):
    data, returns = hopper_data
    write_minari(data, "torchrl_vfo/hopper/test-v0", task="Hopper-v5", minari_root=tmp_path)
    back = read_minari("torchrl_vfo/hopper/test-v0", minari_root=tmp_path)
    assert back.batch_size == data.batch_size
    for key in ("observation", "action", "episode", "step", ("next", "observation"), ("next", "reward"),
                ("next", "terminated"), ("next", "truncated"), ("next", "done")):
        torch.testing.assert_close(back[key], data[key], msg=str(key))
    np.testing.assert_allclose(episode_returns(back), returns, rtol=1e-5)
    with pytest.raises(DatasetError, match="cannot be loaded locally"):
        read_minari("torchrl_vfo/hopper/missing-v0", minari_root=tmp_path)
    with pytest.raises(KeyError, match="Minari datasets need actions"):
        write_minari(data.exclude("action"), "torchrl_vfo/hopper/noact-v0", task="Hopper-v5", minari_root=tmp_path)


def _torchrl_d4rl_layout(data):
    """What TorchRL's D4RLExperienceReplay stores: root-level and next copies, next obs zeroed on done."""
    td = data.exclude("episode", "step").clone()
    td["next", "observation"][td["next", "done"].squeeze(-1)] = 0
    for key in ("reward", "done", "terminated", "truncated"):
        td[key] = td["next", key].clone()
    return td


def test_d4rl_torchrl_memmap(tmp_path):
    data, _ = rollout_episodes("HalfCheetah-v5", None, 2, num_envs=2, seed=1)  # both truncated at 1000
    _torchrl_d4rl_layout(data).memmap(tmp_path / "halfcheetah-random-v2")
    back = read_d4rl("halfcheetah-random-v2", root=tmp_path)
    keep = ~data["next", "truncated"].squeeze(-1)
    assert back.batch_size[0] == 1998  # the two truncated rows, whose next state is lost, are dropped
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        torch.testing.assert_close(back[key], data[key][keep])
    assert back["episode"].tolist() == data["episode"][keep].tolist()
    assert read_d4rl(tmp_path / "halfcheetah-random-v2").batch_size == back.batch_size
    with pytest.raises(DatasetError, match="not found locally"):
        read_d4rl("hopper-expert-v2", root=tmp_path)


def test_d4rl_hdf5_with_and_without_next_observations(tmp_path, hopper_data):
    data, _ = hopper_data
    flat = {
        "observations": data["observation"].double().numpy(),
        "actions": data["action"].numpy(),
        "rewards": data["next", "reward"].squeeze(-1).numpy(),
        "terminals": data["next", "terminated"].squeeze(-1).numpy(),
        "timeouts": data["next", "truncated"].squeeze(-1).numpy(),
    }
    for name, extra in (("full", {"next_observations": data["next", "observation"].numpy()}), ("old", {})):
        with h5py.File(tmp_path / f"{name}.hdf5", "w") as f:
            for k, v in {**flat, **extra}.items():
                f[k] = v
    full = read_d4rl(tmp_path / "full.hdf5")
    for key in ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "terminated")):
        torch.testing.assert_close(full[key], data[key])
    old = read_d4rl(tmp_path / "old.hdf5")
    assert old.batch_size == full.batch_size  # Hopper episodes terminate: nothing to drop
    not_end = ~data["next", "done"].squeeze(-1)
    torch.testing.assert_close(old["next", "observation"][not_end], data["next", "observation"][not_end])
    with h5py.File(tmp_path / "bad.hdf5", "w") as f:
        f["observations"] = flat["observations"]
    with pytest.raises(DatasetError, match=r"lacks \['actions', 'rewards', 'terminals'\]"):
        read_d4rl(tmp_path / "bad.hdf5")


def _write_robomimic(path, episodes):
    with h5py.File(path, "w") as f:
        for i, (pos, vel, act, rew, dones) in enumerate(episodes):
            g = f.create_group(f"data/demo_{i}")
            g["obs/robot0_eef_pos"], g["obs/object"] = pos[:-1], vel[:-1]
            g["next_obs/robot0_eef_pos"], g["next_obs/object"] = pos[1:], vel[1:]
            g["obs/agentview_image"] = np.zeros((len(act), 4, 4, 3), np.uint8)  # not low-dim: skipped
            g["actions"], g["rewards"], g["dones"] = act, rew, dones


def test_robomimic_hdf5(tmp_path):
    rng = np.random.default_rng(0)
    eps = []
    for t, success in ((5, True), (3, False)):
        eps.append((rng.normal(size=(t + 1, 3)), rng.normal(size=(t + 1, 2)), rng.uniform(-1, 1, (t, 7)),
                    np.r_[np.zeros(t - 1), float(success)], np.r_[np.zeros(t - 1), int(success)]))
    # demo order is numeric (demo_10 after demo_2), written here as 0, 1
    _write_robomimic(tmp_path / "demo.hdf5", eps)
    td = read_robomimic(tmp_path / "demo.hdf5")
    assert td.batch_size[0] == 8 and td["observation"].shape[-1] == 5  # object (2) + eef_pos (3), sorted
    np.testing.assert_allclose(td["observation"][:5].numpy(), np.c_[eps[0][1][:-1], eps[0][0][:-1]], rtol=1e-6)
    np.testing.assert_allclose(td["next", "observation"][5:].numpy(), np.c_[eps[1][1][1:], eps[1][0][1:]], rtol=1e-6)
    assert td["next", "terminated"].squeeze(-1).tolist() == [0, 0, 0, 0, 1, 0, 0, 0]
    assert td["next", "truncated"].squeeze(-1).tolist() == [0, 0, 0, 0, 0, 0, 0, 1]
    assert episode_returns(td) == [1.0, 0.0] and td["action"].shape == (8, 7)
    only = read_robomimic(tmp_path / "demo.hdf5", obs_keys=["robot0_eef_pos"])
    assert only["observation"].shape[-1] == 3
    with pytest.raises(DatasetError, match=r"lacks obs keys \['gripper'\]"):
        read_robomimic(tmp_path / "demo.hdf5", obs_keys=["gripper"])
    with pytest.raises(DatasetError, match="does not exist"):
        read_robomimic(tmp_path / "none.hdf5")
    # without next_obs the last transition's next state is unknown: dropped, the demo truncated
    with h5py.File(tmp_path / "demo.hdf5", "a") as f:
        for name in f["data"]:
            del f["data"][name]["next_obs"]
    with pytest.warns(UserWarning, match="no 'next_obs': its last transition"):
        short = read_robomimic(tmp_path / "demo.hdf5")
    assert short.batch_size[0] == 6 and not bool(short["next", "terminated"].any())
    assert short["next", "truncated"].squeeze(-1).tolist() == [0, 0, 0, 1, 0, 1]
    np.testing.assert_allclose(short["next", "observation"][:4].numpy(), np.c_[eps[0][1][1:-1], eps[0][0][1:-1]],
                               rtol=1e-6)


def _write_robomimic_images(path, lengths, *, size=6, next_obs=True, dtype=np.uint8):
    """robomimic's image layout: uint8 [T, H, W, 3] per camera under obs/ (and next_obs/)."""
    rng = np.random.default_rng(1)
    frames = []
    with h5py.File(path, "w") as f:
        for i, t in enumerate(lengths):
            g = f.create_group(f"data/demo_{i}")
            view = rng.integers(0, 256, (t + 1, size, size, 3)).astype(dtype)
            frames.append(view)
            g["obs/object"], g["obs/agentview_image"] = rng.normal(size=(t, 2)), view[:-1]
            if next_obs:
                g["next_obs/object"], g["next_obs/agentview_image"] = rng.normal(size=(t, 2)), view[1:]
            g["actions"], g["rewards"], g["dones"] = rng.uniform(-1, 1, (t, 7)), np.zeros(t), np.zeros(t, int)
    return frames


def test_robomimic_images_are_read_as_uint8_frames(tmp_path):
    frames = _write_robomimic_images(tmp_path / "image.hdf5", (3, 2))
    td = read_robomimic(tmp_path / "image.hdf5", image_keys=["agentview_image"])
    assert td["observation"].shape == (5, 2)  # the default low-dimensional keys leave the image out
    assert td["agentview_image"].dtype == torch.uint8 and td["agentview_image"].shape == (5, 6, 6, 3)
    np.testing.assert_array_equal(td["agentview_image"].numpy(), np.concatenate([v[:-1] for v in frames]))
    np.testing.assert_array_equal(td["next", "agentview_image"].numpy(), np.concatenate([v[1:] for v in frames]))
    assert "agentview_image" not in read_robomimic(tmp_path / "image.hdf5").keys()  # none unless asked
    with pytest.raises(ValueError, match=r"\['object'\] are both obs_keys and image_keys"):
        read_robomimic(tmp_path / "image.hdf5", obs_keys=["object"], image_keys=["object"])
    with pytest.raises(DatasetError, match=r"obs keys \['agentview_image'\] are images \(\[\[6, 6, 3\]\]\).*image_keys"):
        read_robomimic(tmp_path / "image.hdf5", obs_keys=["object", "agentview_image"])
    with pytest.raises(DatasetError, match=r"demo_0 lacks the image obs/robot0_eye_in_hand_image"):
        read_robomimic(tmp_path / "image.hdf5", image_keys=["robot0_eye_in_hand_image"])
    # without next_obs the next frame is the following step's, and the last transition is dropped
    frames = _write_robomimic_images(tmp_path / "short.hdf5", (3, 2), next_obs=False)
    with pytest.warns(UserWarning, match="no 'next_obs'"):
        short = read_robomimic(tmp_path / "short.hdf5", image_keys=["agentview_image"])
    np.testing.assert_array_equal(short["agentview_image"].numpy(), np.concatenate([v[:-2] for v in frames]))
    np.testing.assert_array_equal(short["next", "agentview_image"].numpy(), np.concatenate([v[1:-1] for v in frames]))
    # a file where only some demos have next_obs: each demo read its own way
    frames = _write_robomimic_images(tmp_path / "mixed.hdf5", (3, 2))
    with h5py.File(tmp_path / "mixed.hdf5", "a") as f:
        del f["data/demo_1/next_obs"]
    with pytest.warns(UserWarning, match="demo_1 has no 'next_obs'"):
        mixed = read_robomimic(tmp_path / "mixed.hdf5", image_keys=["agentview_image"])
    np.testing.assert_array_equal(mixed["agentview_image"].numpy(), np.concatenate([frames[0][:-1], frames[1][:-2]]))
    np.testing.assert_array_equal(mixed["next", "agentview_image"].numpy(),
                                  np.concatenate([frames[0][1:], frames[1][1:-1]]))
    assert mixed["next", "truncated"].squeeze(-1).tolist() == [0, 0, 1, 1]
    _write_robomimic_images(tmp_path / "float.hdf5", (3,), dtype=np.float32)
    with pytest.raises(DatasetError, match=r"demo_0: obs/agentview_image is float32 \[3, 6, 6, 3\], expected uint8"):
        read_robomimic(tmp_path / "float.hdf5", image_keys=["agentview_image"])
    _write_robomimic_images(tmp_path / "sizes.hdf5", (3, 2))
    with h5py.File(tmp_path / "sizes.hdf5", "a") as f:
        for group in ("obs", "next_obs"):
            del f[f"data/demo_1/{group}/agentview_image"]
            f[f"data/demo_1/{group}/agentview_image"] = np.zeros((2, 8, 8, 3), np.uint8)
    with pytest.raises(DatasetError, match=r"demo_1: obs/agentview_image has images of \[8, 8, 3\], the file's first "
                                           r"demo \[6, 6, 3\]"):
        read_robomimic(tmp_path / "sizes.hdf5", image_keys=["agentview_image"])


def test_robomimic_images_import_into_an_expert_set_with_its_cameras(tmp_path):
    from torchrl_vfo.data.interop import expert_demos_from_source, imported_path, source_episodes

    _write_robomimic_images(tmp_path / "image.hdf5", (3, 2, 4), size=84)
    source, root = f"robomimic:{tmp_path / 'image.hdf5'}", tmp_path / "root"
    path = imported_path(source, root, image_keys=["agentview_image"])
    assert path.name.endswith("_images-agentview") and path != imported_path(source, root)
    # the low-dimensional import of the same file keeps the name it always had (no image tag)
    assert imported_path(source, root) == imported_path(source, root, image_keys=())
    with pytest.raises(ValueError, match=r"image_keys=\['agentview_image'\] with 'minari:x'"):
        imported_path("minari:x", root, image_keys=["agentview_image"])
    paths = expert_demos_from_source(source, root, 2, 2, image_keys=["agentview_image"])
    demos, card = load_dataset(paths["observations"], check_values=False)
    assert demos["agentview_image"].dtype == torch.uint8 and demos["next", "agentview_image"].shape == (5, 84, 84, 3)
    assert "action" not in demos.keys() and card["image_keys"] == ["agentview_image"] and card["image_size"] == 84
    assert paths["observations"].parent.parent == path.parent and path.name in str(paths["observations"])
    half, half_card = load_dataset(source_episodes(path, 2, 1), check_values=False)
    assert half["agentview_image"].shape == (4, 84, 84, 3) and half_card["image_keys"] == ["agentview_image"]
    # the ladder's rollouts render 84x84 cameras: other sizes would not fit one encoder
    _write_robomimic_images(tmp_path / "small.hdf5", (3,), size=6)
    small = f"robomimic:{tmp_path / 'small.hdf5'}"
    with pytest.raises(DatasetError, match=r"images \{'agentview_image': \[6, 6, 3\]\}, where \[84, 84, 3\] are wanted"):
        expert_demos_from_source(small, root, 2, 1, image_keys=["agentview_image"])
    assert not imported_path(small, root, image_keys=["agentview_image"]).exists()  # refused before writing
    with pytest.raises(ValueError, match="images are read from a robomimic file only"):
        import_dataset(f"dataset:{path}", root, image_keys=["agentview_image"])


def test_import_cache_split_and_errors(tmp_path, hopper_data):
    data, returns = hopper_data
    write_minari(data, "torchrl_vfo/hopper/expert-v0", task="Hopper-v5", minari_root=tmp_path / "minari")
    source = "minari:torchrl_vfo/hopper/expert-v0"
    path = import_dataset(source, tmp_path / "root", obs_dim=11, minari_root=tmp_path / "minari")
    imported, card = load_dataset(path)
    assert card["source"] == source and card["episodes"] == 4 and card["dropped_rows"] == 0
    np.testing.assert_allclose(card["episode_returns"], returns, rtol=1e-5)
    assert import_dataset(source, tmp_path / "root", obs_dim=11, minari_root=tmp_path / "nowhere") == path  # cached
    demos = split_expert_dataset(path, 3)
    obs, obs_card = load_dataset(demos["observations"])
    act, _ = load_dataset(demos["actions"])
    assert "action" not in obs.keys() and int(obs["episode"].max()) == 2 and obs_card["episodes"] == 3
    torch.testing.assert_close(act["action"], imported["action"][imported["episode"] < 3])
    with pytest.raises(ValueError, match="5 expert episodes requested but .* holds 4"):
        split_expert_dataset(path, 5)
    with pytest.raises(DatasetError, match="observations have 11 dimensions, the task expects 17"):
        import_dataset(source, tmp_path / "root", obs_dim=17)
    with pytest.raises(ValueError, match="Unknown dataset source 'hf:foo'"):
        parse_source("hf:foo")
    assert parse_source("d4rl:/x/y.hdf5") == ("d4rl", "/x/y.hdf5")
    own = import_dataset(f"dataset:{path}", tmp_path / "root")
    assert load_dataset(own)[0].batch_size == imported.batch_size


def test_torchrl_d4rl_memmap_can_be_read_through_torchrl(tmp_path):
    """The memmap layout used in these tests is what TorchRL's reader accepts."""
    from torchrl.data.datasets import D4RLExperienceReplay

    td = TensorDict({"observation": torch.randn(4, 2), ("next", "observation"): torch.randn(4, 2)}, [4])
    td.memmap(tmp_path / "x-v2")
    rb = D4RLExperienceReplay("x-v2", batch_size=2, root=tmp_path, download=False)
    assert rb.sample()["observation"].shape == (2, 2)


def _robomimic_episodes(rng, lengths=(5, 3)):
    return [(rng.normal(size=(t + 1, 3)), rng.normal(size=(t + 1, 2)), rng.uniform(-1, 1, (t, 7)),
             np.zeros(t), np.zeros(t, int)) for t in lengths]


def test_robomimic_bad_files_raise_dataset_errors_naming_file_and_problem(tmp_path):
    rng = np.random.default_rng(1)
    good = tmp_path / "good.hdf5"
    _write_robomimic(good, _robomimic_episodes(rng))
    no_actions = tmp_path / "no_actions.hdf5"
    _write_robomimic(no_actions, _robomimic_episodes(rng))
    with h5py.File(no_actions, "a") as f:
        del f["data/demo_1/actions"]
    odd = tmp_path / "odd_names.hdf5"
    _write_robomimic(odd, _robomimic_episodes(rng))
    with h5py.File(odd, "a") as f:
        f.move("data/demo_1", "data/trajectory_b")
    short = tmp_path / "mismatched.hdf5"
    _write_robomimic(short, _robomimic_episodes(rng))
    with h5py.File(short, "a") as f:
        pos = f["data/demo_0/obs/robot0_eef_pos"][()]
        del f["data/demo_0/obs/robot0_eef_pos"]
        f["data/demo_0/obs/robot0_eef_pos"] = pos[:-1]  # 4 rows for 5 actions
    rewards = tmp_path / "rewards.hdf5"
    _write_robomimic(rewards, _robomimic_episodes(rng))
    with h5py.File(rewards, "a") as f:
        del f["data/demo_1/rewards"]
        f["data/demo_1/rewards"] = np.zeros(7)
    empty = tmp_path / "empty_demo.hdf5"
    _write_robomimic(empty, _robomimic_episodes(rng, (5, 0)))
    text = tmp_path / "notes.hdf5"
    text.write_text("not an HDF5 file\n")
    cases = [
        (no_actions, r"demo_1 has no 'actions'"),
        (odd, r"demo names \['trajectory_b'\].*demo_<i>"),
        (short, r"demo_0: obs/robot0_eef_pos has 4 rows but 'actions' has 5"),
        (rewards, r"demo_1: rewards has 7 rows but 'actions' has 3"),
        (empty, r"demo_1 has no transitions"),
        (text, r"is not a readable HDF5 file"),
    ]
    assert read_robomimic(good).batch_size == (8,)
    for path, problem in cases:
        with pytest.raises(DatasetError, match=problem) as err:
            read_robomimic(path)
        assert str(path) in str(err.value)


def test_d4rl_memmap_with_a_planted_pickle_is_refused(tmp_path):
    """TorchRL's D4RLExperienceReplay would unpickle it; read_d4rl never does."""
    td = TensorDict({"observation": torch.randn(4, 2), "action": torch.randn(4, 1),
                     ("next", "observation"): torch.randn(4, 2), ("next", "reward"): torch.randn(4, 1),
                     ("next", "terminated"): torch.zeros(4, 1, dtype=torch.bool)}, [4])
    root = tmp_path / "x-v2"
    td.memmap(root)
    plant_pickle(root, tmp_path / "PWNED")
    with pytest.raises(DatasetError) as err:
        read_d4rl(root)
    assert not (tmp_path / "PWNED").exists()
    assert "other.pickle" in str(err.value)
