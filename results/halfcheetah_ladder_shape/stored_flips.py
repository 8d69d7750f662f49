"""HalfCheetah ladder shape, read from a built ladder: how many of each stored rung's episodes
flipped (|pitch| = |observation[1]| > pi/2 for more than half of the episode's steps, the test
of flips.py) and the returns of flipped and upright episodes. Rolls nothing out.

Usage: python results/halfcheetah_ladder_shape/stored_flips.py <data root>/HalfCheetah-v5 [out.json]
"""
import json
import sys
from pathlib import Path

import numpy as np

from torchrl_vfo.data.store import load_dataset

task_root = Path(sys.argv[1])
out = {}
for path in sorted(task_root.glob("background_bc*_n*_s*"), key=lambda p: int(p.name.split("_")[1][2:])):
    td, card = load_dataset(path, check_values=False)
    ep, pitch = td["episode"].numpy(), td["observation"][:, 1].numpy()
    returns = np.asarray(card["episode_returns"])
    ids = np.unique(ep)
    flipped = np.array([(np.abs(pitch[ep == e]) > np.pi / 2).mean() > 0.5 for e in ids])
    row = {"d": card["num_demos"], "bc_steps": card.get("bc_steps"), "episodes": len(ids),
           "return_mean": float(returns.mean()), "flipped": int(flipped.sum()),
           "return_flipped": float(returns[flipped].mean()) if flipped.any() else None,
           "return_upright": float(returns[~flipped].mean()) if (~flipped).any() else None,
           "quartiles": np.percentile(returns, [25, 50, 75]).round(1).tolist()}
    out[path.name] = row
    print(path.name, json.dumps(row))
if len(sys.argv) > 2:
    json.dump(out, open(sys.argv[2], "w"), indent=1)
