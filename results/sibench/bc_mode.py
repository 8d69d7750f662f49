"""A ladder rung's sampled BC policy against its mode (docs/sibench.md, docs/robosuite.md).

Loads each rung's ``policy.pt`` (the 101-bin discrete BC policy, (512, 512), kept beside its
dataset) and rolls it out on episodes reset with seeds 50,000 + i (none of the rung's own),
sampled (``exploration=random``, what the rung holds) and as its mode (``deterministic``).
Prints one JSON line per rung: the return's mean and std, sampled and by the mode (on a
robosuite task the return is the success, 0 or 1, so the mean is the success rate).

    python results/sibench/bc_mode.py <root>/<task> [--levels 1 10 100] [--episodes 30]
    # <root>: recipes/sibench.py's root; the task is the directory's name
"""
import argparse
import json
from pathlib import Path

import torch

from torchrl_vfo.data import rollout_episodes
from torchrl_vfo.data.generation import action_spec_for
from torchrl_vfo.envs.gym import task_spec
from torchrl_vfo.modules import make_actor

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("task_dir")
parser.add_argument("--levels", type=int, nargs="+", default=[1, 10, 100])
parser.add_argument("--episodes", type=int, default=30)
args = parser.parse_args()
task = Path(args.task_dir).name
torch.set_num_threads(1)
for d in args.levels:
    actor = make_actor("discrete", task_spec(task).obs_dim, action_spec_for(task), (512, 512))
    actor.load_state_dict(torch.load(f"{args.task_dir}/background_bc{d}_discrete_n50_s0/policy.pt", weights_only=True))
    out = {"task": task, "d": d}
    for mode in ("random", "deterministic"):
        torch.manual_seed(0)
        _, returns = rollout_episodes(task, actor, args.episodes, num_envs=10, seed=50_000, exploration=mode)
        out[mode] = (round(float(returns.mean()), 3), round(float(returns.std()), 3))
    print(json.dumps(out), flush=True)
