"""Atomic, ``weights_only`` checkpoints, strict JSON, and one writer per directory."""
from __future__ import annotations

import contextlib
import fcntl
import glob
import json
import math
import os
import secrets
import shutil
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import torch

LOCK_NAME = ".lock"


class CheckpointError(RuntimeError):
    """A checkpoint file is corrupt or does not match the run."""


def save_checkpoint(path: str | Path, state: dict) -> Path:
    """Writes ``state`` to ``path`` through a temporary file, so a crash never leaves half a file.

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.checkpoint import load_checkpoint, save_checkpoint
        >>> p = save_checkpoint(tempfile.mkdtemp() + "/ckpt.pt", {"step": 3})
        >>> load_checkpoint(p)["step"]
        3
    """
    return atomic_write(path, lambda tmp: torch.save(state, tmp))


def atomic_write(path: str | Path, write) -> Path:
    """Calls ``write(tmp)`` on a sibling temporary path, then renames it onto ``path``.

    The temporary name holds the process id and a random suffix, so two writers never share
    one; a failed ``write`` removes it and leaves ``path`` as it was. The file's bytes reach the
    disk before the rename and the rename before the call returns (``fsync`` of the file and of
    its directory), so a machine that crashes leaves the old file or the new one, never an
    empty one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")
    try:
        write(tmp)
        if tmp.is_file():
            _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync(path.parent)
    return path


def atomic_copy(src: str | Path, dst: str | Path) -> Path:
    """Copies the file ``src`` onto ``dst`` with :func:`atomic_write` (``dst`` is the old file or
    the whole copy, never a part of it); returns ``dst``.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_vfo.checkpoint import atomic_copy
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "a.txt").write_text("kept")
        >>> atomic_copy(d / "a.txt", d / "carry" / "a.txt").read_text()
        'kept'
    """
    return atomic_write(dst, lambda tmp: shutil.copyfile(src, tmp))


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def keep_aside(path: str | Path, backup: str | Path) -> Path:
    """Renames ``path`` to ``backup``, or to ``backup`` with ``-1``, ``-2``... before its suffix
    when that name is taken (a rename onto an existing file would silently replace it).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_vfo.checkpoint import keep_aside
        >>> d = Path(tempfile.mkdtemp())
        >>> for _ in range(2):
        ...     _ = (d / "r.json").write_text("{}")
        ...     print(keep_aside(d / "r.json", d / "r.old.json").name)
        r.old.json
        r.old-1.json
    """
    backup = Path(backup)
    candidate, n = backup, 1
    while candidate.exists():
        candidate, n = backup.with_name(f"{backup.stem}-{n}{backup.suffix}"), n + 1
    return Path(path).rename(candidate)


def _non_finite(obj, where: str = "") -> list[str]:
    if isinstance(obj, float) and not math.isfinite(obj):
        return [where or "<root>"]
    if isinstance(obj, dict):
        return [p for k, v in obj.items() for p in _non_finite(v, f"{where}.{k}" if where else str(k))]
    if isinstance(obj, (list, tuple)):
        return [p for i, v in enumerate(obj) for p in _non_finite(v, f"{where}[{i}]")]
    return []


def write_json(path: str | Path, obj) -> Path:
    """Writes ``obj`` as indented, strictly valid JSON (``allow_nan=False``), atomically.

    A NaN or infinite float is refused with a ``ValueError`` naming where it is; nothing is
    written then (a previous file stays as it was).

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.checkpoint import write_json
        >>> write_json(tempfile.mkdtemp() + "/r.json", {"return_mean": float("nan")})
        Traceback (most recent call last):
        ...
        ValueError: Refusing to write non-finite values to .../r.json (at return_mean): ...
    """
    path = Path(path)
    try:
        text = json.dumps(obj, indent=2, allow_nan=False) + "\n"
    except ValueError as err:
        where = ", ".join(_non_finite(obj)) or "?"
        raise ValueError(
            f"Refusing to write non-finite values to {path} (at {where}): NaN and inf are not valid "
            "JSON, and a result holding them comes from a diverged run."
        ) from err
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def remove_temporaries(directory: str | Path, name: str | None = None) -> list[Path]:
    """Removes the temporary files :func:`atomic_write` leaves in ``directory`` when its writer
    is killed between writing and renaming (``<name>.tmp-<pid>-<hex>``); returns them. Call it
    while holding the directory's :func:`exclusive_lock`: no other writer can be using them.
    ``name``: only the temporaries of that file (a directory other writers share).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_vfo.checkpoint import remove_temporaries
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "checkpoint.pt.tmp-123-0a1b2c3d").write_bytes(b"half")
        >>> [p.name for p in remove_temporaries(d)]
        ['checkpoint.pt.tmp-123-0a1b2c3d']
    """
    removed = []
    for path in Path(directory).glob(f"{'*' if name is None else glob.escape(name)}.tmp-*-*"):
        pid, _, suffix = path.name.rsplit(".tmp-", 1)[-1].partition("-")
        if path.is_file() and pid.isdigit() and len(suffix) == 8:
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


class DirectoryLockedError(RuntimeError):
    """Another process holds the exclusive lock of a directory (see :func:`exclusive_lock`);
    ``holder`` says which (``"PID <pid> on <host>"``, as its lock file does)."""

    def __init__(self, message: str, holder: str = "PID unknown"):
        super().__init__(message)
        self.holder = holder


def _read_holder(lock_path: Path) -> str:
    for _ in range(20):  # the holder writes its pid right after locking: give it a moment
        with contextlib.suppress(OSError):
            fields = lock_path.read_text().split()
            if fields:
                return " ".join([f"PID {fields[0]}", *(f"on {h}" for h in fields[1:2])])
        time.sleep(0.01)
    return "PID unknown"


@contextlib.contextmanager
def exclusive_lock(directory: str | Path, *, what: str = "run directory") -> Iterator[Path]:
    """Holds an exclusive, non-blocking ``fcntl.flock`` on ``<directory>/.lock`` for the
    duration of the ``with`` block: one writer per run directory (or dataset being built).

    A second holder, in this process or another, gets a :class:`DirectoryLockedError` naming
    the holder's PID. The lock lives as long as the open file, so a killed holder leaves no
    stale lock (the file, with its last holder's PID, stays; it is never deleted, which would
    let two processes lock two different files of the same name). Local file systems only:
    ``flock`` is not reliable over NFS.

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.checkpoint import DirectoryLockedError, exclusive_lock
        >>> run = tempfile.mkdtemp()
        >>> with exclusive_lock(run):
        ...     try:
        ...         with exclusive_lock(run):
        ...             pass
        ...     except DirectoryLockedError as err:
        ...         print("refused")
        refused
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    lock_path = directory / LOCK_NAME
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(lock_path)
            raise DirectoryLockedError(
                f"The {what} {directory} is in use by another process ({holder}; "
                f"lock file {lock_path}). Wait for it to finish, stop it, or use another directory.", holder
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {socket.gethostname()} {time.strftime('%Y-%m-%dT%H:%M:%S')}\n".encode())
        yield lock_path
    finally:
        os.close(fd)  # releases the lock


def load_checkpoint(path: str | Path) -> dict:
    """Loads a checkpoint with ``weights_only=True``; raises :class:`CheckpointError` if unreadable."""
    path = Path(path)
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise
    except Exception as err:  # noqa: BLE001 - any failure means an unusable file
        raise CheckpointError(
            f"Checkpoint {path} is corrupt or unreadable ({type(err).__name__}: {err}). It was left "
            "in place; move it away (or run with resume=false) to start afresh."
        ) from err
    if not isinstance(state, dict):
        raise CheckpointError(f"Checkpoint {path} does not hold a state dict.")
    return state
