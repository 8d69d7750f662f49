"""Does the stacked engine follow the single-run path over a long training, or only over the
tests' few steps? The main job's networks, data and settings; three fp32 runs on one batch stream:

- ``single``: ``VfOUpdater`` (the single-run path, fused Adam, as the main job builds it);
- ``engine``: ``StackedVfOUpdater`` with ``K = 1``, made from a copy of ``single`` at step 0;
- ``nudged``: ``VfOUpdater`` from the same weights times ``1 + 1e-7`` (a rounding-sized change:
  how fast training itself amplifies a last-bit difference).

Every ``--every`` steps it prints the relative L2 distance of each run's actor and value weights
from ``single``'s, and the mean absolute difference of the three policies' action means on a
fixed batch of the data's observations. If ``engine`` stays as close to ``single`` as ``nudged``
does, the engine is the single-run dynamics up to rounding and the two paths can differ only by
their batch streams.

Usage (the main job's data under ``TORCHRL_VFO_DATA``)::

    python results/stacked_bf16_equivalence/drift.py --steps 20000 --every 1000 --threads 1
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "recipes"))

import utils  # noqa: E402  (recipes/utils.py)
from hydra import compose, initialize_config_dir  # noqa: E402

from torchrl_vfo.trainers.stacked import StackedMixtureSampler, StackedVfOUpdater  # noqa: E402
from torchrl_vfo.transforms import ObservationRewardTransform  # noqa: E402


def flat(params) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in params])


def relative_distance(a, b) -> float:
    a, b = flat(a), flat(b)
    return float((a - b).norm() / a.norm())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--every", type=int, default=1_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("overrides", nargs="*", help="vfo_offline.yaml overrides, e.g. loss.max_weight=null")
    args = parser.parse_args()
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose("vfo_offline", overrides=[f"env.seed={args.seed}", f"threads={args.threads}",
                                                "output_dir=/tmp/vfo_drift", *args.overrides])
    utils.set_runtime(cfg)
    torch.manual_seed(cfg.env.seed)
    data = utils.make_datasets(cfg)
    utils.seed_training(cfg.env.seed)
    single = utils.make_updater(cfg, *utils.make_models(cfg))
    engine = StackedVfOUpdater.from_updaters([single])  # its own copy of single's state
    utils.seed_training(cfg.env.seed)  # the same initial weights again (an updater cannot be deep-copied)
    nudged = utils.make_updater(cfg, *utils.make_models(cfg))
    with torch.no_grad():
        for p in [*nudged.actor.parameters(), *nudged.value_network.parameters()]:
            p.mul_(1 + 1e-7)
    rb = utils.make_replay_buffer(cfg, data)
    rb.transform = ObservationRewardTransform()
    sampler = StackedMixtureSampler(rb, seeds=[cfg.env.seed])
    probe = data["background"]["observation"][torch.randperm(data["background"].shape[0])[:4096]]

    probe_td = TensorDict({"observation": probe}, batch_size=probe.shape[:1])

    def action_mean(upd) -> torch.Tensor:
        with torch.no_grad():
            return upd.actor.get_dist(probe_td.clone()).mean

    print(f"{cfg.env.task}, {tuple(cfg.network.num_cells)} units, encoder {cfg.network.encoder}, "
          f"clip {cfg.loss.max_weight}, batch {cfg.optim.batch_size}, seed {cfg.env.seed}, "
          f"{args.threads} thread(s)")
    print("| step | engine: actor / value | nudged: actor / value | |Δ action mean| engine / nudged |")
    print("|---|---|---|---|")
    t0 = time.perf_counter()
    for step in range(1, args.steps + 1):
        batch = sampler.sample()
        engine.update(batch)
        single.update(batch[0])
        nudged.update(batch[0])
        if step % args.every == 0:
            exported = engine.run_updater(0)
            ref = action_mean(single)
            row = [relative_distance(single.actor.parameters(), exported.actor.parameters()),
                   relative_distance(single.value_network.parameters(), exported.value_network.parameters()),
                   relative_distance(single.actor.parameters(), nudged.actor.parameters()),
                   relative_distance(single.value_network.parameters(), nudged.value_network.parameters()),
                   float((action_mean(exported) - ref).abs().mean()), float((action_mean(nudged) - ref).abs().mean())]
            print(f"| {step} | {row[0]:.2e} / {row[1]:.2e} | {row[2]:.2e} / {row[3]:.2e} | "
                  f"{row[4]:.2e} / {row[5]:.2e} |", flush=True)
    print(f"{args.steps} steps in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
