"""HalfCheetah ladder shape: how often a SIBench-style BC rung flips onto its back, sampled
(the ladder's exploration) against the same policy's mode, and what a flip costs.

Reads the main job's BC(2) background policy (policy.pt beside the dataset) and rolls it out
on the same episode seeds both ways; an episode is "flipped" when |pitch| (observation[1],
the root's rotation) exceeds pi/2 for more than half of its steps.
"""
import json
import sys

import numpy as np
import torch
from flip_test import flip_summary, flipped

from torchrl_vfo.data import rollout_episodes
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.modules import make_actor

root, episodes = sys.argv[1], int(sys.argv[2])
torch.manual_seed(0)
actor = make_actor("discrete", 17, action_spec_for("HalfCheetah-v5"), (512, 512))
actor.load_state_dict(torch.load(f"{root}/policy.pt", weights_only=True))
out = {}
for mode in ("random", "deterministic"):
    torch.manual_seed(1)
    data, returns = rollout_episodes("HalfCheetah-v5", actor, episodes, num_envs=16, seed=7919, exploration=mode)
    out[mode] = {"episodes": episodes, "return_mean": float(returns.mean()), "return_std": float(returns.std()),
                 **flip_summary(returns, flipped(data, episodes)),
                 "histogram": np.histogram(returns, bins=8)[0].tolist()}
    print(mode, json.dumps(out[mode]))
json.dump(out, open(sys.argv[3], "w"), indent=1)
