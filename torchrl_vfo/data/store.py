"""Datasets on disk: memory-mapped TensorDicts in the TED layout, each with a JSON card.

A dataset directory holds ``data/`` (``TensorDict.memmap``) and ``card.json``. It is written
atomically: everything goes to a sibling temporary directory ``.<name>.incomplete-<pid>-<id>``
which is renamed into place only once complete, so an interrupted build never leaves a
directory that loads as a dataset. A temporary directory left by a killed build is removed by
the next build of the same dataset (a live build keeps an ``flock`` on its own, so it is never
removed under a running writer).

Every load is checked against the card before anything is used (format version 2):

* the files under ``data/``: exactly those the card lists (only ``*.memmap`` and ``meta.json``
  are ever read, so a planted ``other.pickle`` is refused by name), each with its recorded byte
  size and CRC-32 of the whole file (``zlib.crc32``, ~2 GB/s: 0.09-0.11 s for 1M HalfCheetah
  transitions, 183 MB, on one core of a busy 2-core machine with the files in the page cache;
  the NaN/inf scan of ``check_values=True`` costs 0.4-1 s more on the same data);
* the loaded entries: the card's keys, dtypes and shapes, plain tensors only (no tensorclass,
  no non-tensor data);
* the card itself: its row count, its ``episode_returns`` against the summed rewards of each
  episode (when the data has rewards) and its return statistics against ``episode_returns``,
  and, when it records an ``action_spec``, every action against those bounds.

The memmaps are opened read-only (``mode="r"``, copy-on-write: writes into a loaded dataset
stay in memory and never reach the files, and a short file is refused instead of being
zero-extended on disk) and with ``allow_pickle=False``: no load path unpickles anything.

Cards of format version 1 (written before checksums) are verified as far as they can be (the
file names, every file's size against its entry's dtype and shape, the keys, row count and
returns) with a warning; :func:`record_checksums` adds the checksums to such a card once.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import time
import uuid
import zlib
from pathlib import Path

import numpy as np
import tensordict
import torch
import torchrl
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase
from torchrl._utils import logger as torchrl_logger

try:
    import fcntl

    _has_fcntl = True
except ImportError:  # pragma: no cover - Windows
    _has_fcntl = False

CARD = "card.json"
DATA = "data"
FORMAT_VERSION = 2
TEMP_MARK = ".incomplete-"
_CHUNK = 1 << 22
_RETURN_STATS = ("return_mean", "return_std", "return_min", "return_max")
_warned_unverified: set[str] = set()


class DatasetError(RuntimeError):
    """A dataset is missing, incomplete, corrupt, unsafe to load, or inconsistent with its card
    or with what uses it."""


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


def spec_bounds(spec) -> dict:
    """``{"low": [...], "high": [...]}`` of a bounded action spec (what a card records as
    ``"action_spec"`` and :func:`check_action_bounds` reads)."""
    if isinstance(spec, dict):
        return {"low": spec["low"], "high": spec["high"]}
    try:
        low, high = spec.low, spec.high
    except AttributeError as err:
        raise TypeError(
            f"An action spec with bounds (e.g. torchrl.data.Bounded) is needed, got {type(spec).__name__}."
        ) from err
    return {"low": torch.as_tensor(low).tolist(), "high": torch.as_tensor(high).tolist()}


def check_action_bounds(actions: torch.Tensor, bounds, *, what: str) -> None:
    """Raises :class:`DatasetError` if any action lies outside ``bounds`` (an action spec or
    :func:`spec_bounds`' dict), naming how many rows do, the worst value and the bounds.

    An error rather than a warning: rollouts clip to the box, so data outside it was not
    collected under this spec, and a tanh-squashed policy's log-probability is infinite there.
    """
    bounds = spec_bounds(bounds)
    actions = torch.as_tensor(actions)
    n = actions.shape[0] if actions.ndim else 1
    low = torch.as_tensor(bounds["low"], dtype=torch.float64)
    high = torch.as_tensor(bounds["high"], dtype=torch.float64)
    flat = actions.reshape(n, -1).double()
    try:
        excess = torch.maximum(low.reshape(-1) - flat, flat - high.reshape(-1))
    except RuntimeError as err:
        raise DatasetError(
            f"{what}: actions of shape {tuple(actions.shape[1:])} do not match the action spec's "
            f"bounds of shape {tuple(low.shape)}."
        ) from err
    outside = excess > 0
    if not bool(outside.any()):
        return
    worst = int(excess.nan_to_num(nan=-1.0).argmax())
    row, dim = divmod(worst, flat.shape[1])
    lo = float(low.reshape(-1)[dim] if low.numel() > 1 else low)
    hi = float(high.reshape(-1)[dim] if high.numel() > 1 else high)
    raise DatasetError(
        f"{what}: {int(outside.any(-1).sum())} of {n} rows have an action outside the action "
        f"spec's bounds; the worst is row {row}, dimension {dim}: {float(flat[row, dim])!r} "
        f"(bounds [{lo!r}, {hi!r}]). Clip or drop those rows, or use the spec the data was "
        "collected under."
    )


def file_crc32(path: str | Path) -> int:
    """CRC-32 of a whole file, read in 4 MiB chunks (~2 GB/s on one core)."""
    crc = 0
    buffer = bytearray(_CHUNK)
    view = memoryview(buffer)
    with open(path, "rb", buffering=0) as f:
        while n := f.readinto(buffer):
            crc = zlib.crc32(view[:n], crc)
    return crc


def _dumps(obj, path: Path | None = None) -> str:
    """JSON of a card; NaN/inf (not JSON) raise :class:`DatasetError` naming the entries."""
    try:
        return json.dumps(obj, indent=2, allow_nan=False) + "\n"
    except ValueError as err:
        bad = sorted(k for k, v in obj.items() if not _finite_json(v))
        raise DatasetError(
            f"The card of {path} holds NaN or inf in {bad}: refusing to write it (a card is "
            "strict JSON, and non-finite returns mean the data are broken)."
        ) from err


def _finite_json(value) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_finite_json(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(_finite_json(v) for v in value)
    return True


def _read_card(path: Path) -> dict:
    card_path = path / CARD
    try:
        card = json.loads(card_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(
            f"Dataset card {card_path} is corrupt ({type(err).__name__}: {err}). A corrupt card is "
            f"never rebuilt over: restore it, or delete {path} to rebuild the dataset."
        ) from err
    if not isinstance(card, dict):
        raise DatasetError(
            f"Dataset card {card_path} is corrupt (a JSON {type(card).__name__}, not an object). "
            f"Restore it, or delete {path} to rebuild the dataset."
        )
    return card


def read_card(path: str | Path) -> dict:
    """The card of the dataset at ``path`` alone (its data are not opened nor checked), e.g. to
    name the data a result was made from; a missing or corrupt card raises
    :class:`DatasetError`, naming it.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.data.store import read_card, save_dataset
        >>> path = save_dataset(TensorDict(x=torch.zeros(3), batch_size=[3]), tempfile.mkdtemp() + "/d", {"kind": "doc"})
        >>> read_card(path)["kind"], read_card(path)["num_transitions"]
        ('doc', 3)
    """
    return _read_card(Path(path))


def dataset_exists(path: str | Path) -> bool:
    """Whether ``path`` holds a complete dataset (a card marked complete and its data).

    ``False`` when there is no card (nothing there, or an unfinished directory). A card that
    exists but is corrupt, not marked complete, or without its ``data/`` raises
    :class:`DatasetError` naming it, so that no builder mistakes a damaged dataset for a
    missing one and deletes it to build it again.
    """
    path = Path(path)
    if not (path / CARD).exists():
        return False
    card = _read_card(path)
    if not card.get("complete"):
        raise DatasetError(
            f"Dataset card {path / CARD} is not marked complete (this package never writes such "
            f"a card): restore it, or delete {path} to rebuild the dataset."
        )
    if not (path / DATA).is_dir():
        raise DatasetError(
            f"Dataset {path} has a card but no {DATA}/ directory: delete {path} to rebuild it."
        )
    return True


def _tensor_leaves(data: TensorDictBase, what: str) -> dict:
    """``{key: tensor}`` of every leaf; any entry that is neither a tensor nor a plain nested
    TensorDict (a tensorclass, non-tensor data...) raises, naming it."""
    leaves = {}
    for key, value in data.items(include_nested=True):
        if isinstance(value, torch.Tensor):
            leaves[key] = value
        elif type(value) is not TensorDict:
            raise DatasetError(
                f"{what}: entry {key!r} is a {type(value).__name__}, not a tensor. A dataset holds "
                "tensors only (non-tensor data would be pickled, and no pickle is ever loaded)."
            )
    return leaves


def _entries(leaves: dict) -> dict:
    return {str(k): {"dtype": str(v.dtype), "shape": list(v.shape)} for k, v in leaves.items()}


def _listing(path: Path, data_dir: Path | None = None) -> dict[str, Path]:
    """``{relative path: path}`` of the files under ``data_dir`` (default ``path / DATA``);
    anything but a regular ``*.memmap`` or ``meta.json`` file raises, naming it (tensordict
    would unpickle a file such as ``other.pickle``)."""
    data_dir = path / DATA if data_dir is None else data_dir
    shown = DATA if data_dir == path / DATA else str(data_dir)
    files = {}
    for root, dirs, names in os.walk(data_dir):
        for name in [*dirs, *names]:
            entry = Path(root) / name
            rel = entry.relative_to(data_dir).as_posix()
            if entry.is_symlink():
                raise DatasetError(f"Dataset {path}: {shown}/{rel} is a symbolic link; refusing to load it.")
            if name in dirs:
                continue
            if not entry.is_file() or not (name.endswith(".memmap") or name == "meta.json"):
                raise DatasetError(
                    f"Dataset {path} holds {shown}/{rel}, which no dataset writer produces (only "
                    "*.memmap and meta.json files): refusing to load it, since tensordict would "
                    "unpickle a file such as other.pickle. Delete that file if you trust the rest."
                )
            files[rel] = entry
    return files


def _manifest(path: Path) -> dict:
    return {
        rel: {"bytes": file.stat().st_size, "crc32": file_crc32(file)}
        for rel, file in sorted(_listing(path).items())
    }


def _warn_unverified(path: Path) -> None:
    key = str(path.resolve())
    if key in _warned_unverified:
        return
    _warned_unverified.add(key)
    torchrl_logger.warning(
        f"Dataset {path} has a format-version-1 card with no checksums: its file names, sizes, "
        "keys, row count and returns are checked, changed bytes are not. Run "
        f"torchrl_vfo.data.store.record_checksums({str(path)!r}) once to record them (every "
        "later load checks them), or delete the directory and rebuild it."
    )


def _check_files(path: Path, card: dict) -> None:
    on_disk = _listing(path)
    files = card.get("files")
    if files is None:
        _warn_unverified(path)
        return
    if not isinstance(files, dict) or not all(isinstance(v, dict) for v in files.values()):
        raise DatasetError(f"Dataset card {path / CARD} is corrupt: 'files' is not an object of objects.")
    missing = sorted(set(files) - set(on_disk))
    if missing:
        raise DatasetError(
            f"Dataset {path} lacks {[f'{DATA}/{m}' for m in missing]}, recorded in its card: "
            "deleted or never copied."
        )
    extra = sorted(set(on_disk) - set(files))
    if extra:
        raise DatasetError(
            f"Dataset {path} holds {[f'{DATA}/{e}' for e in extra]}, which its card does not list: "
            "refusing to load files it did not write."
        )
    for rel in sorted(files):
        size, want = on_disk[rel].stat().st_size, files[rel].get("bytes")
        if size != want:
            raise DatasetError(
                f"Dataset {path}: {DATA}/{rel} has {size} bytes, its card records {want}: the file "
                "is truncated or was overwritten."
            )
    for rel in sorted(files):
        crc, want = file_crc32(on_disk[rel]), files[rel].get("crc32")
        if crc != want:
            raise DatasetError(
                f"Dataset {path}: {DATA}/{rel} fails its checksum (crc32 {crc}, its card records "
                f"{want}): the file is corrupt."
            )


def _load(path: Path, data_dir: Path | None = None) -> TensorDict:
    try:
        # "r": copy-on-write mapping, so the files are never written (nor zero-extended)
        return TensorDict.load_memmap(
            path / DATA if data_dir is None else data_dir, mode="r", allow_pickle=False
        )
    except Exception as err:  # noqa: BLE001 - any failure means unreadable data
        raise DatasetError(f"Dataset {path} cannot be read ({type(err).__name__}: {err}).") from err


def read_memmap(directory: str | Path) -> TensorDict:
    """Reads a memory-mapped tensordict directory this package did not write (e.g. a TorchRL
    ``D4RLExperienceReplay`` local memmap) with the guards of :func:`load_dataset` that need no
    card: only ``*.memmap`` and ``meta.json`` files, read-only, no pickle, tensors only, each
    file the size its entry needs. Raises :class:`DatasetError` naming the problem."""
    directory = Path(directory)
    if not (directory / "meta.json").is_file():
        raise DatasetError(f"{directory} is not a memory-mapped tensordict (no meta.json).")
    _listing(directory, directory)
    data = _load(directory, directory)
    _check_sizes(directory, _tensor_leaves(data, f"Dataset {directory}"))
    return data


def _check_sizes(path: Path, leaves: dict) -> None:
    for key, value in leaves.items():
        if isinstance(value, MemoryMappedTensor) and value.filename is not None:
            size, want = os.path.getsize(value.filename), value.numel() * value.element_size()
            if size != want:
                raise DatasetError(
                    f"Dataset {path}: {value.filename} has {size} bytes but entry {key!r} "
                    f"({value.dtype}, {tuple(value.shape)}) needs {want}: truncated or overwritten."
                )


def _check_entries(path: Path, card: dict, data: TensorDictBase) -> None:
    leaves = _tensor_leaves(data, f"Dataset {path}")
    _check_sizes(path, leaves)
    got = _entries(leaves)
    entries = card.get("entries")
    expected = set(entries) if isinstance(entries, dict) else set(card.get("keys", ()))
    missing, extra = sorted(expected - set(got)), sorted(set(got) - expected)
    if missing:
        raise DatasetError(
            f"Dataset {path} lacks the entries {missing} its card lists (their .memmap files are "
            "missing or its meta.json was changed)."
        )
    if extra:
        raise DatasetError(f"Dataset {path} holds entries {extra} its card does not list.")
    if isinstance(entries, dict):
        for name, info in got.items():
            want = entries[name]
            if want != info:
                raise DatasetError(
                    f"Dataset {path}: entry {name!r} is {info['dtype']} {info['shape']}, its card "
                    f"records {want.get('dtype')} {want.get('shape')}."
                )


def _check_card(path: Path, card: dict, data: TensorDictBase) -> None:
    """The card's row count, returns and action bounds against the data."""
    n = data.batch_size.numel()
    if n != card.get("num_transitions"):
        raise DatasetError(
            f"Dataset {path} holds {n} transitions but its card says "
            f"{card.get('num_transitions')}: it is truncated or corrupt."
        )
    _check_returns(path, card, data)
    if card.get("action_spec") is not None and "action" in data.keys():
        check_action_bounds(data["action"], card["action_spec"], what=f"Dataset {path}")


def _check_returns(path: Path, card: dict, data: TensorDictBase) -> None:
    returns = card.get("episode_returns")
    if returns is None:
        return
    if not isinstance(returns, list) or not all(isinstance(r, (int, float)) for r in returns):
        raise DatasetError(f"Dataset card {path / CARD} is corrupt: 'episode_returns' is not a list of numbers.")
    if returns:
        expected = return_stats(returns)
        for key in _RETURN_STATS:
            if key in card and not math.isclose(card[key], expected[key], rel_tol=1e-9, abs_tol=1e-9):
                raise DatasetError(
                    f"Dataset {path}: its card's {key} ({card[key]}) is not that of its "
                    f"episode_returns ({expected[key]})."
                )
    if isinstance(card.get("episodes"), int) and card["episodes"] != len(returns):
        raise DatasetError(
            f"Dataset {path}: its card says {card['episodes']} episodes but lists "
            f"{len(returns)} episode returns."
        )
    n = data.batch_size.numel()
    if "episode" not in data.keys() or data["episode"].is_floating_point() or data["episode"].numel() != n:
        return
    episode = data["episode"].reshape(-1).long()
    lo, hi = int(episode.min()), int(episode.max())
    if lo < 0:
        raise DatasetError(f"Dataset {path}: the 'episode' index holds negative values ({lo}).")
    # episodes are numbered from 0, or from a shard's first episode
    if len(returns) == hi + 1:
        first = 0
    elif len(returns) == hi - lo + 1:
        first = lo
    else:
        raise DatasetError(
            f"Dataset {path}: its card lists {len(returns)} episode returns but the data holds "
            f"{hi - lo + 1} episodes (indices {lo}..{hi})."
        )
    if ("next", "reward") not in data.keys(include_nested=True):
        return
    reward = data["next", "reward"].reshape(n, -1)[:, 0].double()
    sums = torch.zeros(hi + 1, dtype=torch.float64).index_add_(0, episode, reward)[first:]
    scale = torch.zeros(hi + 1, dtype=torch.float64).index_add_(0, episode, reward.abs())[first:]
    # the card's returns are sums of the env's float64 rewards; the data holds them as float32
    off = (sums - torch.tensor(returns, dtype=torch.float64)).abs() > 1e-5 * scale + 1e-6
    if bool(off.any()):
        i = int(off.nonzero()[0])
        raise DatasetError(
            f"Dataset {path}: episode {first + i} sums to {float(sums[i]):.6g} in the data but its "
            f"card records a return of {returns[i]:.6g}."
        )


def _full_card(card: dict, data: TensorDictBase) -> dict:
    return {
        **card,
        "num_transitions": int(data.batch_size.numel()),
        "keys": sorted(str(k) for k in data.keys(True, True)),
        "entries": _entries(_tensor_leaves(data, "The dataset written")),
        "format_version": FORMAT_VERSION,
        "versions": versions(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "complete": True,
    }


def save_dataset(data: TensorDictBase, path: str | Path, card: dict, *, overwrite: bool = False) -> Path:
    """Writes ``data`` (flat tensordict of transitions) and its card to ``path`` atomically.

    The card records every file's size and CRC-32, every entry's dtype and shape; it is checked
    against the data (row count, ``episode_returns``, ``action_spec``) before the dataset is
    renamed into place. ``data`` must hold tensors only.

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
    try:
        _tensor_leaves(data, "The dataset to save")
    except DatasetError as err:
        raise ValueError(str(err)) from None
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} already exists; pass overwrite=True to replace it.")

    def write(tmp: Path):
        written = data.memmap(tmp / DATA)
        return _full_card(card, written), written

    return _write_atomically(path, write)


def _lock(directory: Path) -> int | None:
    """An exclusive ``flock`` on ``directory`` (released when the process dies, even by
    SIGKILL): the mark of a live writer. ``None`` where ``fcntl`` or ``flock`` is missing.
    :func:`_in_use` keeps any directory it cannot lock, so a missing lock only means that the
    directory is left in place."""
    if not _has_fcntl:
        return None
    fd = os.open(directory, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
    except OSError:  # a file system without flock: the directory is then never removed
        os.close(fd)
        return None
    return fd


def _in_use(directory: Path) -> bool:
    if not _has_fcntl:
        return True  # no way to tell a live writer from a dead one: keep it
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)  # also releases the lock just taken
    return False


def remove_stale_temporaries(path: str | Path) -> list[Path]:
    """Removes the ``.<name>.incomplete-*`` directories of the dataset at ``path`` that no live
    writer holds (left by a build killed before or during its final rename); returns them.
    Every build of ``path`` calls it first. Where ``fcntl`` is missing, none is removed."""
    path = Path(path)
    prefix = f".{path.name}{TEMP_MARK}"
    try:
        candidates = sorted(p for p in path.parent.iterdir() if p.name.startswith(prefix))
    except FileNotFoundError:
        return []
    removed = []
    for tmp in candidates:
        if tmp.is_symlink() or not tmp.is_dir() or _in_use(tmp):
            continue
        shutil.rmtree(tmp, ignore_errors=True)
        torchrl_logger.info(f"Removed {tmp}, left by an interrupted build of {path}.")
        removed.append(tmp)
    return removed


def _write_atomically(path: Path, write) -> Path:
    """Runs ``write(tmp)`` (which fills ``tmp / DATA`` and returns the full card and the written
    tensordict) in a locked sibling temporary directory, checks the card against the data,
    records the files' checksums, writes the card last and renames the directory to ``path``.
    An interruption leaves only the hidden temporary directory, which never loads as a dataset
    and which the next build of ``path`` removes. A dataset being replaced is first renamed
    aside, so ``path`` never holds a half-deleted dataset."""
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    lock = _lock(tmp)
    try:
        full_card, written = write(tmp)
        _check_card(path, full_card, written)
        full_card["files"] = _manifest(tmp)
        (tmp / CARD).write_text(_dumps(full_card, path))
        old = None
        if path.exists() or path.is_symlink():
            old = path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}-replaced")
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if lock is not None:
            os.close(lock)
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def load_dataset(
    path: str | Path, *, check_values: bool = True, required_keys=(), action_spec=None
) -> tuple[TensorDict, dict]:
    """Loads a dataset written by :func:`save_dataset` as a memory-mapped TensorDict, after
    checking it against its card (see the module docstring: files, sizes, checksums, entries,
    row count, returns, action bounds).

    The memmaps are opened read-only (copy-on-write) and without pickle. Raises
    :class:`DatasetError` naming the file and the problem when the directory is missing,
    incomplete (an interrupted build), truncated, corrupt, holds files no writer produces (a
    pickle), lacks ``required_keys``, holds NaN/inf (``check_values=True``), or has actions
    outside ``action_spec`` (a bounded spec, or the ``"action_spec"`` its card records).

    Measured on 1M HalfCheetah transitions (183 MB, files in the page cache, one thread on a
    busy 2-core machine): the checks of files, sizes and CRC-32 take 0.09-0.11 s, the whole
    ``load_dataset(check_values=False)`` 0.12-0.14 s, and the NaN/inf scan adds 0.4-1 s.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"Dataset {path} does not exist.")
    card_path = path / CARD
    if not card_path.exists():
        raise DatasetError(f"Dataset {path} has no {CARD}: it is incomplete (interrupted build?).")
    card = _read_card(path)
    if not card.get("complete"):
        raise DatasetError(f"Dataset {path} is not marked complete.")
    if not (path / DATA).is_dir():
        raise DatasetError(f"Dataset {path} has a card but no {DATA}/ directory.")
    _check_files(path, card)
    data = _load(path)
    _check_entries(path, card, data)
    _check_card(path, card, data)
    missing = [k for k in required_keys if k not in data.keys(include_nested=True)]
    if missing:
        raise DatasetError(f"Dataset {path} lacks the entries {missing}.")
    if check_values:
        for key, value in data.items(include_nested=True, leaves_only=True):
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise DatasetError(f"Dataset {path}: entry {key!r} contains NaN or inf.")
    if action_spec is not None:
        if "action" not in data.keys():
            raise DatasetError(f"Dataset {path} has no 'action' entry to check against the action spec.")
        check_action_bounds(data["action"], action_spec, what=f"Dataset {path}")
    return data, card


def record_checksums(path: str | Path) -> Path:
    """Adds what format version 2 records (every file's size and CRC-32, every entry's dtype
    and shape) to the card of a dataset written before it, after checking everything a
    version-1 card allows (:func:`load_dataset`). Trust on first use: run it on data you
    built. A card that already has checksums is left as it is."""
    path = Path(path)
    if "files" in _read_card(path):
        return path
    data, card = load_dataset(path, check_values=True)
    card = {
        **card,
        "entries": _entries(_tensor_leaves(data, f"Dataset {path}")),
        "files": _manifest(path),
        "format_version": FORMAT_VERSION,
    }
    tmp = path / f".{CARD}.{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.write_text(_dumps(card, path))
    os.replace(tmp, path / CARD)
    return path


def cached(path: str | Path, settings: dict, *, hints: dict | None = None, since: tuple = ()) -> bool:
    """Whether ``path`` holds a complete dataset built with ``settings`` (checked against its
    card). A complete dataset built with other settings raises, naming them, rather than being
    reused or silently replaced; ``hints`` maps a setting to a sentence added to that message
    when this setting is among the differing ones (e.g. the switch that reuses the dataset).
    ``since``: settings that cards began recording later; a card without one of them is reused
    with a warning that it could not be checked (one that has it must match).

    A directory that holds data but lost its card is refused rather than taken for a missing
    dataset (a builder would delete it)."""
    if not dataset_exists(path):
        if (Path(path) / DATA).exists() and not (Path(path) / CARD).exists():
            raise DatasetError(f"{path} holds data but no {CARD}: restore the card, or delete {path} to rebuild it.")
        return False
    _, card = load_dataset(path, check_values=False)
    unrecorded = [k for k in since if k in settings and k not in card]
    if unrecorded:
        torchrl_logger.warning(f"{path} was built before its card recorded {unrecorded}: reused unchecked on them.")
    stale = {k: (card.get(k), v) for k, v in settings.items() if card.get(k) != v and k not in unrecorded}
    if stale:
        extra = "".join(f" {hint}" for key, hint in (hints or {}).items() if key in stale)
        raise ValueError(
            f"The cached dataset {path} was built with other settings (cached, requested): "
            f"{stale}. Delete it or use another data root.{extra}"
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
                done = len(list((self.work / SHARDS).glob("*")))
                if isinstance(previous, dict) and done:
                    differ = sorted(k for k in set(previous) | set(self.settings)
                                    if previous.get(k) != self.settings.get(k))
                    torchrl_logger.warning(
                        f"{self.path}: the interrupted build in {self.work} had other settings ({', '.join(differ)}); "
                        f"its {done} shard(s) are discarded and the build starts again.")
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
        # each shard's own file manifest says nothing about the output
        metas = [{k: v for k, v in m.items() if k not in ("files", "entries")} for _, m in shards]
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

        def write(tmp: Path):
            out = parts[0][:1].to_tensordict().expand(total).memmap_like(tmp / DATA)
            start = 0
            for part in parts:
                n = part.batch_size.numel()
                out[start : start + n] = part
                start += n
            for name, src in files.items():
                shutil.copyfile(src, tmp / name)
            return _full_card(card, out), out

        _write_atomically(target, write)
