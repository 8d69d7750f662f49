"""How a ladder's BC policy grows with its training steps (docs/robosuite.md, docs/sibench.md).

Trains the ladder's BC policy (the 101-bin discrete head, (512, 512), Adam 3e-4, batch 256:
SIBench's defaults) on the first ``d`` expert demonstrations (a robosuite task's scripted ones,
or a locomotion task's ``expert_n*_s0_deterministic``) and, at each of ``--at`` steps, rolls it
out on episodes reset with seeds 50,000 + i, sampled (what a rung holds) and by its mode.
Prints one JSON line per point: the return's mean and std (on a robosuite task the return is
the success, so the mean is the success rate). Each segment between two points trains with a
fresh Adam (``train_bc``'s), which one run of as many steps does not.

    MUJOCO_GL=egl python results/sibench/bc_steps.py <root>/PickPlaceCan --d 200 --at 5000 20000 50000
    python results/sibench/bc_steps.py <root>/Hopper-v5 --d 100 --at 5000 20000 50000
"""
import argparse
import json
import time
from pathlib import Path

import torch

from torchrl_vfo.data import rollout_episodes
from torchrl_vfo.data.generation import action_spec_for, load_demos, train_bc
from torchrl_vfo.envs.gym import task_spec
from torchrl_vfo.modules import make_actor

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("task_dir")
parser.add_argument("--d", type=int, default=200)
parser.add_argument("--at", type=int, nargs="+", default=[5000, 20000, 50000])
parser.add_argument("--episodes", type=int, default=20)
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()
task = Path(args.task_dir).name
torch.set_num_threads(1)
demos_dir = next(d for pattern in ("scripted_n*_s0", "expert_n*_s0_deterministic")
                 for d in sorted(Path(args.task_dir).glob(pattern)))
demos = {"observations": demos_dir / "observations", "actions": demos_dir / "actions"}
data = load_demos(demos, args.d, keys=("observation",))
torch.manual_seed(args.seed)
actor = make_actor("discrete", task_spec(task).obs_dim, action_spec_for(task), (512, 512))
done, t0 = 0, time.perf_counter()
for at in sorted(args.at):
    train_bc(actor, data, steps=at - done, progress=False)
    done, train_s = at, time.perf_counter() - t0
    out = {"task": task, "d": args.d, "bc_steps": at, "train_s": round(train_s)}
    for mode in ("random", "deterministic"):
        torch.manual_seed(0)
        _, returns = rollout_episodes(task, actor, args.episodes, num_envs=10, seed=50_000, exploration=mode)
        out[mode] = (round(float(returns.mean()), 3), round(float(returns.std()), 3))
    print(json.dumps(out), flush=True)
    t0 = time.perf_counter()
