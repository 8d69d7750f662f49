"""The sampled BC policy of a Hopper-v5 ladder rung against its mode (docs/sibench.md).

Loads each rung's ``policy.pt`` (the 101-bin discrete BC policy, (512, 512), kept beside its
dataset) and rolls it out on 30 episodes reset with seeds 50,000 + i (none of the rung's own),
sampled (``exploration=random``, what the rung holds) and as its mode (``deterministic``).

    python results/sibench/hopper_bc_mode.py <root>/Hopper-v5   # <root>: recipes/sibench.py's root
"""
import json
import sys

import torch

from torchrl_vfo.data import rollout_episodes
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.modules import make_actor

task_dir = sys.argv[1]
torch.set_num_threads(1)
for d in (1, 10, 100):
    actor = make_actor("discrete", 11, action_spec_for("Hopper-v5"), (512, 512))
    actor.load_state_dict(torch.load(f"{task_dir}/background_bc{d}_discrete_n50_s0/policy.pt", weights_only=True))
    out = {"d": d}
    for mode in ("random", "deterministic"):
        torch.manual_seed(0)
        _, returns = rollout_episodes("Hopper-v5", actor, 30, num_envs=10, seed=50_000, exploration=mode)
        out[mode] = (round(float(returns.mean())), round(float(returns.std())))
    print(json.dumps(out), flush=True)
