"""VfO offline: train on expert observations + background data, evaluate, plot.

    python recipes/vfo_offline.py                       # VfO-bin on HalfCheetah-v5
    python recipes/vfo_offline.py loss.reward=disc      # VfO-disc (pre-trained, frozen discriminator)
    python recipes/vfo_offline.py loss.reward=env       # AWR oracle: true reward, background only
    python recipes/vfo_offline.py logger.backend=wandb  # offline W&B run

Datasets are generated on first use and cached under ``data.root`` (``$TORCHRL_VFO_DATA`` or
``./data_cache``). Outputs go to ``output_dir``: logs, ``checkpoint.pt`` (re-running the same
command resumes), ``results.json`` and ``learning_curve.png``. Re-running a finished run with a
larger ``optim.steps`` trains on; with other ``eval.*`` settings only (e.g.
``eval.exploration=deterministic eval.final_seed=3000000``, or ``optim.actor_ema=null`` for the
trained weights of a run that averaged them) it re-evaluates the checkpoint without training.
The previous ``results.json`` is then kept as ``results.<UTC time>.json``.

With ``env.seeds=[0,1,2]`` the seeds train together in one process, their networks stacked
(:class:`~torchrl_vfo.trainers.StackedVfOUpdater`, ``precision=bf16`` for bf16 autocast): one
checkpoint for the job, and under ``output_dir/seed_<s>/`` each seed's ``results.json``,
learning curve, logs and a single-run ``checkpoint.pt`` + ``config.yaml`` (that directory then
resumes as a one-seed run). ``output_dir/results.json`` gathers the seeds (mean and std). A
seed's run is the same either way: a one-seed run draws the batches its seed draws in a
stacked job (:class:`~torchrl_vfo.trainers.OneRunSampler`), from the same initial weights.

Every setting is checked before any work (``recipes/validation.py``). One process at a time
writes an ``output_dir`` (a second is refused, naming the first's PID). A run killed and
re-run resumes from its last checkpoint, re-runs the steps since, and first drops their rows
from the CSV logs. A NaN or infinite loss or gradient stops the run, naming the step and the
quantity, before it is applied, logged or checkpointed (docs/guarantees.md).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_vfo._hydra_fixes import expose_editable_plugins
from torchrl_vfo.checkpoint import (
    exclusive_lock,
    keep_aside,
    remove_temporaries,
    write_json,
)
from torchrl_vfo.data import evaluate_policy
from torchrl_vfo.data.sibench import is_success_task, return_decimals
from torchrl_vfo.evaluation import plot_learning_curve
from torchrl_vfo.threads import poll_threads
from torchrl_vfo.trainers import (
    OneRunSampler,
    StackedMixtureSampler,
    StackedVfOUpdater,
    fit,
    pretrained_discriminator,
)
from torchrl_vfo.trainers.multirun import (
    StackedRuns,
    gather_runs,
    run_histories,
    split_runs,
    stack_frozen,
)
from torchrl_vfo.transforms import ObservationRewardTransform

sys.path.insert(0, str(Path(__file__).parent))
import utils  # noqa: E402


@hydra.main(version_base="1.3", config_path="config", config_name="vfo_offline")
def main(cfg: DictConfig) -> dict:
    from torchrl_vfo.checkpoint import CheckpointError, DirectoryLockedError
    from torchrl_vfo.data.store import DatasetError

    t_start = time.time()
    try:
        utils.check_config(cfg)  # every setting, before any work
        out_dir = Path(cfg.output_dir)
        with exclusive_lock(out_dir):  # one writer per run directory
            if cfg.env.seeds is not None:
                return run_stacked(cfg, out_dir, t_start)
            return run(cfg, out_dir, t_start)
    except (utils.validation.ConfigError, CheckpointError, DatasetError, DirectoryLockedError,
            FileNotFoundError) as err:
        # the messages name the setting or file and what to do: no traceback around them
        sys.exit(f"vfo_offline.py: {type(err).__name__}: {err}")


def run(cfg: DictConfig, out_dir: Path, t_start: float) -> dict:
    remove_temporaries(out_dir)  # left by a writer killed mid-write (we hold the lock)
    utils.set_runtime(cfg)
    utils.check_resumable(cfg, out_dir / "config.yaml")
    ckpt_path = out_dir / "checkpoint.pt"
    resume_from = utils.resume_step(ckpt_path, cfg.resume)
    utils.write_config(cfg, out_dir / "config.yaml")
    torch.manual_seed(cfg.env.seed)

    data = utils.make_datasets(cfg)
    utils.seed_training(cfg.env.seed)  # the same weights and batches, whether the data was cached or not
    actor, value = utils.make_models(cfg)
    updater = utils.make_updater(cfg, actor, value)
    logger = utils.make_logger(cfg, cfg.exp_name, resume_from=resume_from)

    # the AWR oracle learns from the background data's own reward, on background rows only
    rb = utils.make_replay_buffer(cfg, data, alpha=1.0 if cfg.loss.reward == "env" else None)
    if cfg.loss.reward == "bin":
        rb.transform = ObservationRewardTransform()
    elif cfg.loss.reward == "disc":
        utils.seed_training(cfg.env.seed)  # as the stacked job seeds each run's discriminator
        disc = utils.make_discriminator_net(cfg)
        stats = pretrained_discriminator(disc, out_dir / "discriminator.pt", rb.sample,
                                         cfg.discriminator.steps, lr=cfg.optim.lr, resume=cfg.resume)
        utils.log_metrics(logger, {f"discriminator/{k}": v for k, v in stats.items()}, 0)
        rb.transform = ObservationRewardTransform(disc)

    def evaluate(step: int) -> dict:
        poll_threads()
        with updater.evaluation_actor() as policy:
            res = evaluate_policy(
                cfg.env.task, policy, cfg.eval.episodes, seed=10_000 + step,
                num_envs=cfg.eval.num_envs, exploration=cfg.eval.exploration,
            )
        res.pop("returns")
        return res

    if cfg.compile.enabled:
        updater.update = torch.compile(updater.update, mode=cfg.compile.mode)
    # the batches the run of this seed draws in a stacked job (env.seeds): the same run either way
    sampler = OneRunSampler(StackedMixtureSampler(rb, seeds=[cfg.env.seed]))
    result = fit(
        updater, sampler.sample, cfg.optim.steps, sampler=sampler,
        checkpoint_path=ckpt_path, checkpoint_every=cfg.checkpoint.every, resume=cfg.resume,
        eval_every=cfg.eval.every, evaluate=evaluate,
        log=lambda m, s: utils.log_metrics(logger, m, s), log_every=cfg.logger.log_every,
        desc=f"VfO-{cfg.loss.reward}",
    )

    def final_evaluation(policy, exploration: str) -> dict:
        poll_threads()
        return evaluate_policy(
            cfg.env.task, policy, cfg.eval.final_episodes, seed=cfg.eval.final_seed,
            num_envs=cfg.eval.num_envs, exploration=exploration,
        )

    # the paper's protocol evaluates the stochastic policy; its mode (the most likely action) is
    # often the better controller, so it is reported next to it, on the same episode seeds
    with updater.evaluation_actor() as policy:
        final = final_evaluation(policy, cfg.eval.exploration)
        mode = (final_evaluation(policy, "deterministic")
                if cfg.eval.final_deterministic and cfg.eval.exploration != "deterministic" else None)
    summary = summarize(cfg, cfg.env.seed, data, result["step"], final, mode, result["history"],
                        updates_per_s=result["updates_per_s"], t_start=t_start - result["resumed_time_s"])
    return report(cfg, out_dir, summary, logger, data)


def summarize(cfg: DictConfig, seed: int, data: dict, step: int, final: dict, mode: dict | None,
              history: list, *, updates_per_s, t_start: float, **extra) -> dict:
    """The run's summary; ``wall_time_s`` counts from ``t_start``, which the callers move back by
    the training time of the starts a resumed run continues (``fit``'s ``resumed_time_s``)."""
    background_return = data["background_card"]["return_mean"]
    summary = {
        "task": cfg.env.task,
        "algorithm": f"vfo-{cfg.loss.reward}" if cfg.loss.reward != "env" else "awr-oracle",
        "bc_demos": cfg.data.bc_demos,
        "seed": seed,
        "steps": step,
        "return_mean": final["return_mean"],
        "return_std": final["return_std"],
        "eval_episodes": final["num_episodes"],
        "eval_exploration": cfg.eval.exploration,
        "eval_seed": cfg.eval.final_seed,
        "actor_ema": cfg.optim.get("actor_ema"),
        "background_return": background_return,
        "background_return_std": data["background_card"]["return_std"],
        "expert_return": data["expert_card"]["return_mean"],
        "improvement": final["return_mean"] - background_return,
        "updates_per_s": updates_per_s,
        **extra,
        "wall_time_s": round(time.time() - t_start, 1),
        "history": history,
    }
    if mode is not None:
        summary.update(
            deterministic_return_mean=mode["return_mean"],
            deterministic_return_std=mode["return_std"],
            deterministic_improvement=mode["return_mean"] - background_return,
        )
    return summary


def report(cfg: DictConfig, out_dir: Path, summary: dict, logger, data: dict) -> dict:
    """Writes a run's ``results.json`` (keeping a previous one aside), logs its final metrics,
    draws its learning curve and prints it; returns the summary without the history."""
    background_return, expert_return = summary["background_return"], summary["expert_return"]
    results_path = out_dir / "results.json"
    if results_path.exists():  # a finished run re-evaluated or extended: keep what it reported
        keep_aside(results_path, out_dir / time.strftime("results.%Y%m%dT%H%M%SZ.json", time.gmtime()))
    write_json(results_path, summary)
    has_mode = "deterministic_return_mean" in summary
    final_metrics = {"final/return_mean": summary["return_mean"], "final/return_std": summary["return_std"],
                     "final/improvement": summary["improvement"]}
    if has_mode:
        final_metrics["final/deterministic_return_mean"] = summary["deterministic_return_mean"]
        final_metrics["final/deterministic_improvement"] = summary["deterministic_improvement"]
    utils.log_metrics(logger, final_metrics, summary["steps"])
    final = {"return_mean": summary["return_mean"], "return_std": summary["return_std"],
             "num_episodes": summary["eval_episodes"]}
    plot_learning_curve(
        summary["history"], out_dir / "learning_curve.png",
        background_return=background_return, expert_return=expert_return,
        final={"step": summary["steps"], **final},
        title=f"{summary['algorithm']} on {cfg.env.task} (background: BC on {cfg.data.bc_demos} demos)",
    )
    # a robosuite task's return is its success (0 or 1): its mean is the success rate
    d, success = return_decimals(cfg.env.task), " (success rate)" if is_success_task(cfg.env.task) else ""
    print(
        f"\n{cfg.env.task} {summary['algorithm']} seed {summary['seed']} after {summary['steps']} steps "
        f"({summary['wall_time_s']:.0f} s){success}:\n"
        f"  background data return: {background_return:9.{d}f} ± {summary['background_return_std']:.{d}f}\n"
        f"  expert return:          {expert_return:9.{d}f}\n"
        f"  trained policy return:  {final['return_mean']:9.{d}f} ± {final['return_std']:.{d}f} "
        f"({final['num_episodes']} episodes, {cfg.eval.exploration})\n"
        f"  improvement:            {summary['improvement']:+9.{d}f}"
    )
    if has_mode:
        print(
            f"  policy mode return:     {summary['deterministic_return_mean']:9.{d}f} ± "
            f"{summary['deterministic_return_std']:.{d}f} (same episodes, deterministic), improvement "
            f"{summary['deterministic_improvement']:+.{d}f}"
        )
    print(f"  outputs: {out_dir}/results.json, {out_dir}/learning_curve.png")
    return {k: v for k, v in summary.items() if k != "history"}


# ------------------------------------------------------------------------------ stacked seeds
def run_stacked(cfg: DictConfig, out_dir: Path, t_start: float) -> dict:
    """``env.seeds`` trained together: one :class:`StackedVfOUpdater` job, one checkpoint, one
    batched evaluation of all seeds' policies per evaluation point; each seed's outputs under
    ``output_dir/seed_<s>/``. Seed ``s`` starts from the weights a one-seed run of seed ``s``
    starts from and draws its batches from its own generator seeded ``s``."""
    seeds = [int(s) for s in cfg.env.seeds]
    k = len(seeds)
    remove_temporaries(out_dir)
    utils.set_runtime(cfg)
    utils.check_resumable(cfg, out_dir / "config.yaml")
    ckpt_path = out_dir / "checkpoint.pt"
    resume_from = utils.resume_step(ckpt_path, cfg.resume)
    utils.write_config(cfg, out_dir / "config.yaml")
    torch.manual_seed(seeds[0])

    data = utils.make_datasets(cfg)
    updaters = []
    for seed in seeds:
        utils.seed_training(seed)  # each seed's initial weights are its one-seed run's
        updaters.append(utils.make_updater(cfg, *utils.make_models(cfg)))
    engine = StackedVfOUpdater.from_updaters(updaters, precision=cfg.precision, compile=cfg.compile.enabled)
    del updaters
    run_dirs = [out_dir / f"seed_{seed}" for seed in seeds]
    loggers = [utils.make_logger(cfg, f"{cfg.exp_name}_seed{seed}", resume_from=resume_from, log_dir=d / "logs")
               for seed, d in zip(seeds, run_dirs)]

    rb = utils.make_replay_buffer(cfg, data, alpha=1.0 if cfg.loss.reward == "env" else None)
    if cfg.loss.reward == "bin":
        rb.transform = ObservationRewardTransform()
    elif cfg.loss.reward == "disc":
        discs = []
        for seed, run_dir, logger in zip(seeds, run_dirs, loggers):
            utils.seed_training(seed)
            disc = utils.make_discriminator_net(cfg)
            stats = pretrained_discriminator(disc, run_dir / "discriminator.pt", rb.sample,
                                             cfg.discriminator.steps, lr=cfg.optim.lr, resume=cfg.resume)
            utils.log_metrics(logger, {f"discriminator/{n}": v for n, v in stats.items()}, 0)
            discs.append(disc)
        rb.transform = ObservationRewardTransform(stack_frozen(discs))
    job = StackedRuns(engine, StackedMixtureSampler(rb, seeds=seeds), names=[f"seed {s}" for s in seeds])

    def evaluate_all(episodes: int, seed: int, exploration: str) -> list[dict]:
        poll_threads()
        return job.evaluate(cfg.env.task, episodes, seed=seed, num_envs=cfg.eval.num_envs, exploration=exploration)

    def evaluate(step: int) -> dict:
        return gather_runs(evaluate_all(cfg.eval.episodes, 10_000 + step, cfg.eval.exploration))

    def log(metrics: dict, step: int) -> None:
        for logger, values in zip(loggers, split_runs(metrics, k)):
            utils.log_metrics(logger, values, step)

    result = fit(
        job, job.sample, cfg.optim.steps,
        checkpoint_path=ckpt_path, checkpoint_every=cfg.checkpoint.every, resume=cfg.resume,
        eval_every=cfg.eval.every, evaluate=evaluate, log=log, log_every=cfg.logger.log_every,
        desc=f"VfO-{cfg.loss.reward} x{k} {cfg.precision}",
    )
    finals = evaluate_all(cfg.eval.final_episodes, cfg.eval.final_seed, cfg.eval.exploration)
    modes = ([None] * k if not cfg.eval.final_deterministic or cfg.eval.exploration == "deterministic"
             else evaluate_all(cfg.eval.final_episodes, cfg.eval.final_seed, "deterministic"))
    histories = run_histories(result["history"], k)
    summaries = []
    for run, (seed, run_dir) in enumerate(zip(seeds, run_dirs)):
        summary = summarize(cfg, seed, data, result["step"], finals[run], modes[run], histories[run],
                            updates_per_s=result["updates_per_s"], t_start=t_start - result["resumed_time_s"],
                            stacked_runs=k,
                            precision=cfg.precision, failed=engine.failures.get(run))
        # the run on its own: a single-run checkpoint + config, so that run_dir resumes as a one-seed run
        job.export_run(run, run_dir / "checkpoint.pt", step=result["step"], history=summary["history"],
                       train_time_s=result["train_time_s"])
        utils.write_config(single_run_config(cfg, seed, run_dir), run_dir / "config.yaml")
        summaries.append(report(cfg, run_dir, summary, loggers[run], data))
    return summarize_seeds(out_dir, summaries)


def single_run_config(cfg: DictConfig, seed: int, run_dir: Path) -> DictConfig:
    """The config of a one-seed run of ``seed`` writing ``run_dir`` (what resumes it there)."""
    single = OmegaConf.create(OmegaConf.to_container(cfg, resolve=False))
    single.env.seed, single.env.seeds, single.output_dir = seed, None, str(run_dir)
    single.precision = "fp32"
    return single


def summarize_seeds(out_dir: Path, summaries: list[dict]) -> dict:
    """``output_dir/results.json`` of a stacked job: each seed's row, and mean and std over
    the seeds of the final returns and improvements."""
    import numpy as np

    group = {"seeds": [s["seed"] for s in summaries], "runs": summaries}
    for name in ("return_mean", "improvement", "deterministic_return_mean", "deterministic_improvement"):
        values = [s[name] for s in summaries if name in s]
        if values:
            group[f"{name}_over_seeds"] = {"mean": float(np.mean(values)), "std": float(np.std(values)),
                                           "n": len(values)}
    path = out_dir / "results.json"
    if path.exists():
        keep_aside(path, out_dir / time.strftime("results.%Y%m%dT%H%M%SZ.json", time.gmtime()))
    write_json(path, group)
    stats = group["return_mean_over_seeds"]
    d = return_decimals(summaries[0]["task"])
    print(f"\n{len(summaries)} seeds: policy return {stats['mean']:.{d}f} ± {stats['std']:.{d}f} over seeds, "
          f"improvement {group['improvement_over_seeds']['mean']:+.{d}f} -> {path}")
    return group


if __name__ == "__main__":
    expose_editable_plugins()  # hydra/launcher=torchrl_vfo_ray under an editable install
    main()
