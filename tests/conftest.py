from __future__ import annotations

import os

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

OBS, ACT = 3, 2

if os.environ.get("PYTEST_XDIST_WORKER"):
    # one pytest-xdist worker per core: each at one thread, and so is every process it starts
    # (two 2-thread torch processes on two cores run many times slower than one each)
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)

# .ci/run installs every optional extra (ray, robosuite, h5py, wandb) and sets this: there, a test
# skipped because one of them cannot be imported fails instead of passing silently as a skip
REQUIRE_EXTRAS = os.environ.get("TORCHRL_VFO_REQUIRE_EXTRAS") == "1"
_MISSING_EXTRA = ("could not import", "is not installed", "is an optional extra")


def missing_extra(reason: str) -> bool:
    """Whether a skip's reason says an optional dependency is missing (the skips above)."""
    return any(marker in reason for marker in _MISSING_EXTRA)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if REQUIRE_EXTRAS and report.skipped and call.excinfo is not None:
        reason = str(call.excinfo.value)
        if missing_extra(reason):
            report.outcome = "failed"
            report.longrepr = (f"TORCHRL_VFO_REQUIRE_EXTRAS=1 (every extra installed) but the test "
                               f"was skipped: {reason}")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture
def spec():
    return Bounded(-torch.ones(ACT), torch.ones(ACT), (ACT,))


def make_transitions(
    n: int,
    *,
    obs_dim: int = OBS,
    act_dim: int | None = ACT,
    reward: bool = True,
    n_expert: int = 0,
    terminated_every: int = 0,
    truncated_every: int = 0,
) -> TensorDict:
    """Random TED transitions; the first ``n_expert`` rows are flagged expert."""
    td = TensorDict(
        {
            "observation": torch.randn(n, obs_dim),
            ("next", "observation"): torch.randn(n, obs_dim),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "truncated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        batch_size=[n],
    )
    if terminated_every:
        td["next", "terminated"][::terminated_every] = True
    if truncated_every:
        td["next", "truncated"][1::truncated_every] = True
    td["next", "done"] = td["next", "terminated"] | td["next", "truncated"]
    if act_dim is not None:
        td["action"] = torch.rand(n, act_dim) * 2 - 1
    if reward:
        td["next", "reward"] = torch.randn(n, 1)
    if n_expert:
        td["is_expert"] = (torch.arange(n) < n_expert).unsqueeze(-1)
    return td


def assert_td_unchanged(before: TensorDict, after: TensorDict, new_keys=("td_error",)) -> None:
    """No entry of ``before`` changed in ``after``; the only new entries allowed are
    ``new_keys`` (a TD loss writes its priority, as TorchRL's losses do)."""
    assert set(before.keys(True, True)) <= set(after.keys(True, True))
    assert set(after.keys(True, True)) - set(before.keys(True, True)) <= set(new_keys)
    for key in before.keys(True, True):
        torch.testing.assert_close(before.get(key), after.get(key), equal_nan=True)


def assert_refuses_unstackable_batches(engine, batch: TensorDict) -> None:
    """A two-run stacked engine refuses a ``[2, B]`` batch whose runs flag different expert rows,
    one with a validity mask, and a batch that is not ``[2, B]``."""
    shifted = batch.clone()
    shifted["is_expert"][1] = shifted["is_expert"][1].roll(1, 0)
    with pytest.raises(ValueError, match="same rows"):
        engine.update(shifted)
    masked = batch.clone()
    masked["collector", "mask"] = torch.ones(*batch.batch_size, dtype=torch.bool)
    with pytest.raises(NotImplementedError, match="mask"):
        engine.update(masked)
    with pytest.raises(ValueError, match="2, B"):
        engine.update(batch[0])


@pytest.fixture(scope="session")
def tiny_experts(tmp_path_factory):
    """Untrained 16-unit 'experts' for HalfCheetah-v5 and Hopper-v5 (fast stand-ins for the
    shipped checkpoints in data-building tests)."""
    from torchrl_vfo.data import save_expert
    from torchrl_vfo.data.generation import action_spec_for
    from torchrl_vfo.envs import task_spec
    from torchrl_vfo.modules import make_tanh_normal_actor

    path = tmp_path_factory.mktemp("tiny_experts")
    for i, task in enumerate(("HalfCheetah-v5", "Hopper-v5")):
        torch.manual_seed(i)
        actor = make_tanh_normal_actor(task_spec(task).obs_dim, action_spec_for(task), (16,))
        save_expert(path, actor, {"task": task, "num_cells": [16], "return_mean": float(i)})
    return path


class _PicklePayload:
    """Creates ``marker`` when unpickled (what an attacker's pickle would do, harmlessly)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def plant_pickle(data_dir, marker) -> None:
    """Plants what an attacker would drop into a memmapped TensorDict directory: a non-tensor
    entry whose ``other.pickle`` creates ``marker`` when unpickled."""
    import json
    import pickle
    from pathlib import Path

    data_dir = Path(data_dir)
    meta = json.loads((data_dir / "meta.json").read_text())
    meta["extra"] = {"type": "NonTensorData"}
    (data_dir / "meta.json").write_text(json.dumps(meta))
    (data_dir / "extra").mkdir()
    (data_dir / "extra" / "meta.json").write_text(json.dumps(
        {"_type": "<class 'tensordict.tensorclass.NonTensorData'>", "_metadata": None, "_is_non_tensor": True}
    ))
    (data_dir / "extra" / "other.pickle").write_bytes(pickle.dumps(_PicklePayload(marker)))
