"""Resumable SAC experts: a training that a kill (``SIGKILL`` included) never sets back by more
than one chunk, and that continues bit for bit on CPU.

:class:`ResumableSAC` trains TorchRL's :class:`~torchrl.objectives.SACLoss` with a
:class:`~torchrl.collectors.Collector` and a memory-mapped replay buffer under its run
directory, and checkpoints at the end of every chunk of ``checkpoint_every_frames`` frames:

* ``checkpoint.pt`` (written atomically, loaded with ``weights_only=True``): the loss's state
  (actor, both critics, target critics, ``log_alpha``), the optimiser (Adam moments of every
  parameter, ``log_alpha``'s included), the RNG states (torch, numpy, python), the seeds of the
  environments so far, the frame count, the evaluation history, the wall time, the buffer's
  write cursor, length and sampler state, and the *best* actor so far (:attr:`ResumableSAC.best`:
  the actor's weights at the evaluation with the highest mean return, and that evaluation).
* ``buffer/``: the replay buffer itself (:class:`~torchrl.data.LazyMemmapStorage`), written in
  place and never copied. The rows the next chunk will overwrite are saved in the checkpoint
  (an undo log of at most ``checkpoint_every_frames`` rows), so a run killed mid-chunk restores
  the buffer exactly as it was at its checkpoint.

Environment state cannot be saved (MuJoCo's warm-start and gymnasium's wrappers are not
picklable), so every chunk starts from a reset: chunk ``k`` is collected by a fresh collector
over a fresh environment seeded with :func:`chunk_seed` ``(seed, k)``. An uninterrupted run does
exactly the same, so a resumed run and an uninterrupted one take the same steps. The cost is one
extra episode cut per chunk; the cut transition keeps its true ``("next", "observation")`` and
``terminated`` flag, so SAC's one-step targets are unaffected.

Bit-exact resumption needs the same thread count (``threads`` fixed, not ``0``), the same
library versions and the same CPU instruction set: thread count changes the order of CPU
reductions, and AVX2 and AVX-512 kernels round differently.

A run can also go on where its run directory cannot follow (a new machine with only the
repository): with ``portable_path``, every checkpoint also writes a *portable* copy without the
replay buffer (~3 MB for a 256-unit SAC, against ~0.25 GB with the buffer at 10^6 frames), and a
run whose directory holds no checkpoint starts from it. Such a continuation is not bit-exact: its
buffer starts empty and updates wait until the policy has collected ``init_random_frames`` rows
again (the current policy's actions, where the run was past its random frames; an evaluation
that falls due meanwhile is made at the first batch after the refill); :attr:`ResumableSAC.starts` records it, and so does the
expert's card. Each run has an identity (``run_id``, made at a fresh start and kept in both
files), so a portable file is never overwritten by another run, nor by a run behind it.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import os
import random
import secrets
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn
from torchrl._utils import logger as torchrl_logger
from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_vfo.checkpoint import (
    CheckpointError,
    keep_aside,
    load_checkpoint,
    remove_temporaries,
    save_checkpoint,
)
from torchrl_vfo.data.evaluate import evaluate_policy
from torchrl_vfo.envs import make_env, task_spec
from torchrl_vfo.modules import make_tanh_normal_actor
from torchrl_vfo.seeding import derived_seed
from torchrl_vfo.threads import poll_threads

CHECKPOINT_NAME = "checkpoint.pt"
BUFFER_DIR = "buffer"
FORMAT = 1
# settings a resumed run may change: the chunks already run are the same under either value
RESUMABLE_CHANGES = ("total_frames",)


@dataclass(frozen=True)
class SACSettings:
    """Everything that determines a SAC expert's training (checked again on resumption).

    Examples:
        >>> from torchrl_vfo.trainers.expert import SACSettings
        >>> SACSettings("Hopper-v5", checkpoint_every_frames=1_500, frames_per_batch=1_000)
        Traceback (most recent call last):
        ...
        ValueError: checkpoint_every_frames=1500: expected a positive multiple of frames_per_batch=1000
    """

    task: str
    seed: int = 0
    total_frames: int = 120_000
    init_random_frames: int = 5_000
    frames_per_batch: int = 1_000
    checkpoint_every_frames: int = 10_000
    buffer_size: int = 1_000_000
    batch_size: int = 256
    num_cells: tuple = (256, 256)
    lr: float = 3.0e-4
    fused_adam: bool = True
    utd_ratio: float = 1.0
    gamma: float = 0.99
    target_update_polyak: float = 0.995
    eval_every_frames: int = 25_000
    eval_episodes: int = 5
    eval_seed: int = 10_000
    eval_exploration: str = "deterministic"

    def __post_init__(self):
        object.__setattr__(self, "num_cells", tuple(int(c) for c in self.num_cells))
        every, fpb = self.checkpoint_every_frames, self.frames_per_batch
        if not (isinstance(every, int) and every > 0 and every % fpb == 0):
            raise ValueError(f"checkpoint_every_frames={every}: expected a positive multiple of "
                             f"frames_per_batch={fpb}")
        if not (isinstance(self.total_frames, int) and self.total_frames > 0 and self.total_frames % every == 0):
            # chunks of equal size: a run extended to more frames is then the run a single
            # command with the larger total gives (a short last chunk would shift every later one)
            raise ValueError(f"total_frames={self.total_frames}: expected a positive multiple of "
                             f"checkpoint_every_frames={every}")
        if self.buffer_size < self.init_random_frames:
            raise ValueError(f"buffer_size={self.buffer_size}: expected at least init_random_frames="
                             f"{self.init_random_frames} (updates start once the buffer holds that many rows)")
        if self.eval_exploration not in ("deterministic", "random"):
            raise ValueError(f"eval_exploration={self.eval_exploration!r}: expected 'deterministic' or 'random'")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def checkpoint_candidates(state: dict) -> list[dict]:
    """A checkpoint's candidate actors, best first; one from before candidate tracking holds its
    best actor alone (none before best-actor tracking)."""
    if "candidates" in state:
        return list(state["candidates"])
    return [state["best"]] if state.get("best") is not None else []


def chunk_seed(seed: int, chunk: int) -> int:
    """The seed of the environment that collects chunk ``chunk`` of a run seeded ``seed``.

    Examples:
        >>> from torchrl_vfo.trainers.expert import chunk_seed
        >>> chunk_seed(0, 0) == chunk_seed(0, 0) != chunk_seed(0, 1)
        True
    """
    return derived_seed(seed, chunk)


def rng_state() -> dict:
    """The global RNG states (torch, numpy, python) as ``weights_only``-loadable values.

    Examples:
        >>> import torch
        >>> from torchrl_vfo.trainers.expert import rng_state, set_rng_state
        >>> state = rng_state()
        >>> a = torch.rand(2)
        >>> set_rng_state(state)
        >>> torch.equal(a, torch.rand(2))
        True
    """
    _, keys, pos, has_gauss, gauss = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(gauss)},
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    """Restores what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


class _QNet(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, num_cells):
        super().__init__()
        self.mlp = MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(num_cells),
                       activation_class=nn.ReLU)

    def forward(self, obs, act):
        return self.mlp(torch.cat([obs, act], -1))


def _plain(tensor: torch.Tensor) -> torch.Tensor:
    return tensor.as_subclass(torch.Tensor).clone()


def _fsync_tree(directory: Path) -> None:
    # memmap writes sit in the page cache: a killed process keeps them, a crashed machine not
    for path in directory.rglob("*"):
        if path.is_file():
            fd = os.open(path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


class ResumableSAC:
    """SAC training of a locomotion expert whose whole state survives a kill.

    Construct it, call :meth:`start` (resumes from ``<run_dir>/checkpoint.pt`` when there is
    one), then :meth:`train`; the actor is :attr:`actor`. See the module docstring for what is
    checkpointed and how resumption is made bit-exact. ``run_dir`` must have one writer at a
    time (hold :func:`torchrl_vfo.checkpoint.exclusive_lock` on it).

    Args:
        settings (SACSettings): the training settings.
        run_dir (path): where the checkpoint and the replay buffer live.
        portable_path (path, optional): where each checkpoint also writes its portable copy
            (everything but the replay buffer), and where a run whose ``run_dir`` has no
            checkpoint starts from when the file exists (see the module docstring).

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.trainers.expert import ResumableSAC, SACSettings
        >>> settings = SACSettings("Hopper-v5", total_frames=200, init_random_frames=100,
        ...     frames_per_batch=50, checkpoint_every_frames=100, num_cells=(8,), batch_size=16,
        ...     eval_every_frames=10_000)
        >>> run = tempfile.mkdtemp()
        >>> ResumableSAC(settings, run).start()   # a fresh run
        False
        >>> ResumableSAC(settings, run).train().frames
        200
        >>> again = ResumableSAC(settings, run)
        >>> again.start(), again.frames         # resumed at its last checkpoint: nothing left
        (True, 200)
    """

    def __init__(self, settings: SACSettings, run_dir: str | Path, portable_path: str | Path | None = None,
                 keep_candidates: int = 5):
        if not (isinstance(keep_candidates, int) and keep_candidates >= 1):
            raise ValueError(f"keep_candidates={keep_candidates!r}: expected a positive int")
        self.settings = s = settings
        self.keep_candidates = keep_candidates
        self.run_dir = Path(run_dir)
        self.portable_path = None if portable_path is None else Path(portable_path)
        self.checkpoint_path = self.run_dir / CHECKPOINT_NAME
        self.buffer_dir = self.run_dir / BUFFER_DIR
        torch.manual_seed(s.seed)  # numpy and python too: all three are checkpointed
        np.random.seed(s.seed)
        random.seed(s.seed)
        spec = task_spec(s.task)
        env = make_env(s.task, seed=s.seed)
        self.actor = make_tanh_normal_actor(spec.obs_dim, env.action_spec, s.num_cells)
        qvalue = ValueOperator(_QNet(spec.obs_dim, spec.action_dim, s.num_cells),
                               in_keys=["observation", "action"], out_keys=["state_action_value"])
        with torch.no_grad():
            td = env.fake_tensordict()
            self.actor(td)
            qvalue(td)
        self.loss = SACLoss(self.actor, qvalue, num_qvalue_nets=2, loss_function="l2",
                            action_spec=env.action_spec)
        self.loss.make_value_estimator(gamma=s.gamma)
        self.target_updater = SoftUpdate(self.loss, eps=s.target_update_polyak)
        # one Adam over actor, critics and log_alpha: each loss_* reaches its own parameters only
        # fused: one kernel for all parameters' steps; measured no faster here (fused / default
        # time 1.06 and 0.99 at 1 thread, ~21 ms per update, benchmarks/sac_update_speed.py)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=s.lr, fused=s.fused_adam)
        env.close()
        self.rb = None
        self.frames = self.chunk = self.last_eval = 0
        self.env_seeds: list[int] = []
        self.eval_history: list[dict] = []
        self.starts: list[dict] = []  # each start of the command: the frames it began at, and when
        self.train_time_s = 0.0
        # the actors of the keep_candidates highest evaluations so far, best first, each
        # {"frames", "return_mean", "return_std", "actor": state_dict}: :attr:`best` is the first,
        # and select_by_validation chooses among them on episodes of their own
        self.candidates: list[dict] = []
        self.run_id: str | None = None  # made at a fresh start, kept by every checkpoint of the run
        self._clock = time.time()
        self.last_metrics: dict = {}

    # ------------------------------------------------------------------ buffer
    def _make_buffer(self) -> TensorDictReplayBuffer:
        storage = LazyMemmapStorage(self.settings.buffer_size, scratch_dir=self.buffer_dir,
                                    auto_cleanup=False)
        return TensorDictReplayBuffer(storage=storage, batch_size=self.settings.batch_size)

    def _buffer_state(self) -> dict:
        """Cursor, length, sampler, and the rows the next chunk may overwrite (its undo log)."""
        storage, s = self.rb.storage, self.settings
        length, cursor = len(storage), self.rb.writer.state_dict()["_cursor"]
        state = {"len": length, "writer": self.rb.writer.state_dict(), "sampler": self.rb.sampler.state_dict()}
        if length:
            ahead = -(-s.checkpoint_every_frames // s.frames_per_batch) * s.frames_per_batch
            index = (cursor + torch.arange(min(ahead, s.buffer_size))) % s.buffer_size
            index = index[index < length]
            rows = storage._storage[index]
            state["undo_index"] = index
            state["undo_rows"] = {k: _plain(v) for k, v in rows.flatten_keys(".").items()}
            _fsync_tree(self.buffer_dir)
        return state

    def _restore_buffer(self, state: dict) -> None:
        self.rb = self._make_buffer()
        if not state["len"]:
            shutil.rmtree(self.buffer_dir, ignore_errors=True)
            return
        if not (self.buffer_dir / "meta.json").is_file():
            raise CheckpointError(f"{self.checkpoint_path} needs its replay buffer {self.buffer_dir}, which is "
                                  "missing: copy the whole run directory, or start afresh (resume=false).")
        data = TensorDict.load_memmap(self.buffer_dir)
        if data.batch_size[0] != self.settings.buffer_size:
            raise CheckpointError(f"{self.buffer_dir} holds {data.batch_size[0]} rows, not buffer_size="
                                  f"{self.settings.buffer_size}.")
        rows = TensorDict(state["undo_rows"], [len(state["undo_index"])]).unflatten_keys(".")
        data[state["undo_index"]] = rows  # the rows written after the checkpoint, as they were
        # TorchRL has no public way to reattach a LazyMemmapStorage to its existing files
        storage = self.rb.storage
        storage._storage, storage.initialized, storage._len = data, True, state["len"]
        self.rb.writer.load_state_dict(state["writer"])
        self.rb.sampler.load_state_dict(state["sampler"])

    # -------------------------------------------------------------- checkpoint
    def state_dict(self, *, portable: bool = False) -> dict:
        """The checkpoint; ``portable=True``: without the replay buffer (``"buffer": None``)."""
        now = time.time()
        self.train_time_s += now - self._clock
        self._clock = now
        return {
            "format": FORMAT, "settings": self.settings.to_dict(), "frames": self.frames,
            "chunk": self.chunk, "last_eval": self.last_eval, "loss": self.loss.state_dict(),
            "optim": self.optim.state_dict(), "rng": rng_state(), "env_seeds": list(self.env_seeds),
            "buffer": None if portable else self._buffer_state(), "eval_history": list(self.eval_history),
            "train_time_s": self.train_time_s, "starts": list(self.starts), "run_id": self.run_id,
            "best": self.best, "candidates": list(self.candidates),
        }

    def save(self) -> Path:
        """Writes the checkpoint atomically (the buffer's memmaps are flushed to disk first), then
        its portable copy to ``portable_path`` when there is one. A portable file that another run
        wrote, or that is further along than this run, is not overwritten (``CheckpointError``,
        after the run's own checkpoint is safe)."""
        state = self.state_dict()
        path = save_checkpoint(self.checkpoint_path, state)
        if self.portable_path is not None:
            other = self._read_portable()
            if other is not None:
                self._check_portable_owner(other, self.run_id, self.frames)
            save_checkpoint(self.portable_path, {**state, "buffer": None})
        return path

    def _read_portable(self) -> dict | None:
        return load_checkpoint(self.portable_path) if self.portable_path.exists() else None

    def _check_portable_owner(self, portable: dict, run_id: str | None, frames: int) -> None:
        """Refuses a portable file of another run, or one further along than ``frames``."""
        theirs = portable.get("run_id")
        if theirs is not None and run_id is not None and theirs != run_id:
            raise CheckpointError(
                f"{self.portable_path} belongs to another run (run {theirs}, {portable['frames']} frames), not "
                f"to the run of {self.run_dir} (run {run_id}, {frames} frames); it was not overwritten. Give "
                "each run its own checkpoint.portable (or null).")
        if portable["frames"] > frames:
            raise CheckpointError(
                f"{self.portable_path} is further along ({portable['frames']} frames) than the run of "
                f"{self.run_dir} ({frames} frames): it was continued elsewhere, and was not overwritten. Run "
                "the command again to continue from it.")

    def _check_settings(self, saved: dict, source: Path) -> None:
        now = self.settings.to_dict()
        saved = {"fused_adam": False, **saved}  # checkpoints from before the setting: the for-loop Adam
        diff = {k: (saved.get(k), now.get(k)) for k in sorted(set(saved) | set(now))
                if k not in RESUMABLE_CHANGES and saved.get(k) != now.get(k)}
        if diff:
            hint = (" Continue it with these settings (e.g. optim.fused=false for fused_adam=False), or"
                    if list(diff) == ["fused_adam"] else "")
            where = ("set checkpoint.portable to another file (or null)" if source == self.portable_path
                     else "use another run directory")
            raise CheckpointError(f"{source} was trained with other settings (saved, now): {diff}.{hint} "
                                  f"To keep it, {where}; resume=false keeps it aside and starts afresh.")

    def load_state_dict(self, state: dict, *, source: Path | None = None) -> None:
        """Restores a checkpoint; a portable one (``"buffer": None``, or any checkpoint read from
        ``portable_path``) leaves the buffer empty."""
        source = self.checkpoint_path if source is None else source
        if state.get("format") != FORMAT:
            raise CheckpointError(f"{source}: unknown checkpoint format {state.get('format')!r}.")
        self._check_settings(state["settings"], source)
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])
        self.run_id = state.get("run_id") or secrets.token_hex(8)  # older checkpoints: a new identity
        if state["buffer"] is None or source == self.portable_path:
            shutil.rmtree(self.buffer_dir, ignore_errors=True)
            self.rb = self._make_buffer()
        else:
            self._restore_buffer(state["buffer"])
        self.frames, self.chunk, self.last_eval = state["frames"], state["chunk"], state["last_eval"]
        self.env_seeds, self.eval_history = list(state["env_seeds"]), list(state["eval_history"])
        self.train_time_s = float(state["train_time_s"])
        self.starts = list(state["starts"] if "starts" in state else state["sessions"])  # older checkpoints
        # best first: a smaller keep_candidates keeps the top ones
        self.candidates = checkpoint_candidates(state)[:self.keep_candidates]
        set_rng_state(state["rng"])

    def start(self, resume: bool = True) -> bool:
        """Resumes from the run directory's checkpoint (returns ``True``), else from the portable
        checkpoint when there is one (returns ``True``; not bit-exact), or starts afresh.

        When both exist, the portable checkpoint wins if it is further along (the run went on
        elsewhere): the run directory's checkpoint and buffer are kept aside (``*.bak-<time>``);
        a portable checkpoint of another run is refused. ``resume=False`` keeps an existing
        checkpoint, buffer and portable checkpoint aside (``*.bak-<time>``). A buffer left by a
        run killed before its first checkpoint is removed.
        """
        remove_temporaries(self.run_dir)
        if self.portable_path is not None:
            remove_temporaries(self.portable_path.parent, name=self.portable_path.name)
        start, stamp = {}, int(time.time())
        local = load_checkpoint(self.checkpoint_path) if resume and self.checkpoint_path.exists() else None
        portable = self._read_portable() if resume and self.portable_path is not None else None
        if local is not None and portable is not None:
            self._check_portable_owner(portable, local.get("run_id"), portable["frames"])
            if portable["frames"] > local["frames"]:
                # refused before anything moves: the run directory's checkpoint stays in place
                if portable.get("format") != FORMAT:
                    raise CheckpointError(f"{self.portable_path}: unknown checkpoint format "
                                          f"{portable.get('format')!r}.")
                self._check_settings(portable["settings"], self.portable_path)
                torchrl_logger.info(f"{self.portable_path} ({portable['frames']} frames) is further along than "
                                    f"{self.checkpoint_path} ({local['frames']}): continuing from it; the run "
                                    f"directory's checkpoint and buffer are kept aside (*.bak-{stamp}).")
                self._keep_run_dir_aside(stamp)
                local = None
            else:
                portable = None
        if local is not None:
            self.load_state_dict(local)
            torchrl_logger.info(f"Resuming {self.run_dir} at {self.frames} frames (chunk {self.chunk}).")
        elif portable is not None:
            self.load_state_dict(portable, source=self.portable_path)
            start = {"from_portable": str(self.portable_path), "buffer": "empty, refilled by the policy"}
            torchrl_logger.info(f"Continuing from the portable checkpoint {self.portable_path} at {self.frames} "
                                f"frames (chunk {self.chunk}) with an empty replay buffer: not bit-exact.")
        else:
            self._keep_run_dir_aside(stamp)
            if self.portable_path is not None and self.portable_path.exists():
                keep_aside(self.portable_path, self.portable_path.with_name(
                    f"{self.portable_path.stem}.bak-{stamp}{self.portable_path.suffix}"))
            shutil.rmtree(self.buffer_dir, ignore_errors=True)
            self.rb = self._make_buffer()
            self.run_id = secrets.token_hex(8)
        resumed = local is not None or portable is not None
        if self.frames > self.settings.total_frames:
            torchrl_logger.warning(f"{self.run_dir} is at {self.frames} frames, past total_frames="
                                   f"{self.settings.total_frames}: nothing is trained; what follows uses "
                                   f"the run as it is at {self.frames} frames.")
        from torchrl_vfo.data.store import versions

        # what bit-exact continuation depends on, per start: a resume on another CPU kind, thread
        # count or library version is accepted, and its card shows where it happened
        self.starts.append({"start_frames": self.frames, "started": time.strftime("%Y-%m-%dT%H:%M:%S"), **start,
                            "threads": torch.get_num_threads(), "cpu": torch.backends.cpu.get_cpu_capability(),
                            "versions": {k: str(v) for k, v in versions().items()}})
        self._clock = time.time()
        return resumed

    def _keep_run_dir_aside(self, stamp: int) -> None:
        if self.checkpoint_path.exists():
            keep_aside(self.checkpoint_path, self.run_dir / f"checkpoint.bak-{stamp}.pt")
            if self.buffer_dir.exists():
                keep_aside(self.buffer_dir, self.run_dir / f"buffer.bak-{stamp}")

    # ---------------------------------------------------------------- training
    def evaluate(self, num_episodes: int, seed: int, actor=None) -> dict:
        """Returns of ``num_episodes`` episodes of ``actor`` (default: the live actor) with
        ``settings.eval_exploration``."""
        return evaluate_policy(self.settings.task, self.actor if actor is None else actor, num_episodes,
                               seed=seed, exploration=self.settings.eval_exploration)

    def _update(self, num_updates: int) -> dict:
        out = None
        for _ in range(num_updates):
            out = self.loss(self.rb.sample())
            total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
            self.optim.zero_grad()
            total.backward()
            self.optim.step()
            self.target_updater.step()
            poll_threads()
        return {} if out is None else {f"train/{k}": float(out[k].detach())
                                       for k in ("loss_actor", "loss_qvalue", "alpha")}

    def _keep_if_best(self, evaluation: dict) -> None:
        """Keeps the actor's weights with ``evaluation`` when it beats every earlier one (:attr:`best`),
        and among the :attr:`candidates` when it is one of the ``keep_candidates`` highest."""
        worst = self.candidates[-1]["return_mean"] if self.candidates else -math.inf
        if len(self.candidates) < self.keep_candidates or evaluation["return_mean"] > worst:
            entry = {**evaluation, "actor": {k: v.detach().clone() for k, v in self.actor.state_dict().items()}}
            # sorted best first; an equal return keeps the earlier actor ahead
            self.candidates = sorted([*self.candidates, entry], key=lambda c: -c["return_mean"])[:self.keep_candidates]

    @property
    def best(self) -> dict | None:
        """The actor at the highest-scoring evaluation so far (``{"frames", "return_mean",
        "return_std", "actor": state_dict}``, the first of :attr:`candidates`; ``None`` before any
        evaluation). SAC's returns swing between evaluations (Hopper's 5-episode evaluations went
        2588 -> 1979 in 25k frames), so the last actor is not the best."""
        return self.candidates[0] if self.candidates else None

    def _actor_with(self, weights: dict):
        actor = copy.deepcopy(self.actor)
        actor.load_state_dict(weights)
        return actor

    def select_by_validation(self, num_episodes: int, seed: int) -> dict:
        """Evaluates every one of :attr:`candidates` on ``num_episodes`` episodes of seeds
        ``seed + i`` and chooses the one with the highest ``return_mean - return_std`` there.

        An expert must rarely fall, not only score well on average: the ranking by the training
        evaluations' few episodes favours a lucky actor, so the choice is made again on episodes
        of its own, penalising a spread of returns. (This criterion is the project's choice; the
        paper uses D4RL's experts.) Give seeds that neither the training evaluations nor the
        card's evaluation use, so that the card's evaluation is not inflated by the choice.

        Returns ``{"actor": the chosen actor (a copy), "frames": its frames, "training_eval":
        {...}, "validation": {"num_episodes", "seed", "return_mean", "return_std", "min"},
        "candidates": [{"frames", "training_eval", "validation"} for every candidate]}``; with
        no candidate yet (no evaluation made), the live actor at :attr:`frames`.
        """
        if not self.candidates:
            return {"actor": self.actor, "frames": self.frames, "candidates": []}
        rows = []
        for cand in self.candidates:
            actor = self._actor_with(cand["actor"])
            res = self.evaluate(num_episodes, seed, actor=actor)
            rows.append({"frames": cand["frames"], "actor": actor,
                         "training_eval": {k: cand[k] for k in ("return_mean", "return_std")},
                         "validation": {"num_episodes": num_episodes, "seed": seed, "return_mean": res["return_mean"],
                                        "return_std": res["return_std"], "min": res["return_min"]}})
        chosen = max(rows, key=lambda r: r["validation"]["return_mean"] - r["validation"]["return_std"])
        table = [{k: r[k] for k in ("frames", "training_eval", "validation")} for r in rows]
        return {**chosen, "candidates": table}

    def policy(self, which: str = "last"):
        """The actor to export: ``"last"`` (the live actor) or ``"best"`` (a copy holding the
        weights of the highest-scoring evaluation, :attr:`best`; the live actor when no
        evaluation has been made yet)."""
        if which not in ("last", "best"):
            raise ValueError(f"which={which!r}: expected 'last' or 'best'.")
        if which == "last" or self.best is None:
            return self.actor
        return self._actor_with(self.best["actor"])

    def run_chunk(self, logger=None) -> None:
        """Collects and trains on one chunk (up to ``checkpoint_every_frames`` frames)."""
        s = self.settings
        seed = chunk_seed(s.seed, self.chunk)
        self.env_seeds.append(seed)
        collector = Collector(
            make_env(s.task, seed=seed), self.actor, frames_per_batch=s.frames_per_batch,
            total_frames=min(s.checkpoint_every_frames, s.total_frames - self.frames),
            init_random_frames=max(0, s.init_random_frames - self.frames),
            auto_register_policy_transforms=False,  # the actor needs no InitTracker
        )
        try:
            for batch in collector:
                self.rb.extend(batch.reshape(-1))
                self.frames += batch.numel()
                # len(buffer) = frames for a run from scratch; after a portable start the policy
                # refills the empty buffer first
                if len(self.rb) < s.init_random_frames:
                    continue
                metrics = self._update(int(s.utd_ratio * batch.numel()))
                ep_rew = batch["next", "episode_reward"][batch["next", "done"]]
                if ep_rew.numel():
                    metrics["train/episode_return"] = float(ep_rew.mean())
                if self.frames - self.last_eval >= s.eval_every_frames:
                    self.last_eval = self.frames
                    poll_threads()
                    result = self.evaluate(s.eval_episodes, s.eval_seed)
                    self.eval_history.append({"frames": self.frames, "return_mean": result["return_mean"],
                                              "return_std": result["return_std"]})
                    self._keep_if_best(self.eval_history[-1])
                    metrics["eval/return_mean"] = result["return_mean"]
                self.last_metrics = metrics
                if logger is not None:
                    for k, v in metrics.items():
                        logger.log_scalar(k, v, step=self.frames)
        finally:
            collector.shutdown()
        self.chunk += 1

    def train(self, logger=None, *, progress=None) -> ResumableSAC:
        """Runs chunks until ``total_frames``, checkpointing after each; returns ``self``.

        ``progress``: optional callable ``progress(trainer)`` called after each checkpoint.
        """
        if self.rb is None:
            self.start()
        while self.frames < self.settings.total_frames:
            self.run_chunk(logger)
            self.save()
            if progress is not None:
                progress(self)
        return self

    def _selected(self, policy: str, selection: dict | None = None) -> dict:
        if policy == "validated" and selection is not None and selection["candidates"]:
            return {"policy": "validated", "criterion": "validation return_mean - return_std",
                    **{k: selection[k] for k in ("frames", "training_eval", "validation", "candidates")}}
        if policy == "best" and self.best is not None:
            return {"policy": "best", "frames": self.best["frames"],
                    "training_eval": {k: self.best[k] for k in ("return_mean", "return_std")}}
        return {"policy": "last", "frames": self.frames}

    def card(self, final: dict, *, command: str, seed: int, config: dict | None = None,
             policy: str = "last", last: dict | None = None, selection: dict | None = None) -> dict:
        """The expert's card: settings, training command, frames, wall time, the evaluation
        history and the final evaluation ``final`` (:meth:`evaluate` of the exported actor over
        seeds ``seed + i``). ``policy``: which actor was exported (:meth:`policy`); the card's
        ``selected`` names it with the frames and the training evaluation it was chosen at, and
        ``last``, the last actor's evaluation on the same seeds, goes in ``last_actor`` beside it.
        With ``policy="validated"``, ``selection`` is :meth:`select_by_validation`'s result, whose
        validation table of every candidate the card keeps."""
        import torchrl

        s = self.settings
        return {
            "task": s.task,
            "algorithm": "SAC (torchrl.objectives.SACLoss)",
            "policy": "make_tanh_normal_actor",
            "num_cells": list(s.num_cells),
            "config": config if config is not None else s.to_dict(),
            "eval_episodes": final["num_episodes"],
            "eval_mode": s.eval_exploration,
            "eval_seed": seed,
            "return_mean": final["return_mean"],
            "return_std": final["return_std"],
            "frames": self.frames,
            "train_time_s": round(self.train_time_s, 1),
            "starts": list(self.starts),
            "eval_history": list(self.eval_history),
            "selected": self._selected(policy, selection),
            **({"last_actor": {k: last[k] for k in ("return_mean", "return_std")}} if last is not None else {}),
            "versions": {"torch": torch.__version__, "torchrl": torchrl.__version__},
            "command": command,
        }
