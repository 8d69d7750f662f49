"""Running a policy through a TorchRL env pipeline into a stored dataset (self-improvement).

In the self-improvement loop of the VfO paper (Bloesch et al., 2025, Section 4.6,
https://arxiv.org/abs/2507.06701) the policy of iteration ``k`` collects the background data
of iteration ``k + 1``. Here it runs in a TorchRL pipeline,

    GymEnv(task) -> DoubleToFloat -> RenameTransform(reward -> env_reward, copy)
                 -> ObservationRewardTransform

(:func:`make_collection_env`), driven by one of three collectors (``collector=``):

- ``"torchrl"``: :class:`torchrl.collectors.Collector` over a :class:`~torchrl.envs.SerialEnv`
  (or :class:`~torchrl.envs.ParallelEnv`, ``parallel=True``) of ``num_envs`` such envs, with
  ``trajs_per_batch``: it yields complete episodes only;
- ``"ray"``: :class:`torchrl.collectors.distributed.RayCollector`, one such collector per Ray
  worker (``ray_workers``), for collection on a cluster;
- ``"rollout"``: :func:`~torchrl_vfo.data.rollout.rollout_episodes`, the project's batched
  gymnasium stepper (no TorchRL env: one batched policy call per step over plain gymnasium
  envs), faster on a CPU (``benchmarks/collect_speed.py``); the env transform's reward is then
  written by the same :class:`~torchrl_vfo.transforms.ObservationRewardTransform` in its
  replay-buffer form, on rows flagged background.

Every path gives the same layout, that of the SIBench datasets plus the imitation reward:
``observation``, ``action``, ``episode``, ``step``, ``("next", "observation" | "reward" |
"imitation_reward" | "terminated" | "truncated" | "done")``. ``("next", "reward")`` is the true
environment reward (as in SIBench data: the AWR oracle reads it, the card's returns are its
sums); ``("next", "imitation_reward")`` is what the pipeline's ``ObservationRewardTransform``
wrote when they were collected (background: ``0`` for VfO-bin; ``d(s')`` of the collecting
iteration's discriminator with one, which the next iteration retrains on its own data, so for
the discriminator algorithms the stored column is a record of the collection, not the reward
the next iteration trains on). Episodes are complete: each ends with ``done`` (``terminated``, or
``truncated`` by gymnasium's time limit, 1000 steps for the v5 tasks).
"""
from __future__ import annotations

import functools
import importlib.util
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    ParallelEnv,
    RenameTransform,
    SerialEnv,
    TransformedEnv,
)

from torchrl_vfo.data.rollout import _exploration, rollout_episodes
from torchrl_vfo.data.store import ShardedBuild, cached, return_stats, spec_bounds
from torchrl_vfo.envs.gym import _check_task, make_base_env
from torchrl_vfo.transforms import ObservationRewardTransform

_has_ray = importlib.util.find_spec("ray") is not None

COLLECTORS = ("torchrl", "rollout", "ray")
ENV_REWARD_KEY = "env_reward"
IMITATION_REWARD_KEY = "imitation_reward"
_KEYS = ("observation", "action", ("next", "observation"), ("next", "terminated"), ("next", "truncated"),
         ("next", "done"))


def make_collection_env(
    task: str,
    *,
    reward_transform: ObservationRewardTransform | None = None,
    num_envs: int = 1,
    parallel: bool = False,
    seed: int | None = None,
    **gym_kwargs,
) -> EnvBase:
    """The TorchRL env a policy collects self-improvement data in.

    ``GymEnv(task)`` (a robosuite task's :class:`~torchrl_vfo.envs.robosuite.RobosuiteEnv`) with
    :class:`~torchrl.envs.DoubleToFloat` (float32 observations), a copy
    of the true reward to ``("next", "env_reward")`` (:class:`~torchrl.envs.RenameTransform`,
    ``create_copy=True``) and ``reward_transform`` (default: VfO-bin's
    :class:`~torchrl_vfo.transforms.ObservationRewardTransform`), which overwrites
    ``("next", "reward")`` with the imitation reward. With ``num_envs > 1``, a
    :class:`~torchrl.envs.SerialEnv` (``parallel=False``) or :class:`~torchrl.envs.ParallelEnv`
    of such envs (a ``ParallelEnv`` spawns workers: scripts need a ``__main__`` guard).

    Args:
        task (str): a locomotion or robosuite task (:data:`~torchrl_vfo.envs.LOCOMOTION_TASKS`,
            :data:`~torchrl_vfo.envs.robosuite.ROBOSUITE_TASKS`).

    Keyword Args:
        reward_transform (ObservationRewardTransform, optional): the imitation reward.
        num_envs (int): environments (one batched policy call per step). Defaults to ``1``.
        parallel (bool): ``ParallelEnv`` instead of ``SerialEnv``. Defaults to ``False``.
        seed (int, optional): seed of the env (the sub-envs get TorchRL's chain of seeds from it:
            distinct, not ``seed + i``).
        **gym_kwargs: forwarded to ``gymnasium.make`` (e.g. ``max_episode_steps``).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_vfo.data.collect import make_collection_env
        >>> env = make_collection_env("Hopper-v5", seed=0)
        >>> check_env_specs(env)
        >>> td = env.rollout(3)
        >>> td["next", "reward"].sum().item(), bool(td["next", "env_reward"].ne(0).all())
        (0.0, True)
    """
    _check_task(task)
    if num_envs < 1:
        raise ValueError(f"num_envs must be positive, got {num_envs}.")
    make = functools.partial(_single_env, task, reward_transform, gym_kwargs)
    if num_envs == 1:
        env = make()
    else:
        env = (ParallelEnv if parallel else SerialEnv)(num_envs, make)
    if seed is not None:
        env.set_seed(seed)
    return env


def _single_env(task: str, reward_transform, gym_kwargs: dict) -> TransformedEnv:
    transform = ObservationRewardTransform() if reward_transform is None else reward_transform.clone()
    return TransformedEnv(
        make_base_env(task, **gym_kwargs),  # GymEnv, or a robosuite task's RobosuiteEnv
        Compose(DoubleToFloat(), RenameTransform(["reward"], [ENV_REWARD_KEY], create_copy=True), transform),
    )


def _seeded_env(task: str, reward_transform, gym_kwargs: dict, num_envs: int, seed: int) -> EnvBase:
    """A picklable env factory (Ray workers build their envs from it)."""
    return make_collection_env(task, reward_transform=reward_transform, num_envs=num_envs, seed=seed,
                               **gym_kwargs)


def to_dataset_layout(batch: TensorDictBase, action_spec=None) -> tuple[TensorDict, np.ndarray]:
    """A collector's flat batch of complete episodes (contiguous, each ending with
    ``("next", "done")``, as ``trajs_per_batch`` with ``traj_format="cat"`` yields) in the
    dataset layout: ``("next", "reward")`` the true reward (from ``("next", "env_reward")``),
    ``("next", "imitation_reward")`` the transform's, ``episode`` and ``step`` indices, actions
    clipped to ``action_spec`` (what the env applied; the rollout path clips the same way).
    Returns ``(data, returns)``. Raises if the batch does not end an episode.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.data.collect import to_dataset_layout
        >>> done = torch.tensor([False, True, False, False, True]).unsqueeze(-1)
        >>> batch = TensorDict({"observation": torch.zeros(5, 2), "action": torch.zeros(5, 1),
        ...     "next": {"observation": torch.zeros(5, 2), "reward": torch.zeros(5, 1),
        ...              "env_reward": torch.ones(5, 1), "done": done, "terminated": done,
        ...              "truncated": torch.zeros(5, 1, dtype=torch.bool)}}, [5])
        >>> data, returns = to_dataset_layout(batch)
        >>> data["episode"].tolist(), data["step"].tolist(), returns.tolist()
        ([0, 0, 1, 1, 1], [0, 1, 0, 1, 2], [2.0, 3.0])
    """
    done = batch.get(("next", "done")).reshape(-1)
    if not bool(done[-1]):
        raise ValueError("The batch does not end with a complete episode (its last ('next', 'done') is False).")
    ends = done.nonzero().squeeze(-1)
    lengths = torch.diff(ends, prepend=torch.tensor([-1])).tolist()
    episode = torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths))
    step = torch.cat([torch.arange(n) for n in lengths])
    action = batch.get("action").float()
    if action_spec is not None:
        bounds = spec_bounds(action_spec)
        action = action.clamp(torch.as_tensor(bounds["low"]), torch.as_tensor(bounds["high"]))
    env_reward = batch.get(("next", ENV_REWARD_KEY)).float()
    data = TensorDict({
        "observation": batch.get("observation").float(),
        "action": action,
        "episode": episode,
        "step": step,
        "next": {
            "observation": batch.get(("next", "observation")).float(),
            "reward": env_reward,
            IMITATION_REWARD_KEY: batch.get(("next", "reward")).float(),
            "terminated": batch.get(("next", "terminated")).bool(),
            "truncated": batch.get(("next", "truncated")).bool(),
            "done": batch.get(("next", "done")).bool(),
        },
    }, batch_size=[done.numel()])
    sums = torch.zeros(len(lengths), dtype=torch.float64).index_add_(0, episode, env_reward.reshape(-1).double())
    return data, sums.numpy()


def _first_episodes(data: TensorDict, returns: np.ndarray, num_episodes: int):
    if len(returns) < num_episodes:
        raise RuntimeError(f"Collected {len(returns)} complete episodes, expected {num_episodes}.")
    return data[data["episode"] < num_episodes], returns[:num_episodes]


def _collect_torchrl(task, policy, num_episodes, *, num_envs, seed, exploration_type, reward_transform,
                     parallel, gym_kwargs, action_spec):
    from torchrl.collectors import Collector

    num_envs = max(1, min(num_envs, num_episodes))
    env = make_collection_env(task, reward_transform=reward_transform, num_envs=num_envs,
                              parallel=parallel, seed=seed, **gym_kwargs)
    collector = Collector(env, policy, frames_per_batch=64 * num_envs, total_frames=-1,
                          exploration_type=exploration_type, auto_register_policy_transforms=False)
    keys = (*_KEYS, ("next", "reward"), ("next", ENV_REWARD_KEY), _TRAJ_IDS)
    parts, finished = [], set()
    try:
        for batch in collector:
            batch = batch.select(*keys)
            parts.append(batch)
            finished.update(batch.get(_TRAJ_IDS)[batch.get(("next", "done")).squeeze(-1)].tolist())
            if finished.issuperset(range(num_episodes)):
                break
    finally:
        collector.shutdown()
    return to_dataset_layout(_first_started(parts, num_episodes), action_spec)


_TRAJ_IDS = ("collector", "traj_ids")


def _first_started(parts: list[TensorDict], num_episodes: int) -> TensorDict:
    """The episodes ``0 … num_episodes - 1`` by the collector's trajectory ids, which it gives in
    the order the episodes *start*, one after another: every length is kept alike, where keeping
    the first episodes to finish (``trajs_per_batch``) would drop the long ones still running."""
    frames = torch.cat(parts, dim=parts[0].ndim - 1).reshape(-1)  # env-major: each env in time order
    ids = frames.get(_TRAJ_IDS)
    frames = frames[ids < num_episodes]
    order = torch.sort(frames.get(_TRAJ_IDS), stable=True).indices  # an episode lives in one env
    return frames[order].exclude("collector")


def _collect_ray(task, policy, num_episodes, *, num_envs, seed, exploration_type, reward_transform,
                 gym_kwargs, action_spec, ray_workers, ray_worker_cpus):
    if not _has_ray:
        raise ImportError('collector="ray" needs Ray: pip install "ray[default]".')
    from torchrl.collectors.distributed import RayCollector

    workers = max(1, min(ray_workers, num_episodes))
    per_worker = math.ceil(num_episodes / workers)
    factories = [functools.partial(_seeded_env, task, reward_transform, gym_kwargs, num_envs, seed + 10_007 * i)
                 for i in range(workers)]
    collector = RayCollector(
        factories, policy, frames_per_batch=64 * num_envs, total_frames=2**62, sync=False,
        exploration_type=exploration_type, trajs_per_batch=per_worker,
        collector_kwargs={"traj_format": "cat", "auto_register_policy_transforms": False},
        remote_configs={"num_cpus": ray_worker_cpus, "num_gpus": None, "memory": 1024**3},
        num_collectors=workers,
    )
    parts, returns, count = [], [], 0
    try:
        for batch in collector:  # one batch of ``per_worker`` complete episodes from one worker
            data, rets = to_dataset_layout(
                batch.select(*_KEYS, ("next", "reward"), ("next", ENV_REWARD_KEY)).cpu(), action_spec)
            data["episode"] += count
            parts.append(data)
            returns.append(rets)
            count += len(rets)
            if count >= num_episodes:
                break
    finally:
        collector.shutdown()
    return torch.cat(parts), np.concatenate(returns)


def _collect_rollout(task, policy, num_episodes, *, num_envs, seed, exploration, reward_transform):
    data, returns = rollout_episodes(task, policy, num_episodes, num_envs=num_envs, seed=seed,
                                     exploration=exploration)
    transform = ObservationRewardTransform() if reward_transform is None else reward_transform
    flagged = TensorDict({"is_expert": torch.zeros(*data.batch_size, 1, dtype=torch.bool),  # every env row is background
                          "next": {"observation": data.get(("next", "observation"))}}, batch_size=data.batch_size)
    imitation = transform(flagged).get(("next", transform.reward_key))
    data.set(("next", IMITATION_REWARD_KEY), imitation.float())
    # the TorchRL path's key order, so that both paths write the same files
    return data.select("observation", "action", "episode", "step", ("next", "observation"), ("next", "reward"),
                       ("next", IMITATION_REWARD_KEY), ("next", "terminated"), ("next", "truncated"),
                       ("next", "done")), returns


@torch.no_grad()
def collect_episodes(
    task: str,
    policy,
    num_episodes: int,
    *,
    collector: str = "rollout",
    num_envs: int = 16,
    seed: int = 0,
    exploration: str = "random",
    reward_transform: ObservationRewardTransform | None = None,
    parallel: bool = False,
    ray_workers: int = 2,
    ray_worker_cpus: float = 1.0,
    **gym_kwargs,
) -> tuple[TensorDict, np.ndarray]:
    """``num_episodes`` complete episodes of ``policy`` on ``task`` in the dataset layout (see the
    module docstring), through ``collector`` (``"torchrl"``, ``"rollout"`` or ``"ray"``).

    The signature is :func:`~torchrl_vfo.data.rollout.rollout_episodes`', so that
    :func:`~torchrl_vfo.data.generation.rollout_into` builds sharded datasets with any collector.

    Episodes: the rollout path's episode ``i`` is reset with seed ``seed + i`` (independent of
    ``num_envs``); the TorchRL path seeds its envs with ``seed`` (the sub-envs: TorchRL's chain
    of seeds from it) and keeps the first ``num_episodes`` episodes to *start* (the collector's
    trajectory ids), whatever their lengths. The Ray path (worker ``w`` seeded ``seed + 10007
    w``) keeps the first batches of ``num_episodes / ray_workers`` episodes its workers
    return, each the first episodes to *finish* on that worker (``trajs_per_batch``): the
    ``num_envs - 1`` episodes still running there are dropped, a bias towards short episodes of
    order ``num_envs / (num_episodes / ray_workers)`` (none with ``num_envs=1``); its workers
    sample actions from unseeded generators, so its episodes are not reproducible.

    Args:
        task (str): a locomotion or robosuite task.
        policy: a TorchRL policy module reading ``"observation"`` and writing ``"action"``.
        num_episodes (int): complete episodes to collect.

    Keyword Args:
        collector (str): ``"torchrl"``, ``"rollout"`` (default) or ``"ray"``.
        num_envs (int): envs stepped together (per Ray worker for ``"ray"``).
        seed (int): base seed.
        exploration (str): ``"random"`` (sample the policy, the paper's) or ``"deterministic"``.
        reward_transform (ObservationRewardTransform, optional): the env's imitation reward
            (default VfO-bin's: every env transition is background, reward ``0``).
        parallel (bool): ``"torchrl"`` with a :class:`~torchrl.envs.ParallelEnv`.
        ray_workers (int): remote collectors of ``"ray"``; ``ray_worker_cpus``: CPUs each takes.
        **gym_kwargs: forwarded to ``gymnasium.make`` (a robosuite task: to
            :class:`~torchrl_vfo.envs.robosuite.RobosuiteEnv`; TorchRL paths only).

    Returns:
        ``(data, returns)``: a flat ``TensorDict`` of transitions and the ``[num_episodes]``
        array of undiscounted true returns.

    Examples:
        >>> from torchrl_vfo.data.collect import collect_episodes
        >>> from torchrl_vfo.data.generation import action_spec_for
        >>> from torchrl_vfo.modules import make_actor
        >>> actor = make_actor("discrete", 11, action_spec_for("Hopper-v5"), (8,))
        >>> a, _ = collect_episodes("Hopper-v5", actor, 2, collector="torchrl", num_envs=2)
        >>> b, _ = collect_episodes("Hopper-v5", actor, 2, collector="rollout", num_envs=2)
        >>> set(a.keys(True, True)) == set(b.keys(True, True)), int(a["episode"].max())
        (True, 1)
        >>> int(a["next", "done"].sum()), float(a["next", "imitation_reward"].abs().sum())
        (2, 0.0)
    """
    _check_task(task)
    if collector not in COLLECTORS:
        raise ValueError(f"Unknown collector {collector!r}: expected one of {', '.join(COLLECTORS)}.")
    if isinstance(num_episodes, bool) or not isinstance(num_episodes, int) or num_episodes <= 0:
        raise ValueError(f"num_episodes must be a positive integer, got {num_episodes!r}.")
    if policy is None:
        raise TypeError("collect_episodes needs a policy module (self-improvement collects with the trained policy).")
    if collector == "rollout":
        if gym_kwargs:
            raise ValueError(f"collector='rollout' takes no gymnasium kwargs, got {sorted(gym_kwargs)}.")
        return _collect_rollout(task, policy, num_episodes, num_envs=num_envs, seed=seed, exploration=exploration,
                                reward_transform=reward_transform)
    from torchrl_vfo.data.generation import action_spec_for

    kwargs = {"num_envs": num_envs, "seed": seed, "exploration_type": _exploration(exploration),
              "reward_transform": reward_transform, "gym_kwargs": gym_kwargs,
              "action_spec": action_spec_for(task)}
    if collector == "torchrl":
        data, returns = _collect_torchrl(task, policy, num_episodes, parallel=parallel, **kwargs)
    else:
        data, returns = _collect_ray(task, policy, num_episodes, ray_workers=ray_workers,
                                     ray_worker_cpus=ray_worker_cpus, **kwargs)
    return _first_episodes(data, returns, num_episodes)


def collect_dataset(
    path: str | Path,
    task: str,
    policy,
    num_episodes: int,
    *,
    card: dict | None = None,
    seed: int = 0,
    collector: str = "rollout",
    exploration: str = "random",
    num_envs: int = 16,
    chunk_episodes: int = 100,
    reward_transform: ObservationRewardTransform | None = None,
    desc: str = "collect",
    **collect_kwargs,
) -> Path:
    """Collects ``num_episodes`` episodes of ``policy`` (:func:`collect_episodes`) into the dataset
    ``path``, with a card, in the store of the SIBench datasets: sharded, resumable and atomic
    (:class:`~torchrl_vfo.data.store.ShardedBuild`, ``chunk_episodes`` per shard; a killed
    collection continues at its last complete shard). A complete dataset with the same settings
    is reused; one with other settings raises.

    The card records ``card`` (e.g. the source policy and iteration), the collection settings,
    the return statistics of the true reward, every episode's return and the action bounds.

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.data.collect import collect_dataset
        >>> from torchrl_vfo.data.generation import action_spec_for
        >>> from torchrl_vfo.data.store import load_dataset
        >>> from torchrl_vfo.modules import make_actor
        >>> actor = make_actor("discrete", 11, action_spec_for("Hopper-v5"), (8,))
        >>> path = collect_dataset(tempfile.mkdtemp() + "/d", "Hopper-v5", actor, 3, collector="torchrl",
        ...                        num_envs=1, chunk_episodes=2, card={"source_policy": "doc"})
        >>> data, card = load_dataset(path)
        >>> card["episodes"], len(card["episode_returns"]), card["collector"], len(card["shards"])
        (3, 3, 'torchrl', 2)
    """
    from torchrl_vfo.data.generation import action_spec_for, rollout_into, success_stats

    if collector not in COLLECTORS:
        raise ValueError(f"Unknown collector {collector!r}: expected one of {', '.join(COLLECTORS)}.")
    settings = {"task": task, "episodes": num_episodes, "seed": seed, "collector": collector,
                "exploration": exploration, **(card or {})}
    if cached(path, settings):
        return Path(path)
    build = ShardedBuild(path, {**settings, "chunk_episodes": chunk_episodes, "num_envs": num_envs})
    rollout: Callable = functools.partial(collect_episodes, collector=collector, reward_transform=reward_transform,
                                          **collect_kwargs)
    returns = rollout_into(build, task, policy, num_episodes, seed=seed, exploration=exploration, num_envs=num_envs,
                           chunk_episodes=chunk_episodes, desc=desc, rollout=rollout)
    transform = reward_transform or ObservationRewardTransform()
    full = {
        "kind": "self_collected",
        **settings,
        **return_stats(returns),
        **success_stats(task, returns),  # a robosuite task's: the fraction of successful episodes
        "episode_returns": returns,
        "reward": "true environment reward (next/reward); next/imitation_reward: ObservationRewardTransform "
                  f"({transform.mode}) in the collection env, every row background",
        "action_spec": spec_bounds(action_spec_for(task)),
    }
    return build.finalize(full)


__all__ = ["COLLECTORS", "collect_dataset", "collect_episodes", "make_collection_env", "to_dataset_layout"]
