"""How much the flip count of one 100-episode rung varies with the policy's samples alone.

Rolls the BC(2) background policy (policy.pt beside the dataset) out, sampled, on the rung's own
episode seeds (7919 + i, as the ladder build does) under several torch seeds, and once more as
its mode (``exploration=deterministic``, no samples). Torch seed 7919 is the one the build used
for its shard, so its row must be the stored dataset itself.

    python results/halfcheetah_ladder_shape/flip_spread.py <rung dir> 100 7919,1,2,3,4,5 flip_spread.json
"""
import json
import sys

import numpy as np
import torch
from flip_test import flip_summary, flipped

from torchrl_vfo.data import rollout_episodes
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.modules import make_actor

root, episodes, seeds, out_file = sys.argv[1], int(sys.argv[2]), [int(s) for s in sys.argv[3].split(",")], sys.argv[4]
actor = make_actor("discrete", 17, action_spec_for("HalfCheetah-v5"), (512, 512))
actor.load_state_dict(torch.load(f"{root}/policy.pt", weights_only=True))
rows = []
for torch_seed in [*seeds, "mode"]:
    torch.manual_seed(0 if torch_seed == "mode" else torch_seed)
    data, returns = rollout_episodes("HalfCheetah-v5", actor, episodes, num_envs=16, seed=7919,
                                     exploration="deterministic" if torch_seed == "mode" else "random")
    flips = flip_summary(returns, flipped(data, episodes))
    rows.append({"torch_seed": torch_seed, "flipped": flips.pop("flipped"), "return_mean": float(returns.mean()), **flips})
    print(json.dumps(rows[-1]), flush=True)
counts = np.array([r["flipped"] for r in rows if r["torch_seed"] != "mode"])
summary = {"episodes": episodes, "rows": rows, "flipped_mean": float(counts.mean()), "flipped_std": float(counts.std(ddof=1))}
print(json.dumps({k: v for k, v in summary.items() if k != "rows"}))
json.dump(summary, open(out_file, "w"), indent=1)
