"""Every recipe's config checked before any work starts: one schema per recipe.

Each error names the key, its value and what is allowed; all bad keys are reported at once::

    >>> from omegaconf import OmegaConf
    >>> import validation
    >>> cfg = OmegaConf.create({"optim": {"steps": "abc"}, "eval": {"every": 0}})
    >>> validation.validate(cfg, {"optim.steps": validation.integer(1), "eval.every": validation.integer(1)})
    Traceback (most recent call last):
    ...
    validation.ConfigError: Invalid configuration (2 settings):
      optim.steps='abc': expected an integer >= 1
      eval.every=0: expected an integer >= 1
"""
from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from torchrl_vfo.data.mixture import STORAGES
from torchrl_vfo.data.sibench import DATA_KINDS, SIBENCH_TASKS, TASK_GROUPS
from torchrl_vfo.envs import LOCOMOTION_TASKS
from torchrl_vfo.modules.networks import ENCODERS, IMAGE_ENCODERS, POLICY_HEADS
from torchrl_vfo.objectives.value import LOSS_FUNCTIONS
from torchrl_vfo.trainers.multirun import seed_tag

# ${seed_tag:...} in the configs' run names; registered here, where every recipe and every check
# of a composed config starts (the function is the library's: Hydra's launchers pickle resolvers,
# and a job process can import torchrl_vfo but not recipes/)
if not OmegaConf.has_resolver("seed_tag"):
    OmegaConf.register_new_resolver("seed_tag", seed_tag)

EXPLORATIONS = ("random", "deterministic")  # torchrl_vfo.data.rollout's modes
HEADS = tuple(POLICY_HEADS)
REWARDS = ("bin", "disc", "env")
LOGGERS = ("csv", "wandb", "tensorboard", "")
WEIGHT_NORMALIZATIONS = ("none", "batch_mean")
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
_MISSING = object()


class ConfigError(ValueError):
    """A recipe setting is missing, of the wrong type or out of range (names every bad key)."""


@dataclass(frozen=True)
class Rule:
    """What a setting may hold: ``test(value)`` is true for allowed values, ``allowed`` says
    which in words; ``None`` is allowed when ``optional``."""

    allowed: str
    test: Callable[[Any], bool]
    optional: bool = False

    def check(self, value) -> bool:
        if value is None:
            return self.optional
        try:
            return bool(self.test(value))
        except (TypeError, ValueError):
            return False

    def describe(self) -> str:
        return f"{self.allowed}, or null" if self.optional else self.allowed


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _bounds(low, high, low_open: bool, high_open: bool) -> str:
    parts = []
    if low is not None:
        parts.append(f"{'>' if low_open else '>='} {low}")
    if high is not None:
        parts.append(f"{'<' if high_open else '<='} {high}")
    return " and ".join(parts)


def _within(v, low, high, low_open, high_open) -> bool:
    if low is not None and (v <= low if low_open else v < low):
        return False
    return not (high is not None and (v >= high if high_open else v > high))


def integer(low: int | None = None, high: int | None = None, *, optional: bool = False) -> Rule:
    """An integer (not a bool, not a float) within ``[low, high]``."""
    bounds = _bounds(low, high, False, False)
    return Rule(f"an integer {bounds}".strip(), lambda v: _is_int(v) and _within(v, low, high, False, False),
                optional)


def number(low: float | None = None, high: float | None = None, *, low_open: bool = False,
           high_open: bool = False, optional: bool = False) -> Rule:
    """A finite number within the given bounds (open or closed)."""
    bounds = _bounds(low, high, low_open, high_open)
    return Rule(f"a finite number {bounds}".strip(),
                lambda v: _is_number(v) and _within(v, low, high, low_open, high_open), optional)


def choice(*values, optional: bool = False) -> Rule:
    """One of ``values``."""
    return Rule(f"one of {', '.join(repr(v) for v in values)}", lambda v: v in values, optional)


def boolean() -> Rule:
    return Rule("true or false", lambda v: isinstance(v, bool))


def string(*, optional: bool = False) -> Rule:
    """A non-empty string (a path, a source name)."""
    return Rule("a non-empty string", lambda v: isinstance(v, str) and v != "", optional)


def seed_list(*, optional: bool = True) -> Rule:
    """A non-empty list of distinct integers ``>= 0`` (the seeds of a stacked job)."""
    return Rule("a non-empty list of distinct integers >= 0, e.g. [0, 1, 2]",
                lambda v: isinstance(v, (list, tuple, ListConfig)) and len(v) > 0
                and all(_is_int(x) and x >= 0 for x in v) and len(set(v)) == len(v), optional)


def level_list() -> Rule:
    """A non-empty list of distinct numbers ``>= 0`` (the levels of a stacked job), or null."""
    return Rule("a non-empty list of distinct numbers >= 0, e.g. [1, 5, 20]",
                lambda v: isinstance(v, (list, tuple, ListConfig)) and len(v) > 0
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) and x >= 0 for x in v)
                and len(set(v)) == len(v), True)


PRECISIONS = ("fp32", "bf16")  # torchrl_vfo.trainers.stacked.PRECISIONS


def int_list(low: int = 1) -> Rule:
    """A non-empty list of integers ``>= low`` (e.g. layer widths)."""
    return Rule(f"a non-empty list of integers >= {low}, e.g. [256, 256]",
                lambda v: isinstance(v, (list, tuple, ListConfig)) and len(v) > 0
                and all(_is_int(x) and x >= low for x in v))


def validate(cfg: DictConfig, schema: Mapping[str, Rule], extra_errors=()) -> None:
    """Checks every key of ``schema`` in ``cfg`` and raises one :class:`ConfigError` listing
    each bad setting (``key=value: expected ...``), plus ``extra_errors`` (cross-key checks)."""
    errors = []
    for key, rule in schema.items():
        value = OmegaConf.select(cfg, key, default=_MISSING)
        if value is _MISSING:
            errors.append(f"{key} is missing: expected {rule.describe()}")
        elif not rule.check(value):
            shown = OmegaConf.to_container(value) if isinstance(value, (DictConfig, ListConfig)) else value
            errors.append(f"{key}={shown!r}: expected {rule.describe()}")
    errors.extend(extra_errors)
    if errors:
        raise ConfigError(f"Invalid configuration ({len(errors)} setting{'s' * (len(errors) > 1)}):\n  "
                          + "\n  ".join(errors))


def _get(cfg, key):
    return OmegaConf.select(cfg, key, default=None)


def _valid(cfg, schema, *keys) -> bool:
    return all(schema[k].check(_get(cfg, k)) for k in keys)


# ----------------------------------------------------------------------------- the schemas
POSITIVE, NON_NEGATIVE = integer(1), integer(0)
LEARNING_RATE = number(0, low_open=True)
GAMMA = number(0, 1, high_open=True)
OPTIONAL_PATH = string(optional=True)
TASK = Rule(f"a known task, one of {', '.join(map(repr, LOCOMOTION_TASKS))}", lambda v: v in LOCOMOTION_TASKS)
# the recipes built on SIBench datasets (sibench, benchmark) also know the robosuite tasks,
# whose expert set is scripted demonstrations; the others need a shipped expert policy
SIBENCH_TASK = Rule(f"a known task, one of {', '.join(map(repr, SIBENCH_TASKS))}", lambda v: v in SIBENCH_TASKS)

EVAL = {
    "eval.every": POSITIVE,
    "eval.episodes": POSITIVE,
    "eval.final_episodes": POSITIVE,
    "eval.exploration": choice(*EXPLORATIONS),
    "eval.num_envs": POSITIVE,
}

# a robomimic file's low-dimensional observation keys, concatenated in the list's order
OBS_KEYS = Rule("a non-empty list of distinct observation keys, e.g. [object, robot0_eef_pos], or null",
                lambda v: isinstance(v, (list, ListConfig)) and len(v) > 0 and len(set(v)) == len(v)
                and all(isinstance(k, str) and k != "" for k in v), optional=True)


VFO_OFFLINE = {
    "env.task": SIBENCH_TASK,  # a locomotion or robosuite task
    "env.seed": NON_NEGATIVE,
    "env.seeds": seed_list(),
    "precision": choice(*PRECISIONS),
    "data.root": string(),
    "data.expert_dir": OPTIONAL_PATH,
    "data.expert_source": OPTIONAL_PATH,
    "data.robomimic_obs_keys": OBS_KEYS,
    "data.minari_root": OPTIONAL_PATH,
    "data.d4rl_root": OPTIONAL_PATH,
    "data.expert_episodes": POSITIVE,
    "data.expert_seed": NON_NEGATIVE,
    "data.expert_exploration": choice(*EXPLORATIONS),
    "data.bc_demos": POSITIVE,
    "data.bc_head": choice(*HEADS),
    "data.bc_steps": POSITIVE,
    "data.background_episodes": POSITIVE,
    "data.background_seed": NON_NEGATIVE,
    "data.storage": choice(*STORAGES),
    "data.num_envs": POSITIVE,
    "network.head": choice(*HEADS),
    "network.num_cells": int_list(),
    "network.num_bins": integer(2),
    "network.kernel_width": number(0),  # 0: no kernel (the plain 101-bin head)
    "network.encoder": choice(*ENCODERS),
    "loss.reward": choice(*REWARDS),
    "loss.alpha": number(0, 1),
    "loss.gamma": GAMMA,
    "loss.temperature": number(0, low_open=True),
    "loss.max_weight": number(0, low_open=True, optional=True),
    "loss.weight_normalization": choice(*WEIGHT_NORMALIZATIONS),
    "loss.terminal_bootstrap": Rule("auto, true or false", lambda v: v == "auto" or isinstance(v, bool)),
    "loss.value_loss_function": choice(*LOSS_FUNCTIONS),
    "loss.target_update_interval": POSITIVE,
    "discriminator.num_cells": int_list(),
    "discriminator.encoder": choice(*ENCODERS),
    "discriminator.steps": POSITIVE,
    "optim.lr": LEARNING_RATE,
    "optim.weight_decay": number(0),
    "optim.batch_size": POSITIVE,
    "optim.steps": POSITIVE,
    "optim.actor_ema": number(0, 1, low_open=True, high_open=True, optional=True),
    **EVAL,
    "eval.final_seed": NON_NEGATIVE,
    "eval.final_deterministic": boolean(),
    "logger.backend": choice(*LOGGERS, optional=True),
    "logger.log_every": POSITIVE,
    "checkpoint.every": POSITIVE,
    "resume": boolean(),
    "threads": NON_NEGATIVE,
    "flush_denormal": boolean(),
    "keep_freed_memory": boolean(),
    "compile.enabled": boolean(),
    "compile.mode": choice(*COMPILE_MODES, optional=True),
    "output_dir": string(),
}


def check_vfo_offline(cfg: DictConfig) -> None:
    """recipes/vfo_offline.py's settings."""
    extra = []
    extra += obs_keys_errors(cfg, "data.expert_source", "data.robomimic_obs_keys")
    from torchrl_vfo.envs.robosuite import ROBOSUITE_TASKS

    if _get(cfg, "env.task") in ROBOSUITE_TASKS and not _get(cfg, "data.expert_source"):
        # a robosuite task's expert set is its scripted demonstrations: no expert policy to roll out
        if _get(cfg, "data.expert_dir") is not None:
            extra.append(f"data.expert_dir={cfg.data.expert_dir} with env.task={cfg.env.task}: a robosuite task has "
                         "no expert policy (its expert set is the scripted demonstrations); drop data.expert_dir")
        if _get(cfg, "data.expert_exploration") != "deterministic":
            extra.append(f"data.expert_exploration={cfg.data.expert_exploration} with env.task={cfg.env.task}: the "
                         "scripted demonstrator has no policy to sample; drop data.expert_exploration")
    if _valid(cfg, VFO_OFFLINE, "data.bc_demos", "data.expert_episodes") \
            and cfg.data.bc_demos > cfg.data.expert_episodes:
        extra.append(f"data.bc_demos={cfg.data.bc_demos}: expected at most data.expert_episodes="
                     f"{cfg.data.expert_episodes} (the background policy is BC on that many of the demos)")
    if _get(cfg, "env.seeds") is None:
        if _get(cfg, "precision") == "bf16":
            extra.append("precision=bf16 needs the stacked engine: give the seeds as a list, e.g. "
                         f"env.seeds=[{_get(cfg, 'env.seed')}]")
    elif _get(cfg, "optim.actor_ema") is not None:
        extra.append(f"optim.actor_ema={cfg.optim.actor_ema} with env.seeds: the stacked engine does "
                     "not average the actor's weights; train those seeds one per process")
    if _valid(cfg, VFO_OFFLINE, "loss.alpha", "loss.reward", "optim.batch_size") and cfg.loss.reward in ("bin", "disc"):
        # VfO's batches need both sides: no background row trains no policy (the value is fit on the
        # mixture, the policy on its background rows), no expert row leaves the value at zero
        alpha, batch = float(cfg.loss.alpha), int(cfg.optim.batch_size)
        n_expert = round((1.0 - alpha) * batch)
        if not 0.0 < alpha < 1.0:
            extra.append(f"loss.alpha={alpha}: expected 0 < alpha < 1 with loss.reward={cfg.loss.reward} (VfO needs "
                         "expert and background rows in every batch)")
        elif n_expert == 0 or n_expert == batch:
            extra.append(f"loss.alpha={alpha} with optim.batch_size={batch} gives {n_expert} expert and "
                         f"{batch - n_expert} background rows per batch: expected at least one of each")
    backend = _get(cfg, "logger.backend")
    needs = {"wandb": "wandb", "tensorboard": "tensorboard"}
    if backend in needs and importlib.util.find_spec(needs[backend]) is None:
        extra.append(f"logger.backend={backend}: the {needs[backend]} package is not installed "
                     f"(pip install {needs[backend]})")
    validate(cfg, VFO_OFFLINE, extra)


def _datasets(*kinds: str) -> dict:
    """The ``datasets.*`` rules of a recipe that builds the SIBench datasets of ``kinds``
    (``"demos"``, ``"ladder"``, ``"bimodal"``) itself."""
    return {
        **{f"datasets.{k}_episodes": POSITIVE for k in kinds},
        **{f"datasets.{k}_seed": NON_NEGATIVE for k in kinds},
        "datasets.demos_exploration": choice(*EXPLORATIONS),
        "datasets.ladder_head": choice(*HEADS),
    }


# the settings of build_algorithm's networks, losses and optimiser, shared by the recipes that
# train any registered algorithm (benchmark, self_improvement)
ALGORITHM_SETTINGS = {
    "network.head": choice(*HEADS),
    "network.num_cells": int_list(),
    "network.encoder": choice(*ENCODERS),
    "loss.alpha": number(0, 1, optional=True),
    "loss.gamma": GAMMA,
    "loss.temperature": number(0, low_open=True),
    "loss.max_weight": number(0, low_open=True, optional=True),
    "loss.target_update_interval": POSITIVE,
    "optim.lr": LEARNING_RATE,
    "optim.batch_size": POSITIVE,
    "optim.weight_decay": number(0),
}
# the pretraining stages of the algorithms that have one (VfO-disc's discriminator, BCO's inverse model)
PRETRAINING = {
    "discriminator.steps": POSITIVE,
    "bco.pretrain_steps": NON_NEGATIVE,
}

# camera names, whose images are the "<camera>_image" entries (a camera the task lacks is named
# when its env is built)
CAMERA_LIST = Rule("a non-empty list of distinct camera names, e.g. [agentview, robot0_eye_in_hand]",
                   lambda v: isinstance(v, (list, ListConfig)) and len(v) > 0 and len(set(v)) == len(v)
                   and all(isinstance(c, str) and c != "" and not c.endswith("_image") for c in v))

def obs_keys_errors(cfg: DictConfig, source_key: str, keys_key: str) -> list[str]:
    """``keys_key`` (robomimic observation keys) is given only with a ``robomimic:`` ``source_key``."""
    keys, source = _get(cfg, keys_key), _get(cfg, source_key)
    if keys and not (isinstance(source, str) and source.startswith("robomimic:")):
        return [f"{keys_key}={list(keys)} with {source_key}={source}: observation keys are chosen for a "
                "robomimic:<file> source only"]
    return []


def source_image_errors(cfg: DictConfig, source_key: str) -> list[str]:
    """``images.enabled=true`` with an external ``source_key`` reads the images of a
    ``robomimic:<file>`` (robomimic's image datasets) only: the other formats hold none."""
    source = _get(cfg, source_key)
    if _get(cfg, "images.enabled") is True and source and not str(source).startswith("robomimic:"):
        return [f"images.enabled=true with {source_key}={source}: an external expert set's images are read from "
                "a robomimic:<file> (robomimic's image datasets) only; the other formats hold no images"]
    return []


BENCHMARK = {
    "name": string(),
    "algorithm": Rule("one of the benchmark's algorithms (torchrl_vfo.trainers.ALGORITHMS)",
                      lambda v: v in _algorithms()),
    "task": SIBENCH_TASK,
    "data": choice(*DATA_KINDS),
    "level": number(0),
    "seed": NON_NEGATIVE,
    "seeds": seed_list(),
    "levels": level_list(),
    "stack": Rule("true (group seed and level sweeps into stacked jobs), seeds (seed sweeps only) or false",
                  lambda v: v is True or v is False or v == "seeds"),
    "precision": choice(*PRECISIONS),
    "root": string(),
    **_datasets("demos", "ladder", "bimodal"),
    "datasets.demos_episodes": integer(1, optional=True),  # null: the task's default (100, robosuite 200)
    "datasets.demos_source": OPTIONAL_PATH,
    "datasets.demos_robomimic_obs_keys": OBS_KEYS,
    **ALGORITHM_SETTINGS,
    # the benchmark also trains on camera images (images.enabled=true, robosuite tasks)
    "network.encoder": choice(*ENCODERS, *IMAGE_ENCODERS),
    "network.conv.num_cells": int_list(),
    "network.conv.kernel_sizes": int_list(),
    "network.conv.strides": int_list(),
    "network.conv.out_features": POSITIVE,
    "images.enabled": boolean(),
    "images.cameras": CAMERA_LIST,
    "optim.steps": POSITIVE,
    **PRETRAINING,
    **EVAL,
    "eval.max_episode_steps": integer(1, optional=True),
    "eval.mode_episodes": integer(0, optional=True),
    "eval.diagnostics_every": NON_NEGATIVE,
    "checkpoint.every": POSITIVE,
    "results_dir": string(),
    "runs_csv": string(),
    "curves_csv": OPTIONAL_PATH,
    "carry_dir": OPTIONAL_PATH,
    "skip_locked": boolean(),
    "threads": NON_NEGATIVE,
}


def _algorithms():
    from torchrl_vfo.trainers.algorithms import ALGORITHMS

    return ALGORITHMS


def check_benchmark(cfg: DictConfig) -> None:
    """recipes/benchmark.py's settings (one cell)."""
    from torchrl_vfo.trainers.algorithms import check_schedule

    extra = []
    if _valid(cfg, BENCHMARK, "algorithm", "bco.pretrain_steps", "optim.steps"):
        try:
            check_schedule(cfg.algorithm, cfg.optim.steps, cfg.bco.pretrain_steps)
        except ValueError as err:
            extra.append(f"bco.pretrain_steps={cfg.bco.pretrain_steps} with optim.steps={cfg.optim.steps}: {err}")
    if _get(cfg, "precision") == "bf16" and _get(cfg, "seeds") is None and _get(cfg, "levels") is None:
        extra.append("precision=bf16 is the stacked jobs' precision: give the seeds as a list (seeds=[0]) or "
                     "sweep seed=... with stack=true; a one-seed cell trains in fp32")
    extra += image_errors(cfg)
    extra += obs_keys_errors(cfg, "datasets.demos_source", "datasets.demos_robomimic_obs_keys")
    extra += source_image_errors(cfg, "datasets.demos_source")
    if _valid(cfg, BENCHMARK, "network.conv.num_cells", "network.conv.kernel_sizes", "network.conv.strides"):
        sizes = {k: len(cfg.network.conv[k]) for k in ("num_cells", "kernel_sizes", "strides")}
        if len(set(sizes.values())) > 1:
            extra.append(f"network.conv: num_cells has {sizes['num_cells']}, kernel_sizes {sizes['kernel_sizes']} and "
                         f"strides {sizes['strides']} entries: expected one per convolution in each")
    validate(cfg, BENCHMARK, extra)


def image_errors(cfg: DictConfig) -> list[str]:
    """The benchmark's image settings checked against each other: images only on a robosuite
    task, with the image encoder (and the image encoder only with images), with an algorithm
    that takes them, and not with bf16 (image cells do not stack)."""
    from torchrl_vfo.envs.robosuite import ROBOSUITE_TASKS

    images, encoder, task = _get(cfg, "images.enabled"), _get(cfg, "network.encoder"), _get(cfg, "task")
    errors = []
    if images is True:
        if task in SIBENCH_TASKS and task not in ROBOSUITE_TASKS:
            errors.append(f"images.enabled=true with task={task}: camera images are recorded on the robosuite "
                          f"tasks only ({', '.join(ROBOSUITE_TASKS)})")
        if encoder in ENCODERS:
            errors.append(f"images.enabled=true with network.encoder={encoder}: the {encoder!r} networks read the "
                          "low-dimensional observation only; set network.encoder=conv (one convolution per "
                          "camera beside the multi-scale encoder), or images.enabled=false")
        algorithm = _get(cfg, "algorithm")
        if algorithm in _algorithms() and _algorithms()[algorithm].no_images:
            errors.append(f"algorithm={algorithm} with images.enabled=true: {_algorithms()[algorithm].no_images}; "
                          "the algorithms that train on images are "
                          + ", ".join(a for a, spec in _algorithms().items() if not spec.no_images))
        if _get(cfg, "precision") == "bf16":
            errors.append("precision=bf16 with images.enabled=true: image cells train one at a time in fp32 "
                          "(the stacked engines read one flat observation entry)")
    elif encoder in IMAGE_ENCODERS:
        errors.append(f"network.encoder={encoder} reads camera images: set images.enabled=true (robosuite tasks, "
                      "on the datasets of recipes/sibench.py images.enabled=true)")
    return errors


SIBENCH = {
    "task": Rule(f"a known task, one of {', '.join(map(repr, SIBENCH_TASKS))}, "
                 f"{', '.join(repr(g) for g in sorted(TASK_GROUPS, reverse=True))}, or a list of them",
                 lambda v: v in TASK_GROUPS or v in SIBENCH_TASKS
                 or (isinstance(v, (list, ListConfig)) and len(v) > 0 and all(t in SIBENCH_TASKS for t in v))),
    "root": string(),
    "expert_dir": OPTIONAL_PATH,
    "demos.episodes": integer(1, optional=True),  # null: the task's default (100, robosuite 200)
    "demos.seed": NON_NEGATIVE,
    "demos.exploration": choice(*EXPLORATIONS),
    "demos.source": OPTIONAL_PATH,
    "demos.robomimic_obs_keys": OBS_KEYS,
    "demos.minari_root": OPTIONAL_PATH,
    "demos.d4rl_root": OPTIONAL_PATH,
    "ladder.levels": Rule(int_list().allowed, int_list().test, optional=True),  # null: the task's default
    "ladder.episodes": POSITIVE,
    "ladder.seeds": Rule("a non-empty list of integers >= 0",
                         lambda v: isinstance(v, (list, ListConfig)) and len(v) > 0
                         and all(_is_int(s) and s >= 0 for s in v)),
    "ladder.head": choice(*HEADS),
    "ladder.num_cells": int_list(),
    "ladder.bc_steps": integer(1, optional=True),  # null: the task's default
    "ladder.exploration": choice(*EXPLORATIONS),
    "bimodal.enabled": boolean(),
    "bimodal.points": integer(2),
    "bimodal.episodes": POSITIVE,
    "bimodal.seed": NON_NEGATIVE,
    "bimodal.exploration": choice(*EXPLORATIONS),
    "images.enabled": boolean(),
    "images.cameras": CAMERA_LIST,
    "num_envs": POSITIVE,
    "chunk_episodes": POSITIVE,
    "threads": NON_NEGATIVE,
    "figure": Rule("a path ending in .png", lambda v: isinstance(v, str) and v.endswith(".png")),
}


def check_sibench(cfg: DictConfig) -> None:
    """recipes/sibench.py's settings (the ladder levels against the demos as well)."""
    extra = []
    if _valid(cfg, SIBENCH, "task", "ladder.levels", "demos.episodes"):
        # a null demos.episodes / ladder.levels is each task's default (torchrl_vfo.data.sibench)
        from torchrl_vfo.data.sibench import default_demos_episodes, default_levels, resolve_tasks

        for task in resolve_tasks(OmegaConf.to_object(cfg.task) if isinstance(cfg.task, ListConfig) else cfg.task):
            episodes = default_demos_episodes(task) if cfg.demos.episodes is None else cfg.demos.episodes
            levels = default_levels(task) if cfg.ladder.levels is None else list(cfg.ladder.levels)
            too_many = [d for d in levels if d > episodes]
            if too_many:
                null = " (null: the task's default)" if cfg.demos.episodes is None else ""
                extra.append(f"ladder.levels={levels if cfg.ladder.levels is not None else None}: levels "
                             f"{too_many} exceed demos.episodes={episodes}{null} for {task}")
                break
        if cfg.ladder.levels is not None and len(set(cfg.ladder.levels)) != len(cfg.ladder.levels):
            extra.append(f"ladder.levels={list(cfg.ladder.levels)}: expected distinct levels")
        if _get(cfg, "images.enabled") is True:
            from torchrl_vfo.envs.robosuite import ROBOSUITE_TASKS

            tasks = resolve_tasks(OmegaConf.to_object(cfg.task) if isinstance(cfg.task, ListConfig) else cfg.task)
            others = [t for t in tasks if t not in ROBOSUITE_TASKS]
            if others:
                extra.append(f"images.enabled=true with task {others}: camera images are recorded on the "
                             f"robosuite tasks only ({', '.join(ROBOSUITE_TASKS)})")
            extra += source_image_errors(cfg, "demos.source")
    extra += obs_keys_errors(cfg, "demos.source", "demos.robomimic_obs_keys")
    validate(cfg, SIBENCH, extra)


TRAIN_EXPERT = {
    "env.task": TASK,
    "env.seed": NON_NEGATIVE,
    "collector.total_frames": POSITIVE,
    "collector.init_random_frames": NON_NEGATIVE,
    "collector.frames_per_batch": POSITIVE,
    "replay_buffer.size": POSITIVE,
    "replay_buffer.batch_size": POSITIVE,
    "network.num_cells": int_list(),
    "optim.lr": LEARNING_RATE,
    "optim.fused": boolean(),
    "optim.utd_ratio": number(0, low_open=True),
    "loss.gamma": GAMMA,
    "loss.target_update_polyak": number(0, 1, low_open=True, high_open=True),
    "eval.every_frames": POSITIVE,
    "eval.episodes": POSITIVE,
    "eval.seed": NON_NEGATIVE,
    "eval.final_episodes": POSITIVE,
    "eval.final_seed": NON_NEGATIVE,
    "eval.validation_episodes": POSITIVE,
    "eval.validation_seed": NON_NEGATIVE,
    "eval.exploration": choice(*EXPLORATIONS),
    "checkpoint.every_frames": POSITIVE,
    "checkpoint.candidates": POSITIVE,
    "checkpoint.portable": OPTIONAL_PATH,
    "resume": boolean(),
    "output.dir": string(),
    "output.export_to": OPTIONAL_PATH,
    "output.policy": choice("best", "last", "validated"),
    "logger.backend": choice(*LOGGERS, optional=True),
    "threads": NON_NEGATIVE,
}


def check_train_expert(cfg: DictConfig) -> None:
    """recipes/train_expert.py's settings."""
    extra = []
    if _valid(cfg, TRAIN_EXPERT, "collector.total_frames", "collector.init_random_frames") \
            and cfg.collector.init_random_frames >= cfg.collector.total_frames:
        extra.append(f"collector.init_random_frames={cfg.collector.init_random_frames}: expected fewer than "
                     f"collector.total_frames={cfg.collector.total_frames} (no SAC update would run)")
    if _valid(cfg, TRAIN_EXPERT, "collector.total_frames", "checkpoint.every_frames") \
            and cfg.collector.total_frames % cfg.checkpoint.every_frames:
        extra.append(f"collector.total_frames={cfg.collector.total_frames}: expected a multiple of "
                     f"checkpoint.every_frames={cfg.checkpoint.every_frames} (equal chunks: a run extended "
                     "to more frames is then the run one command with the larger total gives)")
    if _valid(cfg, TRAIN_EXPERT, "eval.seed", "eval.episodes", "eval.final_seed", "eval.final_episodes",
              "eval.validation_seed", "eval.validation_episodes"):
        # the card's evaluation must be on episodes the actor's selection never saw, and the
        # validation (output.policy=validated) on episodes of its own
        e = cfg.eval
        train = ("eval.seed", range(e.seed, e.seed + e.episodes), "the training evaluations' seeds",
                 ", on which output.policy=best chooses the actor")
        valid = ("eval.validation_seed", range(e.validation_seed, e.validation_seed + e.validation_episodes),
                 "the validation episodes' seeds", ", on which output.policy=validated chooses the actor")
        final = ("eval.final_seed", range(e.final_seed, e.final_seed + e.final_episodes), "the card's seeds", "")
        for (name, mine, _, _), (other, theirs, what, why) in ((final, train), (final, valid), (valid, train)):
            if max(mine.start, theirs.start) < min(mine.stop, theirs.stop):
                extra.append(f"{name}={OmegaConf.select(cfg, name)}: its {len(mine)} episodes overlap {what} "
                             f"{theirs.start}..{theirs.stop - 1} ({other}){why}")
    validate(cfg, TRAIN_EXPERT, extra)


def check_observation_width(datasets: Mapping[str, Any], task: str, obs_dim: int) -> None:
    """Refuses datasets whose observations are not ``obs_dim`` wide (``task``'s), naming each
    dataset and width, before any of them reaches a network.

    ``datasets``: ``{name: TensorDict}``; ``("next", "observation")`` is checked too.
    """
    errors = []
    for name, data in datasets.items():
        for key in ("observation", ("next", "observation")):
            value = data.get(key, None)
            if value is not None and value.shape[-1] != obs_dim:
                label = key if isinstance(key, str) else "/".join(key)
                errors.append(f"{name} dataset: {label!r} is {value.shape[-1]} wide")
    if errors:
        raise ConfigError(f"{task} observations are {obs_dim} wide, but the " + "; the ".join(errors)
                          + ". Was the dataset built for another task?")


def check_image_entries(datasets: Mapping[str, Any], image_keys) -> tuple[int, int, int]:
    """Refuses datasets without ``uint8`` ``[N, H, W, 3]`` images under every camera key and its
    ``("next", key)``, or whose images differ in size or are not square (the evaluation renders
    square cameras), naming each dataset and entry, before any of them reaches a network.
    Returns the ``(H, W, 3)`` they share.

    ``datasets``: ``{name: TensorDict}``.
    """
    import torch

    if not image_keys:
        raise ValueError("check_image_entries needs at least one camera key.")
    errors, shapes = [], {}
    for name, data in datasets.items():
        for key in image_keys:
            for entry in (key, ("next", key)):
                value = data.get(entry, None)
                label = entry if isinstance(entry, str) else "/".join(entry)
                if value is None:
                    errors.append(f"the {name} dataset has no {label!r}")
                elif value.dtype != torch.uint8 or value.ndim != 4 or value.shape[-1] != 3:
                    errors.append(f"the {name} dataset's {label!r} is {str(value.dtype).replace('torch.', '')} "
                                  f"{list(value.shape[1:])}, expected uint8 [H, W, 3]")
                else:
                    shapes.setdefault(tuple(value.shape[1:]), []).append(f"{name} {label!r}")
    if not errors and len(shapes) > 1:
        errors.append("the images differ in size (" + "; ".join(f"{list(s)}: {', '.join(w)}" for s, w in shapes.items())
                      + ")")
    if not errors and next(iter(shapes))[0] != next(iter(shapes))[1]:
        errors.append(f"the images are {list(next(iter(shapes)))}: the evaluation renders square cameras")
    if errors:
        raise ConfigError(f"Camera images {list(image_keys)}: " + "; ".join(errors)
                          + ". Were the datasets recorded with these cameras (recipes/sibench.py images.enabled=true)?")
    return next(iter(shapes))


def _names_or_list(values: Callable[[], Any]) -> Callable[[Any], bool]:
    """One of ``values()`` or a non-empty list of distinct ones."""
    return lambda v: v in values() or (isinstance(v, (list, ListConfig)) and len(v) > 0
                                       and all(x in values() for x in v) and len(set(v)) == len(v))


SELF_IMPROVEMENT = {
    "name": string(),
    "algorithm": Rule("a registered algorithm (torchrl_vfo.trainers.ALGORITHMS) or a list of distinct ones",
                      _names_or_list(_algorithms)),
    "seed": Rule("an integer >= 0 or a list of distinct ones",
                 lambda v: (_is_int(v) and v >= 0) or (isinstance(v, (list, ListConfig)) and len(v) > 0
                                                        and all(_is_int(x) and x >= 0 for x in v)
                                                        and len(set(v)) == len(v))),
    "task": SIBENCH_TASK,  # a locomotion or robosuite task (its SIBench ladder)
    "seed_level": POSITIVE,
    "seed_bc_steps": integer(1, optional=True),
    "iterations": POSITIVE,
    "episodes": POSITIVE,
    "updates": POSITIVE,
    "init": choice("scratch", "previous"),
    "stop_after": integer(0, optional=True),
    "collector": choice("rollout", "torchrl", "ray"),
    "root": string(),
    **_datasets("demos", "ladder"),
    "datasets.demos_episodes": integer(1, optional=True),  # null: the task's default (100, robosuite 200)
    **ALGORITHM_SETTINGS,
    **PRETRAINING,
    "eval.episodes": POSITIVE,
    "eval.num_envs": POSITIVE,
    "eval.exploration": choice(*EXPLORATIONS),
    "collect.num_envs": POSITIVE,
    "collect.chunk_episodes": POSITIVE,
    "collect.exploration": choice(*EXPLORATIONS),
    "collect.parallel": boolean(),
    "collect.ray_workers": POSITIVE,
    "collect.ray_worker_cpus": number(0, low_open=True),
    "checkpoint.every": POSITIVE,
    "launcher": choice("local", "ray"),
    "ray.address": OPTIONAL_PATH,
    "ray.num_cpus": integer(1, optional=True),
    "ray.cpus_per_task": number(0, low_open=True),
    "results_dir": string(),
    "table": Rule("a path ending in .csv", lambda v: isinstance(v, str) and v.endswith(".csv")),
    "figure": Rule("a path ending in .png", lambda v: isinstance(v, str) and v.endswith(".png")),
    "threads": NON_NEGATIVE,
}


def check_self_improvement(cfg: DictConfig) -> None:
    """recipes/self_improvement.py's settings (the grid's algorithms against the schedule too)."""
    from torchrl_vfo.trainers.algorithms import check_schedule

    extra = []
    if _valid(cfg, SELF_IMPROVEMENT, "algorithm", "bco.pretrain_steps", "updates"):
        algorithms = [cfg.algorithm] if isinstance(cfg.algorithm, str) else list(cfg.algorithm)
        if "bco" in algorithms:
            try:
                check_schedule("bco", cfg.updates, cfg.bco.pretrain_steps)
            except ValueError as err:
                extra.append(f"bco.pretrain_steps={cfg.bco.pretrain_steps} with updates={cfg.updates}: {err}")
    if _valid(cfg, SELF_IMPROVEMENT, "stop_after", "iterations") and cfg.stop_after is not None \
            and cfg.stop_after >= cfg.iterations:
        extra.append(f"stop_after={cfg.stop_after}: expected fewer than iterations={cfg.iterations}")
    validate(cfg, SELF_IMPROVEMENT, extra)
