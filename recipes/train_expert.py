"""Train a SAC expert for a locomotion task and export its checkpoint with a card.

    python recipes/train_expert.py env.task=HalfCheetah-v5 output.export_to=torchrl_vfo/data/experts

Resumable: the run checkpoints everything under ``output.dir`` every
``checkpoint.every_frames`` frames (:class:`torchrl_vfo.trainers.expert.ResumableSAC`), and
re-running the same command after a kill continues where it stopped, bit for bit on CPU with a
fixed ``threads``. ``resume=false`` keeps an old checkpoint aside and starts afresh.
``checkpoint.portable=<file>`` also writes a copy of each checkpoint without the replay buffer
(a few MB, small enough to commit); the same command on a machine without ``output.dir``
continues from it, with a refilled buffer (not bit-exact).

``output.policy=best`` (the default) exports the actor of the highest evaluation during
training (``eval.episodes`` episodes on seeds ``eval.seed + i``), ``last`` the actor at
``total_frames``; the card evaluates the exported one on the unseen seeds ``eval.final_seed + i``
and, with ``best``, the last actor beside it. ``validated`` evaluates the actors of the
``checkpoint.candidates`` highest training evaluations again on ``eval.validation_episodes``
episodes of their own (seeds ``eval.validation_seed + i``) and exports the one with the highest
mean − std there (this project's criterion for an expert that rarely falls); the card keeps
every candidate's validation.
The exported checkpoint holds only the actor's weights (``torch.load(..., weights_only=True)``
loads it) and a JSON card with the settings, the training command, frames, wall time and the
evaluations.
"""
from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import hydra
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf

from torchrl_vfo._hydra_fixes import expose_editable_plugins
from torchrl_vfo.allocator import keep_freed_memory
from torchrl_vfo.checkpoint import exclusive_lock
from torchrl_vfo.data.experts import save_expert
from torchrl_vfo.threads import configure_threads
from torchrl_vfo.trainers.expert import ResumableSAC, SACSettings

sys.path.insert(0, str(Path(__file__).parent))
import validation  # noqa: E402
from utils import make_logger  # noqa: E402


@hydra.main(version_base="1.3", config_path="config", config_name="train_expert")
def main(cfg: DictConfig) -> None:
    validation.check_train_expert(cfg)  # every setting, before any work
    settings = make_settings(cfg)  # raises on a bad checkpoint interval
    with exclusive_lock(cfg.output.dir):  # one writer per output directory
        train(cfg, settings)


def make_settings(cfg: DictConfig) -> SACSettings:
    return SACSettings(
        task=cfg.env.task, seed=cfg.env.seed, total_frames=cfg.collector.total_frames,
        init_random_frames=cfg.collector.init_random_frames, frames_per_batch=cfg.collector.frames_per_batch,
        checkpoint_every_frames=cfg.checkpoint.every_frames, buffer_size=cfg.replay_buffer.size,
        batch_size=cfg.replay_buffer.batch_size, num_cells=tuple(cfg.network.num_cells), lr=cfg.optim.lr, fused_adam=cfg.optim.fused,
        utd_ratio=cfg.optim.utd_ratio, gamma=cfg.loss.gamma, target_update_polyak=cfg.loss.target_update_polyak,
        eval_every_frames=cfg.eval.every_frames, eval_episodes=cfg.eval.episodes, eval_seed=cfg.eval.seed,
        eval_exploration=cfg.eval.exploration,
    )


def train(cfg: DictConfig, settings: SACSettings) -> None:
    configure_threads(int(cfg.threads))  # 0: follow the free cores (then resumption is not bitwise)
    torch.set_flush_denormal(True)  # denormal weights/moments slow CPU training down
    keep_freed_memory()  # freed blocks reused: no page faults per update
    out_dir = Path(cfg.output.dir)
    trainer = ResumableSAC(settings, out_dir, portable_path=cfg.checkpoint.portable,
                           keep_candidates=int(cfg.checkpoint.candidates))
    resumed = trainer.start(resume=cfg.resume)
    logger = make_logger(cfg, cfg.logger.exp_name, resume_from=trainer.frames if resumed else None,
                         log_dir=out_dir / "logs")
    pbar = tqdm.tqdm(total=settings.total_frames, initial=trainer.frames, desc="SAC expert")

    def progress(t: ResumableSAC) -> None:
        pbar.update(t.frames - pbar.n)
        if t.eval_history:
            pbar.set_postfix(eval=f"{t.eval_history[-1]['return_mean']:.0f}")

    trainer.train(logger, progress=progress)
    pbar.close()
    selection = None
    if cfg.output.policy == "validated":
        selection = trainer.select_by_validation(cfg.eval.validation_episodes, cfg.eval.validation_seed)
        actor = selection["actor"]
    else:
        actor = trainer.policy(cfg.output.policy)
    final = trainer.evaluate(cfg.eval.final_episodes, seed=cfg.eval.final_seed, actor=actor)
    # the last actor on the same unseen seeds, beside the chosen one (the card shows what choosing cost)
    last = (trainer.evaluate(cfg.eval.final_episodes, seed=cfg.eval.final_seed)
            if actor is not trainer.actor else None)
    card = trainer.card(final, command=shlex.join(["python", "recipes/train_expert.py", *sys.argv[1:]]),
                        seed=cfg.eval.final_seed, config=OmegaConf.to_container(cfg, resolve=True),
                        policy=cfg.output.policy, last=last, selection=selection)
    save_expert(out_dir, actor, card)
    if cfg.output.export_to:
        save_expert(Path(cfg.output.export_to), actor, card)
    print(json.dumps({k: card[k] for k in ("task", "frames", "return_mean", "return_std", "train_time_s", "selected")},
                     allow_nan=False))


if __name__ == "__main__":
    expose_editable_plugins()  # hydra/launcher=torchrl_vfo_ray under an editable install
    main()
