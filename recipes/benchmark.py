"""The benchmark: VfO and its baselines on SIBench ladders and bimodal mixtures, one cell per run.

    python recipes/benchmark.py algorithm=dilo level=5                    # one cell
    python recipes/benchmark.py -m hydra/launcher=joblib hydra.launcher.n_jobs=2 \
        algorithm=vfo_bin,vfo_disc,bc,bco,smodice,dilo,awr level=1,5,20 seed=0,1   # a grid
    python recipes/benchmark_figures.py results/cpu_small/runs.csv       # tables + figures

Each run appends its final evaluation to ``results/<name>/runs.csv`` (one row per run) and is
skipped when that row exists, so an interrupted grid re-run continues where it stopped (an
interrupted cell resumes from its checkpoint). Every cell is checked before any run starts.

robosuite tasks (``task=Lift``, ``PickPlaceCan``, ``NutAssemblySquare``) run on the ladders
``recipes/sibench.py task=Lift`` builds from scripted demonstrations; their return is the
success (sparse reward, success ends the episode), so ``return_mean`` in ``runs.csv`` is the
success rate, also written to its ``success_rate`` column (empty for the locomotion tasks).
The paper's robomimic hyperparameters::

    python recipes/benchmark.py +preset=robomimic task=Lift algorithm=vfo_bin level=5 name=robomimic

(``network.num_cells=[1024,1024] loss.temperature=0.1 optim.weight_decay=0.1``, the file
``config/preset/robomimic.yaml``). From camera images, on the datasets
``recipes/sibench.py task=Lift images.enabled=true`` records::

    MUJOCO_GL=egl python recipes/benchmark.py task=Lift images.enabled=true network.encoder=conv algorithm=vfo_bin level=5

(every network reads the ``uint8`` images of ``images.cameras`` beside the observation; the
policy is evaluated with the cameras rendered; ``runs.csv``'s ``data`` reads
``sibench_images-agentview-robot0_eye_in_hand``; VfO-bin, VfO-disc, AWR, BC and BCO take images,
the other algorithms are refused with the reason).

Cells that share an algorithm and task are trained together in one process (``stack=true``,
the default): ``-m`` sweeps ``seed=0,1,2`` and ``level=1,5`` become one job per other
combination with ``seeds=[0,1,2] levels=[1,5]``, whose networks are stacked
(:mod:`torchrl_vfo.trainers.stacked`, ``precision=bf16`` for bf16 autocast), each run on its
level's datasets. ``stack=seeds`` groups the seeds only (one job per level, for a cluster's
parallel launcher), ``stack=false`` nothing. Such a job still writes one row per cell and one
directory per cell (``result.json`` and a single-run ``checkpoint.pt``), checkpoints the whole
job under ``runs/job_<cell with level=1-5, seed=0-1-2>/`` and resumes from it; cells whose rows
exist are not trained again. A job of image cells trains its cells one after the other (the
stacked engines read one flat observation entry), each as its one-cell run.
For clusters, the same grid runs with ``hydra/launcher=submitit_slurm`` (or ``submitit_local``).
"""
from __future__ import annotations

import importlib
import shutil
import sys
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_vfo._hydra_fixes import expose_editable_plugins
from torchrl_vfo.allocator import keep_freed_memory
from torchrl_vfo.checkpoint import (
    atomic_copy,
    atomic_write,
    exclusive_lock,
    remove_temporaries,
    write_json,
)
from torchrl_vfo.data import evaluate_policy
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.data.sibench import is_success_task, return_decimals
from torchrl_vfo.data.store import load_dataset, read_card
from torchrl_vfo.envs import task_spec
from torchrl_vfo.envs.robosuite import image_tag
from torchrl_vfo.evaluation.diagnostics import IntervalMeans, policy_entropy, probe_observations
from torchrl_vfo.evaluation.results import append_curve, append_run, has_run
from torchrl_vfo.modules import make_discriminator
from torchrl_vfo.seeding import derived_seed
from torchrl_vfo.threads import configure_threads, poll_threads
from torchrl_vfo.trainers import (
    algorithm_spec,
    build_algorithm,
    fit,
    pretrained_discriminator,
)
from torchrl_vfo.trainers.algorithms import make_sampler


def _recipe_module(name: str):
    """A module of recipes/, imported where the job runs (a submitit or joblib worker unpickles
    ``main`` without recipes/ on its path)."""
    here = str(Path(__file__).parent)
    if here not in sys.path:
        sys.path.insert(0, here)
    return importlib.import_module(name)


def image_keys(cfg: DictConfig) -> tuple[str, ...]:
    return _recipe_module("utils").image_keys(cfg)


def cell_row(cfg: DictConfig, spec, settings: tuple[str, str] = ("", "")) -> dict:
    """A cell's identity in ``runs.csv``; an image cell's ``data`` ends with its datasets' tag
    (``sibench_images-agentview-robot0_eye_in_hand``), so it is never taken for the low-dimensional cell.
    ``temperature`` is blank for the algorithms that ignore it (their cells do not differ by it),
    as ``alpha`` is 1 for those that train on the background alone; ``settings``:
    :func:`cell_settings`' digests (training, final evaluation)."""
    alpha = 1.0 if spec.background_only else (spec.default_alpha if cfg.loss.alpha is None else cfg.loss.alpha)
    return {"task": cfg.task, "data": cfg.data + image_tag(image_keys(cfg)), "level": cfg.level,
            "algorithm": cfg.algorithm,
            "seed": cfg.seed, "temperature": cfg.loss.temperature if spec.uses_temperature else "",
            "alpha": alpha, "steps": cfg.optim.steps, "settings": settings[0], "eval_settings": settings[1]}


# the settings that leave a cell's result alone (where it runs, how often it checkpoints or
# evaluates during training, how many envs step together), or that its row's other columns hold
NOT_SETTINGS = ("name", "results_dir", "runs_csv", "curves_csv", "hydra", "threads", "checkpoint", "root", "seed",
                "seeds", "level", "levels", "stack", "task", "data", "algorithm", "skip_locked")


# datasets.* settings added after tables were written: left out of a cell's digest while null
ADDED_DATASET_KEYS = ("demos_source", "demos_robomimic_obs_keys")


def cell_settings(cfg: DictConfig, spec, paths: dict) -> tuple[str, str]:
    """Two digests (12 hex digits of a SHA-256 each) of what else shapes a cell's result:

    * training: the networks, losses, optimiser, precision, the discriminator's and BCO's steps
      where the algorithm has them, and the data, named by their cards (the background's and
      the demonstrations' return, episodes and transitions, so that a ladder rebuilt from
      another expert or with other BC steps is other data). It names the cell's run directory:
      a run with other settings never resumes this one's checkpoint;
    * final evaluation: its episodes (stochastic and mode), exploration and horizon. Another
      table with other evaluation settings re-evaluates the same run directory's policy.

    ``paths``: the cell's datasets. Two rows with the same other key columns and another digest
    are other cells: neither is skipped for the other."""
    import hashlib
    import json

    c = OmegaConf.to_container(cfg, resolve=True)
    for key in NOT_SETTINGS:
        c.pop(key, None)
    c["loss"] = {k: v for k, v in c["loss"].items() if k not in ("temperature", "alpha")}
    c["optim"] = {k: v for k, v in c["optim"].items() if k != "steps"}
    # an unset external demos source is the datasets of before the setting existed: their digests stay
    c["datasets"] = {k: v for k, v in c["datasets"].items() if not (k in ADDED_DATASET_KEYS and v is None)}
    final = c.pop("eval")
    evaluation = {k: final.get(k) for k in ("final_episodes", "exploration", "max_episode_steps")}
    evaluation["mode_episodes"] = mode_episodes(cfg)
    evaluation["episode_seeds"] = "per training seed"  # final_seed: not the one set of episodes of before
    if spec.reward not in ("disc", "log_ratio"):
        c.pop("discriminator", None)
    if spec.name != "bco":
        c.pop("bco", None)
    if not image_keys(cfg):
        c.pop("images", None)
        c.get("network", {}).pop("conv", None)
    if spec.terminal_bootstrap and is_success_task(cfg.task):
        # success terminations bootstrapped (make_sampler): other targets than the cells before it
        c["success_terminations"] = "truncations"
    cards = {name: read_card(paths[name]) for name in ("background", "observations")}
    c["data"] = {name: {k: card.get(k) for k in ("return_mean", "episodes", "num_transitions")}
                 for name, card in cards.items()}
    def digest(obj) -> str:
        return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]

    return digest(c), digest(evaluation)


# the run directory's name: the training's identity (not the final evaluation's)
RUN_NAME_KEYS = ("task", "data", "level", "algorithm", "seed", "temperature", "alpha", "steps", "settings")


def run_name(row: dict) -> str:
    return "_".join(f"{k}={row[k]}" for k in RUN_NAME_KEYS)


@hydra.main(version_base="1.3", config_path="config", config_name="benchmark")
def main(cfg: DictConfig) -> dict | list | None:
    t0 = time.time()
    _recipe_module("validation").check_benchmark(cfg)  # every setting, before any work
    spec = algorithm_spec(cfg.algorithm)
    runs_csv = Path(cfg.runs_csv)
    seeds = [cfg.seed] if cfg.seeds is None else [int(s) for s in cfg.seeds]
    levels = [cfg.level] if cfg.get("levels") is None else list(cfg.levels)
    paths = _recipe_module("utils").benchmark_paths(cfg)
    digests = {level: cell_settings(cfg, spec, paths[level]) for level in levels}
    rows = [cell_row(cfg, spec, digests[level]) | {"level": level, "seed": seed} for level in levels for seed in seeds]
    todo = [row for row in rows if not has_run(runs_csv, row)]
    for row in rows:
        if row not in todo:
            print(f"skipped (already in {runs_csv}): {row}")
            drop_carry(cfg, Path(cfg.results_dir) / "runs" / run_name(row))  # left by a kill after its row
    if not todo:
        return None
    if cfg.seeds is None and cfg.get("levels") is None:
        run_dir = Path(cfg.results_dir) / "runs" / run_name(todo[0])
        with held(cfg, run_dir, rows) as mine:  # one writer per run directory
            return run_cell(cfg, spec, paths[cfg.level], todo[0], run_dir, t0) if mine else None
    # the job trains the cells it was given (its checkpoint's), and records the missing rows
    job = {"seed": "-".join(map(str, seeds))}
    if cfg.get("levels") is not None:
        job["level"] = "-".join(map(str, levels))
        job["settings"] = "-".join(dict.fromkeys(d[0] for d in digests.values()))
    # a folder of its own (job_...), even for a job of one cell, whose cell folder holds a one-cell checkpoint
    job_dir = Path(cfg.results_dir) / "runs" / ("job_" + run_name(rows[0] | job))
    with held(cfg, job_dir, rows) as mine:
        return run_stacked_cells(cfg, spec, paths, rows, job_dir, t0) if mine else None


@contextmanager
def held(cfg: DictConfig, directory: Path, rows: list[dict]):
    """Holds the job's lock (``exclusive_lock``) for the ``with`` block and yields whether this
    process is to train it: ``False`` where another process holds it (``skip_locked``, the
    default: processes running the same grid share it; else the ``DirectoryLockedError``
    naming the holder is raised) or where, by the time the lock was taken, another process had
    recorded every row (a job it finished between this one's table check and its lock)."""
    from torchrl_vfo.checkpoint import DirectoryLockedError

    with ExitStack() as stack:
        try:
            stack.enter_context(exclusive_lock(directory))
            holder = None
        except DirectoryLockedError as err:
            if not cfg.skip_locked:
                raise
            holder = err
        if holder is not None:
            print(f"skipped (another process trains it, {holder.holder}): {directory.name}")
            yield False
            return
        done = all(has_run(Path(cfg.runs_csv), row) for row in rows)
        if done:
            print(f"skipped (its rows were recorded while it waited): {directory.name}")
        yield not done


def load_cell_data(cfg: DictConfig, paths: dict) -> dict:
    expert, expert_card = load_dataset(paths["observations"])
    actions, _ = load_dataset(paths["actions"])
    background, background_card = load_dataset(paths["background"], required_keys=("action",))
    obs_dim = task_spec(cfg.task).obs_dim
    named = {f"expert ({paths['observations']})": expert, f"background ({paths['background']})": background}
    validation = _recipe_module("validation")
    validation.check_observation_width(named, cfg.task, obs_dim)
    keys = image_keys(cfg)
    image_shape = validation.check_image_entries(named, keys) if keys else None
    return {"expert": expert, "expert_card": expert_card, "actions": actions, "background": background,
            "background_card": background_card, "obs_dim": obs_dim, "image_keys": keys, "image_shape": image_shape}


def network_images(cfg: DictConfig, data: dict) -> dict:
    """The image keywords of the networks (``encoder="conv"``: the cameras, the datasets' image
    shape, the convolution stack), ``{}`` for a low-dimensional cell."""
    if not data["image_keys"]:
        return {}
    return {"image_keys": data["image_keys"], "image_shape": data["image_shape"],
            "conv_kwargs": {k: (tuple(v) if not isinstance(v, int) else v) for k, v in cfg.network.conv.items()}}


def eval_settings(cfg: DictConfig, data: dict) -> dict:
    """How a cell's policy is evaluated: the horizon, and for an image cell its cameras rendered at
    the datasets' size (the policy reads them as it did in training)."""
    out = {"num_envs": cfg.eval.num_envs, "exploration": cfg.eval.exploration,
           "max_episode_steps": cfg.eval.max_episode_steps}
    if data["image_keys"]:
        out.update(image_keys=data["image_keys"], camera_size=data["image_shape"][0])
    return out


def finished_cell(run_dir: str | Path) -> tuple:
    """A finished cell's ``(cfg, result, data, updater)`` from its run directory (its
    ``result.json``, its single-run ``checkpoint.pt`` and the ``config.yaml`` it or, for a run of
    a stacked job, its job directory holds), for read-only analyses of trained networks
    (``benchmarks/bf16_advantages.py``). The cell's datasets are read from the config's root."""
    import json

    from torchrl_vfo.checkpoint import load_checkpoint

    run_dir = Path(run_dir)
    result = json.loads((run_dir / "result.json").read_text())
    config = run_dir / "config.yaml"
    if not config.exists():  # a stacked job's run: its job directory holds the config
        pattern = (f"job_task={result['task']}_data={result['data']}_level={result['level']:g}*"
                   f"algorithm={result['algorithm']}_*settings={result['settings']}")
        jobs = sorted(run_dir.parent.glob(pattern))
        if not jobs:
            raise FileNotFoundError(f"{run_dir} has no config.yaml and no job directory {pattern} beside it.")
        config = jobs[0] / "config.yaml"
    cfg = OmegaConf.load(config)
    cfg.seed, cfg.level = int(result["seed"]), result["level"]
    cfg.seeds = cfg.levels = None  # the one cell
    cfg.setdefault("skip_locked", True)  # a config saved before the setting existed
    data = load_cell_data(cfg, _recipe_module("utils").benchmark_paths(cfg)[cfg.level])
    updater, _ = build_cell(cfg, cfg.seed, data)
    updater.load_state_dict(load_checkpoint(run_dir / "checkpoint.pt")["updater"])
    return cfg, result, data, updater


def finished_cells_from_command_line(description: str):
    """The finished cells a read-only analysis script names on its command line (``<run dir>
    [<run dir> ...]``, parsed here, before any cell is loaded), each loaded in turn by
    :func:`finished_cell` as ``(name, cfg, result, data, updater)``, ``name`` the cell's task,
    rung, algorithm and seed; torch at one thread (benchmarks/bf16_advantages.py,
    results/robomimic/weights_by_outcome.py)."""
    import argparse

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("run_dirs", nargs="+")
    run_dirs = parser.parse_args().run_dirs
    torch.set_num_threads(1)

    def cells():
        for run_dir in run_dirs:
            cfg, result, data, updater = finished_cell(run_dir)
            name = f"{result['task']} d={result['level']:g} {result['algorithm']} s{int(result['seed'])}"
            yield name, cfg, result, data, updater

    return cells()


def background_advantages(cfg: DictConfig, result: dict, data: dict, updater) -> torch.Tensor:
    """A finished cell's advantages ``r + γ v(s') − v(s)`` on its background rows, one value
    network pass each (under whatever autocast the caller holds), with the reward the
    algorithm trains on there: the true reward for the AWR oracle, 0 for VfO-bin's background."""
    rows = data["background"].to_tensordict()
    value = updater.value_loss.value_network
    reward = rows["next", "reward"].reshape(-1).float() if result["algorithm"] == "awr" else 0.0
    with torch.no_grad():
        v = value(rows.select("observation").clone())["state_value"].float().reshape(-1)
        v_next = value(rows["next"].select("observation").clone())["state_value"].float().reshape(-1)
    return reward + float(cfg.loss.gamma) * v_next - v


def build_cell(cfg: DictConfig, seed: int, data: dict | None = None):
    """``(updater, actor)`` of one cell, its initial weights drawn from ``seed`` (``data``: the
    cell's datasets, whose images an image cell's networks read)."""
    torch.manual_seed(seed)  # after the data: the same weights and batches however it was obtained
    return build_algorithm(
        cfg.algorithm, task_spec(cfg.task).obs_dim, action_spec_for(cfg.task), head=cfg.network.head,
        num_cells=tuple(cfg.network.num_cells), encoder=cfg.network.encoder,
        **({} if data is None else network_images(cfg, data)), gamma=cfg.loss.gamma,
        lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay, temperature=cfg.loss.temperature,
        max_weight=cfg.loss.max_weight,
        target_update_interval=cfg.loss.target_update_interval, pretrain_steps=cfg.bco.pretrain_steps,
        num_steps=cfg.optim.steps,
    )


def diagnostic_probe(cfg: DictConfig, background, in_keys):
    """The fixed background rows a run's policy entropy is measured on at every evaluation
    (fewer for image cells, whose rows hold the camera images)."""
    return probe_observations(background, in_keys, size=256 if image_keys(cfg) else 1024)


def diagnostics_logging(cfg: DictConfig, diagnostics) -> dict:
    """:func:`fit`'s ``log`` and ``log_every`` that feed ``diagnostics`` (an ``IntervalMeans``,
    ``None`` when ``eval.diagnostics_every`` is 0: nothing logged)."""
    return {} if diagnostics is None else {"log": diagnostics.log, "log_every": cfg.eval.diagnostics_every}


def cell_discriminator(cfg: DictConfig, spec, data: dict, run_dir: Path):
    """The frozen discriminator of a VfO-disc or SMODICE cell (``None`` for the others):
    pre-trained on a 50/50 mixture with no reward transform (the discriminator gives the reward)."""
    if spec.reward not in ("disc", "log_ratio"):
        return None
    discriminator = make_discriminator(data["obs_dim"], tuple(cfg.network.num_cells), encoder=cfg.network.encoder,
                                       **network_images(cfg, data))
    plain = make_sampler(algorithm_spec("vfo_disc"), data["expert"], data["background"], alpha=0.5,
                         batch_size=cfg.optim.batch_size)
    pretrained_discriminator(discriminator, run_dir / "discriminator.pt", plain.sample,
                             cfg.discriminator.steps, lr=cfg.optim.lr)
    return discriminator


# what a cell (or stacked job) needs to continue on another machine: its checkpoint and its
# frozen discriminator (a retrained one could differ there, under the resumed policy)
CARRIED = ("checkpoint.pt", "discriminator.pt")


def carry_path(cfg: DictConfig, run_dir: Path) -> Path | None:
    """``carry_dir/<run directory name>/``, or ``None`` without ``carry_dir``."""
    return None if not cfg.get("carry_dir") else Path(cfg.carry_dir) / run_dir.name


def write_carry(cfg: DictConfig, run_dir: Path) -> None:
    """Copies the run directory's checkpoint and discriminator to its carry (atomically)."""
    carry = carry_path(cfg, run_dir)
    if carry is None:
        return
    for name in CARRIED:
        if (run_dir / name).exists():
            atomic_copy(run_dir / name, carry / name)


def restore_carry(cfg: DictConfig, run_dir: Path) -> None:
    """A run directory without a checkpoint gets its carry's files (another machine continues
    the cell where the carried checkpoint stopped); a corrupt carried file is refused, naming it."""
    from torchrl_vfo.checkpoint import load_checkpoint

    carry = carry_path(cfg, run_dir)
    if carry is None or not carry.is_dir() or (run_dir / "checkpoint.pt").exists():
        return
    for name in CARRIED:
        if (carry / name).exists() and not (run_dir / name).exists():
            load_checkpoint(carry / name)  # a CheckpointError names a corrupt one
            atomic_copy(carry / name, run_dir / name)
    print(f"{run_dir.name}: continued from its carry {carry}")


def drop_carry(cfg: DictConfig, run_dir: Path) -> None:
    """The carry of a recorded cell (its row says all) or of a finished job removed."""
    carry = carry_path(cfg, run_dir)
    if carry is not None:
        shutil.rmtree(carry, ignore_errors=True)


def start_job(cfg: DictConfig, run_dir: Path) -> None:
    remove_temporaries(run_dir)  # left by a writer killed mid-write (we hold the lock)
    restore_carry(cfg, run_dir)
    configure_threads(int(cfg.threads))
    torch.set_flush_denormal(True)
    keep_freed_memory()  # freed blocks reused: no page faults per update
    text = OmegaConf.to_yaml(cfg, resolve=True)
    atomic_write(run_dir / "config.yaml", lambda tmp: tmp.write_text(text))


def mode_episodes(cfg: DictConfig) -> int:
    """Episodes of the final evaluation of the policy's mode (``eval.mode_episodes``; null: as many
    as the stochastic one's, ``eval.final_episodes``; 0: none)."""
    return cfg.eval.final_episodes if cfg.eval.get("mode_episodes") is None else int(cfg.eval.mode_episodes)


def background_se(card: dict) -> float | str:
    """The standard error of a background's return (its episodes' std, ddof 1, over
    sqrt(episodes)), from its card's ``episode_returns`` (or ``return_std`` and ``episodes``); blank
    for a card with one episode."""
    import numpy as np

    returns = card.get("episode_returns")
    if returns:
        returns = np.asarray(returns, dtype=float)
        return float(returns.std(ddof=1) / np.sqrt(len(returns))) if len(returns) > 1 else ""
    n = background_episodes(card) or 0
    return float(card["return_std"]) / np.sqrt(n - 1) if n > 1 and "return_std" in card else ""


def background_episodes(card: dict) -> int | str:
    """How many episodes a background's card holds (``episode_returns`` or ``episodes``); blank
    where it says neither."""
    returns = card.get("episode_returns")
    return len(returns) if returns else int(card.get("episodes") or 0) or ""


def record(cfg: DictConfig, spec, data: dict, row: dict, final: dict, run_dir: Path, history: list,
           updates_per_s, t0: float, *, mode: dict | None = None, failed: str | None = None,
           resumed_s: float = 0.0, **extra) -> dict:
    """Writes a finished cell's ``result.json`` and appends its row to ``runs.csv`` (``mode``: the
    evaluation of the policy's mode on the same episodes; ``failed``: why a stacked member
    stopped early). ``wall_time_s`` is this start's seconds since ``t0`` plus ``resumed_s``, the
    training time of the earlier starts it resumed (:func:`~torchrl_vfo.trainers.vfo.fit`'s
    ``resumed_time_s``)."""
    row = dict(row)
    background = data["background_card"]["return_mean"]
    row.update({
        "return_mean": final["return_mean"], "return_std": final["return_std"],
        "background_return": background, "background_se": background_se(data["background_card"]),
        "background_episodes": background_episodes(data["background_card"]),
        "expert_return": data["expert_card"]["return_mean"],
        "improvement": final["return_mean"] - background,
        "eval_episodes": final["num_episodes"], "wall_time_s": round(time.time() - t0 + resumed_s, 1),
        "failed": failed or "",
    })
    if mode is not None:
        row.update({"mode_return_mean": mode["return_mean"], "mode_return_std": mode["return_std"],
                    "mode_improvement": mode["return_mean"] - background})
    if is_success_task(cfg.task):  # the return is the success (0/1): its mean is the success rate
        row["success_rate"] = final["return_mean"]
        extra = {"return_is_success": True, **extra}
    write_json(run_dir / "result.json", {**row, "history": history, "updates_per_s": updates_per_s, **extra})
    if failed:
        print(f"{spec.label} seed {row['seed']} stopped early ({failed}): its row says so and tables leave it out")
    if cfg.curves_csv:  # the run's evaluations during training, one line each; before its row,
        append_curve(Path(cfg.curves_csv), row, history)  # which makes a re-run skip the cell
    append_run(Path(cfg.runs_csv), row)
    what, f = "success rate " if is_success_task(cfg.task) else "", f".{return_decimals(cfg.task)}f"
    print(f"{spec.label} on {cfg.task} {row['data']}={row['level']} seed {row['seed']}: {what}"
          f"{final['return_mean']:{f}} ± {final['return_std']:{f}} (background {row['background_return']:{f}}, "
          f"improvement {row['improvement']:+{f}}) -> {cfg.runs_csv}")
    return row


def run_cell(cfg: DictConfig, spec, paths: dict, row: dict, run_dir: Path, t0: float) -> dict:
    start_job(cfg, run_dir)
    data = load_cell_data(cfg, paths)
    expert, background, actions = data["expert"], data["background"], data["actions"]
    updater, actor = build_cell(cfg, row["seed"], data)
    kwargs = {"alpha": row["alpha"], "batch_size": cfg.optim.batch_size, "expert_actions": actions}
    discriminator = cell_discriminator(cfg, spec, data, run_dir)
    write_carry(cfg, run_dir)  # the discriminator, before the first checkpoint
    rb = make_sampler(spec, expert, background, discriminator=discriminator,
                      success_terminations=is_success_task(cfg.task), **kwargs)
    settings = eval_settings(cfg, data)
    sampler = None
    if not image_keys(cfg):  # the batches this cell's run draws in a stacked job (image cells do not stack)
        from torchrl_vfo.trainers.stacked import OneRunSampler
        from torchrl_vfo.trainers.stacked_baselines import StackedBaselineSampler

        sampler = OneRunSampler(StackedBaselineSampler(rb, seeds=[row["seed"]]))

    diagnostics = IntervalMeans() if cfg.eval.diagnostics_every else None
    probe = diagnostic_probe(cfg, background, actor.in_keys) if diagnostics is not None else None

    def evaluate(step: int) -> dict:
        poll_threads()
        res = evaluate_policy(cfg.task, actor, cfg.eval.episodes, seed=10_000 + step, **settings)
        res.pop("returns")
        if diagnostics is not None:
            res.update(diagnostics.pop(), train_policy_entropy=policy_entropy(actor, probe))
        return res

    result = fit(updater, rb.sample if sampler is None else sampler.sample, cfg.optim.steps, sampler=sampler,
                 checkpoint_path=run_dir / "checkpoint.pt", checkpoint_every=cfg.checkpoint.every,
                 eval_every=cfg.eval.every, evaluate=evaluate, on_checkpoint=lambda _: write_carry(cfg, run_dir),
                 **diagnostics_logging(cfg, diagnostics),
                 desc=f"{spec.label} {cfg.task} {cfg.data}={row['level']} s{row['seed']}")
    poll_threads()
    final = evaluate_policy(cfg.task, actor, cfg.eval.final_episodes, seed=final_seed(row["seed"]), **settings)
    mode = None
    if mode_episodes(cfg):
        mode = evaluate_policy(cfg.task, actor, mode_episodes(cfg), seed=final_seed(row["seed"]),
                               **{**settings, "exploration": "deterministic"})
    out = record(cfg, spec, data, row, final, run_dir, result["history"], result["updates_per_s"], t0, mode=mode,
                 resumed_s=result["resumed_time_s"])
    drop_carry(cfg, run_dir)
    return out


FINAL_SEED = 2_000_000


def final_seed(seed: int) -> int:
    """The first episode seed of a run's final evaluation (episode ``i``: ``final_seed + i``).

    One set of episodes per training seed, the same for every cell and algorithm of that seed
    (paired comparisons) and apart from the other seeds', so that the spread over seeds holds
    the variance of the start states too: the improvement's standard error over seeds then
    covers the evaluation's sampling, not only the training's."""
    return FINAL_SEED + 100_000 * int(seed)


def policy_sample_seed(seed: int) -> int:
    """The seed of a stacked SQIL run's policy samples: derived from the run's seed, apart from
    its initial weights (``seed``) and its batch indices (``batch_stream_seed``, purpose 0)."""
    return derived_seed(seed, 1)


def run_stacked_cells(cfg: DictConfig, spec, paths: dict, rows: list[dict], job_dir: Path, t0: float) -> list:
    """The cells ``rows`` (one per level and seed) trained as one stacked job: each run starts
    from the weights its one-cell run starts from, draws its batches from a generator seeded
    with its seed and trains on its level's datasets (``paths[level]``). Algorithms without a
    stacked engine, and image cells, train their cells one after the other in this process."""
    from torchrl_vfo.trainers.multirun import StackedRuns, gather_runs, run_histories

    run_dirs = [Path(cfg.results_dir) / "runs" / run_name(row) for row in rows]
    if image_keys(cfg):
        print(f"image cells do not stack (the stacked engines read one flat observation entry): "
              f"the {len(rows)} cells train one after the other")
        return run_one_by_one(cfg, spec, paths, rows, run_dirs)
    start_job(cfg, job_dir)
    levels = list(dict.fromkeys(row["level"] for row in rows))
    datas = {level: load_cell_data(cfg, paths[level]) for level in levels}
    seeds = [row["seed"] for row in rows]
    k = len(rows)
    updaters, discs = [], []
    for row, run_dir in zip(rows, run_dirs):  # in the order of a one-cell run: weights, discriminator
        updaters.append(build_cell(cfg, row["seed"])[0])
        restore_carry(cfg, run_dir)
        discs.append(cell_discriminator(cfg, spec, datas[row["level"]], run_dir))
        write_carry(cfg, run_dir)
    try:
        engine = stacked_engine(cfg, spec, updaters, seeds)
    except NotImplementedError as err:
        print(f"{spec.label} has no stacked engine ({err}): its {k} cells train one after the other")
        return run_one_by_one(cfg, spec, paths, rows, run_dirs)
    del updaters
    names = [f"{cfg.data}={row['level']} seed {row['seed']}" if len(levels) > 1 else f"seed {row['seed']}"
             for row in rows]
    job = StackedRuns(engine, stacked_sampler(cfg, spec, rows, datas, discs), names=names)

    def evaluate_all(episodes: int, seed, exploration: str | None = None) -> list[dict]:
        poll_threads()
        return job.evaluate(cfg.task, episodes, seed=seed, num_envs=cfg.eval.num_envs,
                            exploration=exploration or cfg.eval.exploration, max_episode_steps=cfg.eval.max_episode_steps)

    diagnostics = IntervalMeans() if cfg.eval.diagnostics_every else None
    in_keys = engine.export_actor(0).in_keys
    probes = [] if diagnostics is None else [  # each run's entropy on its own level's background
        diagnostic_probe(cfg, datas[row["level"]]["background"], in_keys) for row in rows]

    def evaluate(step: int) -> dict:
        out = gather_runs(evaluate_all(cfg.eval.episodes, 10_000 + step))
        if diagnostics is not None:
            out.update(diagnostics.pop(), train_policy_entropy=[  # blank for a run that stopped
                None if run in engine.failures else policy_entropy(engine.export_actor(run), probe)
                for run, probe in enumerate(probes)])
        return out

    result = fit(job, job.sample, cfg.optim.steps, checkpoint_path=job_dir / "checkpoint.pt",
                 checkpoint_every=cfg.checkpoint.every, eval_every=cfg.eval.every, evaluate=evaluate,
                 on_checkpoint=lambda _: write_carry(cfg, job_dir), **diagnostics_logging(cfg, diagnostics),
                 desc=f"{spec.label} x{k} {cfg.task} {cfg.data}={'/'.join(map(str, levels))}")
    seeds = [final_seed(row["seed"]) for row in rows]
    finals = evaluate_all(cfg.eval.final_episodes, seeds)
    modes = evaluate_all(mode_episodes(cfg), seeds, "deterministic") if mode_episodes(cfg) else [None] * k
    histories = run_histories(result["history"], k)
    out = []
    for run, (row, run_dir) in enumerate(zip(rows, run_dirs)):
        if has_run(Path(cfg.runs_csv), row):
            continue
        history = histories[run]
        run_dir.mkdir(parents=True, exist_ok=True)
        job.export_run(run, run_dir / "checkpoint.pt", step=result["step"], history=history,
                       train_time_s=result["train_time_s"])
        out.append(record(cfg, spec, datas[row["level"]], row, finals[run], run_dir, history, result["updates_per_s"], t0,
                          mode=modes[run], failed=engine.failures.get(run), resumed_s=result["resumed_time_s"],
                          stacked_runs=k, precision=cfg.precision))
    for run_dir in (job_dir, *run_dirs):  # every row is in: the job is done
        drop_carry(cfg, run_dir)
    return out


def stacked_engine(cfg: DictConfig, spec, updaters: list, seeds: list[int]):
    """The stacked engine of a job's updaters (one per run, seeds ``seeds``); raises
    ``NotImplementedError`` for an algorithm that has none."""
    from torchrl_vfo.trainers.stacked_baselines import stack_updaters

    # SQIL's policy samples come from a generator per run, seeded apart from its batches'
    extra = {"seeds": [policy_sample_seed(s) for s in seeds]} if spec.name == "sqil" else {}
    return stack_updaters(updaters, precision=cfg.precision, **extra)


def stacked_sampler(cfg: DictConfig, spec, rows: list[dict], datas: dict, discs: list):
    """A stacked job's batch stream: each run (``rows``: its ``level``, ``seed`` and ``alpha``)
    drawing from its own generator on its level's datasets (``datas[level]``), rewarded by its
    frozen discriminator (``discs``, ``None`` each for the algorithms without one)."""
    from torchrl_vfo.trainers.multirun import stack_frozen
    from torchrl_vfo.trainers.stacked_baselines import StackedBaselineSampler

    levels = list(dict.fromkeys(row["level"] for row in rows))
    discriminator = None if discs[0] is None else stack_frozen(discs)

    def buffer(level, disc):
        data = datas[level]
        return make_sampler(spec, data["expert"], data["background"], discriminator=disc,
                            alpha=rows[0]["alpha"], batch_size=cfg.optim.batch_size, expert_actions=data["actions"],
                            success_terminations=is_success_task(cfg.task))

    if len(levels) == 1:
        buffers = buffer(levels[0], discriminator)
    else:  # one buffer per run; the first one's transform (the stacked discriminator's) serves all
        buffers = [buffer(row["level"], discriminator if i == 0 else discs[i]) for i, row in enumerate(rows)]
    return StackedBaselineSampler(buffers, seeds=[row["seed"] for row in rows])


def run_one_by_one(cfg: DictConfig, spec, paths: dict, rows: list[dict], run_dirs: list[Path]) -> list:
    """A job's cells trained one after the other, each as its one-cell run (those whose rows exist skipped)."""
    done = []
    for row, run_dir in zip(rows, run_dirs):
        if not has_run(Path(cfg.runs_csv), row):
            with exclusive_lock(run_dir):
                done.append(run_cell(cfg, spec, paths[row["level"]], row, run_dir, time.time()))
    return done


if __name__ == "__main__":
    expose_editable_plugins()  # hydra/launcher=torchrl_vfo_ray under an editable install
    # checked here, in the launching process: Hydra callbacks cannot stop a sweep
    # a sweep over seeds becomes one stacked job per other combination (stack=false: one job per seed)
    sys.argv[1:] = _recipe_module("utils").group_seed_sweep(sys.argv[1:])
    _recipe_module("utils").check_benchmark_grid(sys.argv[1:], Path(__file__).parent / "config")
    main()
