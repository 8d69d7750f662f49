"""Does a trained VfO value carry the signal the policy needs? Compares advantages.

    python recipes/diagnose_advantage.py RUN_DIR [ORACLE_RUN_DIR]

Loads the checkpoint of a finished ``vfo_offline`` run, computes its advantages
``A = r + gamma v(s') - v(s)`` (with the run's own reward: 0 on background rows for VfO-bin) on
every background transition, and prints: their spread and the AWR weight statistics; the rank
correlation of ``A`` with the true return of the episode each transition comes from; and, given
an AWR-oracle run, the rank correlation between the two runs' advantages.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from torchrl_vfo.checkpoint import load_checkpoint
from torchrl_vfo.data import terminations_as_truncations
from torchrl_vfo.data.sibench import is_success_task
from torchrl_vfo.data.store import load_dataset
from torchrl_vfo.objectives import advantage_weights

sys.path.insert(0, str(Path(__file__).parent))
import utils  # noqa: E402


def rank_corr(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


@torch.no_grad()
def advantages(run_dir: Path, background) -> tuple[np.ndarray, object]:
    cfg = OmegaConf.load(run_dir / "config.yaml")
    actor, value = utils.make_models(cfg)
    updater = utils.make_updater(cfg, actor, value)
    updater.load_state_dict(load_checkpoint(run_dir / "checkpoint.pt")["updater"])
    data = background.to_tensordict()
    if utils.terminal_bootstrap(cfg) and is_success_task(cfg.env.task):
        data = terminations_as_truncations(data)  # the targets the run trained on (utils.make_replay_buffer)
    if cfg.loss.reward == "bin":
        data["next", "reward"] = torch.zeros_like(data["next", "reward"])
    out = [updater.actor_loss.advantage(chunk).squeeze(-1) for chunk in data.split(8192)]
    return torch.cat(out).numpy(), cfg


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("oracle", nargs="?")
    args = parser.parse_args()
    cfg = OmegaConf.load(Path(args.run) / "config.yaml")
    bg_dir = next((Path(cfg.data.root) / cfg.env.task).glob(
        f"background_bc{cfg.data.bc_demos}_{cfg.data.bc_head}_n{cfg.data.background_episodes}_s{cfg.data.background_seed}"))
    background, card = load_dataset(bg_dir)
    ep_return = np.asarray(card["episode_returns"])[background["episode"].numpy()]
    adv, cfg = advantages(Path(args.run), background)
    w, clipped = advantage_weights(torch.from_numpy(adv), cfg.loss.temperature, cfg.loss.max_weight)
    print(f"run {args.run} ({cfg.loss.reward}, temperature {cfg.loss.temperature}, clip {cfg.loss.max_weight})")
    print(f"  advantage: mean {adv.mean():.4f} std {adv.std():.4f} p5 {np.percentile(adv, 5):.4f} p95 {np.percentile(adv, 95):.4f}")
    print(f"  weights: mean {float(w.mean()):.3f} max {float(w.max()):.1f} clipped {float(clipped.float().mean()):.4f}")
    print(f"  rank corr(advantage, episode return): {rank_corr(adv, ep_return):+.3f}")
    if args.oracle:
        oracle, _ = advantages(Path(args.oracle), background)
        print(f"  rank corr(advantage, oracle advantage): {rank_corr(adv, oracle):+.3f}")
        print(f"  oracle: rank corr(advantage, episode return): {rank_corr(oracle, ep_return):+.3f}")


if __name__ == "__main__":
    main()
