"""Record scripted demonstrations of the robosuite tasks into the dataset store, with cards.

    MUJOCO_GL=egl python recipes/robosuite_demos.py                    # 200 per task, 3 tasks
    python recipes/robosuite_demos.py 'tasks=[Lift]' episodes=20 robomimic_hdf5=true
    MUJOCO_GL=egl python recipes/robosuite_demos.py 'tasks=[Lift]' images.enabled=true   # + cameras

Each task gets ``<root>/<task>/scripted_n<episodes>_s<seed>/observations`` (the expert set:
no action) and ``.../actions`` (actions, sparse rewards, success labels, kept apart), as
:func:`torchrl_vfo.data.generation.build_expert_demos` lays out the locomotion experts'; with
``robomimic_hdf5=true`` also ``.../demo.hdf5`` in robomimic's layout. With
``images.enabled=true`` the images of ``images.cameras`` are recorded too (``uint8``, 84x84x3),
into ``scripted_n<episodes>_s<seed>_images-<cameras>``. Cached and resumable.
Prints one line per task: demonstrations, attempts, success rate, mean length, time.
"""
from __future__ import annotations

import time

import hydra
from omegaconf import DictConfig

from torchrl_vfo._hydra_fixes import expose_editable_plugins
from torchrl_vfo.data.generation import build_scripted_demos
from torchrl_vfo.data.image_rollout import check_image_keys
from torchrl_vfo.data.interop import write_robomimic
from torchrl_vfo.data.store import load_dataset
from torchrl_vfo.envs.robosuite import ROBOSUITE_TASKS, robosuite_make_kwargs


def check_config(cfg: DictConfig) -> list[str]:
    """Fails before any build with a message naming the bad setting."""
    tasks = [cfg.tasks] if isinstance(cfg.tasks, str) else list(cfg.tasks)
    unknown = [t for t in tasks if t not in ROBOSUITE_TASKS]
    if not tasks or unknown:
        raise ValueError(f"tasks={tasks}: expected a non-empty list of {list(ROBOSUITE_TASKS)}.")
    for name in ("episodes", "chunk_episodes"):
        if int(cfg[name]) <= 0:
            raise ValueError(f"{name}={cfg[name]}: expected a positive integer.")
    if float(cfg.noise) < 0:
        raise ValueError(f"noise={cfg.noise}: expected >= 0.")
    if cfg.images.enabled:
        cameras = list(cfg.images.cameras)
        if any(not isinstance(c, str) or c.endswith("_image") for c in cameras):
            raise ValueError(f"images.cameras={cameras}: expected camera names, e.g. [agentview, "
                             "robot0_eye_in_hand] (their images are the <camera>_image entries).")
        check_image_keys([f"{c}_image" for c in cameras])
    return tasks


def image_keys(cfg: DictConfig) -> tuple[str, ...]:
    """``<camera>_image`` of each of ``images.cameras`` with ``images.enabled``, else none."""
    return tuple(f"{c}_image" for c in cfg.images.cameras) if cfg.images.enabled else ()


@hydra.main(version_base="1.3", config_path="config", config_name="robosuite_demos")
def main(cfg: DictConfig) -> None:
    tasks = check_config(cfg)
    for task in tasks:
        t0 = time.time()
        paths = build_scripted_demos(cfg.root, task, int(cfg.episodes), seed=int(cfg.seed),
                                     noise=float(cfg.noise), chunk_episodes=int(cfg.chunk_episodes),
                                     progress=True,
                                     image_keys=image_keys(cfg))
        _, card = load_dataset(paths["observations"], check_values=False)
        line = (f"{task}: {card['episodes']} demonstrations from {card['attempts']} attempts "
                f"(success rate {100 * card['success_rate']:.0f}%), mean length "
                f"{sum(card['episode_lengths']) / len(card['episode_lengths']):.0f} steps, "
                f"{time.time() - t0:.0f} s -> {paths['observations'].parent}")
        if cfg.robomimic_hdf5:
            target = paths["observations"].parent / "demo.hdf5"
            if not target.exists():
                data = load_dataset(paths["observations"])[0].to_tensordict()
                data.update(load_dataset(paths["actions"])[0].select("action", ("next", "reward")).to_tensordict())
                # robosuite.make's own keywords, so that robomimic rebuilds this env from the file
                cameras = [k.removesuffix("_image") for k in image_keys(cfg)]
                write_robomimic(data, target, env_name=task, card=card,
                                env_kwargs=robosuite_make_kwargs(cameras=cameras))
            line += f" (+ {target.name})"
        print(line, flush=True)


if __name__ == "__main__":
    expose_editable_plugins()  # hydra/launcher=torchrl_vfo_ray under an editable install
    main()
