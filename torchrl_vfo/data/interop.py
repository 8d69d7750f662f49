"""Readers and writers of public offline-RL formats, to and from this package's TED datasets.

* **Minari** (``minari.load_dataset`` / ``minari.create_dataset_from_buffers``, HDF5 backend):
  :func:`read_minari`, :func:`write_minari`. TorchRL 0.15's ``MinariExperienceReplay`` returns
  all-zero data when it converts a dataset (see :mod:`torchrl_vfo._torchrl_fixes`), so
  :func:`read_minari` is the one place that reads Minari, through Minari's own API.
* **D4RL**: TorchRL's local ``D4RLExperienceReplay`` memmaps (``root/<dataset_id>``, read by
  :func:`~torchrl_vfo.data.store.read_memmap`: TorchRL's own reader would unpickle a planted
  ``other.pickle``) and D4RL's own HDF5 files (``observations``, ``actions``, ``rewards``,
  ``terminals``, ``timeouts``, ``next_observations``): :func:`read_d4rl`.
* **robomimic** HDF5 (``data/demo_<i>/obs/<key>``, ``next_obs/<key>``, ``actions``,
  ``rewards``, ``dones``): :func:`read_robomimic`, :func:`write_robomimic`.

Every reader returns a flat TED ``TensorDict`` (``observation``, ``action``, ``episode``,
``step``, ``("next", "observation" | "reward" | "terminated" | "truncated" | "done")``) with
float32 observations. :func:`import_dataset` parses a source string (``minari:<id>``,
``d4rl:<id or file>``, ``robomimic:<file>``, ``dataset:<dir>``) and caches the result as a
dataset with a card, which is how a real D4RL or Minari expert dataset becomes the expert
source of a recipe with one config change (``data.expert_source=...``).
"""
from __future__ import annotations

import hashlib
import os
import re
import warnings
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_vfo.data.store import (
    DatasetError,
    dataset_exists,
    load_dataset,
    read_memmap,
    return_stats,
    save_dataset,
)

SOURCES = ("minari", "d4rl", "robomimic", "dataset")


def ted_from_arrays(
    observations,
    actions,
    rewards,
    terminated,
    truncated,
    next_observations,
) -> TensorDict:
    """A flat TED ``TensorDict`` from per-transition arrays (numpy or torch); episodes are
    delimited by ``terminated | truncated`` and numbered from 0, with a ``step`` counter.

    Examples:
        >>> import numpy as np
        >>> from torchrl_vfo.data.interop import ted_from_arrays
        >>> o = np.arange(8, dtype=np.float32).reshape(4, 2)
        >>> td = ted_from_arrays(o, np.zeros((4, 1)), np.ones(4), [0, 0, 0, 1], [0, 1, 0, 0], o + 1)
        >>> td["episode"].tolist(), td["step"].tolist()
        ([0, 0, 1, 1], [0, 1, 0, 1])
    """
    raw = {
        "observation": observations, "action": actions, ("next", "observation"): next_observations,
        ("next", "reward"): rewards, ("next", "terminated"): terminated, ("next", "truncated"): truncated,
    }
    arrays = {k: torch.as_tensor(np.asarray(v)) for k, v in raw.items() if v is not None}
    n = arrays["observation"].shape[0]
    if n == 0:
        raise DatasetError("The source holds no transitions.")
    for key, value in arrays.items():
        if value.ndim == 0 or value.shape[0] != n:
            raise DatasetError(
                f"Entry {key!r} has {value.shape[0] if value.ndim else 0} rows, expected {n} (one per transition)."
            )
    term = arrays["next", "terminated"].bool().reshape(n, 1)
    trunc = arrays["next", "truncated"].bool().reshape(n, 1)
    done = term | trunc
    ends = done.squeeze(-1).clone()
    ends[-1] = True  # an unfinished last episode still ends with the data
    episode = torch.cat([torch.zeros(1, dtype=torch.long), ends[:-1].long().cumsum(0)])
    first = torch.cat([torch.ones(1, dtype=torch.bool), ends[:-1]])
    step = torch.arange(n) - torch.arange(n)[first][episode]
    data = {
        "observation": arrays["observation"].float(),
        "episode": episode,
        "step": step,
        ("next", "observation"): arrays["next", "observation"].float(),
        ("next", "reward"): arrays["next", "reward"].float().reshape(n, 1),
        ("next", "terminated"): term,
        ("next", "truncated"): trunc,
        ("next", "done"): done,
    }
    if "action" in arrays:
        data["action"] = arrays["action"].float().reshape(n, -1)
    return TensorDict(data, batch_size=[n])


def episode_returns(data: TensorDictBase) -> list[float]:
    """Undiscounted return of every episode (by the ``"episode"`` index)."""
    rewards = data["next", "reward"].reshape(-1).double()
    sums = torch.zeros(int(data["episode"].max()) + 1, dtype=torch.float64)
    sums.index_add_(0, data["episode"].reshape(-1), rewards)
    return sums.tolist()


# ---------------------------------------------------------------------------------------- Minari
@contextmanager
def _minari_root(root):
    if root is None:
        yield
        return
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def _require(module: str, extra: str = "interop"):
    try:
        return __import__(module)
    except ImportError as err:
        raise ImportError(f"{module} is needed here: pip install 'torchrl_vfo[{extra}]'.") from err


def write_minari(
    data: TensorDictBase,
    dataset_id: str,
    *,
    task: str,
    minari_root: str | Path | None = None,
    algorithm_name: str = "torchrl_vfo",
    author: str = "torchrl_vfo",
    author_email: str = "torchrl_vfo@users.noreply.github.com",
    description: str = "Exported from a torchrl_vfo TED dataset.",
) -> str:
    """Exports a TED dataset (with actions) as a local Minari dataset (HDF5 backend).

    Minari stores ``T + 1`` observations per episode: the episode's observations followed by
    the last next-observation. Returns the dataset id; the data lands under ``minari_root``
    (default: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``).
    """
    minari = _require("minari")
    from minari.data_collector import EpisodeBuffer

    if "action" not in data.keys():
        raise KeyError(
            "Minari datasets need actions: join the expert actions first "
            "(torchrl_vfo.data.generation.load_demos)."
        )
    buffers = []
    episodes = data["episode"]
    for e in torch.unique(episodes).tolist():
        ep = data[episodes == e]
        obs = torch.cat([ep["observation"], ep["next", "observation"][-1:]]).numpy()
        buffers.append(EpisodeBuffer(
            id=len(buffers),
            observations=obs,
            actions=ep["action"].numpy(),
            rewards=ep["next", "reward"].reshape(-1).double().numpy(),
            terminations=ep["next", "terminated"].reshape(-1).numpy(),
            truncations=ep["next", "truncated"].reshape(-1).numpy(),
        ))
    with _minari_root(minari_root):
        minari.create_dataset_from_buffers(
            dataset_id, buffers, env=task, eval_env=task, algorithm_name=algorithm_name,
            author=author, author_email=author_email, description=description, data_format="hdf5",
        )
    return dataset_id


def read_minari(dataset_id: str, *, minari_root: str | Path | None = None) -> TensorDict:
    """Reads a local Minari dataset into a TED ``TensorDict`` (never downloads)."""
    minari = _require("minari")
    with _minari_root(minari_root):
        try:
            dataset = minari.load_dataset(dataset_id, download=False)
        except Exception as err:  # noqa: BLE001 - minari raises several types for a missing id
            raise DatasetError(f"Minari dataset {dataset_id!r} cannot be loaded locally: {err}") from err
        parts = {k: [] for k in ("obs", "act", "rew", "term", "trunc", "nobs")}
        for ep in dataset.iterate_episodes():
            obs = np.asarray(ep.observations)
            if obs.ndim != 2:
                raise DatasetError(
                    f"Minari dataset {dataset_id!r}: only flat (Box) observations are supported, "
                    f"got an array of shape {obs.shape} per episode."
                )
            parts["obs"].append(obs[:-1])
            parts["nobs"].append(obs[1:])
            parts["act"].append(np.asarray(ep.actions))
            parts["rew"].append(np.asarray(ep.rewards))
            parts["term"].append(np.asarray(ep.terminations))
            parts["trunc"].append(np.asarray(ep.truncations))
    if not parts["obs"]:
        raise DatasetError(f"Minari dataset {dataset_id!r} has no episodes.")
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    # each Minari episode ends with the data even when neither flag is set
    trunc = cat["trunc"].astype(bool)
    ends = np.cumsum([len(x) for x in parts["obs"]]) - 1
    trunc[ends] |= ~cat["term"].astype(bool)[ends]
    return ted_from_arrays(cat["obs"], cat["act"], cat["rew"], cat["term"], trunc, cat["nobs"])


# ------------------------------------------------------------------------------------------ D4RL
def read_d4rl(source: str | Path, *, root: str | Path | None = None) -> TensorDict:
    """Reads D4RL data: a D4RL HDF5 file, or a TorchRL ``D4RLExperienceReplay`` local memmap
    (``source`` a dataset id under ``root`` (default: TorchRL's ``~/.cache/torchrl/d4rl``), or
    the memmap directory itself), read-only and without pickle.

    Transitions whose next state is unknown are dropped: TorchRL's converter zeroes
    ``("next", "observation")`` on done rows, and old D4RL files have no ``next_observations``
    at episode ends. On *truncated* rows that state would be bootstrapped from, so those rows
    go (:func:`import_dataset` records how many in the card). Terminated rows stay: the
    terminal convention never reads their next state (a discriminator reward would, so
    VfO-disc on such data sees ``d(0)`` there).
    """
    return _read_d4rl(source, root)[0]


def _read_d4rl(source, root) -> tuple[TensorDict, int]:
    path = Path(source)
    if path.suffix in (".hdf5", ".h5") or path.is_file():
        return _read_d4rl_hdf5(path)
    if path.is_dir() and root is None:
        directory = path
    else:
        directory = Path(root if root is not None else _torchrl_root("d4rl")) / str(source)
    if not directory.is_dir():
        raise DatasetError(f"D4RL dataset {str(source)!r} not found locally: no directory {directory}.")
    # TorchRL's D4RLExperienceReplay reads the same directory but with pickle allowed
    td = read_memmap(directory)
    dataset_id = str(source)
    for key in ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "terminated")):
        if key not in td.keys(include_nested=True):
            raise DatasetError(f"D4RL memmap {dataset_id!r} lacks the entry {key!r}.")
    trunc = td.get(("next", "truncated"), torch.zeros_like(td["next", "terminated"]))
    keep = ~(trunc.reshape(-1) & (td["next", "observation"] == 0).all(-1))
    data = ted_from_arrays(
        td["observation"], td["action"], td["next", "reward"], td["next", "terminated"], trunc,
        td["next", "observation"],
    )
    return data[keep], int((~keep).sum())


def _torchrl_root(kind: str) -> Path:
    # TorchRL's default root of its dataset classes (torchrl.data.datasets.utils._get_root_dir)
    return Path.home() / ".cache" / "torchrl" / kind


def _read_d4rl_hdf5(path: Path) -> tuple[TensorDict, int]:
    h5py = _require("h5py")
    with _open_hdf5(h5py, path, "D4RL") as f:
        missing = [k for k in ("observations", "actions", "rewards", "terminals") if k not in f]
        if missing:
            raise DatasetError(f"D4RL file {path} lacks {missing}.")
        obs = f["observations"][()]
        n = obs.shape[0]
        term = f["terminals"][()].astype(bool)
        trunc = f["timeouts"][()].astype(bool) if "timeouts" in f else np.zeros(n, bool)
        if "next_observations" in f:
            nobs = f["next_observations"][()]
            keep = np.ones(n, bool)
        else:  # old D4RL files: the next state is the next row, unknown at episode ends
            nobs = np.concatenate([obs[1:], obs[-1:]])
            keep = ~trunc
            keep[-1] = term[-1]
        data = ted_from_arrays(obs, f["actions"][()], f["rewards"][()], term, trunc, nobs)
    # episode and step indices were set before dropping, so they stay those of the source
    return data[torch.from_numpy(keep)], int((~keep).sum())


# ------------------------------------------------------------------------------------- robomimic
_DEMO_NAME = re.compile(r"demo_(\d+)")


def _open_hdf5(h5py, path: Path, what: str):
    if not path.exists():
        raise DatasetError(f"{what} file {path} does not exist.")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(f"{what} file {path} is not a readable HDF5 file ({err}).") from err


def read_robomimic(path: str | Path, *, obs_keys=None, image_keys=()) -> TensorDict:
    """Reads a robomimic-layout HDF5 file (``data/demo_<i>/obs/<key>``, ``actions``, ``rewards``,
    ``dones``, optional ``next_obs/<key>``); the low-dimensional ``obs_keys`` (default: every
    1-D key, sorted) are concatenated into ``observation``. A demo ends terminated when its last
    ``dones`` is 1, else truncated. A demo without ``next_obs`` loses its last transition, whose
    next state is unknown (with a warning), and ends truncated.

    ``image_keys`` (robomimic's ``"<camera>_image"``, e.g. ``agentview_image`` of its image
    datasets) are read as they are stored, ``uint8`` ``[N, H, W, C]``, into the entries of
    that name and ``("next", key)``: the layout of this package's image datasets
    (:func:`~torchrl_vfo.data.image_rollout.rollout_image_episodes`). None by default.

    A file that is not HDF5, has no demos, demos not named ``demo_<i>``, a demo without
    ``actions``, ``obs`` or transitions, arrays whose lengths differ from its ``actions``, or an
    image that is not ``uint8`` ``[N, H, W, C]`` of the first demo's size raises
    :class:`~torchrl_vfo.data.store.DatasetError` naming the file, the demo and the entry.

    Examples:
        >>> import pytest, tempfile, torch
        >>> _ = pytest.importorskip("h5py")
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.data.interop import read_robomimic, write_robomimic
        >>> image = torch.randint(0, 255, (4, 84, 84, 3), dtype=torch.uint8)
        >>> data = TensorDict({"observation": torch.randn(4, 3), "action": torch.zeros(4, 2),
        ...     "agentview_image": image, ("next", "agentview_image"): image.flip(0),
        ...     "episode": torch.tensor([0, 0, 1, 1]), ("next", "observation"): torch.randn(4, 3),
        ...     ("next", "reward"): torch.zeros(4, 1),
        ...     ("next", "terminated"): torch.tensor([[0], [1], [0], [1]]).bool()}, [4])
        >>> back = read_robomimic(write_robomimic(data, tempfile.mkdtemp() + "/lift.hdf5"),
        ...                       image_keys=["agentview_image"])
        >>> back["agentview_image"].dtype, torch.equal(back["next", "agentview_image"], image.flip(0))
        (torch.uint8, True)
    """
    h5py = _require("h5py")
    path = Path(path)
    with _open_hdf5(h5py, path, "robomimic") as f:
        if "data" not in f or not isinstance(f["data"], h5py.Group) or not len(f["data"]):
            raise DatasetError(f"robomimic file {path} has no demos under 'data/'.")
        odd = sorted(name for name in f["data"] if not _DEMO_NAME.fullmatch(name))
        if odd:
            raise DatasetError(
                f"robomimic file {path} has demo names {odd} under 'data/': expected demo_<i> "
                "(their number gives the order)."
            )
        demos = sorted(f["data"], key=lambda name: int(_DEMO_NAME.fullmatch(name)[1]))
        for name in demos:
            demo = f["data"][name]
            for entry in ("actions", "obs"):
                if entry not in demo:
                    raise DatasetError(f"robomimic file {path}: data/{name} has no {entry!r}.")
        keys = list(obs_keys) if obs_keys else sorted(
            k for k, v in f["data"][demos[0]]["obs"].items() if v.ndim == 2
        )
        if not keys:
            raise DatasetError(f"robomimic file {path}: data/{demos[0]}/obs has no low-dimensional key.")
        image_keys = [image_keys] if isinstance(image_keys, str) else list(image_keys)
        first = f["data"][demos[0]]["obs"]
        shared = sorted(set(keys) & set(image_keys))
        if shared:
            raise ValueError(f"{shared} are both obs_keys and image_keys: obs_keys are concatenated into "
                             "'observation', image_keys kept as images.")
        flat = [k for k in keys if k in first and first[k].ndim > 2]
        if flat:
            raise DatasetError(f"robomimic file {path}: obs keys {flat} are images "
                               f"({[list(first[k].shape[1:]) for k in flat]}), not low-dimensional observations: "
                               "read them with image_keys.")
        parts = {k: [] for k in ("obs", "act", "rew", "term", "trunc", "nobs")}
        shapes, lengths = {}, []
        for name in demos:
            demo = f["data"][name]
            parts_of_demo = _robomimic_demo(path, name, demo, keys)
            for k, v in zip(parts, parts_of_demo):
                parts[k].append(v)
            _check_robomimic_images(f"robomimic file {path}: data/{name}", demo, image_keys, len(demo["actions"]),
                                    shapes)
            lengths.append(len(parts_of_demo[0]))
        cat = {k: np.concatenate(v) for k, v in parts.items()}
        td = ted_from_arrays(cat["obs"], cat["act"], cat["rew"], cat["term"], cat["trunc"], cat["nobs"])
        # the frames straight into one array per entry (an image file's frames are gigabytes:
        # no per-demo copies concatenated)
        for key in image_keys:
            frames = {key: np.empty((len(td), *shapes[key]), np.uint8),
                      ("next", key): np.empty((len(td), *shapes[key]), np.uint8)}
            start = 0
            for name, n in zip(demos, lengths):
                demo, rows = f["data"][name], np.s_[start:start + n]
                demo["obs"][key].read_direct(frames[key], np.s_[:n], rows)
                # without next_obs the next frame is the following step's (its last transition dropped)
                source, first_row = ((demo["next_obs"][key], 0) if "next_obs" in demo else (demo["obs"][key], 1))
                source.read_direct(frames["next", key], np.s_[first_row:first_row + n], rows)
                start += n
            for entry, value in frames.items():
                td.set(entry, torch.from_numpy(value))
    return td


def _check_robomimic_images(where: str, demo, keys, t: int, shapes: dict) -> None:
    """A demo's images of ``keys`` (under ``obs`` and, when the demo has it, ``next_obs``) are
    ``uint8`` ``[t, H, W, C]``, each key of the shape it has in the first demo (``shapes``,
    filled by the first demo); read from the file's metadata, not its frames."""
    for group in ("obs", "next_obs"):
        if group == "next_obs" and group not in demo:
            continue
        for key in keys:
            if key not in demo[group]:
                raise DatasetError(f"{where} lacks the image {group}/{key} (its {group} has "
                                   f"{sorted(demo[group])}).")
            value = demo[group][key]
            if value.dtype != np.uint8 or value.ndim != 4 or len(value) != t:
                raise DatasetError(f"{where}: {group}/{key} is {value.dtype} {list(value.shape)}, expected uint8 "
                                   f"[{t}, H, W, C] (one image per action, as robomimic stores them).")
            shape = shapes.setdefault(key, tuple(value.shape[1:]))
            if tuple(value.shape[1:]) != shape:
                raise DatasetError(f"{where}: {group}/{key} has images of {list(value.shape[1:])}, the file's "
                                   f"first demo {list(shape)}: one image size per camera.")


def _robomimic_demo(path: Path, name: str, demo, keys) -> tuple:
    where = f"robomimic file {path}: data/{name}"
    actions = demo["actions"][()]
    t = len(actions) if actions.ndim else 0
    if t == 0:
        raise DatasetError(f"{where} has no transitions (empty 'actions').")

    def rows(entry: str):
        value = demo[entry][()]
        if value.ndim == 0 or len(value) != t:
            raise DatasetError(
                f"{where}: {entry} has {len(value) if value.ndim else 0} rows but 'actions' has {t}."
            )
        return value.reshape(t, -1) if value.ndim != 1 else value

    missing = [k for k in keys if k not in demo["obs"]]
    if missing:
        raise DatasetError(f"robomimic {path}:{name} lacks obs keys {missing}.")
    obs = np.concatenate([rows(f"obs/{k}").reshape(t, -1) for k in keys], -1)
    if "next_obs" in demo:
        missing = [k for k in keys if k not in demo["next_obs"]]
        if missing:
            raise DatasetError(f"robomimic {path}:{name} lacks next_obs keys {missing}.")
        nobs = np.concatenate([rows(f"next_obs/{k}").reshape(t, -1) for k in keys], -1)
    dones = rows("dones").astype(bool).reshape(-1) if "dones" in demo else np.zeros(t, bool)
    rewards = rows("rewards").reshape(-1) if "rewards" in demo else np.zeros(t)
    actions = actions.reshape(t, -1)
    if "next_obs" not in demo:
        # the last action's next observation is unknown: that transition is dropped (a made-up
        # s' = s would be a fake transition for (s, s') targets) and the demo ends truncated
        if t < 2:
            raise DatasetError(f"{where} has one step and no 'next_obs': no transition with a known next state.")
        warnings.warn(f"{where} has no 'next_obs': its last transition (next state unknown) is dropped and the "
                      "demo ends truncated.", stacklevel=3)
        obs, nobs, actions, rewards = obs[:-1], obs[1:], actions[:-1], rewards[:-1]
        t, dones = t - 1, np.zeros(t - 1, bool)
    term = np.zeros(t, bool)
    trunc = np.zeros(t, bool)
    term[-1], trunc[-1] = dones[-1], not dones[-1]
    return obs, actions, rewards, term, trunc, nobs


# robomimic's environment types (robomimic/envs/env_base.py, EnvType)
_ROBOMIMIC_ROBOSUITE_TYPE = 1
# TED bookkeeping entries, never written as observations
_TED_ENTRIES = {"action", "episode", "step", "next", "is_expert", "success"}


def write_robomimic(
    data: TensorDictBase,
    path: str | Path,
    *,
    obs_keys=None,
    env_name: str | None = None,
    env_kwargs: dict | None = None,
    card: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Writes a TED dataset as a robomimic HDF5 file, the layout of robomimic's released
    datasets (``data/demo_<i>/obs/<key>``, ``next_obs/<key>``, ``actions``, ``rewards``,
    ``dones``; attributes ``data.attrs["total"]``, ``data.attrs["env_args"]`` and
    ``demo_<i>.attrs["num_samples"]``), one demo per ``"episode"`` in episode order.

    ``obs_keys`` are the entries written under ``obs/`` (and, from ``("next", key)``, under
    ``next_obs/``). By default: robomimic's low-dimensional keys
    (:data:`~torchrl_vfo.envs.robosuite.LOW_DIM_KEYS`) when the data has them all (the
    recordings of :func:`~torchrl_vfo.envs.robosuite_demos.record_demos` do), plus any
    image entries (``"<camera>_image"``, stored ``uint8`` ``[N, H, W, C]`` as robomimic
    wants them); otherwise ``"observation"`` itself. Reading the file back with
    :func:`read_robomimic` (default keys) gives the same ``observation`` vector, since both
    concatenate in sorted order.

    ``dones`` is 1 where the next state is terminal (robomimic's ``done_mode=0``); for demos
    that end at their first success this is also robomimic's ``done_mode=2`` (the released
    files), and a demo cut by the horizon keeps ``dones=0`` at its end so that it reads back
    as truncated. ``env_args`` records ``env_name`` and ``env_kwargs`` with robomimic's
    robosuite env type.

    Args:
        data (TensorDictBase): flat TED transitions with ``"action"`` and ``"episode"``.
        path (path): the ``.hdf5`` file to write.

    Keyword Args:
        obs_keys (sequence of str, optional): the observation entries to write.
        env_name (str, optional): the robosuite env name recorded in ``env_args``.
        env_kwargs (dict, optional): the env's keyword arguments recorded in ``env_args``: the
            keywords of ``robosuite.make`` that robomimic rebuilds the env with (for this
            project's envs, :func:`~torchrl_vfo.envs.robosuite.robosuite_make_kwargs`).
        card (dict, optional): a dataset card, kept as JSON in the ``data`` group's
            ``torchrl_vfo_card`` attribute (robomimic does not read it).
        overwrite (bool): replace an existing file. Defaults to ``False``.

    Examples:
        >>> import pytest, tempfile, torch
        >>> _ = pytest.importorskip("h5py")
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.data.interop import read_robomimic, write_robomimic
        >>> obs = torch.randn(5, 3)
        >>> data = TensorDict({"observation": obs, "action": torch.zeros(5, 2),
        ...     "episode": torch.tensor([0, 0, 0, 1, 1]), ("next", "observation"): obs + 1,
        ...     ("next", "reward"): torch.zeros(5, 1),
        ...     ("next", "terminated"): torch.tensor([[0], [0], [1], [0], [0]]).bool(),
        ...     ("next", "truncated"): torch.tensor([[0], [0], [0], [0], [1]]).bool()}, [5])
        >>> path = write_robomimic(data, tempfile.mkdtemp() + "/demo.hdf5", env_name="Lift")
        >>> back = read_robomimic(path)
        >>> torch.equal(back["observation"], obs), back["next", "truncated"].reshape(-1).tolist()
        (True, [False, False, False, False, True])
    """
    import json

    h5py = _require("h5py")
    from torchrl_vfo.envs.robosuite import IMAGE_KEYS, LOW_DIM_KEYS

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists (pass overwrite=True to replace it).")
    if env_kwargs and "env_name" in env_kwargs:
        raise ValueError("env_kwargs holds 'env_name': robomimic passes env_args['env_name'] itself "
                         "(create_env(env_name=..., **env_kwargs)); give it as env_name.")
    for key in ("action", "episode", ("next", "reward"), ("next", "terminated")):
        if key not in data.keys(include_nested=True):
            raise KeyError(f"write_robomimic needs the entry {key!r} (robomimic stores actions, rewards and dones).")
    roots = [k for k in data.keys() if k not in _TED_ENTRIES]
    if obs_keys is None:
        low_dim = list(LOW_DIM_KEYS) if all(k in roots for k in LOW_DIM_KEYS) else ["observation"]
        # every camera's image (robomimic's "<camera>_image"), the default cameras first
        obs_keys = low_dim + [k for k in IMAGE_KEYS if k in roots] + sorted(
            k for k in roots if k.endswith("_image") and k not in IMAGE_KEYS)
    obs_keys = list(obs_keys)
    missing = [k for k in obs_keys if k not in roots]
    if missing:
        raise KeyError(f"write_robomimic: the data has no observation entries {missing}.")
    has_next = {k: ("next", k) in data.keys(include_nested=True) for k in obs_keys}
    episodes = data["episode"].reshape(-1)
    order = torch.unique(episodes, sorted=True).tolist()
    env_args = {"env_name": env_name or "", "type": _ROBOMIMIC_ROBOSUITE_TYPE,
                "env_kwargs": dict(env_kwargs or {})}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.incomplete-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            group = f.create_group("data")
            for i, e in enumerate(order):
                ep = data[episodes == e]
                demo = group.create_group(f"demo_{i}")
                demo.attrs["num_samples"] = len(ep)
                demo.create_dataset("actions", data=ep["action"].double().numpy())
                demo.create_dataset("rewards", data=ep["next", "reward"].reshape(-1).double().numpy())
                dones = ep["next", "terminated"].reshape(-1).to(torch.int64).numpy()
                demo.create_dataset("dones", data=dones)
                for key in obs_keys:
                    value = ep[key]
                    value = value.numpy() if value.dtype == torch.uint8 else value.double().numpy()
                    demo.create_dataset(f"obs/{key}", data=value)
                    if has_next[key]:
                        nxt = ep["next", key]
                        nxt = nxt.numpy() if nxt.dtype == torch.uint8 else nxt.double().numpy()
                        demo.create_dataset(f"next_obs/{key}", data=nxt)
            group.attrs["total"] = int(len(data))
            group.attrs["env_args"] = json.dumps(env_args)
            if card is not None:
                group.attrs["torchrl_vfo_card"] = json.dumps(card)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


# -------------------------------------------------------------------------------- import / export
def parse_source(source: str) -> tuple[str, str]:
    """``"minari:<id>"`` -> ``("minari", "<id>")``; the kind must be one of :data:`SOURCES`."""
    kind, sep, ref = str(source).partition(":")
    if not sep or kind not in SOURCES or not ref:
        raise ValueError(
            f"Unknown dataset source {source!r}: expected '<kind>:<reference>' with kind in {SOURCES}, "
            "e.g. 'minari:mujoco/halfcheetah/expert-v0' or 'd4rl:/path/halfcheetah_expert-v2.hdf5'."
        )
    return kind, ref


def read_source(source: str, **kwargs) -> tuple[TensorDict, int]:
    """Reads any supported source string into a TED ``TensorDict``; returns it with the number
    of source rows dropped (D4RL rows whose next state is unknown)."""
    kind, ref = parse_source(source)
    if kwargs.get("image_keys") and kind != "robomimic":
        raise ValueError(f"image_keys={list(kwargs['image_keys'])} with {source!r}: images are read from a "
                         "robomimic file only (the other formats store one observation vector).")
    if kind == "minari":
        return read_minari(ref, minari_root=kwargs.get("minari_root")), 0
    if kind == "d4rl":
        return _read_d4rl(ref, kwargs.get("d4rl_root"))
    if kind == "robomimic":
        return read_robomimic(ref, obs_keys=kwargs.get("obs_keys"), image_keys=kwargs.get("image_keys") or ()), 0
    return load_dataset(ref)[0].to_tensordict(), 0


def imported_path(source: str, root: str | Path, *, obs_keys=None, image_keys=()) -> Path:
    """Where :func:`import_dataset` caches ``source``: ``root/imported/<kind>_<slug>_<digest>``,
    the digest covering the source string and, for a robomimic file, the ``obs_keys`` and
    ``image_keys`` it was read with (the same file read with other keys is another dataset); a
    dataset with images ends with their :func:`~torchrl_vfo.envs.robosuite.image_tag`, as the
    image datasets this package records do.

    Examples:
        >>> from torchrl_vfo.data.interop import imported_path
        >>> imported_path("robomimic:/data/lift/low_dim.hdf5", "root").name
        'robomimic__data_lift_low_dim.hdf5_f413ae0a'
        >>> a = imported_path("robomimic:lift.hdf5", "root", obs_keys=["object", "robot0_eef_pos"])
        >>> a != imported_path("robomimic:lift.hdf5", "root")
        True
        >>> imported_path("robomimic:lift.hdf5", "root", image_keys=["agentview_image"]).name
        'robomimic_lift.hdf5_b1b7bd5b_images-agentview'
    """
    from torchrl_vfo.envs.robosuite import image_tag

    kind, ref = parse_source(source)
    image_keys = [image_keys] if isinstance(image_keys, str) else list(image_keys or ())
    for what, keys, rule in (("obs_keys", obs_keys, "observation keys are chosen for a robomimic source only"),
                             ("image_keys", image_keys, "images are read from a robomimic file only")):
        if keys and kind != "robomimic":
            raise ValueError(f"{what}={list(keys)} with {source!r}: {rule} (the other formats store one "
                             "observation vector).")
    slug = "".join(c if c.isalnum() or c in "-_." else "_" for c in ref)[-60:]
    key = str(source) if not obs_keys else f"{source}|obs_keys={','.join(obs_keys)}"
    if image_keys:  # added only with images: the low-dimensional imports keep their names
        key += f"|image_keys={','.join(image_keys)}"
    digest = hashlib.sha1(key.encode()).hexdigest()[:8]
    return Path(root) / "imported" / f"{kind}_{slug}_{digest}{image_tag(image_keys)}"


def import_dataset(source: str, root: str | Path, *, obs_dim: int | None = None,
                   image_shape: Sequence[int] | None = None, **kwargs) -> Path:
    """Imports ``source`` once into :func:`imported_path` (a dataset with a card: source,
    episodes, return statistics, dropped rows, a robomimic file's ``obs_keys`` and, with
    ``image_keys``, its cameras' ``image_keys``, ``image_size`` and ``image_shapes``) and
    returns its path; cached afterwards.

    ``obs_dim``, when given, is checked against the source's observations (e.g. a Hopper
    dataset offered for HalfCheetah fails here, with both sizes in the message), and
    ``image_shape`` (``[H, W, C]``) against every camera's frames; a source that fails is
    refused before anything is written.
    """
    obs_keys = kwargs.get("obs_keys")
    image_keys = list(kwargs.get("image_keys") or ())
    path = imported_path(source, root, obs_keys=obs_keys, image_keys=image_keys)

    def check(data) -> None:
        if obs_dim is not None and data["observation"].shape[-1] != obs_dim:
            raise DatasetError(f"{source}: observations have {data['observation'].shape[-1]} dimensions, the task "
                               f"expects {obs_dim}.")
        wrong = {k: list(data[k].shape[1:]) for k in image_keys
                 if image_shape is not None and list(data[k].shape[1:]) != list(image_shape)}
        if wrong:
            raise DatasetError(f"{source}: images {wrong}, where {list(image_shape)} are wanted (the env's cameras "
                               "render those): the demonstrations and the rollouts would not fit one encoder.")

    if not dataset_exists(path):
        data, dropped = read_source(source, **kwargs)
        check(data)
        returns = episode_returns(data)
        card = {"kind": "imported", "source": str(source), "episodes": len(returns),
                "dropped_rows": dropped, **return_stats(returns), "episode_returns": returns}
        if obs_keys:
            card["obs_keys"] = list(obs_keys)
        if image_keys:  # what an image dataset's card records (image_rollout.image_settings)
            shapes = {k: list(data[k].shape[1:]) for k in image_keys}
            sizes = {(h, w) for h, w, _ in shapes.values()}
            square = len(sizes) == 1 and len({*next(iter(sizes))}) == 1
            card.update(image_keys=image_keys, image_size=next(iter(sizes))[0] if square else None,
                        image_shapes=shapes)
        save_dataset(data, path, card, overwrite=True)
    check(load_dataset(path, check_values=False)[0])  # a cached import too
    return path


def split_paths(path: str | Path, num_episodes: int) -> dict:
    """The ``observations`` / ``actions`` paths :func:`split_expert_dataset` writes for the
    first ``num_episodes`` episodes of the dataset at ``path``."""
    group = Path(path).parent / f"{Path(path).name}_demos_n{num_episodes}"
    return {"observations": group / "observations", "actions": group / "actions"}


def split_expert_dataset(path: str | Path, num_episodes: int | None = None) -> dict:
    """Splits a full dataset (e.g. an imported expert dataset) into this package's expert-demo
    layout: ``observations`` (no action, no reward) and ``actions``, optionally keeping only the
    first ``num_episodes`` episodes. Cached beside the source (:func:`split_paths`); returns the
    two paths."""
    from torchrl_vfo.data.generation import EXPERT_KEYS, select_episodes

    path = Path(path)
    data, card = load_dataset(path, required_keys=("action",))
    available = int(data["episode"].max()) + 1
    n = available if num_episodes is None else num_episodes
    if n > available:
        raise ValueError(f"{n} expert episodes requested but {card.get('source', path)} holds {available}.")
    paths = split_paths(path, n)
    if all(dataset_exists(p) for p in paths.values()):
        return paths
    demos = select_episodes(data, n).to_tensordict()
    returns = episode_returns(demos)
    images = list(card.get("image_keys", ()))  # an import with images keeps them in the expert set
    base = {"kind": "expert", "source_policy": card.get("source", str(path)), "episodes": n,
            **{k: card[k] for k in ("obs_keys", "image_keys", "image_size", "image_shapes") if k in card},
            **return_stats(returns), "episode_returns": returns}
    keys = EXPERT_KEYS + tuple(images) + tuple(("next", k) for k in images)
    save_dataset(demos.select(*keys), paths["observations"], base, overwrite=True)
    save_dataset(demos.select("action", "episode", "step", ("next", "reward")), paths["actions"],
                 {**base, "kind": "expert_actions"}, overwrite=True)
    return paths


def source_episodes(path: str | Path, first: int, count: int) -> Path:
    """Episodes ``first`` to ``first + count - 1`` of an imported dataset, full TED (actions and
    rewards kept) beside it: the episodes of an external expert set after its first ``first``
    demonstrations, e.g. the expert half of the bimodal mixtures
    (:func:`~torchrl_vfo.data.sibench.build_bimodal`'s ``expert_rollouts``). Cached; raises
    naming the source and its episode count when it holds too few.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.data.interop import source_episodes
        >>> from torchrl_vfo.data.store import load_dataset, save_dataset
        >>> td = TensorDict({"observation": torch.zeros(6, 2), "action": torch.zeros(6, 1),
        ...                  "episode": torch.tensor([0, 0, 1, 1, 2, 2]), "step": torch.tensor([0, 1] * 3),
        ...                  ("next", "reward"): torch.arange(6.).unsqueeze(-1)}, [6])
        >>> path = save_dataset(td, tempfile.mkdtemp() + "/imported", {"source": "d4rl:x.hdf5"})
        >>> data, card = load_dataset(source_episodes(path, 1, 2), check_values=False)
        >>> data["episode"].tolist(), card["episode_returns"], card["source_policy"]
        ([0, 0, 1, 1], [5.0, 9.0], 'd4rl:x.hdf5 (episodes 1-2)')
    """
    path = Path(path)
    data, card = load_dataset(path, required_keys=("action",), check_values=False)
    available = int(data["episode"].max()) + 1
    if first + count > available:
        raise ValueError(f"{card.get('source', path)} holds {available} episodes: {count} more after its first "
                         f"{first} (the demonstrations) are needed.")
    out = path.parent / f"{path.name}_episodes_{first}-{first + count - 1}"
    if dataset_exists(out):
        return out
    part = data[(data["episode"] >= first) & (data["episode"] < first + count)].to_tensordict()
    part["episode"] -= first
    returns = episode_returns(part)
    source = card.get("source", str(path))
    out_card = {"kind": "rollouts_expert", "source_policy": f"{source} (episodes {first}-{first + count - 1})",
                "episodes": count,
                **{k: card[k] for k in ("obs_keys", "image_keys", "image_size", "image_shapes") if k in card},
                **return_stats(returns), "episode_returns": returns}
    return save_dataset(part, out, out_card, overwrite=True)


def expert_demos_from_source(
    source: str, root: str | Path, task_obs_dim: int, num_episodes: int, **kwargs
) -> dict:
    """An external expert dataset (``minari:...``, ``d4rl:...``, ``robomimic:...``,
    ``dataset:...``) as expert demonstrations in this package's layout: imported once, checked
    against the task's observation size, split into ``observations`` and ``actions``; the
    first ``num_episodes`` episodes are used. Returns the two paths
    (what :func:`~torchrl_vfo.data.generation.build_expert_demos` returns for the shipped expert).

    With ``image_keys`` (a robomimic file's cameras, robomimic's ``"<camera>_image"``) the
    expert set keeps their images, which must be the ``84x84x3`` that this package's image
    rollouts render (:data:`~torchrl_vfo.data.image_rollout.IMAGE_SIZE`, robomimic's size),
    so that the demonstrations and the ladder's rollouts feed one encoder.
    """
    from torchrl_vfo.data.image_rollout import IMAGE_SIZE

    shape = (IMAGE_SIZE, IMAGE_SIZE, 3) if kwargs.get("image_keys") else None
    path = import_dataset(source, root, obs_dim=task_obs_dim, image_shape=shape, **kwargs)
    return split_expert_dataset(path, num_episodes)
