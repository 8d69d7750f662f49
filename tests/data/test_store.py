"""Dataset store: round trip, atomicity, corrupt and truncated datasets."""
from __future__ import annotations

import json

import pytest
import torch
from conftest import make_transitions
from tensordict import MemoryMappedTensor, TensorDict

from torchrl_vfo.data.store import DatasetError, dataset_exists, load_dataset, save_dataset


def test_round_trip_values(tmp_path):
    td = make_transitions(20)
    save_dataset(td, tmp_path / "d", {"source": "test", "episodes": 1})
    data, card = load_dataset(tmp_path / "d")
    for key in td.keys(True, True):
        torch.testing.assert_close(data.get(key), td.get(key))
    assert card["num_transitions"] == 20 and card["source"] == "test" and "torchrl" in card["versions"]
    assert isinstance(data["observation"], MemoryMappedTensor)  # read from disk, not loaded


def test_interrupted_build_leaves_nothing_loadable(tmp_path, monkeypatch):
    def boom(self, *args, **kwargs):
        raise KeyboardInterrupt("killed midway")

    monkeypatch.setattr(TensorDict, "memmap", boom)
    with pytest.raises(KeyboardInterrupt):
        save_dataset(make_transitions(5), tmp_path / "d", {})
    monkeypatch.undo()
    assert not dataset_exists(tmp_path / "d") and not (tmp_path / "d").exists()
    assert list(tmp_path.iterdir()) == []  # the temporary directory was cleaned up
    save_dataset(make_transitions(5), tmp_path / "d", {})  # a re-run rebuilds
    assert dataset_exists(tmp_path / "d")


def test_incomplete_directory_is_detected(tmp_path):
    (tmp_path / "d" / "data").mkdir(parents=True)
    with pytest.raises(DatasetError, match="incomplete"):
        load_dataset(tmp_path / "d")
    assert not dataset_exists(tmp_path / "d")


def test_truncated_and_corrupt(tmp_path):
    save_dataset(make_transitions(8), tmp_path / "d", {})
    card = json.loads((tmp_path / "d" / "card.json").read_text())
    card["num_transitions"] = 9
    (tmp_path / "d" / "card.json").write_text(json.dumps(card))
    with pytest.raises(DatasetError, match="truncated"):
        load_dataset(tmp_path / "d")
    (tmp_path / "d" / "card.json").write_text("{not json")
    with pytest.raises(DatasetError, match="corrupt"):
        load_dataset(tmp_path / "d")
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nope")


def test_nan_and_missing_keys(tmp_path):
    td = make_transitions(6)
    td["observation"][2, 0] = float("nan")
    save_dataset(td, tmp_path / "d", {})
    with pytest.raises(DatasetError, match="observation"):
        load_dataset(tmp_path / "d")
    save_dataset(make_transitions(6, act_dim=None), tmp_path / "e", {})
    with pytest.raises(DatasetError, match="action"):
        load_dataset(tmp_path / "e", required_keys=("action",))


def test_refuses_empty_and_existing(tmp_path):
    with pytest.raises(ValueError, match="non-empty"):
        save_dataset(make_transitions(4)[:0], tmp_path / "d", {})
    save_dataset(make_transitions(4), tmp_path / "d", {})
    with pytest.raises(FileExistsError):
        save_dataset(make_transitions(4), tmp_path / "d", {})
    save_dataset(make_transitions(3), tmp_path / "d", {}, overwrite=True)
    assert load_dataset(tmp_path / "d")[1]["num_transitions"] == 3


def test_background_cache_rejects_other_settings(tmp_path):
    from torchrl_vfo.data.generation import EXPERT_KEYS, build_bc_background
    from torchrl_vfo.data.rollout import rollout_episodes

    data, _ = rollout_episodes("HalfCheetah-v5", None, 2, num_envs=2)
    save_dataset(data.select(*EXPERT_KEYS), tmp_path / "demos" / "observations", {})
    save_dataset(data.select("action", "episode", "step", ("next", "reward")), tmp_path / "demos" / "actions", {})
    demos = {"observations": tmp_path / "demos" / "observations", "actions": tmp_path / "demos" / "actions"}
    kwargs = {"num_cells": (8,), "num_envs": 2}
    path = build_bc_background(tmp_path, "HalfCheetah-v5", demos, 1, 1, bc_steps=2, **kwargs)
    assert build_bc_background(tmp_path, "HalfCheetah-v5", demos, 1, 1, bc_steps=2, **kwargs) == path
    with pytest.raises(ValueError, match="bc_steps"):
        build_bc_background(tmp_path, "HalfCheetah-v5", demos, 1, 1, bc_steps=3, **kwargs)
    with pytest.raises(ValueError, match="5 demonstrations requested but only 2 are available"):
        build_bc_background(tmp_path, "HalfCheetah-v5", demos, 5, 1, bc_steps=2, **kwargs)
