"""Evaluates a running expert training's checkpoint the way a card does: the actor's mode over 20
episodes, episode i reset with seed 20,000 + i (train_expert.yaml's eval.final_seed, unseen by
the evaluations during training). Reads the checkpoint only (no lock, the training may go on).

Usage: python results/experts_training/eval_checkpoint.py Walker2d-v5 <output.dir of the run> [--best] [--sampled]
       python results/experts_training/eval_checkpoint.py Ant-v5 <run or checkpoint> --candidates
       python results/experts_training/eval_checkpoint.py HalfCheetah-v5 shipped [--sampled]
(a checkpoint file works too, e.g. carry/Walker2d-v5.pt; --best: the actor of the run's best
training evaluation, the one ``output.policy=best`` exports, instead of its last actor).
``shipped`` instead of a run evaluates the expert shipped in the package; ``--sampled`` samples
the actor instead of taking its mode. ``--candidates`` evaluates every kept candidate actor the way
``output.policy=validated`` chooses among them (20 episodes on the validation seeds 30,000 + i,
never the card's), prints one line each and the one it would choose. ``--episodes=N --seed=S``
evaluate N episodes on the seeds S + i instead of the card's 20 on 20,000 + i (not with
``--candidates``, whose validation is the recipe's own; e.g. a larger
evaluation, after the choice, on seeds no choice has seen: ``--episodes=100 --seed=40000``).
"""
import json
import sys

import torch

from torchrl_vfo.checkpoint import load_checkpoint
from torchrl_vfo.data import evaluate_policy, load_expert
from torchrl_vfo.trainers.expert import ResumableSAC, SACSettings, checkpoint_candidates

task, run_dir, best, candidates = sys.argv[1], sys.argv[2], "--best" in sys.argv[3:], "--candidates" in sys.argv[3:]
exploration = "random" if "--sampled" in sys.argv[3:] else "deterministic"
options = dict(arg[2:].split("=", 1) for arg in sys.argv[3:] if "=" in arg)
episodes, seed = int(options.pop("episodes", 20)), int(options.pop("seed", 20_000))
if options:
    sys.exit(f"unknown options {sorted(options)}: --episodes=N and --seed=S are the ones with a value")
if candidates and any("=" in arg for arg in sys.argv[3:]):
    sys.exit("--candidates runs output.policy=validated's own validation (20 episodes on seeds 30,000 + i); "
             "--episodes/--seed apply to the card-style evaluation only")
torch.set_num_threads(1)
if run_dir == "shipped":
    if best:
        sys.exit("--best reads a training checkpoint; a shipped expert is one actor.")
    actor, card = load_expert(task)
    about = {"policy": "shipped", "frames": card["frames"] if "frames" in card else card["config"]["collector"]["total_frames"]}
else:
    s = SACSettings(task=task, total_frames=10, init_random_frames=0, frames_per_batch=10, checkpoint_every_frames=10)
    t = ResumableSAC(s, "/tmp/eval_unused")
    state = load_checkpoint(run_dir if run_dir.endswith(".pt") else f"{run_dir}/checkpoint.pt")
    t.loss.load_state_dict(state["loss"])
    if candidates:
        t.candidates = checkpoint_candidates(state)
        chosen = t.select_by_validation(20, 30_000)
        for row in chosen["candidates"]:
            print(json.dumps(row))
        sys.exit(print(json.dumps({"chosen_frames": chosen["frames"], "validation": chosen.get("validation")})))
    if best:
        if state.get("best") is None:
            sys.exit(f"{run_dir}: no best actor recorded yet (a checkpoint from before best-actor tracking).")
        t.actor.load_state_dict(state["best"]["actor"])
    actor, about = t.actor, {"frames": state["best"]["frames"] if best else state["frames"], "policy": "best" if best else "last"}
res = evaluate_policy(task, actor, episodes, seed=seed, exploration=exploration)
r = res.pop("returns")
print(json.dumps({**about, "exploration": exploration, "episodes": episodes, "seed": seed, **{k: v for k, v in res.items() if isinstance(v, (int, float))},
                  "min": float(min(r)), "returns": [round(float(x)) for x in r]}))
