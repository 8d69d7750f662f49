"""HalfCheetah ladder shape, read from a built ladder: how many of each stored rung's episodes
flipped (flip_test.py's test, the one flips.py and flip_spread.py use) and the returns of
flipped and upright episodes. Rolls nothing out.

Usage: python results/halfcheetah_ladder_shape/stored_flips.py <data root>/HalfCheetah-v5 [out.json]
"""
import json
import sys
from pathlib import Path

import numpy as np
from flip_test import flip_summary, flipped

from torchrl_vfo.data.store import load_dataset

task_root = Path(sys.argv[1])
out = {}
for path in sorted(task_root.glob("background_bc*_n*_s*"), key=lambda p: int(p.name.split("_")[1][2:])):
    td, card = load_dataset(path, check_values=False)
    returns = np.asarray(card["episode_returns"])  # in episode order 0 .. episodes - 1
    row = {"d": card["num_demos"], "bc_steps": card.get("bc_steps"), "episodes": card["episodes"],
           "return_mean": float(returns.mean()), **flip_summary(returns, flipped(td, card["episodes"])),
           "quartiles": np.percentile(returns, [25, 50, 75]).round(1).tolist()}
    out[path.name] = row
    print(path.name, json.dumps(row))
if len(sys.argv) > 2:
    json.dump(out, open(sys.argv[2], "w"), indent=1)
