"""The expert trainings' progress, from their portable checkpoints (carry/<task>.pt) alone.

Writes ``<task>_eval_return_mean.csv`` (``frames,return``: the 5-episode deterministic evaluations
every 25k frames, fresh seeds 10,000 + i) beside this file for each carried run, and prints one
markdown row per run: frames, training time, the last evaluations, the best actor kept (the one
``output.policy=best`` exports) and each start of the command.

    python results/experts_training/progress.py
"""
from pathlib import Path

from torchrl_vfo.checkpoint import load_checkpoint

HERE = Path(__file__).parent
print("| task | frames | training time | last evaluations (frames: return) | best kept (frames: return) | starts (frames) |")
print("|---|---|---|---|---|---|")
for carry in sorted((HERE / "carry").glob("*.pt")):
    state = load_checkpoint(carry)
    task, history = carry.stem, state["eval_history"]
    rows = [f"{h['frames']},{h['return_mean']}" for h in history]
    (HERE / f"{task}_eval_return_mean.csv").write_text("\n".join(rows) + "\n")
    last = ", ".join(f"{h['frames'] // 1000}k: {h['return_mean']:.0f}" for h in history[-4:])
    starts = ", ".join(str(s["start_frames"]) + (" (portable)" if "from_portable" in s else "") for s in state["starts"])
    best = state.get("best")
    kept = f"{best['frames'] // 1000}k: {best['return_mean']:.0f}" if best else "none yet"
    print(f"| {task} | {state['frames']:,} | {state['train_time_s'] / 3600:.2f} h | {last} | {kept} | {starts} |")
