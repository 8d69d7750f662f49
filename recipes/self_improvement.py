"""Iterative self-improvement (VfO paper, Section 4.6): the policy of iteration k collects the
data iteration k+1 trains on, starting from a bad SIBench rung; the expert demonstrations
(observations only) stay the same throughout.

    python recipes/self_improvement.py algorithm=vfo_bin seed=0                    # one loop
    python recipes/self_improvement.py 'algorithm=[vfo_bin,smodice,awr]' 'seed=[0,1,2]'   # a grid, here
    python recipes/self_improvement.py 'algorithm=[vfo_bin,awr]' 'seed=[0,1]' launcher=ray ray.address=auto
    python recipes/self_improvement.py -m hydra/launcher=submitit_slurm algorithm=vfo_bin,awr seed=0,1
    python recipes/self_improvement_figures.py results/self_improvement/iterations.csv
    MUJOCO_GL=egl python recipes/self_improvement.py task=Lift +preset=robomimic episodes=200   # robosuite

Every loop is resumable per iteration (torchrl_vfo.trainers.self_improvement): re-running the
same command continues at the iteration and step a killed run reached; each iteration's
dataset, checkpoint and evaluation stay under results_dir/runs/<loop>/iter_<k>/, and
``iterations.csv`` gains one row per finished iteration. Every loop of the grid is checked
before any work starts. With ``launcher=ray`` each (algorithm, seed) loop is one Ray task
(``ray.address``: a cluster, or null for a local instance of ``ray.num_cpus`` CPUs);
``collector=ray`` collects through TorchRL's RayCollector. On a robosuite task (its SIBench
ladder built by ``recipes/sibench.py task=<task>``) the return is the success, so every return
column is a success rate; ``+preset=robomimic`` sets the paper's robomimic hyperparameters.
"""
from __future__ import annotations

import functools
import importlib
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_vfo._hydra_fixes import expose_editable_plugins
from torchrl_vfo.allocator import keep_freed_memory
from torchrl_vfo.checkpoint import atomic_write
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.data.sibench import cell_datasets, default_demos_episodes, return_decimals
from torchrl_vfo.data.store import read_card
from torchrl_vfo.envs import task_spec
from torchrl_vfo.evaluation.plots import plot_self_improvement
from torchrl_vfo.modules import make_discriminator
from torchrl_vfo.threads import configure_threads
from torchrl_vfo.trainers import ALGORITHMS, algorithm_spec, build_algorithm
from torchrl_vfo.trainers.self_improvement import IterationTable, SelfImprovementLoop


def _recipe_module(name: str):
    here = str(Path(__file__).parent)
    if here not in sys.path:
        sys.path.insert(0, here)
    return importlib.import_module(name)


def grid(cfg: DictConfig) -> list[tuple[str, int]]:
    """The (algorithm, seed) loops of the config: ``algorithm`` and ``seed`` may each be a list."""
    algorithms = [cfg.algorithm] if isinstance(cfg.algorithm, str) else list(cfg.algorithm)
    seeds = [cfg.seed] if isinstance(cfg.seed, int) else [int(s) for s in cfg.seed]
    return [(a, s) for a in algorithms for s in seeds]


def make_loop(cfg: DictConfig, algorithm: str, seed: int) -> SelfImprovementLoop:
    """The loop of one (algorithm, seed): wiring of the config to the library."""
    paths = cell_datasets(cfg.root, cfg.task, "sibench", cfg.seed_level, **cfg.datasets)
    obs_dim, cells = task_spec(cfg.task).obs_dim, tuple(cfg.network.num_cells)
    build = functools.partial(
        build_algorithm, algorithm, obs_dim, action_spec_for(cfg.task), head=cfg.network.head, num_cells=cells,
        encoder=cfg.network.encoder, gamma=cfg.loss.gamma, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay,
        temperature=cfg.loss.temperature,
        max_weight=cfg.loss.max_weight, target_update_interval=cfg.loss.target_update_interval,
        pretrain_steps=cfg.bco.pretrain_steps, num_steps=cfg.updates,
    )
    disc = None
    if algorithm_spec(algorithm).reward in ("disc", "log_ratio"):
        disc = functools.partial(make_discriminator, obs_dim, cells, encoder=cfg.network.encoder)
    collect_kwargs = {}
    if cfg.collector == "torchrl":
        collect_kwargs = {"parallel": cfg.collect.parallel}
    elif cfg.collector == "ray":
        collect_kwargs = {"ray_workers": cfg.collect.ray_workers, "ray_worker_cpus": cfg.collect.ray_worker_cpus}
    seed_data = f"sibench_bc{cfg.seed_level}"
    return SelfImprovementLoop(
        cfg.task, algorithm, seed, {"observations": paths["observations"], "actions": paths["actions"]},
        paths["background"], Path(cfg.results_dir) / "runs" / f"{cfg.task}_{algorithm}_{seed_data}_{cfg.init}_s{seed}",
        build, iterations=cfg.iterations, episodes=cfg.episodes, updates=cfg.updates, init=cfg.init,
        alpha=cfg.loss.alpha, batch_size=cfg.optim.batch_size, make_discriminator=disc,
        discriminator_steps=cfg.discriminator.steps, lr=cfg.optim.lr, checkpoint_every=cfg.checkpoint.every,
        eval_episodes=cfg.eval.episodes, eval_num_envs=cfg.eval.num_envs, exploration=cfg.eval.exploration,
        collect_exploration=cfg.collect.exploration, collector=cfg.collector, collect_num_envs=cfg.collect.num_envs, chunk_episodes=cfg.collect.chunk_episodes,
        collect_kwargs=collect_kwargs, seed_data_name=seed_data, table=cfg.table, stop_after=cfg.stop_after,
        carry_dir=cfg.carry_dir, settings=loop_settings(cfg),
    )


def loop_settings(cfg: DictConfig) -> dict:
    """What defines a loop's rows beyond its table key, recorded beside the table: a later run of
    the loop with other values is refused (``iterations`` may grow; threads, env counts and shard
    sizes change no result of the default collector and are left out). The defaults of the
    settings added since the first loops are recorded as those loops were: ``datasets.demos_episodes``
    as the task's default it stands for, ``optim.weight_decay`` only when it is not 0."""
    datasets = OmegaConf.to_container(cfg.datasets, resolve=True)
    if datasets["demos_episodes"] is None:
        datasets["demos_episodes"] = default_demos_episodes(cfg.task)
    optim = OmegaConf.to_container(cfg.optim, resolve=True)
    if optim.get("weight_decay") == 0:
        optim.pop("weight_decay")
    keep = {"episodes": cfg.episodes, "updates": cfg.updates, "collector": cfg.collector,
            "datasets": datasets, "network": cfg.network, "loss": cfg.loss, "optim": optim,
            "discriminator": cfg.discriminator, "bco": cfg.bco,
            "eval": {"episodes": cfg.eval.episodes, "exploration": cfg.eval.exploration},
            "collect": {"exploration": cfg.collect.exploration}}
    return {k: OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v for k, v in keep.items()}


def run_loop(cfg: DictConfig, algorithm: str, seed: int) -> list[dict]:
    """One loop, where it runs (this process, or a Ray worker)."""
    configure_threads(int(cfg.threads))
    torch.set_flush_denormal(True)
    keep_freed_memory()  # freed blocks reused: no page faults per update
    return make_loop(cfg, algorithm, seed).run()


def _ray_loop(container: dict, algorithm: str, seed: int) -> list[dict]:
    return run_loop(OmegaConf.create(container), algorithm, seed)


def run_on_ray(cfg: DictConfig, loops: list[tuple[str, int]]) -> list[dict]:
    """One Ray task per loop (``ray.address``: a cluster; null: a local instance)."""
    import ray

    if not ray.is_initialized():
        kwargs = {"address": cfg.ray.address} if cfg.ray.address else {"num_cpus": cfg.ray.num_cpus}
        ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
    remote = ray.remote(num_cpus=cfg.ray.cpus_per_task)(_ray_loop)
    container = OmegaConf.to_container(cfg, resolve=True)
    futures = [remote.remote(container, a, s) for a, s in loops]
    return [row for rows in ray.get(futures) for row in rows]


def check_seed_rung(cfg: DictConfig) -> None:
    """The seed rung was built with ``seed_bc_steps`` BC steps (its card's ``bc_steps``), so that
    every loop of a study starts from the same kind of ``D_0`` whatever the ladder default of
    the machine that built it; raises naming both and the way out."""
    paths = cell_datasets(cfg.root, cfg.task, "sibench", cfg.seed_level, **cfg.datasets)
    built = read_card(paths["background"]).get("bc_steps")
    if cfg.seed_bc_steps is not None and built != cfg.seed_bc_steps:
        d = cfg.datasets
        raise ValueError(
            f"seed_bc_steps={cfg.seed_bc_steps}: the seed rung {paths['background']} was built with "
            f"{'unrecorded' if built is None else built} BC steps. Build the rung into another root with "
            f"recipes/sibench.py task={cfg.task} root=<other root> 'ladder.levels=[{cfg.seed_level}]' "
            f"ladder.bc_steps={cfg.seed_bc_steps} ladder.episodes={d.ladder_episodes} "
            f"demos.episodes={d.demos_episodes or default_demos_episodes(cfg.task)} and run with root=<other root>, or pass "
            f"seed_bc_steps={'null' if built is None else built} (seed_bc_steps=null: any).")


def check(cfg: DictConfig) -> list[tuple[str, int]]:
    """Every setting, and every loop's datasets and checkpoints, checked before any work;
    returns the grid's loops."""
    _recipe_module("validation").check_self_improvement(cfg)
    check_seed_rung(cfg)
    loops = grid(cfg)
    for algorithm, seed in loops:
        make_loop(cfg, algorithm, seed).check()
    return loops


@hydra.main(version_base="1.3", config_path="config", config_name="self_improvement")
def main(cfg: DictConfig) -> list[dict]:
    t0 = time.time()
    loops = check(cfg)
    results = Path(cfg.results_dir)
    results.mkdir(parents=True, exist_ok=True)
    text = OmegaConf.to_yaml(cfg, resolve=True)
    atomic_write(results / "config.yaml", lambda tmp: tmp.write_text(text))
    if cfg.launcher == "ray":
        rows = run_on_ray(cfg, loops)
    else:
        rows = [row for a, s in loops for row in run_loop(cfg, a, s)]
    table = IterationTable(cfg.table)
    figure = plot_self_improvement(table.rows(), cfg.figure, labels={k: v.label for k, v in ALGORITHMS.items()})
    d = return_decimals(cfg.task)  # a robosuite task's returns are success rates
    for row in rows:
        print(f"{cfg.task} {row['algorithm']} seed {int(row['seed'])} iteration {int(row['iteration'])}: "
              f"policy {row['policy_return_mean']:.{d}f} ± {row['policy_return_std']:.{d}f} "
              f"(its data {row['dataset_return']:.{d}f}, expert {row['expert_return']:.{d}f})")
    print(f"{len(loops)} loop(s) in {time.time() - t0:.0f} s -> {cfg.table}, {figure}")
    return rows


if __name__ == "__main__":  # ParallelEnv and Ray start worker processes: keep the guard
    expose_editable_plugins()  # hydra/launcher=torchrl_vfo_ray under an editable install
    main()
