"""Generating the datasets of an experiment: expert demonstrations (the shipped SAC experts'
rollouts, or a robosuite task's scripted demonstrations) and BC-policy background data.

This is what makes ``python recipes/vfo_offline.py`` run with no download: the expert is a
policy checkpoint shipped with the package; demonstrations are its rollouts with the actions
set apart; the background data are rollouts of a BC policy trained on ``d`` of those
demonstrations (one rung of the paper's SIBench ladder, Section 4.1 of
https://arxiv.org/abs/2507.06701). Everything is cached on disk with a card.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
import tqdm
from tensordict import TensorDictBase
from torchrl._utils import logger as torchrl_logger
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_vfo._torchrl_fixes import SingleForwardBCLoss
from torchrl_vfo.checkpoint import load_checkpoint, save_checkpoint, write_json
from torchrl_vfo.data.experts import load_expert, load_expert_card
from torchrl_vfo.data.image_rollout import image_rollout, image_settings
from torchrl_vfo.data.rollout import rollout_episodes
from torchrl_vfo.data.store import (
    ShardedBuild,
    cached,
    dataset_exists,
    load_dataset,
    read_card,
    return_stats,
    spec_bounds,
)
from torchrl_vfo.envs.gym import task_spec
from torchrl_vfo.envs.robosuite import (
    LOW_DIM_KEYS,
    ROBOSUITE_TASKS,
    RobosuiteGymEnv,
    _require_robosuite,
    image_tag,
    robosuite_task,
)
from torchrl_vfo.envs.robosuite_demos import record_demos
from torchrl_vfo.modules import make_actor

EXPERT_KEYS = ("observation", "episode", "step", ("next", "observation"), ("next", "terminated"),
               ("next", "truncated"), ("next", "done"))


def action_spec_for(task: str) -> Bounded:
    """The ``[-1, 1]^A`` action box of a task (locomotion, or robosuite's ``OSC_POSE`` + gripper)."""
    dim = task_spec(task).action_dim
    return Bounded(-torch.ones(dim), torch.ones(dim), (dim,))


def success_stats(task: str, returns) -> dict:
    """``{"success_rate": ...}`` for a task whose return is its success (the robosuite tasks:
    sparse reward 1 on success, and a success ends the episode, so each return is 0 or 1), the
    fraction of episodes with a positive return; ``{}`` for any other task, whose cards keep
    their return statistics only.

    Examples:
        >>> from torchrl_vfo.data.generation import success_stats
        >>> success_stats("Lift", [1.0, 0.0, 0.0, 1.0]), success_stats("Hopper-v5", [3000.0])
        ({'success_rate': 0.5}, {})
    """
    if task not in ROBOSUITE_TASKS:
        return {}
    returns = [float(r) for r in returns]
    return {"success_rate": sum(r > 0 for r in returns) / max(len(returns), 1)}


def select_episodes(data: TensorDictBase, num_episodes: int) -> TensorDictBase:
    """The transitions of the first ``num_episodes`` episodes (by the ``"episode"`` index)."""
    available = int(data["episode"].max()) + 1
    if num_episodes > available:
        raise ValueError(f"Asked for {num_episodes} episodes but the dataset has {available}.")
    return data[data["episode"] < num_episodes]


def rollout_into(
    build: ShardedBuild,
    task: str,
    policy,
    num_episodes: int,
    *,
    seed: int,
    exploration: str,
    num_envs: int = 16,
    chunk_episodes: int = 100,
    desc: str = "rollout",
    rollout=None,
) -> list[float]:
    """Rolls ``policy`` out into the shards of ``build``, ``chunk_episodes`` episodes per shard,
    skipping the shards already complete (resume). Episode ``i`` is seeded with ``seed + i``
    and the torch RNG is reseeded per shard, so a resumed build equals an uninterrupted one run
    with the same ``num_envs``.
    Returns every episode's return, in order.

    ``rollout`` collects one shard: a callable with :func:`~torchrl_vfo.data.rollout.rollout_episodes`'
    signature (``(task, policy, count, *, num_envs, seed, exploration) -> (data, returns)``),
    e.g. :func:`~torchrl_vfo.data.collect.collect_episodes` with a TorchRL collector (default:
    :func:`~torchrl_vfo.data.rollout.rollout_episodes`)."""
    if chunk_episodes <= 0:
        raise ValueError(f"chunk_episodes must be positive, got {chunk_episodes}.")
    rollout = rollout_episodes if rollout is None else rollout  # looked up at call time
    starts = list(range(0, num_episodes, chunk_episodes))
    pbar = tqdm.tqdm(total=num_episodes, desc=desc, leave=False)
    for index, first in enumerate(starts):
        count = min(chunk_episodes, num_episodes - first)
        if not build.has_shard(index):
            torch.manual_seed(seed + first)
            data, returns = rollout(
                task, policy, count, num_envs=num_envs, seed=seed + first, exploration=exploration,
            )
            data["episode"] += first
            build.write_shard(index, data, {"first_episode": first, "episode_returns": [float(r) for r in returns]})
        pbar.update(count)
    pbar.close()
    return [r for index in range(len(starts)) for r in build.shard_meta(index)["episode_returns"]]



def train_bc(
    actor,
    data: TensorDictBase,
    *,
    steps: int,
    batch_size: int = 256,
    lr: float = 3e-4,
    progress: bool = True,
    desc: str = "BC",
):
    """Behaviour cloning of ``actor`` on ``data`` (observation, action) with TorchRL's ``BCLoss`` (single-forward fix)."""
    if "action" not in data.keys():
        raise KeyError("Behaviour cloning needs an 'action' entry in the data.")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.batch_size.numel()), batch_size=batch_size)
    rb.extend(data.select("observation", "action"))
    loss = SingleForwardBCLoss(actor)
    optim = torch.optim.Adam(loss.parameters(), lr=lr)
    for _ in tqdm.trange(steps, desc=desc, disable=not progress, leave=False):
        out = loss(rb.sample())
        optim.zero_grad()
        out["loss_bc"].backward()
        optim.step()
    return actor


def demos_path(root, task: str, episodes: int, seed: int = 0, exploration: str = "deterministic") -> Path:
    """Directory of the expert demos :func:`build_expert_demos` writes."""
    return Path(root) / task / f"expert_n{episodes}_s{seed}_{exploration}"


def ladder_path(root, task: str, level: int, episodes: int, seed: int = 0, head: str = "discrete",
                image_keys=()) -> Path:
    """Directory of the background dataset of ladder level ``d`` (:func:`build_bc_background`);
    an image dataset's name ends with :func:`~torchrl_vfo.envs.robosuite.image_tag`."""
    return Path(root) / task / f"background_bc{level}_{head}_n{episodes}_s{seed}{image_tag(image_keys)}"


def build_expert_demos(
    root: str | Path,
    task: str,
    num_episodes: int,
    *,
    seed: int = 0,
    expert_dir: str | Path | None = None,
    exploration: str = "deterministic",
    num_envs: int = 16,
    chunk_episodes: int = 100,
) -> dict:
    """Rolls out the shipped expert into two datasets: ``observations`` (no action, no reward)
    and ``actions`` (the same rows' actions and rewards, for privileged baselines only).

    Returns the two paths. Cached: an existing complete pair is reused; an interrupted build
    resumes from its last complete shard.
    """
    root = Path(root)
    group = demos_path(root, task, num_episodes, seed, exploration)
    paths = {"observations": group / "observations", "actions": group / "actions"}
    expert_card = load_expert_card(task, expert_dir)
    if all(dataset_exists(p) for p in paths.values()):
        _, card = load_dataset(paths["observations"], check_values=False)
        if card.get("expert_card_return_mean") != expert_card.get("return_mean"):
            raise ValueError(
                f"The cached expert demonstrations {group} come from another expert "
                f"checkpoint (its card's return {card.get('expert_card_return_mean')}, this "
                f"one's {expert_card.get('return_mean')}). Delete them or use another data root."
            )
        return paths
    settings = {"task": task, "episodes": num_episodes, "seed": seed, "exploration": exploration,
                "chunk_episodes": chunk_episodes, "expert_card_return_mean": expert_card.get("return_mean")}
    build = ShardedBuild(group, settings)
    actor, expert_card = load_expert(task, expert_dir)
    torchrl_logger.info(f"Rolling out {num_episodes} expert episodes on {task}")
    returns = rollout_into(build, task, actor, num_episodes, seed=seed, exploration=exploration,
                           num_envs=num_envs, chunk_episodes=chunk_episodes, desc="expert demos")
    card = {
        "kind": "expert",
        "source_policy": f"expert ({expert_card.get('algorithm', 'unknown')})",
        **settings,
        **return_stats(returns),
        "episode_returns": returns,
        "action_spec": spec_bounds(action_spec_for(task)),
    }
    build.finalize(card, {
        "observations": (EXPERT_KEYS, {}),
        "actions": (("action", "episode", "step", ("next", "reward")), {"kind": "expert_actions"}),
    })
    return paths


# the actions' half of a scripted demonstration set (its expert set holds EXPERT_KEYS): actions,
# rewards and success labels, kept apart for the privileged baselines
_SCRIPTED_ACTION_KEYS = ("action", "episode", "step", ("next", "reward"), ("next", "success"))


def scripted_demos_path(root, task: str, episodes: int, seed: int = 0, image_keys=()):
    """Directory of the demonstrations :func:`build_scripted_demos` writes (with images:
    suffixed by :func:`~torchrl_vfo.envs.robosuite.image_tag`)."""
    return Path(root) / task / f"scripted_n{episodes}_s{seed}{image_tag(image_keys)}"


def build_scripted_demos(
    root,
    task: str,
    num_episodes: int = 200,
    *,
    seed: int = 0,
    noise: float = 1.0,
    chunk_episodes: int = 50,
    progress: bool = False,
    image_keys=(),
) -> dict:
    """Records ``num_episodes`` successful scripted demonstrations of a robosuite task into the
    dataset store: ``observations`` (the expert set: observations, the individual
    low-dimensional keys, episode/step indices and the termination flags; no action, reward or
    success label) and ``actions`` (the same rows' actions, sparse rewards and success labels,
    for privileged baselines only), with cards (demonstrator, attempts, success rate, seeds,
    env settings, versions). The paper's robomimic sets hold 200 demonstrations per task.

    Built in shards of ``chunk_episodes`` successes (shard ``k`` draws its attempts from seeds
    ``seed + 100_000 * k + i``), resumable and atomic
    (:class:`~torchrl_vfo.data.store.ShardedBuild`); a complete pair is reused. Returns the two
    paths.

    With ``image_keys`` (e.g. :data:`~torchrl_vfo.envs.robosuite.IMAGE_KEYS`) the expert set
    also holds the cameras' ``uint8`` images under each key and ``("next", key)``, in a
    directory of its own (``scripted_n{N}_s{seed}_images-<cameras>``); the episodes are those
    of the same build without images (the demonstrator reads the low-dimensional state).

    Examples:
        >>> import pytest, tempfile
        >>> _ = pytest.importorskip("robosuite")
        >>> from torchrl_vfo.data.store import load_dataset
        >>> from torchrl_vfo.data.generation import build_scripted_demos
        >>> paths = build_scripted_demos(tempfile.mkdtemp(), "Lift", 2)
        >>> data, card = load_dataset(paths["observations"])
        >>> "action" in data.keys(), card["episodes"], card["kind"]
        (False, 2, 'expert')
    """
    robosuite = _require_robosuite()  # the optional extra: refused with the install command

    if num_episodes <= 0 or chunk_episodes <= 0:
        raise ValueError(f"num_episodes and chunk_episodes must be positive, got {num_episodes}, {chunk_episodes}.")
    spec = robosuite_task(task)
    image_keys = tuple(image_keys)
    group = scripted_demos_path(root, task, num_episodes, seed, image_keys)
    paths = {"observations": group / "observations", "actions": group / "actions"}
    settings = {"task": task, "episodes": num_episodes, "seed": seed, "noise": noise,
                "chunk_episodes": chunk_episodes}
    settings.update(image_settings(image_keys))  # {} without images
    # another noise or shard size (its attempts' seeds) is another set: refused, naming it
    if all(cached(p, settings) for p in paths.values()):
        return paths
    build = ShardedBuild(group, settings)
    env = RobosuiteGymEnv(task, image_keys=image_keys)
    try:
        for index, first in enumerate(range(0, num_episodes, chunk_episodes)):
            if build.has_shard(index):
                continue
            count = min(chunk_episodes, num_episodes - first)
            data, summary = record_demos(task, count, seed=seed + 100_000 * index, noise=noise, env=env,
                                         progress=progress)
            if summary["successes"] < count:
                raise RuntimeError(
                    f"The {task} demonstrator gave {summary['successes']} successes in "
                    f"{summary['attempts']} attempts, {count} were needed."
                )
            data["episode"] += first
            returns = [float(data["next", "reward"][data["episode"] == first + e].sum()) for e in range(count)]
            build.write_shard(index, data, {**summary, "episode_returns": returns})
    finally:
        env.close()
    metas = [build.shard_meta(i) for i in range(len(range(0, num_episodes, chunk_episodes)))]
    returns = [r for m in metas for r in m["episode_returns"]]
    attempts = sum(m["attempts"] for m in metas)
    lengths = [n for m in metas for n in m["episode_lengths"]]
    card = {
        "kind": "expert",
        "source_policy": "scripted demonstrator (torchrl_vfo.envs.robosuite_demos)",
        **settings,
        "attempts": attempts,
        "success_rate": num_episodes / attempts,
        "attempt_seeds": [s for m in metas for s in m["attempt_seeds"]],
        "episode_lengths": lengths,
        **return_stats(returns),
        "episode_returns": returns,
        "env": {"robosuite": robosuite.__version__, "env_name": task, "robots": "Panda",
                "controller": "OSC_POSE", "control_freq": 20, "horizon": spec.horizon,
                "terminate_on_success": True, "reward": "sparse", "low_dim_keys": list(LOW_DIM_KEYS),
                **image_settings(image_keys)},
        "action_spec": {"low": [-1.0] * spec.action_dim, "high": [1.0] * spec.action_dim},
    }
    extra = tuple(LOW_DIM_KEYS) + tuple(("next", k) for k in LOW_DIM_KEYS)
    extra += image_keys + tuple(("next", k) for k in image_keys)
    build.finalize(card, {
        "observations": (EXPERT_KEYS + extra, {}),
        "actions": (_SCRIPTED_ACTION_KEYS, {"kind": "expert_actions"}),
    })
    return paths


def load_demos(demos: dict, num_demos: int | None = None, *, keys=None) -> TensorDictBase:
    """The expert demonstrations with their actions joined back (for BC/privileged baselines),
    optionally only the first ``num_demos`` episodes and only the observation entries ``keys``
    (``"episode"`` is always kept; e.g. no images for a BC policy that reads none); errors name
    what is missing."""
    obs, obs_card = load_dataset(demos["observations"])
    act, _ = load_dataset(demos["actions"], required_keys=("action",))
    available = int(obs_card.get("episodes", int(obs["episode"].max()) + 1))
    if num_demos is not None and num_demos > available:
        raise ValueError(
            f"{num_demos} demonstrations requested but only {available} are available in "
            f"{Path(demos['observations']).parent}."
        )
    merged = (obs if keys is None else obs.select(*keys, "episode")).to_tensordict()
    merged.update(act.select("action").to_tensordict())
    return merged if num_demos is None else select_episodes(merged, num_demos)


def demos_fingerprint(demos: dict, num_demos: int) -> dict:
    """What identifies the first ``num_demos`` demonstrations of ``demos`` (the paths of
    :func:`build_expert_demos` or :func:`build_scripted_demos`): their source and seed (an
    imported robomimic file's observation keys), the expert's card return or the
    demonstrator's noise, and the episodes' returns.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.data.generation import demos_fingerprint
        >>> from torchrl_vfo.data.store import save_dataset
        >>> path = save_dataset(TensorDict(observation=torch.zeros(4, 2), batch_size=[4]), tempfile.mkdtemp() + "/obs",
        ...                     {"source_policy": "expert", "seed": 0, "episode_returns": [1.0, 2.0]})
        >>> demos_fingerprint({"observations": path}, 1)
        {'source_policy': 'expert', 'seed': 0, 'episode_returns': [1.0]}
    """
    card = read_card(demos["observations"])
    out = {k: card[k] for k in ("source_policy", "obs_keys", "seed", "exploration", "noise", "expert_card_return_mean")
           if k in card}
    out["episode_returns"] = list(card.get("episode_returns", []))[:num_demos]
    return out


class _RungPolicyCarry:
    """A rung's trained BC policy kept outside the data root (:func:`build_bc_background`'s
    ``policy_carry``): ``<dir>/<task>/<rung>.pt`` and ``<rung>.json`` (the settings it was
    trained with, the demonstrations' fingerprint among them)."""

    def __init__(self, directory, task: str, rung: str, settings: dict):
        self.settings = settings
        self.file = None if directory is None else Path(directory) / task / f"{rung}.pt"

    def _recorded(self):
        try:
            return json.loads(self.file.with_suffix(".json").read_text())
        except (OSError, ValueError):  # missing or unreadable: not this rung's
            return None

    def load(self, actor) -> bool:
        if self.file is None or not self.file.exists():
            return False
        record = self.file.with_suffix(".json")
        if self._recorded() != self.settings:
            torchrl_logger.info(f"The carried BC policy {self.file} was trained with other settings "
                                f"or demonstrations ({record}): training BC afresh.")
            return False
        state = load_checkpoint(self.file)  # a corrupt file: CheckpointError naming it
        try:
            actor.load_state_dict(state)
        except RuntimeError as err:
            raise ValueError(f"The carried BC policy {self.file} does not fit this rung's network "
                             f"({err}); delete it to train BC afresh.") from err
        torchrl_logger.info(f"BC policy from the carry {self.file} (no BC training)")
        return True

    def current(self) -> bool:
        """Whether the carry already holds this rung's policy (same settings)."""
        return self.file is not None and self.file.exists() and self._recorded() == self.settings

    def save(self, state: dict) -> None:
        if self.file is None or self.current():
            return
        save_checkpoint(self.file, state)
        write_json(self.file.with_suffix(".json"), self.settings)


def build_bc_background(
    root: str | Path,
    task: str,
    demos: dict,
    num_demos: int,
    num_episodes: int,
    *,
    seed: int = 0,
    head: str = "discrete",
    num_cells=(512, 512),
    bc_steps: int = 5_000,
    exploration: str = "random",
    num_envs: int = 16,
    chunk_episodes: int = 100,
    image_keys=(),
    policy_carry: str | Path | None = None,
) -> Path:
    """Trains BC on ``num_demos`` expert demonstrations and rolls it out into a background
    dataset of ``num_episodes`` episodes (observations, actions, true rewards, termination):
    one rung of the SIBench ladder. The BC policy's weights are kept beside the data
    (``policy.pt``). Cached by its settings; an interrupted build resumes with the same policy.

    With ``image_keys`` (a robosuite task's cameras) the rollouts also record the ``uint8``
    camera images (:func:`~torchrl_vfo.data.image_rollout.rollout_image_episodes`), into a
    directory of their own (:func:`ladder_path`); the BC policy still reads the
    low-dimensional ``"observation"``, so it is the policy of the build without images.

    ``bc_steps`` is taken as given (5,000 by default, whatever the task);
    :func:`~torchrl_vfo.data.sibench.build_ladder` uses the task's default
    (:func:`~torchrl_vfo.data.sibench.default_bc_steps`) when it is not given.

    ``policy_carry`` (a directory, e.g. in the repository): the trained BC policy is also kept
    there (``<task>/<rung>.pt`` with the settings it was trained with beside it, ~2.3 MB at 512
    units), and a build that finds a carried policy of the same settings and demonstrations
    rolls it out instead of training BC again, so a machine without the data root rebuilds a
    50,000-step rung in the minutes of its rollouts. A carried policy of other settings is left
    alone (BC is trained and the carry replaced).
    """
    root = Path(root)
    path = ladder_path(root, task, num_demos, num_episodes, seed, head, image_keys)
    settings = {
        "source_policy": f"BC ({head}, {list(num_cells)}) on {num_demos} expert demos",
        "bc_steps": bc_steps,
        "exploration": exploration,
        **image_settings(image_keys),
    }
    # which demonstrations the BC saw (another expert, seed or demonstrator is other data)
    settings["demonstrations"] = demos_fingerprint(demos, num_demos)
    # the per-task default may differ from the steps an older rung was built with
    hints = {"bc_steps": "A rung built with other BC steps is reused with ladder.bc_steps=<its bc_steps> "
                         "(recipes/sibench.py).",
             "demonstrations": "The rung's BC was trained on other demonstrations (another expert, seed or "
                               "demonstrator): delete the rung to rebuild it from these."}
    carry = _RungPolicyCarry(policy_carry, task, path.name, {**settings, "num_cells": list(num_cells),
                                                            "head": head, "seed": seed})
    if cached(path, settings, hints=hints, since=("demonstrations",)):
        # a rung built before its carry was asked for (read only when the carry lacks it)
        if policy_carry is not None and not carry.current() and (path / "policy.pt").exists():
            carry.save(load_checkpoint(path / "policy.pt"))
        return path
    demos_td = load_demos(demos, num_demos, keys=("observation",))  # BC reads no image
    # (the fingerprint stays out of the build's settings: an interrupted build of the same demos,
    # from before it was recorded, keeps its trained policy)
    build = ShardedBuild(path, {**{k: v for k, v in settings.items() if k != "demonstrations"},
                                "demos": str(demos["observations"]), "episodes": num_episodes,
                                "seed": seed, "chunk_episodes": chunk_episodes})
    spec = task_spec(task)
    torch.manual_seed(seed)
    actor = make_actor(head, spec.obs_dim, action_spec_for(task), num_cells)
    policy_file = build.work / "policy.pt"
    if policy_file.exists():
        actor.load_state_dict(torch.load(policy_file, weights_only=True))
    elif carry.load(actor):
        save_checkpoint(policy_file, actor.state_dict())
    else:
        train_bc(actor, demos_td, steps=bc_steps, desc=f"BC on {num_demos} demos")
        save_checkpoint(policy_file, actor.state_dict())
    carry.save(actor.state_dict())
    torchrl_logger.info(f"Rolling out the BC({num_demos}) policy for {num_episodes} episodes")
    returns = rollout_into(build, task, actor, num_episodes, seed=seed + 7919, exploration=exploration,
                           num_envs=num_envs, chunk_episodes=chunk_episodes,
                           desc=f"background BC({num_demos})", rollout=image_rollout(image_keys))
    card = {
        "kind": "background",
        "task": task,
        **settings,
        "num_demos": num_demos,
        "episodes": num_episodes,
        "seed": seed,
        **return_stats(returns),
        **success_stats(task, returns),
        "episode_returns": returns,
        "action_spec": spec_bounds(action_spec_for(task)),
    }
    return build.finalize(card, files={"policy.pt": policy_file})
