"""A stacked engine and its sampler as one job that :func:`~torchrl_vfo.trainers.fit` drives.

:class:`StackedRuns` is what the recipes train when they are given several seeds: ``K`` runs of
one algorithm on one dataset in one process (:class:`~torchrl_vfo.trainers.StackedVfOUpdater`
or a baseline's engine from :mod:`torchrl_vfo.trainers.stacked_baselines`), each with its own
batch stream (:class:`~torchrl_vfo.trainers.StackedMixtureSampler`). The checkpoint holds both,
so a killed job resumes every run where it was; each run can then be exported on its own in the
single-run checkpoint format (:meth:`StackedRuns.run_checkpoint`).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule

from torchrl_vfo.objectives.common import NonFiniteError


class StackedRuns:
    """``K`` independent runs trained together: ``update(sample())`` steps all of them.

    Args:
        engine: a stacked engine (``update([K, B] batch) -> [K] tensordict`` with a ``"failed"``
            entry, ``state_dict``, ``load_state_dict``, ``policy_action``, ``run_state_dict``,
            ``alive``, ``failures``).
        sampler: a :class:`~torchrl_vfo.trainers.StackedMixtureSampler` with one seed per run.

    Keyword Args:
        names (sequence of str, optional): a name per run, used in messages (default
            ``"run <k>"``).

    A run whose update is not finite is frozen by the engine and named in a warning; the job
    goes on with the others, and :meth:`update` raises
    :class:`~torchrl_vfo.objectives.common.NonFiniteError` only once no run is left.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.data import MixtureReplayBuffer
        >>> from torchrl_vfo.modules import make_discretized_actor, make_value_network
        >>> from torchrl_vfo.trainers import StackedMixtureSampler, StackedVfOUpdater, fit
        >>> from torchrl_vfo.trainers.multirun import StackedRuns
        >>> from torchrl_vfo.transforms import ObservationRewardTransform
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> def data(n, action):
        ...     td = TensorDict({"observation": torch.randn(n, 3), ("next", "observation"): torch.randn(n, 3),
        ...                      ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
        ...     if action:
        ...         td["action"] = torch.rand(n, 2) * 2 - 1
        ...     return td
        >>> rb = MixtureReplayBuffer(data(64, False), data(64, True), batch_size=16,
        ...                          transform=ObservationRewardTransform())
        >>> engine = StackedVfOUpdater([make_discretized_actor(3, spec, (16,)) for _ in range(2)],
        ...                            [make_value_network(3, (16,)) for _ in range(2)])
        >>> job = StackedRuns(engine, StackedMixtureSampler(rb, seeds=[0, 1]))
        >>> out = fit(job, job.sample, 3, eval_every=10)
        >>> out["step"], job.num_runs
        (3, 2)
    """

    def __init__(self, engine, sampler, *, names: Sequence[str] | None = None) -> None:
        if sampler.num_runs != engine.num_runs:
            raise ValueError(f"The sampler draws batches for {sampler.num_runs} runs and the engine "
                             f"trains {engine.num_runs}: give the sampler one seed per run.")
        self.engine = engine
        self.sampler = sampler
        self.names = list(names) if names is not None else [f"run {k}" for k in range(engine.num_runs)]
        if len(self.names) != engine.num_runs:
            raise ValueError(f"Got {len(self.names)} names for {engine.num_runs} runs.")

    @property
    def num_runs(self) -> int:
        return self.engine.num_runs

    def sample(self) -> TensorDictBase:
        return self.sampler.sample()

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        out = self.engine.update(batch)
        if not any(self.engine.alive):
            detail = "; ".join(f"{self.names[k]}: {why}" for k, why in sorted(self.engine.failures.items()))
            raise NonFiniteError(f"every run of the stacked job has failed ({detail})")
        return out

    def policy_action(self, exploration: str):
        """``obs [K, n, O] -> action [K, n, A]`` for
        :func:`~torchrl_vfo.data.evaluate_policies`."""
        def act(obs: torch.Tensor) -> torch.Tensor:
            return self.engine.policy_action(obs, exploration)

        return act

    def evaluate(self, task: str, num_episodes: int, *, seed, num_envs: int, exploration: str,
                 max_episode_steps: int | None = None) -> list[dict]:
        """Every run's :func:`~torchrl_vfo.data.evaluate_policy` summary, from one batched
        evaluation (:func:`~torchrl_vfo.data.evaluate_policies`; run ``k`` on its own
        ``num_envs`` environments, episode ``i`` seeded ``seed + i``, ``seed`` one int or one per
        run; ``max_episode_steps``: a horizon other than the task's)."""
        from torchrl_vfo.data import evaluate_policies

        return evaluate_policies(task, self.policy_action(exploration), self.num_runs, num_episodes, seed=seed,
                                 num_envs=num_envs, exploration=exploration, max_episode_steps=max_episode_steps)

    def state_dict(self) -> dict:
        return {"engine": self.engine.state_dict(), "sampler": self.sampler.state_dict(),
                "names": list(self.names)}

    def load_state_dict(self, state: dict) -> None:
        if list(state["names"]) != self.names:
            raise KeyError(f"the checkpoint holds the runs {state['names']}, this job {self.names}")
        self.engine.load_state_dict(state["engine"])
        self.sampler.load_state_dict(state["sampler"])

    def export_run(self, run: int, path, *, step: int, history: list, train_time_s: float | None = None):
        """Writes run ``run``'s :meth:`run_checkpoint` to ``path`` (atomically). A checkpoint
        there that is further on than ``step`` (that run resumed on its own and trained on) or
        that cannot be read is kept aside as ``<name>.bak-<time>``, never overwritten; one at
        ``step`` is left as it is (this job's earlier export, or a run that got there on its
        own: a finished job re-evaluated writes nothing); an earlier one is replaced."""
        import time
        from pathlib import Path

        from torchrl_vfo.checkpoint import (
            CheckpointError,
            keep_aside,
            load_checkpoint,
            save_checkpoint,
        )

        path = Path(path)
        if path.exists():
            try:
                there = int(load_checkpoint(path)["step"])
            except (CheckpointError, KeyError, TypeError, ValueError):
                there = None
            if there == int(step):
                return path
            if there is None or there > int(step):
                keep_aside(path, path.with_name(f"{path.name}.bak-{int(time.time())}"))
        return save_checkpoint(path, self.run_checkpoint(run, step=step, history=history, train_time_s=train_time_s))

    def run_checkpoint(self, run: int, *, step: int, history: list, train_time_s: float | None = None) -> dict:
        """Run ``run`` as a single-run :func:`~torchrl_vfo.trainers.fit` checkpoint (its
        updater's state, its batch stream, the step, its evaluation history and, when given,
        ``train_time_s``: the job's training time, which every run of the job shared): a
        single-run job drawing from a :class:`~torchrl_vfo.trainers.stacked.OneRunSampler`
        resumes it where the stacked run was."""
        state = {"updater": self.engine.run_state_dict(run), "sampler": self.sampler.run_state_dict(run),
                 "step": int(step), "history": list(history), "rng": torch.get_rng_state()}
        if train_time_s is not None:
            state["train_time_s"] = float(train_time_s)
        return state


def gather_runs(results: Sequence[dict]) -> dict:
    """One summary per run -> ``{name: [value of each run]}`` (the per-episode ``"returns"``
    dropped): what a stacked job's ``evaluate`` gives :func:`~torchrl_vfo.trainers.fit`.

    Examples:
        >>> from torchrl_vfo.trainers.multirun import gather_runs
        >>> gather_runs([{"return_mean": 1.0, "returns": [1.0]}, {"return_mean": 2.0, "returns": [2.0]}])
        {'return_mean': [1.0, 2.0]}
    """
    return {name: [r[name] for r in results] for name in results[0] if name != "returns"}


def run_histories(history: Sequence[dict], num_runs: int) -> list[list[dict]]:
    """A stacked job's evaluation history (per-run lists, :func:`gather_runs`) -> one history
    per run (:func:`split_runs` of every entry).

    Examples:
        >>> from torchrl_vfo.trainers.multirun import run_histories
        >>> run_histories([{"step": 5, "return_mean": [1.0, 2.0]}], 2)
        [[{'step': 5, 'return_mean': 1.0}], [{'step': 5, 'return_mean': 2.0}]]
    """
    per_entry = [split_runs(entry, num_runs) for entry in history]
    return [[entry[run] for entry in per_entry] for run in range(num_runs)]


def stack_frozen(modules: Sequence) -> TensorDictModule:
    """``K`` frozen ``TensorDictModule`` s of one architecture (e.g. the runs' pre-trained
    discriminators) as one module on ``[K, B, ...]`` inputs
    (:func:`~torchrl_vfo.trainers.stacked.stack_modules` of their networks, no gradient)."""
    from torchrl_vfo.trainers.stacked import stack_modules

    return TensorDictModule(stack_modules([m.module for m in modules]).requires_grad_(False),
                            in_keys=modules[0].in_keys, out_keys=modules[0].out_keys)


def split_runs(values: dict, num_runs: int) -> list[dict]:
    """``{name: [v_0, ..., v_K-1] or v}`` -> one ``{name: v_k}`` per run (a value that is not a
    ``K``-list is given to every run).

    Examples:
        >>> from torchrl_vfo.trainers.multirun import split_runs
        >>> split_runs({"step": 5, "return_mean": [1.0, 2.0]}, 2)
        [{'step': 5, 'return_mean': 1.0}, {'step': 5, 'return_mean': 2.0}]
    """
    out = [{} for _ in range(num_runs)]
    for name, value in values.items():
        per_run = isinstance(value, (list, tuple)) and len(value) == num_runs
        for k in range(num_runs):
            out[k][name] = value[k] if per_run else value
    return out


def seed_tag(seed, seeds=None) -> str:
    """``s0`` for one seed, ``s0-1-2`` for a stacked job's seeds (the recipes' ``${seed_tag:...}``
    in run names).

    Examples:
        >>> from torchrl_vfo.trainers.multirun import seed_tag
        >>> seed_tag(0), seed_tag(0, [3, 5])
        ('s0', 's3-5')
    """
    return f"s{seed}" if seeds is None else "s" + "-".join(str(s) for s in seeds)
