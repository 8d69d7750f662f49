"""SIBench builder: layout, cards, atomicity of interrupted builds, resume, bimodal, bad input."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_vfo.data import generation
from torchrl_vfo.data.generation import build_expert_demos, load_demos
from torchrl_vfo.data.sibench import (
    bimodal_fractions,
    build_bimodal,
    build_ladder,
    build_rollouts,
    check_levels,
    format_table,
    non_monotonic_levels,
    resolve_tasks,
)
from torchrl_vfo.data.store import DatasetError, dataset_exists, load_dataset

TASK = "Hopper-v5"  # terminates early under poor policies: short episodes, fast tests
KW = {"num_envs": 2, "chunk_episodes": 2}
BC = {"num_cells": (8,), "bc_steps": 3}


@pytest.fixture
def demos(tmp_path, tiny_experts):
    return build_expert_demos(tmp_path, TASK, 4, expert_dir=tiny_experts, **KW)


def test_expert_demos_layout_and_cards(tmp_path, demos):
    obs, card = load_dataset(demos["observations"])
    act, act_card = load_dataset(demos["actions"])
    assert "action" not in obs.keys() and ("next", "reward") not in obs.keys(True)
    assert obs.batch_size == act.batch_size and act["action"].shape[-1] == 3
    assert torch.equal(obs["episode"], act["episode"]) and card["episodes"] == 4
    assert card["kind"] == "expert" and act_card["kind"] == "expert_actions"
    assert {"return_mean", "return_std", "return_min", "return_max", "versions", "seed"} <= set(card)
    # per-episode returns in the card are the sums of the stored rewards
    sums = [float(act["next", "reward"][act["episode"] == e].sum()) for e in range(4)]
    np.testing.assert_allclose(card["episode_returns"], sums, rtol=1e-4)
    # TED: next observation of step t is the observation of step t+1 within an episode
    same = obs["episode"][1:] == obs["episode"][:-1]
    assert torch.equal(obs["next", "observation"][:-1][same], obs["observation"][1:][same])
    assert not list(tmp_path.joinpath(TASK).glob(".*"))  # no work directory left behind


def test_ladder_layout_cards_and_index(tmp_path, demos):
    rows = build_ladder(tmp_path, TASK, demos, [2, 1], 3, **BC, **KW)
    assert [r["level"] for r in rows] == [1, 2]
    for row in rows:
        data, card = load_dataset(row["path"], required_keys=("action", ("next", "reward")))
        assert card["num_demos"] == row["level"] and card["episodes"] == 3 == int(data["episode"].max()) + 1
        assert card["source_policy"].startswith("BC") and "versions" in card and len(card["shards"]) == 2
        assert (row["path"] and os.path.exists(os.path.join(row["path"], "policy.pt")))
        ends = data["next", "done"].squeeze(-1)
        assert int(ends.sum()) == 3 and bool(ends[-1])
    index = json.loads((tmp_path / TASK / "ladder_s0.json").read_text())
    assert [lv["level"] for lv in index["levels"]] == [1, 2]
    table = format_table(rows, expert_return=1.0)
    assert table.count("\n") == 4 and "expert demos" in table


class _Crash(RuntimeError):
    pass


def test_interrupted_build_is_not_loadable_and_resumes_to_the_same_data(tmp_path, demos, monkeypatch):
    reference = build_ladder(tmp_path / "ref", TASK, demos, [1], 5, **BC, **KW)[0]
    calls = {"n": 0}
    real = generation.rollout_episodes

    def crash_on_second(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise _Crash("killed")
        return real(*args, **kwargs)

    monkeypatch.setattr(generation, "rollout_episodes", crash_on_second)
    with pytest.raises(_Crash):
        build_ladder(tmp_path / "run", TASK, demos, [1], 5, **BC, **KW)
    target = tmp_path / "run" / TASK / "background_bc1_discrete_n5_s0"
    assert not dataset_exists(target)
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(target)
    calls["n"] = 10  # no more crashes; count the shards still to roll out
    row = build_ladder(tmp_path / "run", TASK, demos, [1], 5, **BC, **KW)[0]
    assert calls["n"] == 10 + 2  # 3 shards of 2,2,1 episodes: the first was kept
    got, _ = load_dataset(row["path"])
    want, _ = load_dataset(reference["path"])
    assert got.batch_size == want.batch_size
    for key in ("observation", "action", ("next", "reward")):
        assert torch.equal(got[key], want[key]), key


def test_killed_process_leaves_nothing_loadable_and_rerun_recovers(tmp_path, tiny_experts):
    code = (
        "import sys; from torchrl_vfo.data.sibench import build_rollouts;"
        "build_rollouts(sys.argv[1], 'HalfCheetah-v5', 'random', 40, num_envs=1, chunk_episodes=1)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)])
    work = tmp_path / "HalfCheetah-v5" / ".rollouts_random_n40_s0.building" / "shards"
    deadline = time.time() + 120
    while time.time() < deadline and not (work.exists() and len(list(work.glob("00000[1-9]"))) >= 1):
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    target = tmp_path / "HalfCheetah-v5" / "rollouts_random_n40_s0"
    assert not dataset_exists(target) and work.exists()
    path = build_rollouts(tmp_path, "HalfCheetah-v5", "random", 40, num_envs=4, chunk_episodes=1)
    data, card = load_dataset(path)
    assert card["episodes"] == 40 and int(data["episode"].max()) == 39 and data.batch_size[0] == 40_000
    assert not work.parent.exists()


def test_stale_work_directory_is_discarded(tmp_path, caplog, monkeypatch):
    import logging

    from tensordict import TensorDict

    from torchrl_vfo.data.store import ShardedBuild

    monkeypatch.setattr(logging.getLogger("torchrl"), "propagate", True)  # let caplog see it
    build = ShardedBuild(tmp_path / "x", {"a": 1, "b": 0})
    build.write_shard(0, TensorDict(x=torch.ones(2), batch_size=[2]), {})
    assert ShardedBuild(tmp_path / "x", {"a": 1, "b": 0}).has_shard(0)
    assert not caplog.text
    assert not ShardedBuild(tmp_path / "x", {"a": 2, "b": 0}).has_shard(0)
    assert "had other settings (a); its 1 shard(s) are discarded" in caplog.text  # said, not silent


def test_bimodal_mixtures(tmp_path, tiny_experts):
    rows = build_bimodal(tmp_path, TASK, bimodal_fractions(3), 4, expert_dir=tiny_experts, **KW)
    assert [r["level"] for r in rows] == [0.0, 0.5, 1.0]
    expert, e_card = load_dataset(build_rollouts(tmp_path, TASK, "expert", 4, expert_dir=tiny_experts, **KW))
    random_, r_card = load_dataset(build_rollouts(tmp_path, TASK, "random", 4, **KW))
    data, card = load_dataset(rows[1]["path"], required_keys=("action",))
    assert card["expert_episodes"] == 2 and card["random_episodes"] == 2
    assert card["episode_is_expert"] == [True, True, False, False]
    assert card["episode_returns"] == e_card["episode_returns"][:2] + r_card["episode_returns"][:2]
    first_two = expert[expert["episode"] < 2]
    assert torch.equal(data["observation"][: first_two.shape[0]], first_two["observation"])
    assert sorted(set(data["episode"].tolist())) == [0, 1, 2, 3]
    all_random, _ = load_dataset(rows[0]["path"])
    assert torch.equal(all_random["action"], random_["action"])


def test_load_demos_joins_actions(demos):
    td = load_demos(demos, 2)
    assert "action" in td.keys() and int(td["episode"].max()) == 1


def test_bad_input(tmp_path, demos):
    with pytest.raises(ValueError, match="Unknown task 'Pong-v5'"):
        resolve_tasks("Pong-v5")
    assert resolve_tasks("all") == ["HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "Ant-v5"]
    with pytest.raises(ValueError, match=r"Ladder levels \[10\] need more expert demonstrations than the 4"):
        build_ladder(tmp_path, TASK, demos, [1, 10], 2, **BC, **KW)
    for levels, msg in (([], "at least one level"), ([0], "positive"), ([1, 1], "repeat")):
        with pytest.raises(ValueError, match=msg):
            check_levels(levels, 4)
    with pytest.raises(ValueError, match="at least 2 points"):
        bimodal_fractions(1)
    with pytest.raises(ValueError, match="Unknown rollout source"):
        build_rollouts(tmp_path, TASK, "medium", 2)
    with pytest.raises(ValueError, match="chunk_episodes must be positive"):
        build_ladder(tmp_path, TASK, demos, [1], 2, **BC, num_envs=2, chunk_episodes=0)


def test_corrupt_and_truncated_level_is_reported(tmp_path, demos):
    row = build_ladder(tmp_path, TASK, demos, [1], 2, **BC, **KW)[0]
    card_path = os.path.join(row["path"], "card.json")
    card = json.loads(open(card_path).read())
    card["num_transitions"] += 5
    open(card_path, "w").write(json.dumps(card))
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        build_ladder(tmp_path, TASK, demos, [1], 2, **BC, **KW)
    open(card_path, "w").write("{not json")
    with pytest.raises(DatasetError, match="corrupt"):
        load_dataset(row["path"])


def test_non_monotonic_levels_are_reported():
    rows = [{"level": 1, "return_mean": 5.0}, {"level": 2, "return_mean": 3.0}, {"level": 5, "return_mean": 9.0}]
    assert non_monotonic_levels(rows) == [(1, 2, 5.0, 3.0)]


def test_corrupt_card_is_refused_by_every_builder_and_nothing_is_deleted(tmp_path, demos, tiny_experts):
    """A damaged card used to read as 'not built yet', so the builders deleted the dataset and
    rebuilt it; now each names the card and leaves the directory alone."""
    rollouts = build_rollouts(tmp_path, TASK, "random", 2, **KW)
    rows = build_bimodal(tmp_path, TASK, [0.5], 2, expert_dir=tiny_experts, **KW)
    level = build_ladder(tmp_path, TASK, demos, [1], 2, **BC, **KW)[0]["path"]
    builders = [
        (rollouts, lambda: build_rollouts(tmp_path, TASK, "random", 2, **KW)),
        (rows[0]["path"], lambda: build_bimodal(tmp_path, TASK, [0.5], 2, expert_dir=tiny_experts, **KW)),
        (level, lambda: build_ladder(tmp_path, TASK, demos, [1], 2, **BC, **KW)),
        (demos["actions"], lambda: build_expert_demos(tmp_path, TASK, 4, expert_dir=tiny_experts, **KW)),
    ]
    for path, build in builders:
        card = os.path.join(path, "card.json")
        inode = os.stat(os.path.join(path, "data")).st_ino
        good = open(card).read()
        open(card, "w").write(good[: len(good) // 2])  # e.g. a disk filled up mid-write
        with pytest.raises(DatasetError, match=rf"{card}.*corrupt"):
            build()
        assert os.stat(os.path.join(path, "data")).st_ino == inode  # not deleted and rebuilt
        open(card, "w").write(good)
        build()  # the restored card is accepted again


def test_bimodal_expert_half_is_demonstration_like_and_checked(tmp_path, tiny_experts):
    """The expert half follows the demonstrations' exploration (the paper mixes expert
    demonstrations with random episodes); its card records it, and a cached point built from
    other expert rollouts is refused rather than reused."""
    rows = build_bimodal(tmp_path, TASK, [0.5], 2, expert_dir=tiny_experts, exploration="deterministic", **KW)
    _, card = load_dataset(rows[0]["path"])
    assert card["expert_exploration"] == "deterministic"
    _, e_card = load_dataset(build_rollouts(tmp_path, TASK, "expert", 2, expert_dir=tiny_experts,
                                            exploration="deterministic", **KW))
    assert e_card["exploration"] == "deterministic"
    with pytest.raises(ValueError, match="other settings"):
        build_bimodal(tmp_path, TASK, [0.5], 2, expert_dir=tiny_experts, exploration="random", **KW)


def test_sibench_recipe_bimodal_follows_the_demos():
    from pathlib import Path

    from omegaconf import OmegaConf

    cfg = OmegaConf.load(Path(__file__).resolve().parents[2] / "recipes" / "config" / "sibench.yaml")
    assert cfg.bimodal.exploration == cfg.demos.exploration == "deterministic"


def test_a_rung_or_point_of_other_source_data_is_refused(tmp_path, tiny_experts):
    """A rung's cache names the demonstrations its BC saw, a bimodal point the rollouts it
    mixes: rebuilt from other ones, the cached data are refused (and left in place), not reused."""
    from torchrl_vfo.data.generation import build_bc_background

    root = tmp_path / "root"
    first = build_expert_demos(root, TASK, 2, expert_dir=tiny_experts, **KW)
    other = build_expert_demos(tmp_path / "other", TASK, 2, seed=5, expert_dir=tiny_experts,
                               exploration="random", **KW)
    rung = build_bc_background(root, TASK, first, 1, 2, **BC, **KW)
    assert load_dataset(rung)[1]["demonstrations"]["seed"] == 0
    with pytest.raises(ValueError, match="demonstrations.*trained on other demonstrations"):
        build_bc_background(root, TASK, other, 1, 2, **BC, **KW)
    assert dataset_exists(rung)
    # a rung built before its card named its demonstrations is reused, with a warning
    card = json.loads((rung / "card.json").read_text())
    del card["demonstrations"]
    (rung / "card.json").write_text(json.dumps(card))
    assert build_bc_background(root, TASK, other, 1, 2, **BC, **KW) == rung

    (point,) = build_bimodal(root, TASK, [0.5], 2, expert_dir=tiny_experts, **KW)
    card_path = Path(point["path"]) / "card.json"
    card = json.loads(card_path.read_text())
    card["source_rollouts"]["expert"]["episode_returns"] = [-1.0]  # as if mixed from other rollouts
    card_path.write_text(json.dumps(card))
    with pytest.raises(ValueError, match="source_rollouts"):
        build_bimodal(root, TASK, [0.5], 2, expert_dir=tiny_experts, **KW)


def test_data_without_its_card_is_refused_not_rebuilt(tmp_path, demos):
    from torchrl_vfo.data.generation import build_bc_background

    rung = build_bc_background(tmp_path, TASK, demos, 1, 2, **BC, **KW)
    (rung / "card.json").unlink()
    with pytest.raises(DatasetError, match="holds data but no card.json"):
        build_bc_background(tmp_path, TASK, demos, 1, 2, **BC, **KW)
    assert (rung / "data").exists()


def test_carried_rung_policy_is_rolled_out_without_bc_on_another_root(tmp_path, demos, monkeypatch):
    """``policy_carry``: the trained BC policy is kept outside the root; a build on an empty root
    with the same settings and demonstrations loads it instead of training BC and yields the same
    data; other BC settings train afresh (the carry is replaced), a corrupt carry is refused."""
    from torchrl_vfo.checkpoint import CheckpointError
    from torchrl_vfo.data.generation import build_bc_background

    carry = tmp_path / "carry"
    first = build_bc_background(tmp_path / "a", TASK, demos, 2, 3, policy_carry=carry, **BC, **KW)
    (carried,) = (carry / TASK).glob("*.pt")
    assert carried.stem == first.name and json.loads(carried.with_suffix(".json").read_text())["bc_steps"] == 3
    trained = []
    real_train = generation.train_bc
    monkeypatch.setattr(generation, "train_bc", lambda *a, **k: trained.append(1) or real_train(*a, **k))
    second = build_bc_background(tmp_path / "b", TASK, demos, 2, 3, policy_carry=carry, **BC, **KW)
    assert trained == []  # no BC: the carried policy
    (a, card_a), (b, card_b) = load_dataset(first), load_dataset(second)
    assert card_a["episode_returns"] == card_b["episode_returns"]
    assert torch.equal(a["action"], b["action"])
    for key, value in torch.load(first / "policy.pt", weights_only=True).items():
        assert torch.equal(value, torch.load(second / "policy.pt", weights_only=True)[key])
    # other BC steps: trained afresh, and the carry now holds that policy's settings
    build_bc_background(tmp_path / "c", TASK, demos, 2, 3, policy_carry=carry, num_cells=(8,), bc_steps=4, **KW)
    assert trained == [1] and json.loads(carried.with_suffix(".json").read_text())["bc_steps"] == 4
    carried.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt or unreadable"):
        build_bc_background(tmp_path / "d", TASK, demos, 2, 3, policy_carry=carry, num_cells=(8,), bc_steps=4,
                            **KW)


def test_a_cached_rung_fills_an_empty_carry(tmp_path, demos):
    from torchrl_vfo.data.generation import build_bc_background

    rung = build_bc_background(tmp_path, TASK, demos, 1, 2, **BC, **KW)
    assert build_bc_background(tmp_path, TASK, demos, 1, 2, policy_carry=tmp_path / "carry", **BC, **KW) == rung
    carried = tmp_path / "carry" / TASK / f"{rung.name}.pt"
    state = torch.load(rung / "policy.pt", weights_only=True)
    assert all(torch.equal(v, torch.load(carried, weights_only=True)[k]) for k, v in state.items())


def test_an_external_expert_half_must_hold_the_points_cameras(tmp_path):
    """build_bimodal's expert_rollouts (an imported source's episodes) with image_keys: refused
    before any rollout unless the source was imported with these very cameras."""
    from tensordict import TensorDict

    from torchrl_vfo.data.store import save_dataset

    half = TensorDict({"observation": torch.zeros(4, 19), "action": torch.zeros(4, 7),
                       "episode": torch.tensor([0, 0, 1, 1]), ("next", "reward"): torch.zeros(4, 1)}, [4])
    low_dim = save_dataset(half, tmp_path / "half", {"episodes": 2})
    with pytest.raises(ValueError, match=r"holds the images \[\], the points \['agentview_image'\]: import the source"):
        build_bimodal(tmp_path, "Lift", [0.5], 2, image_keys=("agentview_image",), expert_rollouts=low_dim)
    wrong = save_dataset(half, tmp_path / "wrong", {"episodes": 2, "image_keys": ["robot0_eye_in_hand_image"]})
    with pytest.raises(ValueError, match=r"holds the images \['robot0_eye_in_hand_image'\]"):
        build_bimodal(tmp_path, "Lift", [0.5], 2, image_keys=("agentview_image",), expert_rollouts=wrong)
