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


def _full_card(card: dict, data: TensorDictBase) -> dict:
    return {
        **card,
        "num_transitions": int(data.batch_size.numel()),
        "keys": sorted(str(k) for k in data.keys(True, True)),
        "format_version": FORMAT_VERSION,
        "versions": versions(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "complete": True,
    }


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
    return _write_atomically(path, lambda tmp: _full_card(card, data.memmap(tmp / DATA)))


def _write_atomically(path: Path, write) -> Path:
    """Runs ``write(tmp)`` (which fills ``tmp / DATA`` and returns the full card) in a sibling
    temporary directory, writes the card last, and renames the directory to ``path``; an
    interruption leaves only the hidden temporary directory, which never loads as a dataset."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.incomplete-{uuid.uuid4().hex[:8]}")
    try:
        full_card = write(tmp)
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


def cached(path: str | Path, settings: dict) -> bool:
    """Whether ``path`` holds a complete dataset built with ``settings`` (checked against its
    card). A complete dataset built with other settings raises, naming them, rather than being
    reused or silently replaced."""
    if not dataset_exists(path):
        return False
    _, card = load_dataset(path, check_values=False)
    stale = {k: (card.get(k), v) for k, v in settings.items() if card.get(k) != v}
    if stale:
        raise ValueError(
            f"The cached dataset {path} was built with other settings (cached, requested): "
            f"{stale}. Delete it or use another data root."
        )
    return True


BUILD = "build.json"
SHARDS = "shards"


class ShardedBuild:
    """A resumable, atomic build of one or more datasets from shards of episodes.

    Large datasets (the paper's 1000 episodes per level) are rolled out a chunk of episodes at a
    time; every chunk is saved as an atomic shard under a hidden work directory
    ``.<name>.building`` beside the target, so an interrupted build resumes from the last
    complete shard and memory holds one chunk, not the whole dataset. :meth:`finalize` copies
    the shards into one memory-mapped dataset per output (atomic, as :func:`save_dataset`) and
    removes the work directory. A work directory left by a build with other ``settings`` is
    discarded, never mixed in.

    Args:
        path (path): the target dataset directory (or, with several outputs, their parent).
        settings (dict): JSON-serialisable settings that define the build.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.data.store import ShardedBuild, load_dataset
        >>> root = tempfile.mkdtemp()
        >>> build = ShardedBuild(f"{root}/ds", {"episodes": 4})
        >>> for i in range(2):
        ...     if not build.has_shard(i):
        ...         build.write_shard(i, TensorDict(x=torch.full((3,), float(i)), batch_size=[3]), {"returns": [i]})
        >>> path = build.finalize({"source": "doc"})
        >>> data, card = load_dataset(path)
        >>> data["x"].tolist(), [m["returns"] for m in card["shards"]]
        ([0.0, 0.0, 0.0, 1.0, 1.0, 1.0], [[0], [1]])
    """

    def __init__(self, path: str | Path, settings: dict):
        self.path = Path(path)
        self.work = self.path.with_name(f".{self.path.name}.building")
        self.settings = json.loads(json.dumps(settings))
        build_file = self.work / BUILD
        if self.work.exists():
            try:
                previous = json.loads(build_file.read_text())
            except (OSError, json.JSONDecodeError):
                previous = None
            if previous != self.settings:
                shutil.rmtree(self.work)
        if not self.work.exists():
            (self.work / SHARDS).mkdir(parents=True)
            build_file.write_text(json.dumps(self.settings, indent=2) + "\n")

    def _shard(self, index: int) -> Path:
        return self.work / SHARDS / f"{index:06d}"

    def has_shard(self, index: int) -> bool:
        """Whether shard ``index`` is complete (an interrupted shard is not)."""
        return dataset_exists(self._shard(index))

    def write_shard(self, index: int, data: TensorDictBase, meta: dict) -> None:
        save_dataset(data, self._shard(index), meta, overwrite=True)

    def shard_meta(self, index: int) -> dict:
        return load_dataset(self._shard(index), check_values=False)[1]

    def _shards(self) -> list[tuple[TensorDict, dict]]:
        names = sorted(p.name for p in (self.work / SHARDS).iterdir() if not p.name.startswith("."))
        indices = [int(n) for n in names]
        if indices != list(range(len(indices))) or not indices:
            raise DatasetError(f"Build {self.work} has shards {indices}: expected 0..n-1.")
        return [load_dataset(self._shard(i), check_values=False) for i in indices]

    def finalize(self, card: dict, outputs: dict | None = None, *, files: dict | None = None) -> Path:
        """Writes the dataset(s) and removes the work directory.

        Args:
            card (dict): the card, extended with ``"shards"`` (each shard's metadata) and
                everything :func:`save_dataset` records.
            outputs (dict, optional): ``{subdir: (keys, extra_card)}`` to write several datasets
                (each a selection of keys) under ``path``; default: one dataset at ``path``.
            files (dict, optional): ``{name: source_path}`` extra files copied into each output
                (e.g. the source policy's weights).
        """
        shards = self._shards()
        metas = [m for _, m in shards]
        outputs = outputs or {None: (None, {})}
        for sub, (keys, extra) in outputs.items():
            target = self.path if sub is None else self.path / sub
            if dataset_exists(target):
                continue
            parts = [d if keys is None else d.select(*keys) for d, _ in shards]
            self._concat_to(target, parts, {**card, **extra, "shards": metas}, files or {})
        shutil.rmtree(self.work, ignore_errors=True)
        return self.path

    @staticmethod
    def _concat_to(target: Path, parts: list, card: dict, files: dict) -> None:
        total = sum(p.batch_size.numel() for p in parts)

        def write(tmp: Path) -> dict:
            out = parts[0][:1].to_tensordict().expand(total).memmap_like(tmp / DATA)
            start = 0
            for part in parts:
                n = part.batch_size.numel()
                out[start : start + n] = part
                start += n
            for name, src in files.items():
                shutil.copyfile(src, tmp / name)
            return _full_card(card, out)

        _write_atomically(target, write)
