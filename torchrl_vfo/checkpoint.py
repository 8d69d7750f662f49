"""Atomic, ``weights_only`` checkpoints."""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch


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
    """Calls ``write(tmp)`` on a sibling temporary path, then renames it onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)
    return path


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


def write_json(path: str | Path, obj) -> Path:
    """Writes ``obj`` as indented JSON, atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(json.dumps(obj, indent=2) + "\n"))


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
