"""Datasets on disk: memory-mapped TensorDicts in the TED layout, each with a JSON card.

A dataset directory holds ``data/`` (``TensorDict.memmap``) and ``card.json``. It is written
atomically: everything goes to a sibling temporary directory which is renamed into place only
once complete, so an interrupted build never leaves a directory that loads as a dataset.
"""
from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from pathlib import Path

import numpy as np
import tensordict
import torch
import torchrl
from tensordict import TensorDict, TensorDictBase

CARD = "card.json"
DATA = "data"
FORMAT_VERSION = 1


class DatasetError(RuntimeError):
    """A dataset directory is missing, incomplete or corrupt."""


def versions() -> dict:
    """Versions recorded in every card."""
    import gymnasium
    import mujoco

    return {
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "gymnasium": gymnasium.__version__,
        "mujoco": mujoco.__version__,
    }


def return_stats(returns) -> dict:
    returns = np.asarray(returns, dtype=np.float64)
    return {
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "return_min": float(returns.min()),
        "return_max": float(returns.max()),
    }


def dataset_exists(path: str | Path) -> bool:
    """Whether ``path`` holds a complete dataset (a card marked complete and its data)."""
    path = Path(path)
    card = path / CARD
    if not (card.exists() and (path / DATA).is_dir()):
        return False
    try:
        return bool(json.loads(card.read_text()).get("complete"))
    except json.JSONDecodeError:
        return False


def save_dataset(data: TensorDictBase, path: str | Path, card: dict, *, overwrite: bool = False) -> Path:
    """Writes ``data`` (flat tensordict of transitions) and its card to ``path`` atomically.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.data.store import load_dataset, save_dataset
        >>> td = TensorDict({"observation": torch.zeros(4, 3)}, [4])
        >>> root = tempfile.mkdtemp()
        >>> _ = save_dataset(td, f"{root}/demo", {"source": "doc"})
        >>> data, card = load_dataset(f"{root}/demo")
        >>> data.shape, card["num_transitions"]
        (torch.Size([4]), 4)
    """
    path = Path(path)
    if data.batch_dims != 1 or data.batch_size.numel() == 0:
        raise ValueError(
            f"A dataset must be a non-empty flat tensordict, got batch_size {tuple(data.batch_size)}."
        )
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} already exists; pass overwrite=True to replace it.")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.incomplete-{uuid.uuid4().hex[:8]}")
    try:
        data.memmap(tmp / DATA)
        full_card = {
            **card,
            "num_transitions": int(data.batch_size.numel()),
            "keys": sorted(str(k) for k in data.keys(True, True)),
            "format_version": FORMAT_VERSION,
            "versions": versions(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "complete": True,
        }
        (tmp / CARD).write_text(json.dumps(full_card, indent=2) + "\n")
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def load_dataset(
    path: str | Path, *, check_values: bool = True, required_keys=()
) -> tuple[TensorDict, dict]:
    """Loads a dataset written by :func:`save_dataset` as a memory-mapped TensorDict.

    Raises :class:`DatasetError` naming the problem when the directory is missing, incomplete
    (an interrupted build), truncated, or holds NaN/inf (``check_values=True``).
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"Dataset {path} does not exist.")
    card_path = path / CARD
    if not card_path.exists():
        raise DatasetError(f"Dataset {path} has no {CARD}: it is incomplete (interrupted build?).")
    try:
        card = json.loads(card_path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"Dataset card {card_path} is corrupt: {err}") from err
    if not card.get("complete"):
        raise DatasetError(f"Dataset {path} is not marked complete.")
    try:
        data = TensorDict.load_memmap(path / DATA)
    except Exception as err:  # noqa: BLE001 - any failure means unreadable data
        raise DatasetError(f"Dataset {path} cannot be read ({type(err).__name__}: {err}).") from err
    if data.batch_size.numel() != card.get("num_transitions"):
        raise DatasetError(
            f"Dataset {path} holds {data.batch_size.numel()} transitions but its card says "
            f"{card.get('num_transitions')}: it is truncated or corrupt."
        )
    missing = [k for k in required_keys if k not in data.keys(include_nested=True)]
    if missing:
        raise DatasetError(f"Dataset {path} lacks the entries {missing}.")
    if check_values:
        for key, value in data.items(include_nested=True, leaves_only=True):
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise DatasetError(f"Dataset {path}: entry {key!r} contains NaN or inf.")
    return data, card
