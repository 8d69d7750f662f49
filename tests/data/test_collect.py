"""torchrl_vfo.data.collect: the TorchRL, Ray and rollout collection paths into stored datasets."""
from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_vfo.data import collect as collect_module
from torchrl_vfo.data.collect import collect_dataset, collect_episodes, make_collection_env
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.data.store import load_dataset
from torchrl_vfo.modules import make_actor, make_discriminator
from torchrl_vfo.transforms import ObservationRewardTransform

TASK = "Hopper-v5"


@pytest.fixture
def actor():
    torch.manual_seed(0)
    return make_actor("discrete", 11, action_spec_for(TASK), (8,))


def layout(data):
    return {k: (v.dtype, tuple(v.shape[1:])) for k, v in data.items(True, True)}


def check_complete_episodes(data, returns, n):
    episode, done = data["episode"], data["next", "done"].squeeze(-1)
    assert episode.unique().tolist() == list(range(n)) and len(returns) == n
    for i in range(n):
        rows = episode == i
        assert data["step"][rows].tolist() == list(range(int(rows.sum())))
        assert done[rows].tolist() == [False] * (int(rows.sum()) - 1) + [True]  # ends once, at its end
        assert float(data["next", "reward"][rows].sum()) == pytest.approx(float(returns[i]), rel=1e-5)
    assert torch.equal(data["next", "done"], data["next", "terminated"] | data["next", "truncated"])


def test_env_pipeline_specs_and_reward():
    env = make_collection_env(TASK, num_envs=2, seed=0)
    check_env_specs(env)
    td = env.rollout(4)
    assert td["next", "reward"].abs().sum() == 0  # VfO-bin: every env transition is background
    assert td["next", "env_reward"].ne(0).all()  # the true reward, kept beside it


@pytest.mark.parametrize("with_disc", [False, True])
def test_torchrl_and_rollout_paths_same_layout_and_reward(actor, with_disc):
    transform = None
    if with_disc:
        transform = ObservationRewardTransform(make_discriminator(11, (8,)).requires_grad_(False))
    out = {name: collect_episodes(TASK, actor, 3, collector=name, num_envs=2, seed=5, reward_transform=transform)
           for name in ("torchrl", "rollout")}
    assert layout(out["torchrl"][0]) == layout(out["rollout"][0])
    for data, returns in out.values():
        check_complete_episodes(data, returns, 3)
        # the reward the env transform wrote is the one VfO's buffer transform gives these rows
        offline = (transform or ObservationRewardTransform()).clone()
        rows = data.select("observation", ("next", "observation")).clone()
        rows["is_expert"] = torch.zeros(*data.shape, 1, dtype=torch.bool)
        expected = offline(rows)["next", "reward"]
        torch.testing.assert_close(data["next", "imitation_reward"], expected)
        assert bool(expected.ne(0).all()) == with_disc


def test_truncated_episodes_are_complete(actor):
    data, returns = collect_episodes("HalfCheetah-v5", make_actor("discrete", 17, action_spec_for("HalfCheetah-v5"), (8,)),
                                     2, collector="torchrl", num_envs=2, max_episode_steps=25)
    check_complete_episodes(data, returns, 2)
    ends = data[data["next", "done"].squeeze(-1)]
    assert ends["next", "truncated"].all() and not ends["next", "terminated"].any()
    assert data["step"].max() == 24


def test_collect_dataset_resumes_from_its_shards(tmp_path, actor, monkeypatch):
    calls = []
    real = collect_module.collect_episodes

    def dies_on_second_shard(*args, **kwargs):
        calls.append(kwargs["seed"])
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        return real(*args, **kwargs)

    monkeypatch.setattr(collect_module, "collect_episodes", dies_on_second_shard)
    path = tmp_path / "d"
    with pytest.raises(KeyboardInterrupt):
        collect_dataset(path, TASK, actor, 3, collector="torchrl", num_envs=1, chunk_episodes=2, seed=3,
                        card={"iteration": 1})
    assert not path.exists()  # nothing loads as complete
    monkeypatch.setattr(collect_module, "collect_episodes", real)
    collect_dataset(path, TASK, actor, 3, collector="torchrl", num_envs=1, chunk_episodes=2, seed=3,
                    card={"iteration": 1})
    data, card = load_dataset(path, required_keys=("action", ("next", "imitation_reward")))
    assert card["episodes"] == 3 and card["iteration"] == 1 and card["collector"] == "torchrl"
    assert [s["first_episode"] for s in card["shards"]] == [0, 2]
    check_complete_episodes(data, card["episode_returns"], 3)
    with pytest.raises(ValueError, match="other settings"):
        collect_dataset(path, TASK, actor, 3, collector="rollout", chunk_episodes=2, seed=3, card={"iteration": 1})


def test_bad_input(actor):
    with pytest.raises(ValueError, match="Unknown collector 'gym'"):
        collect_episodes(TASK, actor, 2, collector="gym")
    with pytest.raises(ValueError, match="num_episodes must be a positive integer"):
        collect_episodes(TASK, actor, 0, collector="torchrl")
    with pytest.raises(ValueError, match="Unknown task"):
        collect_episodes("Pong-v5", actor, 2)


def test_ray_collector_path(actor):
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'ray[default]')")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        data, returns = collect_episodes(TASK, actor, 3, collector="ray", num_envs=1, ray_workers=2)
    finally:
        ray.shutdown()
    reference, _ = collect_episodes(TASK, actor, 3, collector="rollout", num_envs=1)
    assert layout(data) == layout(reference)
    check_complete_episodes(data, returns, 3)
    assert data["next", "imitation_reward"].abs().sum() == 0


def test_speed_benchmark_prints_its_ratio_last():
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "collect_speed.py"
    out = subprocess.run([sys.executable, str(script), "--task", "Hopper-v5", "--episodes", "2", "--num-envs", "2",
                          "--blocks", "1", "--num-cells", "8"], capture_output=True, text=True, check=True,
                         timeout=300).stdout.strip().splitlines()
    assert out[-1].startswith("speed ratio rollout / torchrl") and float(out[-1].split()[-1]) > 0


def test_torchrl_path_keeps_the_first_episodes_to_start():
    """Env 0 runs one long episode (id 0) while env 1 finishes three short ones (ids 1, 2, 3):
    the first two to *start* are 0 and 1, where the first two to finish (1 and 2) would drop the
    long one."""
    from tensordict import TensorDict

    from torchrl_vfo.data.collect import _first_started

    def part(ids, dones):
        ids, dones = torch.tensor(ids), torch.tensor(dones)
        return TensorDict({"observation": ids.float().unsqueeze(-1), "collector": {"traj_ids": ids},
                           "next": {"done": dones.unsqueeze(-1)}}, batch_size=ids.shape)

    parts = [part([[0, 0, 0], [1, 2, 3]], [[False, False, False], [True, True, True]]),
             part([[0, 0, 4], [4, 5, 5]], [[False, True, False], [False, False, True]])]
    out = _first_started(parts, 2)
    assert out["observation"].squeeze(-1).tolist() == [0, 0, 0, 0, 0, 1]
    assert out["next", "done"].squeeze(-1).tolist() == [False] * 4 + [True, True]
    assert "collector" not in out.keys()
