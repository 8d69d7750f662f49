"""Dataset store: round trip, atomicity, corrupt and truncated datasets."""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys

import pytest
import torch
from conftest import make_transitions, plant_pickle
from tensordict import MemoryMappedTensor, TensorDict

from torchrl_vfo.data.store import (
    DatasetError,
    cached,
    dataset_exists,
    load_dataset,
    return_stats,
    save_dataset,
)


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
    with pytest.raises(ValueError, match="bc_steps") as err:
        build_bc_background(tmp_path, "HalfCheetah-v5", demos, 1, 1, bc_steps=3, **kwargs)
    assert "'bc_steps': (2, 3)" in str(err.value) and "ladder.bc_steps=<its bc_steps>" in str(err.value)
    assert (path / "card.json").exists()  # the cached rung is left as it was
    with pytest.raises(ValueError, match="5 demonstrations requested but only 2 are available"):
        build_bc_background(tmp_path, "HalfCheetah-v5", demos, 5, 1, bc_steps=2, **kwargs)


# ------------------------------------------------------------------- integrity against the card
def _saved(tmp_path, n=1000, **card):
    td = make_transitions(n)
    td["episode"] = torch.arange(n) // 100
    save_dataset(td, tmp_path / "d", card)
    return tmp_path / "d", td


def _rewrite_card(path, **changes):
    card = json.loads((path / "card.json").read_text())
    card.update(changes)
    (path / "card.json").write_text(json.dumps(card))
    return card


def test_truncated_memmap_is_refused_and_left_as_it_is(tmp_path):
    """The file is named, and loading never zero-extends it back to full size on disk."""
    path, _ = _saved(tmp_path)
    file = path / "data" / "observation.memmap"
    half = file.stat().st_size // 2
    os.truncate(file, half)
    with pytest.raises(DatasetError, match=r"observation\.memmap.* bytes"):
        load_dataset(path)
    assert file.stat().st_size == half


def test_deleted_memmap_is_refused(tmp_path):
    path, _ = _saved(tmp_path)
    (path / "data" / "action.memmap").unlink()
    with pytest.raises(DatasetError, match=r"action\.memmap"):
        load_dataset(path)
    (path / "data" / "next" / "reward.memmap").unlink()
    with pytest.raises(DatasetError, match=r"next/reward\.memmap"):
        load_dataset(path, check_values=False)


def test_changed_bytes_fail_the_checksum(tmp_path):
    path, _ = _saved(tmp_path)
    file = path / "data" / "episode.memmap"
    raw = bytearray(file.read_bytes())
    raw[len(raw) // 2] ^= 0x01  # one bit, same size: only the checksum can see it
    file.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=r"episode\.memmap.*checksum"):
        load_dataset(path)


def test_card_records_every_file_entry_and_checksum(tmp_path):
    path, td = _saved(tmp_path)
    card = json.loads((path / "card.json").read_text())
    assert card["format_version"] == 2
    files = card["files"]
    assert {"observation.memmap", "meta.json", "next/reward.memmap", "next/meta.json"} <= set(files)
    for rel, info in files.items():
        assert (path / "data" / rel).stat().st_size == info["bytes"] and isinstance(info["crc32"], int)
    assert card["entries"][str(("next", "observation"))] == {"dtype": "torch.float32", "shape": [1000, 3]}
    _rewrite_card(path, entries={**card["entries"], "action": {"dtype": "torch.float64", "shape": [1000, 2]}})
    with pytest.raises(DatasetError, match=r"'action'.*torch\.float32.*card records torch\.float64"):
        load_dataset(path)


def test_card_return_statistics_must_match_the_data(tmp_path):
    td = make_transitions(300)
    td["episode"] = torch.arange(300) // 100
    returns = [float(td["next", "reward"][td["episode"] == e].double().sum()) for e in range(3)]
    stats = return_stats(returns)
    path = save_dataset(td, tmp_path / "d", {"episodes": 3, "episode_returns": returns, **stats})
    load_dataset(path)
    _rewrite_card(path, return_mean=stats["return_mean"] + 1.0)
    with pytest.raises(DatasetError, match="return_mean"):
        load_dataset(path)
    shifted = [r + 1.0 for r in returns]
    _rewrite_card(path, episode_returns=shifted, **return_stats(shifted))
    with pytest.raises(DatasetError, match="episode 0"):
        load_dataset(path)
    _rewrite_card(path, episodes=2, episode_returns=returns[:2], **return_stats(returns[:2]))
    with pytest.raises(DatasetError, match="2 episode returns.*3 episodes"):
        load_dataset(path)
    with pytest.raises(DatasetError, match="episode 0"):  # a wrong card is refused at write time too
        save_dataset(td, tmp_path / "e", {"episode_returns": shifted})
    assert not (tmp_path / "e").exists()


def test_memmaps_are_opened_read_only_and_without_pickle(tmp_path, monkeypatch):
    path, _ = _saved(tmp_path, n=10)
    seen = {}
    real = TensorDict.load_memmap.__func__

    def spy(cls, prefix, *args, **kwargs):
        seen.update(kwargs)
        return real(cls, prefix, *args, **kwargs)

    monkeypatch.setattr(TensorDict, "load_memmap", classmethod(spy))
    data, _ = load_dataset(path)
    assert seen["allow_pickle"] is False and seen["mode"] == "r"
    data["observation"].fill_(7.0)  # copy-on-write: the file keeps its bytes
    monkeypatch.undo()
    assert bool((load_dataset(path)[0]["observation"] != 7.0).any())


@pytest.mark.parametrize("forge_card", [False, True])
def test_planted_pickle_is_refused_and_never_runs(tmp_path, forge_card):
    """Even with a card forged to list the planted files (and their checksums), nothing is
    unpickled: only ``*.memmap`` and ``meta.json`` files are read, with ``allow_pickle=False``."""
    path, _ = _saved(tmp_path, n=10)
    marker = tmp_path / "PWNED"
    plant_pickle(path / "data", marker)
    if forge_card:
        from torchrl_vfo.data.store import file_crc32

        files = {p.relative_to(path / "data").as_posix(): {"bytes": p.stat().st_size, "crc32": file_crc32(p)}
                 for p in (path / "data").rglob("*") if p.is_file()}
        _rewrite_card(path, files=files)
    with pytest.raises(DatasetError) as err:
        load_dataset(path)
    assert not marker.exists()
    assert "other.pickle" in str(err.value)


def test_pickle_is_refused_by_tensordict_too(tmp_path, monkeypatch):
    """The second line of defence: with the file filter out of the way, tensordict itself
    refuses the pickle because it is loaded with ``allow_pickle=False``."""
    from torchrl_vfo.data import store

    path, _ = _saved(tmp_path, n=10)
    marker = tmp_path / "PWNED"
    plant_pickle(path / "data", marker)
    monkeypatch.setattr(store, "_check_files", lambda *args, **kwargs: None)
    with pytest.raises(DatasetError) as err:
        load_dataset(path)
    assert not marker.exists()
    assert "pickle" in str(err.value).lower()


def test_non_tensor_entries_are_refused_at_write(tmp_path):
    from tensordict import NonTensorData

    td = make_transitions(4)
    td["note"] = NonTensorData("hello", batch_size=[4])
    with pytest.raises(ValueError, match="'note'.*not a tensor"):
        save_dataset(td, tmp_path / "d", {})


# ------------------------------------------------------------------------ kills and leftovers
_KILL_AT_RENAME = """
import os, signal, sys
import torch
from tensordict import TensorDict
from torchrl_vfo.data import store

real = os.replace

def replace(src, dst):
    if os.path.abspath(dst) == os.path.abspath(sys.argv[1]):  # the final rename
        os.kill(os.getpid(), signal.SIGKILL)
    real(src, dst)

os.replace = replace
td = TensorDict({"observation": torch.zeros(8, 3)}, [8])
store.save_dataset(td, sys.argv[1], {}, overwrite=True)
"""


def test_directories_left_by_a_kill_at_the_final_rename_are_removed_by_the_next_build(tmp_path):
    target = tmp_path / "d"
    out = subprocess.run([sys.executable, "-c", _KILL_AT_RENAME, str(target)], capture_output=True)
    assert out.returncode == -signal.SIGKILL, out.stderr.decode()[-2000:]
    left = list(tmp_path.glob(".d.incomplete-*"))
    assert left and not dataset_exists(target)
    save_dataset(make_transitions(4), target, {})
    assert dataset_exists(target) and not list(tmp_path.glob(".d.incomplete-*"))


def test_a_live_writers_temporary_directory_is_kept(tmp_path):
    fcntl = pytest.importorskip("fcntl")
    live = tmp_path / ".d.incomplete-123-abcdef12"
    live.mkdir()
    fd = os.open(live, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        save_dataset(make_transitions(4), tmp_path / "d", {})
        assert live.exists()
    finally:
        os.close(fd)
    save_dataset(make_transitions(4), tmp_path / "d", {}, overwrite=True)
    assert not live.exists()


def test_overwrite_replaces_the_dataset_as_a_whole(tmp_path):
    save_dataset(make_transitions(4), tmp_path / "d", {"v": 1})
    save_dataset(make_transitions(6), tmp_path / "d", {"v": 2}, overwrite=True)
    data, card = load_dataset(tmp_path / "d")
    assert card["v"] == 2 and data.batch_size == (6,) and sorted(p.name for p in tmp_path.iterdir()) == ["d"]


# ------------------------------------------------------------------------------- corrupt cards
def test_corrupt_card_is_refused_not_treated_as_missing(tmp_path):
    path, _ = _saved(tmp_path, n=10)
    (path / "card.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"card\.json.*corrupt"):
        dataset_exists(path)
    with pytest.raises(DatasetError, match=r"card\.json.*corrupt"):
        cached(path, {"kind": "x"})
    (path / "card.json").write_text("[1, 2]")
    with pytest.raises(DatasetError, match=r"card\.json.*corrupt"):
        dataset_exists(path)
    assert (path / "data" / "observation.memmap").exists()  # nothing was deleted


# --------------------------------------------------------------------------- older (v1) cards
def _as_version_1(path):
    card = json.loads((path / "card.json").read_text())
    for key in ("files", "entries"):
        card.pop(key, None)
    card["format_version"] = 1
    (path / "card.json").write_text(json.dumps(card))


def test_version_1_card_is_verified_as_far_as_it_can_be(tmp_path, caplog, monkeypatch):
    from torchrl_vfo.data.store import record_checksums

    monkeypatch.setattr(logging.getLogger("torchrl"), "propagate", True)  # let caplog see it
    path, td = _saved(tmp_path)
    _as_version_1(path)
    data, _ = load_dataset(path)  # loads, with a warning that it has no checksums
    assert "no checksums" in caplog.text and "record_checksums" in caplog.text
    torch.testing.assert_close(data["observation"], td["observation"])
    record_checksums(path)
    assert json.loads((path / "card.json").read_text())["format_version"] == 2
    file = path / "data" / "episode.memmap"
    raw = bytearray(file.read_bytes())
    raw[3] ^= 0x01
    file.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="checksum"):
        load_dataset(path)


@pytest.mark.parametrize("damage", ["truncate", "delete", "extend", "pickle"])
def test_version_1_card_still_refuses_damage(tmp_path, damage):
    path, _ = _saved(tmp_path)
    _as_version_1(path)
    file = path / "data" / "observation.memmap"
    size = file.stat().st_size
    if damage == "truncate":
        os.truncate(file, size // 2)
    elif damage == "delete":
        file.unlink()
    elif damage == "extend":
        os.truncate(file, size + 4)
    else:
        plant_pickle(path / "data", tmp_path / "PWNED")
    with pytest.raises(DatasetError) as err:
        load_dataset(path)
    assert not (tmp_path / "PWNED").exists()
    if damage == "truncate":
        assert file.stat().st_size == size // 2
    assert ("other.pickle" if damage == "pickle" else "observation") in str(err.value)


# ------------------------------------------------------------------------------ action bounds
def test_actions_outside_the_spec_are_refused(tmp_path, spec):
    from torchrl_vfo.data.store import spec_bounds

    td = make_transitions(20)
    td["action"][7, 1] = 1.5
    path = save_dataset(td, tmp_path / "d", {})
    load_dataset(path)  # no spec known: nothing to check against
    with pytest.raises(DatasetError, match=r"1 of 20 rows.*dimension 1.*1\.5.*\[-1\.0, 1\.0\]"):
        load_dataset(path, action_spec=spec)
    ok = save_dataset(make_transitions(20), tmp_path / "ok", {"action_spec": spec_bounds(spec)})
    load_dataset(ok)  # bounds recorded in the card are checked on every load
    with pytest.raises(DatasetError, match="outside the action spec"):  # and when it is written
        save_dataset(td, tmp_path / "bad", {"action_spec": spec_bounds(spec)})
    _rewrite_card(path, action_spec=spec_bounds(spec))
    with pytest.raises(DatasetError, match="outside the action spec"):
        load_dataset(path)


def test_non_finite_card_values_are_refused_naming_them(tmp_path):
    td = make_transitions(4)
    with pytest.raises(DatasetError, match=r"NaN or inf in \['return_mean'\]"):
        save_dataset(td, tmp_path / "d", {"return_mean": float("nan")})
    assert not (tmp_path / "d").exists() and not list(tmp_path.iterdir())
