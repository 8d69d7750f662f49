"""SIBench: the self-improvement benchmark data of the VfO paper, built locally.

Bloesch et al. (2025), "Value from Observations", Section 4.1, https://arxiv.org/abs/2507.06701:
the background datasets are a *ladder* of behaviour-cloning policies trained on ``d`` expert
demonstrations, ``d in {1, 2, 5, ..., 1000}``, each rolled out into its own dataset, so the
data quality is graded rather than the usual bimodal expert/random mixture. The bimodal
mixtures are built too, sweeping linearly from all-random to all-expert.

Every dataset is a memory-mapped TensorDict in the TED layout with a card (source policy,
``d``, episodes, seeds, return statistics, versions); builds are sharded, resumable and atomic
(:class:`~torchrl_vfo.data.store.ShardedBuild`).

Layout under ``root/<task>/``::

    expert_n{N}_s{seed}_{exploration}/observations   expert demos, no action key
    expert_n{N}_s{seed}_{exploration}/actions        their actions (privileged baselines only)
    scripted_n{N}_s{seed}/{observations,actions}     the same for a robosuite task (scripted)
    background_bc{d}_{head}_n{M}_s{seed}/            ladder level d (+ policy.pt)
    rollouts_{expert|random}_n{M}_s{seed}/           sources of the bimodal mixtures
    bimodal_e{pct}_n{M}_s{seed}/                     pct % expert episodes, the rest random
    ladder_s{seed}.json                              index of the ladder (levels, returns)

A robosuite task's datasets can also record camera images (``image_keys``, robomimic's
``"<camera>_image"`` entries, ``uint8``): the same datasets, with the images beside the
low-dimensional entries, in directories whose names end with
:func:`~torchrl_vfo.envs.robosuite.image_tag` (e.g. ``background_bc5_discrete_n50_s0_images-
agentview-robot0_eye_in_hand``), so that they never mix with the low-dimensional ones.
"""
from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import torch
from torchrl._utils import logger as torchrl_logger

from torchrl_vfo.checkpoint import write_json
from torchrl_vfo.data.experts import load_expert, load_expert_card
from torchrl_vfo.data.generation import (
    action_spec_for,
    build_bc_background,
    demos_fingerprint,
    demos_path,
    ladder_path,
    rollout_into,
    scripted_demos_path,
    success_stats,
)
from torchrl_vfo.data.image_rollout import image_rollout, image_settings
from torchrl_vfo.data.store import (
    ShardedBuild,
    cached,
    dataset_exists,
    load_dataset,
    read_card,
    return_stats,
    save_dataset,
    spec_bounds,
)
from torchrl_vfo.envs.gym import LOCOMOTION_TASKS, task_spec
from torchrl_vfo.envs.robosuite import ROBOSUITE_TASKS, image_tag
from torchrl_vfo.envs.robosuite_demos import rollout_scripted

# The paper's ladder: BC on d demonstrations.
PAPER_LEVELS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)
# recipes/sibench.py's CPU-scale ladder of a locomotion task (its 100 expert demos).
DEFAULT_LEVELS = (1, 2, 5, 10, 20, 50, 100)
# The robomimic ladder: 200 demonstrations per task (robomimic's proficient-human sets).
ROBOMIMIC_LEVELS = (1, 2, 5, 10, 20, 50, 100, 200)
# BC steps of a ladder's policies (this project's: the paper gives none). 50,000 by default: BC
# on the 100 demonstrations of a locomotion ladder's top rung scores 265 (Walker2d), 888 (Hopper)
# and 4005 (HalfCheetah) after 5,000 steps and 2316, 2869 and 5516 after 50,000, where BC on one
# demonstration stays "bad but non-zero" (Walker2d: 177 and 168); PickPlaceCan's BC on 200 demos
# succeeds in 10% of episodes after 5,000 steps and 65% after 50,000 (docs/sibench.md,
# docs/robosuite.md). Lift keeps 5,000: its ladder already spans 12-86% success there.
DEFAULT_BC_STEPS = 50_000
TASK_BC_STEPS = {"Lift": 5_000}
# Every task SIBench can be built on; "all" is the locomotion tasks, "robomimic" the robosuite ones.
SIBENCH_TASKS = tuple(LOCOMOTION_TASKS) + tuple(ROBOSUITE_TASKS)
TASK_GROUPS = {"all": tuple(LOCOMOTION_TASKS), "robomimic": tuple(ROBOSUITE_TASKS)}


def _check_sibench_task(task: str) -> None:
    if task not in SIBENCH_TASKS:
        raise ValueError(f"Unknown task {task!r}: expected one of {', '.join(SIBENCH_TASKS)}.")


def is_success_task(task: str) -> bool:
    """Whether ``task``'s return is its success (0/1): the sparse-reward robosuite tasks, whose
    episodes end at the first success."""
    return task in ROBOSUITE_TASKS


def return_decimals(task: str) -> int:
    """The decimals a printed return of ``task`` gets: 2 where it is a success rate
    (:func:`is_success_task`), 1 for a locomotion return.

    Examples:
        >>> from torchrl_vfo.data.sibench import return_decimals
        >>> return_decimals("Lift"), return_decimals("Hopper-v5")
        (2, 1)
    """
    return 2 if is_success_task(task) else 1


def default_demos_episodes(task: str) -> int:
    """The expert demonstrations a ladder is built from when ``demos.episodes`` is null: 100
    (locomotion, CPU scale) or 200 (robosuite, the size of robomimic's PH sets).

    Examples:
        >>> from torchrl_vfo.data.sibench import default_demos_episodes, default_levels
        >>> default_demos_episodes("Lift"), default_levels("Lift")
        (200, [1, 2, 5, 10, 20, 50, 100, 200])
        >>> default_demos_episodes("Hopper-v5"), default_levels("Hopper-v5")[-1]
        (100, 100)
    """
    _check_sibench_task(task)
    return 200 if task in ROBOSUITE_TASKS else 100


def default_levels(task: str) -> list[int]:
    """The ladder levels used when ``ladder.levels`` is null: :data:`ROBOMIMIC_LEVELS` for a
    robosuite task, :data:`DEFAULT_LEVELS` for a locomotion one."""
    _check_sibench_task(task)
    return list(ROBOMIMIC_LEVELS if task in ROBOSUITE_TASKS else DEFAULT_LEVELS)


def default_bc_steps(task: str) -> int:
    """The BC training steps of a ladder's policies when ``ladder.bc_steps`` is null:
    :data:`TASK_BC_STEPS` for a task that has an entry (Lift), else :data:`DEFAULT_BC_STEPS`.
    The paper gives no BC budget for its ladders; these are this project's, measured in
    docs/sibench.md and docs/robosuite.md (5,000 steps leave BC on 100 Walker2d demonstrations
    at 265, 50,000 at 2316; PickPlaceCan's at 10% and 65% success).

    Examples:
        >>> from torchrl_vfo.data.sibench import default_bc_steps
        >>> default_bc_steps("HalfCheetah-v5"), default_bc_steps("Lift"), default_bc_steps("PickPlaceCan")
        (50000, 5000, 50000)
    """
    _check_sibench_task(task)
    return TASK_BC_STEPS.get(task, DEFAULT_BC_STEPS)


def _check_images(task: str, image_keys) -> None:
    if image_keys and task not in ROBOSUITE_TASKS:
        raise ValueError(f"Camera images are recorded on the robosuite tasks ({', '.join(ROBOSUITE_TASKS)}) "
                         f"only, not on {task!r}: pass no image_keys.")


def expert_demos_path(root, task: str, episodes: int, seed: int = 0, exploration: str = "deterministic",
                      image_keys=()) -> Path:
    """The directory of a task's expert demonstrations: the shipped expert's rollouts
    (:func:`~torchrl_vfo.data.generation.demos_path`) or, for a robosuite task, the scripted
    demonstrations (:func:`~torchrl_vfo.data.generation.scripted_demos_path`, which have
    no exploration mode; with ``image_keys``, those recorded with the cameras)."""
    _check_images(task, image_keys)
    if task in ROBOSUITE_TASKS:
        return scripted_demos_path(root, task, episodes, seed, image_keys)
    return demos_path(root, task, episodes, seed, exploration)


def bimodal_path(root, task: str, fraction: float, episodes: int, seed: int = 0, image_keys=()) -> Path:
    """Directory of the bimodal dataset with expert fraction ``fraction`` (with images: the
    name ends with :func:`~torchrl_vfo.envs.robosuite.image_tag`)."""
    return Path(root) / task / f"bimodal_e{round(100 * fraction):03d}_n{episodes}_s{seed}{image_tag(image_keys)}"


def resolve_tasks(task: str | Sequence[str]) -> list[str]:
    """``"all"`` -> the four locomotion tasks, ``"robomimic"`` -> the three robosuite tasks; a
    name or a list -> checked names."""
    if isinstance(task, str):
        tasks = list(TASK_GROUPS.get(task, [task]))
    else:
        tasks = list(task)
    for name in tasks:
        task_spec(name)  # unknown task -> clear error
    return tasks


def check_levels(levels: Sequence[int], available_demos: int) -> list[int]:
    """Validates ladder levels: positive, distinct, and at most the demonstrations available."""
    levels = [int(d) for d in levels]
    if not levels:
        raise ValueError("The ladder needs at least one level (ladder.levels is empty).")
    bad = [d for d in levels if d <= 0]
    if bad:
        raise ValueError(f"Ladder levels must be positive numbers of demonstrations, got {bad}.")
    if len(set(levels)) != len(levels):
        raise ValueError(f"Ladder levels repeat: {levels}.")
    too_many = [d for d in levels if d > available_demos]
    if too_many:
        raise ValueError(
            f"Ladder levels {too_many} need more expert demonstrations than the "
            f"{available_demos} available (raise demos.episodes or drop those levels)."
        )
    return sorted(levels)


def build_ladder(
    root: str | Path,
    task: str,
    demos: dict,
    levels: Sequence[int],
    num_episodes: int,
    *,
    seed: int = 0,
    head: str = "discrete",
    num_cells=(512, 512),
    bc_steps: int | None = None,
    exploration: str = "random",
    num_envs: int = 16,
    chunk_episodes: int = 100,
    image_keys=(),
    policy_carry: str | Path | None = None,
) -> list[dict]:
    """Builds (or reuses) one background dataset per ladder level and writes the ladder index.

    Args:
        root (path): data root.
        task (str): a locomotion or robosuite task (:data:`SIBENCH_TASKS`).
        demos (dict): the expert demonstrations (:func:`~torchrl_vfo.data.generation.build_expert_demos`,
            or :func:`~torchrl_vfo.data.generation.build_scripted_demos` for a robosuite task).
        levels (sequence of int): numbers of demonstrations ``d`` the BC policies are trained on.
        num_episodes (int): episodes rolled out per level (paper: 1000).
        bc_steps (int, optional): BC training steps of every level's policy. Defaults to the
            task's (:func:`default_bc_steps`).
        image_keys (sequence of str): on a robosuite task, cameras whose ``uint8`` images the
            background datasets record (:func:`~torchrl_vfo.data.generation.build_bc_background`);
            the index is then ``ladder_s{seed}_images-<cameras>.json``. Default: none.
        policy_carry (path, optional): a directory that keeps every rung's trained BC policy, so
            that a machine without ``root`` rebuilds the rungs without training BC again
            (:func:`~torchrl_vfo.data.generation.build_bc_background`). Default: none.

    Returns:
        one dict per level: ``level``, ``path``, ``episodes``, and the return statistics.

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.data.generation import build_expert_demos
        >>> from torchrl_vfo.data.sibench import build_ladder
        >>> root = tempfile.mkdtemp()
        >>> demos = build_expert_demos(root, "HalfCheetah-v5", 2, num_envs=2)  # doctest: +SKIP
        >>> rows = build_ladder(root, "HalfCheetah-v5", demos, [1, 2], 2, bc_steps=10)  # doctest: +SKIP
    """
    _check_images(task, image_keys)
    bc_steps = default_bc_steps(task) if bc_steps is None else bc_steps
    _, demo_card = load_dataset(demos["observations"], check_values=False)
    levels = check_levels(levels, int(demo_card["episodes"]))
    rows = []
    for d in levels:
        path = build_bc_background(
            root, task, demos, d, num_episodes, seed=seed, head=head, num_cells=num_cells,
            bc_steps=bc_steps, exploration=exploration, num_envs=num_envs,
            chunk_episodes=chunk_episodes, image_keys=image_keys, policy_carry=policy_carry,
        )
        _, card = load_dataset(path, check_values=False)
        rows.append(_row(d, path, card))
    index = {
        "task": task,
        "seed": seed,
        "demos": str(demos["observations"]),
        "expert_demo_return_mean": demo_card["return_mean"],
        **image_settings(image_keys),
        "levels": rows,
    }
    write_json(Path(root) / task / f"ladder_s{seed}{image_tag(image_keys)}.json", index)
    return rows


def _row(level, path: Path, card: dict) -> dict:
    return {
        "level": level,
        "path": str(path),
        "episodes": card["episodes"],
        "num_transitions": card["num_transitions"],
        **{k: card[k] for k in ("return_mean", "return_std", "return_min", "return_max")},
        **({"success_rate": card["success_rate"]} if "success_rate" in card else {}),
        "episode_returns": card["episode_returns"],
    }


def build_rollouts(
    root: str | Path,
    task: str,
    source: str,
    num_episodes: int,
    *,
    seed: int = 0,
    expert_dir: str | Path | None = None,
    exploration: str = "random",
    num_envs: int = 16,
    chunk_episodes: int = 100,
    image_keys=(),
) -> Path:
    """Full TED rollouts (actions and rewards included) of the expert (``source="expert"``) or of
    a uniform-random policy (``source="random"``): the two ends of the bimodal mixtures.

    On a robosuite task the expert is the scripted demonstrator
    (:func:`~torchrl_vfo.envs.robosuite_demos.rollout_scripted`: every attempt kept, failures
    included, as the shipped experts' rollouts are not filtered either; ``exploration`` does
    not apply and is recorded as ``"scripted"``). With ``image_keys`` (robosuite only) both
    record the cameras' ``uint8`` images too, into ``rollouts_{source}_n{M}_s{seed}_images-<cameras>``."""
    if source not in ("expert", "random"):
        raise ValueError(f"Unknown rollout source {source!r}: expected 'expert' or 'random'.")
    _check_images(task, image_keys)
    path = Path(root) / task / f"rollouts_{source}_n{num_episodes}_s{seed}{image_tag(image_keys)}"
    scripted = source == "expert" and task in ROBOSUITE_TASKS
    if scripted:
        exploration = "scripted"
    settings = {"kind": f"rollouts_{source}", "task": task, "episodes": num_episodes, "seed": seed,
                "exploration": exploration if source == "expert" else "uniform", **image_settings(image_keys)}
    policy, rollout = None, {"rollout": image_rollout(image_keys)}
    if scripted:
        settings["expert"] = "scripted demonstrator (torchrl_vfo.envs.robosuite_demos)"
        rollout = {"rollout": functools.partial(rollout_scripted, image_keys=tuple(image_keys))}
    elif source == "expert":
        settings["expert_card_return_mean"] = load_expert_card(task, expert_dir).get("return_mean")
    if cached(path, settings):
        return path
    if source == "expert" and not scripted:
        policy, _ = load_expert(task, expert_dir)
    build = ShardedBuild(path, {**settings, "chunk_episodes": chunk_episodes})
    returns = rollout_into(build, task, policy, num_episodes, seed=seed + 104_729, exploration=exploration,
                           num_envs=num_envs, chunk_episodes=chunk_episodes, desc=f"{source} rollouts", **rollout)
    card = {**settings, "source_policy": settings.get("expert", source), **return_stats(returns),
            **success_stats(task, returns), "episode_returns": returns,
            "action_spec": spec_bounds(action_spec_for(task))}
    return build.finalize(card)


def bimodal_fractions(points: int) -> list[float]:
    """``points`` expert fractions spaced linearly from 0 (all random) to 1 (all expert)."""
    if points < 2:
        raise ValueError(f"The bimodal sweep needs at least 2 points (0 and 1), got {points}.")
    return [i / (points - 1) for i in range(points)]


def build_bimodal(
    root: str | Path,
    task: str,
    fractions: Sequence[float],
    num_episodes: int,
    *,
    seed: int = 0,
    expert_dir: str | Path | None = None,
    exploration: str = "random",
    num_envs: int = 16,
    chunk_episodes: int = 100,
    image_keys=(),
    expert_rollouts: str | Path | None = None,
) -> list[dict]:
    """Builds the bimodal datasets: at fraction ``f``, ``round(f * num_episodes)`` expert
    episodes and the rest uniform-random ones (paper: 1000 episodes at each point). Both sources
    are rolled out once (:func:`build_rollouts`) and each point takes its first episodes.

    The paper mixes "expert demonstrations and trajectories generated with a random policy":
    ``exploration`` should be that of the demonstrations (``recipes/sibench.py`` passes
    ``demos.exploration``, deterministic by default), so the expert half is more episodes of the
    demonstrations' kind (other seeds than the demonstrations themselves). It is recorded in
    every point's card, and a point built from other expert rollouts is refused. On a robosuite
    task the expert half is scripted-demonstrator episodes (:func:`build_rollouts`). With
    ``image_keys`` (robosuite only) every point holds the cameras' ``uint8`` images too
    (:func:`bimodal_path`). ``expert_rollouts``: a dataset of full expert episodes to take the
    expert half from instead (an external expert set's episodes after its demonstrations,
    :func:`~torchrl_vfo.data.interop.source_episodes`; its exploration is recorded as
    ``"dataset"``), holding the images of ``image_keys`` when there are any.

    Returns one dict per point: ``level`` (the expert fraction), ``path``, return statistics.
    """
    for f in fractions:
        if not 0.0 <= f <= 1.0:
            raise ValueError(f"Bimodal expert fractions must lie in [0, 1], got {f}.")
    kw = {"seed": seed, "num_envs": num_envs, "chunk_episodes": chunk_episodes, "image_keys": image_keys}
    if expert_rollouts is not None:
        exploration = "dataset"
        expert = Path(expert_rollouts)
        _, card = load_dataset(expert, required_keys=("action", ("next", "reward")), check_values=False)
        if list(card.get("image_keys", ())) != list(image_keys):
            raise ValueError(f"expert_rollouts {expert} holds the images {card.get('image_keys', [])}, the points "
                             f"{list(image_keys)}: import the source with these image_keys.")
        if card.get("episodes", 0) < num_episodes:
            raise ValueError(f"expert_rollouts {expert} holds {card.get('episodes')} episodes: a point of "
                             f"{num_episodes} episodes may need all of them expert.")
    else:
        if task in ROBOSUITE_TASKS:
            exploration = "scripted"
        expert = build_rollouts(root, task, "expert", num_episodes, expert_dir=expert_dir,
                                exploration=exploration, **kw)
    sources = {"expert": expert, "random": build_rollouts(root, task, "random", num_episodes, **kw)}
    rows = []
    # which rollouts a point mixes (rebuilt expert rollouts, from another expert, are other data)
    source_cards = {name: read_card(p) for name, p in sources.items()}
    for f in fractions:
        n_expert = round(f * num_episodes)
        path = bimodal_path(root, task, f, num_episodes, seed, image_keys)
        point = {"kind": "bimodal", "expert_fraction": f, "episodes": num_episodes, "seed": seed,
                 "expert_exploration": exploration, **image_settings(image_keys),
                 "source_rollouts": {name: {"source_policy": card.get("source_policy"),
                                    "expert_card_return_mean": card.get("expert_card_return_mean"),
                                    "episode_returns": list(card.get("episode_returns", []))[:count]}
                             for (name, card), count in zip(source_cards.items(),
                                                            (n_expert, num_episodes - n_expert))}}
        if not cached(path, point, since=("source_rollouts",)):
            parts, returns, is_expert = [], [], []
            for name, count in (("expert", n_expert), ("random", num_episodes - n_expert)):
                if count == 0:
                    continue
                data, card = load_dataset(sources[name], check_values=False)
                part = data[data["episode"] < count].to_tensordict()
                part["episode"] += len(returns)
                parts.append(part)
                returns += card["episode_returns"][:count]
                is_expert += [name == "expert"] * count
            card = {
                **point, "task": task, "expert_episodes": n_expert,
                "random_episodes": num_episodes - n_expert,
                "source_policy": f"{n_expert} expert + {num_episodes - n_expert} uniform-random episodes",
                "sources": {k: str(v) for k, v in sources.items()},
                **return_stats(returns), **success_stats(task, returns), "episode_returns": returns,
                "episode_is_expert": is_expert,
                "action_spec": spec_bounds(action_spec_for(task)),
            }
            torchrl_logger.info(f"Writing bimodal dataset {path.name}")
            save_dataset(torch.cat(parts), path, card, overwrite=True)
        _, card = load_dataset(path, check_values=False)
        rows.append(_row(f, path, card))
    return rows


SUCCESS_NOTE = ("return = success: the reward is sparse (1 on success) and a success ends the episode, "
                "so an episode's return is 0 or 1 and the return mean is the success rate")


def format_table(rows: list[dict], *, level_name: str = "d", expert_return: float | None = None,
                 success: bool | None = None) -> str:
    """A markdown table of a ladder or a bimodal sweep (one row per level).

    With ``success`` (default: whether the rows hold a ``success_rate``, as the robosuite
    tasks' cards do) the table has a success-rate column, the returns get two decimals and a
    note below says that the return is the success (:data:`SUCCESS_NOTE`).

    Examples:
        >>> from torchrl_vfo.data.sibench import format_table
        >>> row = {"level": 1, "episodes": 4, "num_transitions": 900, "success_rate": 0.25,
        ...        "return_mean": 0.25, "return_std": 0.43, "return_min": 0.0, "return_max": 1.0}
        >>> print(format_table([row], expert_return=1.0).splitlines()[2])
        | 1 | 4 | 900 | 25% | 0.25 ± 0.43 | 0.00 | 1.00 |
    """
    if success is None:
        success = bool(rows) and all("success_rate" in r for r in rows)
    fmt = ".2f" if success else ".0f"
    head = f"| {level_name} | episodes | transitions | " + ("success rate | " if success else "")
    lines = [head + "return mean ± std | min | max |", "|---|---|---|" + "---|" * (3 + success)]
    for r in rows:
        level = f"{r['level']:.2f}" if isinstance(r["level"], float) else str(r["level"])
        rate = f"{100 * r['success_rate']:.0f}% | " if success else ""
        lines.append(
            f"| {level} | {r['episodes']} | {r['num_transitions']} | {rate}{r['return_mean']:{fmt}} ± "
            f"{r['return_std']:{fmt}} | {r['return_min']:{fmt}} | {r['return_max']:{fmt}} |"
        )
    if expert_return is not None:
        rate = f"{100 * expert_return:.0f}% | " if success else ""
        lines.append(f"| expert demos | | | {rate}{expert_return:{fmt}} | | |")
    if success:
        lines.append(f"\n({SUCCESS_NOTE}.)")
    return "\n".join(lines)


def non_monotonic_levels(rows: list[dict]) -> list[tuple]:
    """Pairs of consecutive levels whose mean return falls as ``d`` grows (reported, not hidden)."""
    return [
        (a["level"], b["level"], a["return_mean"], b["return_mean"])
        for a, b in zip(rows, rows[1:])
        if b["return_mean"] < a["return_mean"]
    ]


DATA_KINDS = ("sibench", "bimodal")


def cell_datasets(
    root,
    task: str,
    data: str,
    level,
    *,
    demos_episodes: int | None = None,
    demos_seed: int = 0,
    demos_exploration: str = "deterministic",
    ladder_episodes: int = 50,
    ladder_seed: int = 0,
    ladder_head: str = "discrete",
    bimodal_episodes: int = 50,
    bimodal_seed: int = 0,
    image_keys: Sequence[str] = (),
    demos_source: str | None = None,
    demos_robomimic_obs_keys: Sequence[str] | None = None,
) -> dict:
    """The datasets of one benchmark cell: ``{"observations", "actions", "background"}`` paths.

    ``data="sibench"``: ``level`` is the ladder's ``d``; ``data="bimodal"``: the expert fraction.
    ``demos_episodes=None``: the task's default (:func:`default_demos_episodes`: 100, or 200
    scripted demonstrations on a robosuite task, whose expert set is
    :func:`expert_demos_path`'s ``scripted_n{N}_s{seed}``). With ``image_keys`` (a robosuite
    task's cameras, robomimic's ``"<camera>_image"`` names) the paths are those of the datasets
    recorded with these cameras (names ending with :func:`~torchrl_vfo.envs.robosuite.image_tag`,
    built by ``recipes/sibench.py images.enabled=true``); a locomotion task has none.
    Raises naming the bad setting, or the missing datasets and the ``recipes/sibench.py``
    command that builds them. The keyword defaults are ``recipes/sibench.py``'s.
    ``demos_source`` (and a robomimic file's ``demos_robomimic_obs_keys``): the expert set of a
    ladder built with ``recipes/sibench.py demos.source=...`` (a Minari, D4RL or robomimic
    dataset, e.g. robomimic's human demonstrations), imported under ``root/imported/``; with
    ``image_keys``, a robomimic file's images of these cameras (robomimic's image datasets).

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.data.sibench import cell_datasets
        >>> try:
        ...     cell_datasets(tempfile.mkdtemp(), "Lift", "sibench", 5)
        ... except FileNotFoundError as err:
        ...     print(str(err).split("Build them with: ")[1].split(" root=")[0])
        python recipes/sibench.py task=Lift
        >>> try:
        ...     cell_datasets(tempfile.mkdtemp(), "Lift", "sibench", 5, image_keys=["agentview_image"])
        ... except FileNotFoundError as err:
        ...     print(str(err).split("Build them with: ")[1].split(" root=")[0])
        ...     print(str(err).split("images.enabled")[1])
        MUJOCO_GL=egl python recipes/sibench.py task=Lift
        =true 'images.cameras=[agentview]' chunk_episodes=10
    """
    task_spec(task)
    if data not in DATA_KINDS:
        raise ValueError(f"data={data!r}: expected one of {DATA_KINDS}.")
    image_keys = tuple(image_keys)
    _check_images(task, image_keys)
    if demos_episodes is None:
        demos_episodes = default_demos_episodes(task)
    source = ""
    if demos_source:
        from torchrl_vfo.data.interop import imported_path, split_paths

        keys = list(demos_robomimic_obs_keys) if demos_robomimic_obs_keys else None
        imported = imported_path(demos_source, root, obs_keys=keys, image_keys=image_keys)
        demos = split_paths(imported, demos_episodes)["observations"].parent
        source = f" demos.source={demos_source}" + (f" 'demos.robomimic_obs_keys=[{','.join(keys)}]'" if keys else "")
    else:
        demos = expert_demos_path(root, task, demos_episodes, demos_seed, demos_exploration, image_keys)
    if data == "sibench":
        if float(level) != int(level) or int(level) <= 0:
            raise ValueError(f"level={level}: a SIBench level is a positive number of demonstrations.")
        background = ladder_path(root, task, int(level), ladder_episodes, ladder_seed, ladder_head, image_keys)
        build = (f"python recipes/sibench.py task={task} root={root} 'ladder.levels=[{int(level)}]' "
                 f"ladder.episodes={ladder_episodes} demos.episodes={demos_episodes}{source}")
    else:
        if not 0.0 <= float(level) <= 1.0:
            raise ValueError(f"level={level}: a bimodal level is an expert fraction in [0, 1].")
        background = bimodal_path(root, task, float(level), bimodal_episodes, bimodal_seed, image_keys)
        build = (f"python recipes/sibench.py task={task} root={root} bimodal.episodes={bimodal_episodes} "
                 f"bimodal.points=<a sweep with this fraction> demos.episodes={demos_episodes}{source}")
    if image_keys:  # rendered offscreen; a shard of image episodes is held in memory while it is rolled out
        cameras = ",".join(key[: -len("_image")] for key in image_keys)
        build = f"MUJOCO_GL=egl {build} images.enabled=true 'images.cameras=[{cameras}]' chunk_episodes=10"
    paths = {"observations": demos / "observations", "actions": demos / "actions", "background": background}
    missing = [str(p) for p in paths.values() if not dataset_exists(p)]
    if missing:
        raise FileNotFoundError(f"Benchmark cell {task}/{data}/{level}: missing datasets {missing}. "
                                f"Build them with: {build}")
    _check_cell_sources(f"{task}/{data}/{level}", paths, data, level, demos_source, demos_episodes, bimodal_episodes)
    return paths


def _check_cell_sources(cell: str, paths: dict, data: str, level, demos_source, demos_episodes: int,
                        bimodal_episodes: int) -> None:
    """A cell's background was built from its demonstrations: a rung's BC from these very demos
    (its card's fingerprint, :func:`~torchrl_vfo.data.generation.demos_fingerprint`), a bimodal
    point's expert half from the same source, after the demonstrations. Raises ``ValueError``
    naming both otherwise (datasets of other settings share these directory names)."""
    card = read_card(paths["background"])
    if data == "sibench" and "demonstrations" in card:  # rungs built before it was recorded: not checked
        mine = demos_fingerprint({"observations": paths["observations"]}, int(level))
        if card["demonstrations"] != mine:
            raise ValueError(
                f"Benchmark cell {cell}: the rung {paths['background']} was trained on other demonstrations "
                f"({card['demonstrations'].get('source_policy')}) than the cell's {paths['observations']} "
                f"({mine.get('source_policy')}): its datasets settings (demos_source, demos_episodes, demos_seed) "
                "are not those the ladder was built with.")
    if data == "bimodal" and card.get("expert_episodes"):
        expert = card.get("source_rollouts", {}).get("expert", {}).get("source_policy")
        wanted = (f"{demos_source} (episodes {demos_episodes}-{demos_episodes + bimodal_episodes - 1})"
                  if demos_source else None)
        from_source = card.get("expert_exploration") == "dataset"
        if (wanted is not None and expert != wanted) or (wanted is None and from_source):
            raise ValueError(
                f"Benchmark cell {cell}: the bimodal point {paths['background']}'s expert half is {expert!r}, "
                f"where the cell's demonstrations ({demos_source or 'the shipped expert or scripted demos'}, "
                f"{demos_episodes} episodes) call for {wanted or 'their rollouts'}.")
