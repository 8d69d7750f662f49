"""Config -> library wiring shared by the recipes (no algorithm lives here)."""
from __future__ import annotations

import csv
import os
import time
import warnings
from pathlib import Path

import torch
import validation
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import get_logger

from torchrl_vfo.allocator import keep_freed_memory
from torchrl_vfo.checkpoint import atomic_write, keep_aside, load_checkpoint
from torchrl_vfo.data import MixtureReplayBuffer, terminations_as_truncations
from torchrl_vfo.data.generation import (
    action_spec_for,
    build_bc_background,
    build_expert_demos,
    build_scripted_demos,
)
from torchrl_vfo.data.interop import expert_demos_from_source
from torchrl_vfo.data.sibench import is_success_task
from torchrl_vfo.data.store import load_dataset
from torchrl_vfo.envs import task_spec
from torchrl_vfo.envs.robosuite import ROBOSUITE_TASKS
from torchrl_vfo.modules import make_actor, make_discriminator, make_value_network
from torchrl_vfo.threads import configure_threads
from torchrl_vfo.trainers import VfOUpdater

REWARDS = validation.REWARDS




def check_config(cfg: DictConfig) -> None:
    """Fails before any work with a message naming every bad setting, its value and what is
    allowed (:func:`validation.check_vfo_offline`)."""
    validation.check_vfo_offline(cfg)


def write_config(cfg: DictConfig, path: Path) -> None:
    """The resolved config, written atomically (a kill never leaves half a ``config.yaml``)."""
    text = OmegaConf.to_yaml(cfg, resolve=True)
    atomic_write(path, lambda tmp: tmp.write_text(text))


def seed_training(seed: int) -> None:
    """Seeds what comes after the data (network initialisation, batches, evaluation): called
    once the datasets are ready, so a run draws the same numbers whether its datasets were just
    built (which consumes the global RNG) or loaded from the cache."""
    torch.manual_seed(seed)


def make_expert_demos(data_cfg: DictConfig, task: str, root, num_episodes: int) -> dict:
    """Expert demos from the shipped expert (rolled out), a robosuite task's scripted
    demonstrations, or ``expert_source`` (a Minari, D4RL, robomimic or torchrl_vfo dataset)."""
    if data_cfg.get("expert_source"):
        return expert_demos_from_source(
            data_cfg.expert_source, root, task_spec(task).obs_dim, num_episodes,
            minari_root=data_cfg.get("minari_root"), d4rl_root=data_cfg.get("d4rl_root"),
            obs_keys=data_cfg.get("robomimic_obs_keys"),
        )
    if task in ROBOSUITE_TASKS:  # no shipped expert: the scripted demonstrator's successful episodes
        return build_scripted_demos(root, task, num_episodes, seed=data_cfg.expert_seed, progress=True)
    return build_expert_demos(
        root, task, num_episodes, seed=data_cfg.expert_seed, expert_dir=data_cfg.expert_dir,
        exploration=data_cfg.expert_exploration, num_envs=data_cfg.num_envs,
    )


def make_datasets(cfg: DictConfig) -> dict:
    """Builds (or reuses from the cache) the expert demos and the background dataset."""
    demos = make_expert_demos(cfg.data, cfg.env.task, cfg.data.root, cfg.data.expert_episodes)
    background = build_bc_background(
        cfg.data.root, cfg.env.task, demos, cfg.data.bc_demos, cfg.data.background_episodes,
        seed=cfg.data.background_seed, head=cfg.data.bc_head, bc_steps=cfg.data.bc_steps,
        num_envs=cfg.data.num_envs,
    )
    expert, expert_card = load_dataset(demos["observations"])
    # the task's action box: an external or older background dataset is checked against it too
    bg, bg_card = load_dataset(background, required_keys=("action",),
                               action_spec=action_spec_for(cfg.env.task))
    validation.check_observation_width({f"expert ({demos['observations']})": expert,
                                        f"background ({background})": bg},
                                       cfg.env.task, task_spec(cfg.env.task).obs_dim)
    return {"expert": expert, "expert_card": expert_card, "background": bg, "background_card": bg_card}


def make_replay_buffer(cfg: DictConfig, data: dict, transform=None, *, alpha=None) -> MixtureReplayBuffer:
    alpha = cfg.loss.alpha if alpha is None else alpha
    expert, background = data["expert"], data["background"]
    if terminal_bootstrap(cfg) and is_success_task(cfg.env.task):
        # a success (robosuite) bootstraps from v(s') instead of r / (1 - gamma): see
        # torchrl_vfo.data.terminations_as_truncations
        expert, background = terminations_as_truncations(expert), terminations_as_truncations(background)
    return MixtureReplayBuffer(
        expert if alpha < 1 else None,
        background,
        alpha=alpha,
        batch_size=cfg.optim.batch_size,
        storage=cfg.data.storage,
        scratch_dir=os.path.join(cfg.output_dir, "rb_scratch"),
        transform=transform,
    )


def make_models(cfg: DictConfig):
    spec = task_spec(cfg.env.task)
    actor = make_actor(
        cfg.network.head, spec.obs_dim, action_spec_for(cfg.env.task), tuple(cfg.network.num_cells),
        num_bins=cfg.network.num_bins, kernel_width=cfg.network.kernel_width,
        encoder=cfg.network.encoder,
    )
    value = make_value_network(spec.obs_dim, tuple(cfg.network.num_cells), encoder=cfg.network.encoder)
    return actor, value


def make_discriminator_net(cfg: DictConfig):
    spec = task_spec(cfg.env.task)
    return make_discriminator(
        spec.obs_dim, tuple(cfg.discriminator.num_cells), encoder=cfg.discriminator.encoder
    )


def terminal_bootstrap(cfg: DictConfig) -> bool:
    """``loss.terminal_bootstrap``: ``auto`` is the paper's ``r / (1 - gamma)`` for VfO's
    rewards (bin, disc) and a terminal value of ``0`` for the oracle's true reward
    (:attr:`torchrl_vfo.trainers.algorithms.AlgorithmSpec.terminal_bootstrap`)."""
    value = cfg.loss.terminal_bootstrap
    if value == "auto":
        return cfg.loss.reward != "env"
    if not isinstance(value, bool):
        raise ValueError(f"loss.terminal_bootstrap must be auto, true or false, got {value!r}.")
    return value


def make_updater(cfg: DictConfig, actor, value) -> VfOUpdater:
    return VfOUpdater(
        actor, value,
        gamma=cfg.loss.gamma, temperature=cfg.loss.temperature, max_weight=cfg.loss.max_weight,
        weight_normalization=cfg.loss.weight_normalization,
        terminal_bootstrap=terminal_bootstrap(cfg),
        value_loss_function=cfg.loss.value_loss_function,
        target_update_interval=cfg.loss.target_update_interval,
        lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay,
        actor_ema=cfg.optim.get("actor_ema"),
    )


def resume_step(checkpoint_path: Path, resume: bool) -> int | None:
    """The step a run resumes from: its checkpoint's (``0`` when it has none yet), or ``None``
    when it starts afresh (``resume=false``). An unreadable checkpoint raises here, before any
    work."""
    if not resume:
        return None
    if not checkpoint_path.exists():
        return 0
    return int(load_checkpoint(checkpoint_path)["step"])


def _row_step(row: list[str]) -> float:
    try:
        return float(row[0])
    except (IndexError, ValueError):
        return float("-inf")  # not a step row: kept


def prune_csv_logs(log_dir: Path, step: int) -> int:
    """Drops the CSV log rows a resumed run will write again: those after ``step`` (the
    checkpoint's; the steps after it are re-run), and the ``final/*`` rows at ``step`` (the
    final evaluation is re-run). Rewrites each changed file atomically; returns the rows dropped.

    TorchRL's CSV logger appends ``step,value`` rows to ``<log_dir>/<exp>/scalars/<name>.csv``.
    """
    dropped = 0
    for path in sorted(Path(log_dir).rglob("*.csv")):
        last = step - 1 if "final" in path.relative_to(log_dir).parts[:-1] else step
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
        kept = [row for row in rows if _row_step(row) <= last]
        if len(kept) != len(rows):
            dropped += len(rows) - len(kept)
            text = "".join(",".join(r) + "\n" for r in kept)
            atomic_write(path, lambda tmp, text=text: tmp.write_text(text))
    return dropped


def make_logger(cfg: DictConfig, name: str, *, resume_from: int | None = 0, log_dir=None):
    """The run's logger, writing under ``log_dir`` (default ``<output_dir>/logs``). Resuming
    from step ``resume_from`` first drops the CSV rows the resumed run writes again
    (:func:`prune_csv_logs`), so no step is logged twice; a fresh start (``None``) keeps the
    previous logs aside as ``logs.bak-<time>``, like the checkpoint. W&B and TensorBoard keep
    what they logged (their viewers show the latest value per step)."""
    log_dir = Path(cfg.output_dir) / "logs" if log_dir is None else Path(log_dir)
    if log_dir.exists():
        if resume_from is None:
            keep_aside(log_dir, log_dir.with_name(f"logs.bak-{int(time.time())}"))
        else:
            prune_csv_logs(log_dir, resume_from)
    if not cfg.logger.backend:
        return None
    kwargs = {}
    if cfg.logger.backend == "wandb":
        # offline: works with no account and no network; `wandb sync` uploads later
        os.environ.setdefault("WANDB_MODE", "offline")
        kwargs["wandb_kwargs"] = {"offline": True, "project": cfg.logger.project_name}
    return get_logger(
        cfg.logger.backend, logger_name=str(log_dir), experiment_name=name,
        **kwargs,
    )


def log_metrics(logger, metrics: dict, step: int) -> None:
    if logger is None:
        return
    for key, value in metrics.items():
        logger.log_scalar(key, float(value), step=step)


def set_runtime(cfg: DictConfig) -> None:
    """Threads (``threads=0``: follow the cores other processes leave free,
    :func:`torchrl_vfo.threads.configure_threads`), flush-to-zero of denormal floats (trained
    weights and Adam moments drift into denormal range, which halves CPU throughput; measured:
    38 -> 57 updates/s on a trained VfO), and freed memory kept for reuse
    (:func:`torchrl_vfo.allocator.keep_freed_memory`: no page faults on every update's large
    tensors; ~8% more stacked updates/s, docs/speed.md)."""
    configure_threads(int(cfg.threads))
    torch.set_flush_denormal(bool(cfg.get("flush_denormal", True)))
    if bool(cfg.get("keep_freed_memory", True)):
        keep_freed_memory()


# settings that may change between an interrupted run and its resumption (the actor's weight
# average only changes which weights are evaluated, never the updates)
RESUMABLE_CHANGES = ("optim.steps", "optim.actor_ema", "eval", "logger", "checkpoint", "resume",
                     "threads", "flush_denormal", "keep_freed_memory", "compile", "precision")


def check_resumable(cfg: DictConfig, previous_config_path: Path) -> None:
    """Refuses to resume a checkpoint written under other training settings (names the keys)."""
    if not (cfg.resume and previous_config_path.exists() and (previous_config_path.parent / "checkpoint.pt").exists()):
        return
    previous = OmegaConf.load(previous_config_path)
    current = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))

    def flat(node, prefix=""):
        out = {}
        for key, value in node.items():
            name = f"{prefix}{key}"
            if any(name == k or name.startswith(k + ".") for k in RESUMABLE_CHANGES):
                continue
            out.update(flat(value, name + ".") if isinstance(value, DictConfig) else {name: value})
        return out

    kept = OmegaConf.select(previous, "optim.actor_ema")
    if kept is not None and OmegaConf.select(current, "optim.actor_ema") is None:
        # allowed (the average changes no update), but what it would have given is lost
        warnings.warn(f"{previous_config_path.parent} was trained with optim.actor_ema={kept}: resumed without it, "
                      f"the actor's weight average is dropped (pass optim.actor_ema={kept} to keep it).",
                      stacklevel=2)
    old, new = flat(previous), flat(current)
    diff = {k: (old.get(k), new.get(k)) for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)}
    if diff:
        raise ValueError(
            f"{previous_config_path.parent} holds a checkpoint trained with other settings "
            f"(previous, now): {diff}. Use another output_dir, or resume=false to start afresh "
            "(the old checkpoint is kept as a backup)."
        )


# ------------------------------------------------------------------------------ benchmark grid
def image_keys(cfg: DictConfig) -> tuple[str, ...]:
    """The camera entries (``"<camera>_image"``) a benchmark cell trains on: ``images.cameras``'
    with ``images.enabled=true``, else none (the low-dimensional datasets)."""
    images = cfg.get("images")
    if images is None or not images.enabled:
        return ()
    return tuple(f"{camera}_image" for camera in images.cameras)


def benchmark_paths(cfg: DictConfig) -> dict:
    """The datasets a benchmark job reads, ``{level: paths}`` for each of its levels (``levels``,
    or ``[level]``; see :func:`torchrl_vfo.data.sibench.cell_datasets`; with
    ``images.enabled=true`` those recorded with ``images.cameras``)."""
    from torchrl_vfo.data.sibench import cell_datasets

    validation.check_benchmark(cfg)
    levels = [cfg.level] if cfg.get("levels") is None else list(cfg.levels)
    return {level: cell_datasets(cfg.root, cfg.task, cfg.data, level, image_keys=image_keys(cfg), **cfg.datasets)
            for level in levels}


def check_benchmark_grid(argv: list[str], config_dir: Path, config_name: str = "benchmark") -> None:
    """Checks every cell of a ``-m`` grid given on the command line before Hydra launches any
    job (Hydra callbacks cannot stop a sweep): unknown algorithm, task or data kind, bad
    level, missing dataset. Raises ``SystemExit`` listing every bad cell."""
    import itertools

    from hydra import compose, initialize_config_dir
    from hydra.core.override_parser.overrides_parser import OverridesParser

    if not ({"-m", "--multirun"} & set(argv)):
        return
    args = [a for a in argv if not a.startswith("-") and not a.startswith("hydra")]
    parser = OverridesParser.create()
    overrides = parser.parse_overrides(args)
    choices = []
    for o in overrides:
        values = list(o.sweep_string_iterator()) if o.is_sweep_override() else [o.get_value_element_as_str()]
        choices.append([f"{o.get_key_element()}={v}" for v in values])
    errors = []
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        for combo in itertools.product(*choices):
            try:
                benchmark_paths(compose(config_name, overrides=list(combo)))
            except (ValueError, FileNotFoundError) as err:
                errors.append(f"  {' '.join(c for c in combo if c.split('=')[0] in CELL_KEYS)}: {err}")
    if errors:
        raise SystemExit("The benchmark grid has bad cells; nothing was run:\n" + "\n".join(errors))


CELL_KEYS = ("algorithm", "task", "data", "level", "levels", "seed", "seeds")
STACKED_SWEEPS = {"seed": "seeds", "level": "levels"}  # a sweep over the key becomes the list


def group_seed_sweep(argv: list[str]) -> list[str]:
    """A ``-m`` command line whose ``seed=`` or ``level=`` sweeps several values, with each such
    sweep replaced by the list ``seeds=[...]`` / ``levels=[...]`` (one stacked job per
    combination of the other settings: cells that share an algorithm and task); ``stack=seeds``
    groups the seeds only (one job per level, e.g. for a cluster's parallel launcher) and
    ``stack=false`` nothing. Any other command line is returned unchanged.

    Examples:
        >>> group_seed_sweep(["-m", "algorithm=bc,dilo", "seed=0,1,2"])
        ['-m', 'algorithm=bc,dilo', 'seeds=[0,1,2]']
        >>> group_seed_sweep(["-m", "level=1,5", "seed=0,1"])
        ['-m', 'levels=[1,5]', 'seeds=[0,1]']
        >>> group_seed_sweep(["-m", "level=1,5", "seed=0,1", "stack=seeds"])
        ['-m', 'level=1,5', 'seeds=[0,1]', 'stack=seeds']
        >>> group_seed_sweep(["-m", "seed=range(3)", "stack=false"])
        ['-m', 'seed=range(3)', 'stack=false']
        >>> group_seed_sweep(["-m", "seed=0,1", "stack=False"])
        ['-m', 'seed=0,1', 'stack=False']
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    # the last stack= on the line wins, spelled as Hydra reads it (false, False, 'false', seeds)
    stack = next((a.split("=", 1)[1].strip("'\"").lower() for a in reversed(argv)
                  if a.split("=", 1)[0].lstrip("+") == "stack" and "=" in a), "true")
    if not ({"-m", "--multirun"} & set(argv)) or stack in ("false", "0", "no", "off"):
        return list(argv)
    grouped = {"seed"} if stack == "seeds" else set(STACKED_SWEEPS)
    parser = OverridesParser.create()
    out = []
    for arg in argv:
        key = arg.split("=", 1)[0]
        if key in grouped and "=" in arg:
            override = parser.parse_override(arg)
            if override.is_sweep_override():
                values = list(override.sweep_string_iterator())
                if key == "seed":
                    values = [str(int(v)) for v in values]
                if len(values) > 1:
                    out.append(f"{STACKED_SWEEPS[key]}=[{','.join(values)}]")
                    continue
        out.append(arg)
    return out
