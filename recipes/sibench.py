"""Build SIBench locally: expert demos, the BC ladder and the bimodal mixtures, with cards.

    python recipes/sibench.py                       # HalfCheetah-v5 ladder at CPU scale
    python recipes/sibench.py task=all              # the four locomotion tasks
    MUJOCO_GL=egl python recipes/sibench.py task=Lift   # a robosuite task: scripted demos, d = 1..200
    python recipes/sibench.py task=robomimic        # Lift, PickPlaceCan, NutAssemblySquare
    python recipes/sibench.py ladder.episodes=1000 demos.episodes=1000 \
        'ladder.levels=[1,2,5,10,20,50,100,200,500,1000]' bimodal.episodes=1000 bimodal.points=11

Everything is cached under ``root`` (``$TORCHRL_VFO_DATA`` or ``data_cache``); re-running
skips finished datasets and resumes interrupted ones from their last complete shard. Prints
one table per task and ladder seed, writes ``<root>/<task>/ladder_s<seed>.json`` and draws
the return distributions (the paper's Figure 1) as a PNG.

A robosuite task has no shipped expert: its expert set is ``demos.episodes`` scripted
demonstrations (:func:`~torchrl_vfo.data.generation.build_scripted_demos`, the same
directory ``recipes/robosuite_demos.py`` writes, so demonstrations recorded there are reused),
and the defaults ``demos.episodes=null`` / ``ladder.levels=null`` mean 200 demonstrations and
``d in {1, 2, 5, 10, 20, 50, 100, 200}`` (100 and ``{1, ..., 100}`` for a locomotion task).
The expert half of its bimodal mixtures is scripted-demonstrator episodes, the other half
uniform-random actions. Its return is the success (sparse reward, success ends the episode):
the tables show the success rate, which is the return mean.

``images.enabled=true`` (robosuite tasks) records the images of ``images.cameras`` (robomimic's
``agentview`` and ``robot0_eye_in_hand`` by default: ``agentview_image`` and
``robot0_eye_in_hand_image``, ``uint8`` 84x84x3) in every dataset, demonstrations included,
in directories of their own (``..._images-<cameras>``)::

    MUJOCO_GL=egl python recipes/sibench.py task=Lift images.enabled=true chunk_episodes=10
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from torchrl_vfo._hydra_fixes import expose_editable_plugins
from torchrl_vfo.allocator import keep_freed_memory
from torchrl_vfo.data.generation import build_expert_demos, build_scripted_demos
from torchrl_vfo.data.interop import expert_demos_from_source, imported_path, source_episodes
from torchrl_vfo.data.sibench import (
    bimodal_fractions,
    build_bimodal,
    build_ladder,
    check_levels,
    default_bc_steps,
    default_demos_episodes,
    default_levels,
    format_table,
    is_success_task,
    non_monotonic_levels,
    resolve_tasks,
)
from torchrl_vfo.data.store import load_dataset
from torchrl_vfo.envs import task_spec
from torchrl_vfo.envs.robosuite import ROBOSUITE_TASKS
from torchrl_vfo.evaluation import plot_return_distributions
from torchrl_vfo.threads import configure_threads, poll_threads

sys.path.insert(0, str(Path(__file__).parent))
import validation  # noqa: E402


def task_settings(cfg: DictConfig, task: str) -> tuple[int, list[int], int]:
    """``(demos.episodes, ladder.levels, ladder.bc_steps)`` of ``task``, a null setting replaced
    by the task's default (:func:`~torchrl_vfo.data.sibench.default_demos_episodes`,
    :func:`~torchrl_vfo.data.sibench.default_levels`, :func:`~torchrl_vfo.data.sibench.default_bc_steps`)."""
    episodes = default_demos_episodes(task) if cfg.demos.episodes is None else int(cfg.demos.episodes)
    levels = default_levels(task) if cfg.ladder.levels is None else [int(d) for d in cfg.ladder.levels]
    bc_steps = default_bc_steps(task) if cfg.ladder.bc_steps is None else int(cfg.ladder.bc_steps)
    return episodes, levels, bc_steps


def check_config(cfg: DictConfig) -> list[str]:
    """Fails before any build with a message naming every bad setting, its value and what is
    allowed (:func:`validation.check_sibench`); returns the tasks."""
    validation.check_sibench(cfg)
    tasks = resolve_tasks(cfg.task)
    for task in tasks:
        episodes, levels, _ = task_settings(cfg, task)
        check_levels(levels, episodes)
        if task in ROBOSUITE_TASKS and cfg.demos.source is None and cfg.expert_dir is not None:
            raise ValueError(f"expert_dir={cfg.expert_dir} with task {task}: a robosuite task has no expert "
                             "policy (its expert set is the scripted demonstrations); drop expert_dir.")
    return tasks


def image_keys(cfg: DictConfig) -> tuple[str, ...]:
    """The image entries every dataset records: ``<camera>_image`` of each of
    ``images.cameras`` with ``images.enabled``, else none."""
    return tuple(f"{c}_image" for c in cfg.images.cameras) if cfg.images.enabled else ()


def robomimic_keys(cfg: DictConfig) -> list[str] | None:
    """``demos.robomimic_obs_keys`` as a list (``None``: a robomimic source's every low-dimensional key)."""
    return list(cfg.demos.robomimic_obs_keys) if cfg.demos.robomimic_obs_keys else None


def expert_demos(cfg: DictConfig, task: str, episodes: int, **kw) -> dict:
    """The expert demonstrations of ``task``: ``demos.source``'s dataset, the scripted
    demonstrations of a robosuite task, or the shipped expert's rollouts."""
    if cfg.demos.source:  # an external expert dataset instead of the shipped expert
        return expert_demos_from_source(
            cfg.demos.source, cfg.root, task_spec(task).obs_dim, episodes,
            minari_root=cfg.demos.minari_root, d4rl_root=cfg.demos.d4rl_root,
            obs_keys=robomimic_keys(cfg), image_keys=image_keys(cfg),
        )
    if task in ROBOSUITE_TASKS:
        return build_scripted_demos(cfg.root, task, episodes, seed=cfg.demos.seed, progress=True,
                                    image_keys=image_keys(cfg))
    return build_expert_demos(
        cfg.root, task, episodes, seed=cfg.demos.seed, expert_dir=cfg.expert_dir,
        exploration=cfg.demos.exploration, **kw,
    )


def source_expert_half(cfg: DictConfig, episodes: int):
    """With ``demos.source``, the bimodal mixtures' expert half: the source's ``bimodal.episodes``
    episodes after the ``episodes`` demonstrations (the paper mixes expert demonstrations with
    random trajectories); ``None`` without a source (the shipped expert's or scripted rollouts)."""
    if not cfg.demos.source:
        return None
    imported = imported_path(cfg.demos.source, cfg.root, obs_keys=robomimic_keys(cfg),
                             image_keys=image_keys(cfg))  # by expert_demos
    try:
        return source_episodes(imported, episodes, cfg.bimodal.episodes)
    except ValueError as err:
        raise ValueError(f"demos.source={cfg.demos.source}: {err} Lower bimodal.episodes or demos.episodes, "
                         "or set bimodal.enabled=false.") from err


@hydra.main(version_base="1.3", config_path="config", config_name="sibench")
def main(cfg: DictConfig) -> None:
    tasks = check_config(cfg)
    configure_threads(int(cfg.threads))  # 0: follow the cores other processes leave free
    torch.set_flush_denormal(True)
    keep_freed_memory()  # freed blocks reused: no page faults per update
    kw = {"num_envs": cfg.num_envs, "chunk_episodes": cfg.chunk_episodes}
    ladders, bimodals, expert_returns = {}, {}, {}
    for task in tasks:
        t0 = time.time()
        episodes, levels, bc_steps = task_settings(cfg, task)
        demos = expert_demos(cfg, task, episodes, **kw)
        # with demos.source, the bimodal expert half (checked here, before any rung is trained)
        expert_half = source_expert_half(cfg, episodes) if cfg.bimodal.enabled else None
        expert_returns[task] = load_dataset(demos["observations"], check_values=False)[1]["return_mean"]
        what = "success rate and return" if is_success_task(task) else "return"
        for seed in cfg.ladder.seeds:
            poll_threads()
            rows = build_ladder(
                cfg.root, task, demos, levels, cfg.ladder.episodes, seed=seed,
                head=cfg.ladder.head, num_cells=tuple(cfg.ladder.num_cells),
                bc_steps=bc_steps, exploration=cfg.ladder.exploration,
                image_keys=image_keys(cfg), policy_carry=cfg.ladder.policy_carry, **kw,
            )
            ladders[f"{task} (seed {seed})"] = rows
            print(f"\n## {task} ladder, seed {seed} ({cfg.ladder.episodes} episodes per level, "
                  f"BC on d of {episodes} demos; {what})\n")
            print(format_table(rows, expert_return=expert_returns[task]))
            fmt = ".2f" if is_success_task(task) else ".0f"
            for a, b, ra, rb in non_monotonic_levels(rows):
                print(f"note: the return falls from d={a} ({ra:{fmt}}) to d={b} ({rb:{fmt}})")
        if cfg.bimodal.enabled:
            poll_threads()
            rows = build_bimodal(
                cfg.root, task, bimodal_fractions(cfg.bimodal.points), cfg.bimodal.episodes,
                seed=cfg.bimodal.seed, expert_dir=cfg.expert_dir,
                exploration=cfg.bimodal.exploration, image_keys=image_keys(cfg),
                expert_rollouts=expert_half, **kw,
            )
            bimodals[f"{task} bimodal"] = rows
            print(f"\n## {task} bimodal sweep ({cfg.bimodal.episodes} episodes per point; {what})\n")
            print(format_table(rows, level_name="expert fraction"))
        print(f"\n{task}: built or verified in {time.time() - t0:.0f} s")
    expert_by_panel = {name: expert_returns[name.split(" ")[0]] for name in ladders}
    figure = plot_return_distributions(ladders, cfg.figure, expert_returns=expert_by_panel,
                                       title="SIBench background datasets")
    print(f"ladder figure: {figure}")
    if bimodals:
        path = cfg.figure.replace(".png", "_bimodal.png")
        plot_return_distributions(bimodals, path, level_name="expert fraction",
                                  title="Bimodal expert/random mixtures")
        print(f"bimodal figure: {path}")


if __name__ == "__main__":
    expose_editable_plugins()  # hydra/launcher=torchrl_vfo_ray under an editable install
    main()
