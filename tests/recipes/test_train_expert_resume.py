"""recipes/train_expert.py killed with SIGKILL mid-chunk and re-run with the same command ends
bitwise where an uninterrupted run with the same seed ends: actor, critics, optimiser, replay
buffer (which wraps around, so the undo log of overwritten rows is exercised), evaluations."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_vfo.checkpoint import CheckpointError, load_checkpoint
from torchrl_vfo.trainers.expert import ResumableSAC, SACSettings

ROOT = Path(__file__).resolve().parents[2]
TOTAL, EVERY, BATCH, BUFFER = 1_200, 300, 50, 400


def _command(run: Path, hydra: Path) -> list[str]:
    return [
        sys.executable, str(ROOT / "recipes" / "train_expert.py"), "env.task=Hopper-v5",
        f"collector.total_frames={TOTAL}", "collector.init_random_frames=100",
        f"collector.frames_per_batch={BATCH}", f"checkpoint.every_frames={EVERY}",
        f"replay_buffer.size={BUFFER}", "replay_buffer.batch_size=32", "optim.utd_ratio=0.5",
        "eval.every_frames=600", "eval.episodes=1", "eval.final_episodes=2",
        "network.num_cells=[16,16]", "threads=1", f"output.dir={run}", f"hydra.run.dir={hydra}",
    ]


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def _last_logged_step(run: Path) -> int:
    path = run / "logs" / "sac_expert" / "scalars" / "train" / "alpha.csv"
    if not path.exists():
        return -1
    rows = [r for r in path.read_text().splitlines() if r]
    return int(float(rows[-1].split(",")[0])) if rows else -1


def _run(cmd, cwd) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=cwd, env=_env())
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_killed_run_resumes_bitwise(tmp_path):
    killed, straight = tmp_path / "killed", tmp_path / "straight"
    cmd = _command(killed, tmp_path / "hydra_killed")

    # kill mid-chunk 2, after the buffer has wrapped over rows the checkpoint still needs
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 200
        while _last_logged_step(killed) < EVERY + 200 and proc.poll() is None and time.time() < deadline:
            time.sleep(0.01)
        assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
        proc.stderr.close()
    checkpointed = load_checkpoint(killed / "checkpoint.pt")["frames"]
    assert checkpointed < TOTAL and _last_logged_step(killed) > checkpointed  # died past its checkpoint
    assert not (killed / "Hopper-v5.pt").exists()

    _run(cmd, tmp_path)  # the same command: continues the killed run
    _run(_command(straight, tmp_path / "hydra_straight"), tmp_path)

    actors = [torch.load(d / "Hopper-v5.pt", weights_only=True) for d in (killed, straight)]
    assert actors[0].keys() == actors[1].keys()
    for key in actors[0]:
        assert torch.equal(actors[0][key], actors[1][key]), key
    ckpts = [load_checkpoint(d / "checkpoint.pt") for d in (killed, straight)]
    for part in ("loss", "optim", "rng", "env_seeds", "eval_history", "frames", "buffer", "best"):
        assert _equal(ckpts[0][part], ckpts[1][part]), part
    buffers = [TensorDict.load_memmap(d / "buffer") for d in (killed, straight)]
    assert ckpts[0]["buffer"]["len"] == BUFFER  # wrapped
    assert (buffers[0] == buffers[1]).all()
    cards = [json.loads((d / "Hopper-v5.json").read_text()) for d in (killed, straight)]
    assert cards[0]["return_mean"] == cards[1]["return_mean"] and cards[0]["frames"] == TOTAL
    assert [s["start_frames"] for s in cards[0]["starts"]] == [0, checkpointed]
    assert "train_expert.py" in cards[0]["command"] and cards[0]["eval_mode"] == "deterministic"
    steps = [r.split(",")[0] for r in (killed / "logs/sac_expert/scalars/train/alpha.csv").read_text().split()]
    assert len(steps) == len(set(steps))  # the re-run steps were not logged twice


def _equal(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b


def _tiny(**kw):
    base = dict(task="Hopper-v5", total_frames=100, init_random_frames=50, frames_per_batch=50,
                checkpoint_every_frames=50, buffer_size=80, batch_size=8, num_cells=(8,),
                eval_every_frames=10_000)
    return SACSettings(**{**base, **kw})


def test_resume_refuses_other_settings_and_fresh_start_keeps_it_aside(tmp_path):
    (tmp_path / "buffer").mkdir()
    (tmp_path / "buffer" / "meta.json").write_text("{}")  # left by a run killed before its first checkpoint
    trainer = ResumableSAC(_tiny(), tmp_path)
    assert trainer.start() is False and not (tmp_path / "buffer" / "meta.json").exists()
    trainer.run_chunk()
    trainer.save()
    with pytest.raises(CheckpointError, match="lr"):
        ResumableSAC(_tiny(lr=1e-3), tmp_path).start()
    longer = ResumableSAC(_tiny(total_frames=150), tmp_path)  # extending a run is allowed
    assert longer.start() is True and longer.frames == 50 and longer.train().frames == 150
    assert ResumableSAC(_tiny(), tmp_path).start(resume=False) is False
    assert list(tmp_path.glob("checkpoint.bak-*.pt")) and list(tmp_path.glob("buffer.bak-*"))


def test_a_run_continues_from_its_portable_checkpoint_with_a_refilled_buffer(tmp_path):
    portable = tmp_path / "carry" / "Hopper-v5.pt"
    settings = dict(init_random_frames=50, frames_per_batch=25, checkpoint_every_frames=50)
    first = ResumableSAC(_tiny(total_frames=100, **settings), tmp_path / "a", portable_path=portable)
    first.start()
    first.train()
    state = load_checkpoint(portable)  # weights_only
    assert state["buffer"] is None and state["frames"] == 100
    assert portable.stat().st_size < (tmp_path / "a" / "checkpoint.pt").stat().st_size

    # another machine: only the portable file came along
    second = ResumableSAC(_tiny(total_frames=200, **settings), tmp_path / "b", portable_path=portable)
    assert second.start() is True and second.frames == 100 and len(second.rb) == 0
    for key, value in first.loss.state_dict().items():
        assert torch.equal(second.loss.state_dict()[key], value), key
    assert second.starts[-1]["from_portable"] == str(portable)
    buffer_lengths, update = [], second._update
    second._update = lambda n: (buffer_lengths.append(len(second.rb)), update(n))[1]
    second.run_chunk()
    assert buffer_lengths == [50]  # no update on the first 25 rows the policy collected
    second.save()
    assert load_checkpoint(portable)["frames"] == 150  # the portable copy follows the run
    third = ResumableSAC(_tiny(total_frames=200, **settings), tmp_path / "b", portable_path=portable)
    assert third.start() is True and len(third.rb) == 50  # its own checkpoint first, buffer and all
    assert "from_portable" not in third.starts[-1]

    with pytest.raises(CheckpointError, match=r"carry.*lr.*set checkpoint.portable to another file"):
        ResumableSAC(_tiny(lr=1e-3, **settings), tmp_path / "c", portable_path=portable).start()

    # a portable file that is further along but has other settings is refused before anything
    # moves: the run directory's own checkpoint stays in place
    with pytest.raises(CheckpointError, match=r"carry.*lr"):
        ResumableSAC(_tiny(total_frames=200, lr=1e-3, **settings), tmp_path / "a", portable_path=portable).start()
    assert (tmp_path / "a" / "checkpoint.pt").exists() and not list((tmp_path / "a").glob("checkpoint.bak-*.pt"))

    # the run went on elsewhere (b, 150 frames): a's own checkpoint (100) is behind, kept aside
    again = ResumableSAC(_tiny(total_frames=200, **settings), tmp_path / "a", portable_path=portable)
    assert again.start() is True and again.frames == 150 and "from_portable" in again.starts[-1]
    assert again.run_id == third.run_id == first.run_id and list((tmp_path / "a").glob("checkpoint.bak-*.pt"))

    # another run never overwrites it: its own checkpoint is written, the portable file is not
    other = ResumableSAC(_tiny(total_frames=200, **settings), tmp_path / "e")
    other.start()
    other.train()
    other.portable_path = portable
    with pytest.raises(CheckpointError, match="belongs to another run"):
        other.save()
    assert load_checkpoint(tmp_path / "e" / "checkpoint.pt")["frames"] == 200
    assert load_checkpoint(portable)["frames"] == 150 and load_checkpoint(portable)["run_id"] == first.run_id
    with pytest.raises(CheckpointError, match="belongs to another run"):  # nor resumes beside it
        ResumableSAC(_tiny(total_frames=200, **settings), tmp_path / "e", portable_path=portable).start()

    # resume=false keeps it aside with the rest; the temporaries of a killed write of it are removed
    (portable.parent / f"{portable.name}.tmp-123-0a1b2c3d").write_bytes(b"half")
    (portable.parent / "Walker2d-v5.pt.tmp-124-0a1b2c3d").write_bytes(b"another run's")
    fresh = ResumableSAC(_tiny(**settings), tmp_path / "f", portable_path=portable)
    assert fresh.start(resume=False) is False and not portable.exists()
    assert len(list(portable.parent.glob("Hopper-v5.bak-*.pt"))) == 1
    assert [p.name for p in portable.parent.glob("*.tmp-*")] == ["Walker2d-v5.pt.tmp-124-0a1b2c3d"]
    portable.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        ResumableSAC(_tiny(**settings), tmp_path / "d", portable_path=portable).start()


def test_the_best_actor_is_kept_with_its_evaluation_and_travels(tmp_path):
    portable = tmp_path / "carry" / "Hopper-v5.pt"
    settings = _tiny(total_frames=150, frames_per_batch=25, eval_every_frames=50)
    trainer = ResumableSAC(settings, tmp_path / "a", portable_path=portable)
    trainer.start()
    assert trainer.best is None and trainer.policy("best") is trainer.actor
    returns, seen = iter([1.0, 5.0, 2.0]), []

    def evaluate(num_episodes, seed, actor=None):  # scripted returns; the weights each one saw
        seen.append({k: v.clone() for k, v in trainer.actor.state_dict().items()})
        return {"return_mean": next(returns), "return_std": 0.5, "num_episodes": num_episodes}

    trainer.evaluate = evaluate
    trainer.train()
    assert [e["frames"] for e in trainer.eval_history] == [50, 100, 150]
    assert trainer.best["frames"] == 100 and trainer.best["return_mean"] == 5.0
    best = trainer.policy("best")
    assert best is not trainer.actor
    for key, value in best.state_dict().items():
        assert torch.equal(value, seen[1][key]), key  # the weights the 5.0 evaluation saw
    assert any(not torch.equal(v, seen[1][k]) for k, v in trainer.actor.state_dict().items())
    assert trainer._selected("best") == {"policy": "best", "frames": 100,
                                         "training_eval": {"return_mean": 5.0, "return_std": 0.5}}
    with pytest.raises(ValueError, match="'last' or 'best'"):
        trainer.policy("mode")

    # resumed from its checkpoint, and on a machine with only the portable file: the same best
    for run_dir in (tmp_path / "a", tmp_path / "b"):
        again = ResumableSAC(settings, run_dir, portable_path=portable)
        assert again.start() is True and again.best["frames"] == 100
        for key, value in again.policy("best").state_dict().items():
            assert torch.equal(value, seen[1][key]), key


def test_the_top_evaluations_are_kept_and_validation_chooses_the_steadiest(tmp_path):
    settings = _tiny(total_frames=150, frames_per_batch=25, eval_every_frames=25)
    trainer = ResumableSAC(settings, tmp_path / "a", keep_candidates=3)
    trainer.start()
    assert trainer.select_by_validation(4, 30_000)["actor"] is trainer.actor  # nothing evaluated yet
    training = iter([1.0, 5.0, 2.0, 4.0, 3.0])  # at frames 50, 75, ..., 150 (updates start at 50)
    seen = {}  # frames -> the weights its evaluation saw

    def evaluate(num_episodes, seed, actor=None):
        if actor is None:  # a training evaluation
            seen[trainer.frames] = {k: v.clone() for k, v in trainer.actor.state_dict().items()}
            return {"return_mean": next(training), "return_std": 0.5, "num_episodes": num_episodes}
        frames = next(f for f, w in seen.items() if all(torch.equal(v, w[k]) for k, v in actor.state_dict().items()))
        # validation: the best-trained actor (75) is the most spread out, the 125 one the steadiest
        mean, std = {75: (6.0, 4.0), 125: (5.0, 1.0), 150: (3.0, 0.0)}[frames]
        assert (num_episodes, seed) == (4, 30_000)
        return {"return_mean": mean, "return_std": std, "return_min": mean - 2 * std, "num_episodes": num_episodes}

    trainer.evaluate = evaluate
    trainer.train()
    assert [(c["frames"], c["return_mean"]) for c in trainer.candidates] == [(75, 5.0), (125, 4.0), (150, 3.0)]
    assert trainer.best is trainer.candidates[0]
    chosen = trainer.select_by_validation(4, 30_000)
    assert chosen["frames"] == 125 and chosen["validation"]["return_std"] == 1.0
    for key, value in chosen["actor"].state_dict().items():
        assert torch.equal(value, seen[125][key]), key
    assert [c["frames"] for c in chosen["candidates"]] == [75, 125, 150]
    selected = trainer._selected("validated", chosen)
    assert selected["policy"] == "validated" and selected["frames"] == 125
    assert selected["training_eval"] == {"return_mean": 4.0, "return_std": 0.5}
    assert "actor" not in selected and all("actor" not in c for c in selected["candidates"])

    # the candidates travel with the checkpoint; one from before them holds its best actor alone
    again = ResumableSAC(settings, tmp_path / "a", keep_candidates=3)
    assert again.start() and [c["frames"] for c in again.candidates] == [75, 125, 150]
    fewer = ResumableSAC(settings, tmp_path / "a", keep_candidates=2)
    assert fewer.start() and [c["frames"] for c in fewer.candidates] == [75, 125]
    state = load_checkpoint(tmp_path / "a" / "checkpoint.pt")
    del state["candidates"]
    state["buffer"] = None  # as a portable copy: the buffer is not what this checks
    older = ResumableSAC(settings, tmp_path / "b")
    older.load_state_dict(state, source=tmp_path / "a" / "checkpoint.pt")
    assert [c["frames"] for c in older.candidates] == [75] and older.best["frames"] == 75
    with pytest.raises(ValueError, match="keep_candidates=0"):
        ResumableSAC(settings, tmp_path / "c", keep_candidates=0)


def test_settings_refuse_a_buffer_smaller_than_the_random_frames():
    with pytest.raises(ValueError, match="buffer_size=40: expected at least init_random_frames=50"):
        _tiny(buffer_size=40)
