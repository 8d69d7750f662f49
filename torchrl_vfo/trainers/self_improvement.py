"""Iterative self-improvement (Bloesch et al., 2025, Section 4.6, https://arxiv.org/abs/2507.06701).

"After learning an initial policy from a seed dataset, we collect 1,000 episodes to form a new
dataset for the next iteration (and then repeat this process in an improvement loop). We
perform 20 iterations in total and seed with data with bad but non-zero performance."

Iteration ``k`` trains any registered algorithm on the background dataset ``D_k`` (``D_0``: the
seed dataset, a SIBench rung) and the expert demonstrations (the same observations throughout),
evaluates the policy ``pi_k``, and, unless it is the last iteration, lets ``pi_k`` collect
``D_{k+1}`` through a TorchRL env pipeline (:func:`~torchrl_vfo.data.collect.collect_dataset`).
Each iteration is a resumable unit under ``run_dir/iter_<k>/``::

    data/              D_k (k >= 1): the dataset pi_{k-1} collected, with its card
    discriminator.pt   VfO-disc / SMODICE: the frozen discriminator trained on D_k
    checkpoint.pt      the training checkpoint (resumed at its step)
    evaluation.json    pi_k's evaluation

and one row of the loop's table (:class:`IterationTable`, ``iterations.csv``). Every stage is
skipped when its output exists, so a killed loop continues at the iteration, stage and step it
reached, and nothing finished is redone.

The datasets make a run directory large (~36 MB per HalfCheetah iteration of 200 episodes);
what continuing needs is small. With ``carry_dir``, the loop keeps there, after each iteration's
row, a copy of that iteration's checkpoint, evaluation and discriminator (~4.5 MB at 256 units):
the loop's *carry*. A machine that has the table and the carry but no run directory continues
the loop: the carried policy collects the next dataset again (the same episodes on a CPU with the
same kernels, other samples of the same policy elsewhere) and the loop goes on from there.
"""
from __future__ import annotations

import csv
import fcntl
import io
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torchrl._utils import logger as torchrl_logger

from torchrl_vfo.checkpoint import (
    CheckpointError,
    atomic_copy,
    atomic_write,
    exclusive_lock,
    load_checkpoint,
    remove_temporaries,
    write_json,
)
from torchrl_vfo.data.collect import COLLECTORS, collect_dataset
from torchrl_vfo.data.evaluate import evaluate_policy
from torchrl_vfo.data.rollout import _EXPLORATION
from torchrl_vfo.data.sibench import is_success_task, return_decimals
from torchrl_vfo.data.store import DatasetError, dataset_exists, load_dataset
from torchrl_vfo.trainers.algorithms import algorithm_spec, make_sampler
from torchrl_vfo.trainers.vfo import fit, pretrained_discriminator

# how iteration k's networks start: fresh weights (the paper's SIBench proxy, see
# SelfImprovementLoop) or the weights iteration k-1 ended with
INITS = ("scratch", "previous")
ITERATION_COLUMNS = (
    "task", "algorithm", "seed", "iteration", "dataset_return", "dataset_return_std", "policy_return_mean",
    "policy_return_std", "updates", "episodes", "eval_episodes", "expert_return", "seed_data", "init",
    # the start that finished the iteration plus the training time of the starts it resumed
    # (kept in the checkpoint; fit's resumed_time_s)
    "wall_time_s",
)
ITERATION_KEY = ("task", "algorithm", "seed", "seed_data", "init", "iteration")


class IterationTable:
    """The loop's table (``iterations.csv``): one row per finished iteration, appended
    atomically (the whole file rewritten to a temporary file and renamed, under an exclusive
    ``flock``, so that parallel loops can share one table and a killed writer never leaves half
    a row), and never twice (a row whose :data:`ITERATION_KEY` is there is not appended again).

    Examples:
        >>> import tempfile
        >>> from torchrl_vfo.trainers.self_improvement import IterationTable
        >>> table = IterationTable(tempfile.mkdtemp() + "/iterations.csv")
        >>> row = {"task": "Hopper-v5", "algorithm": "bc", "seed": 0, "seed_data": "bc1", "init": "scratch",
        ...        "iteration": 0, "policy_return_mean": 12.5}
        >>> table.append(row), table.append(row), len(table.rows())
        (True, False, 1)
        >>> table.rows()[0]["policy_return_mean"]
        12.5
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)

    @staticmethod
    def key(row: dict) -> tuple:
        def norm(v):
            try:
                return f"{float(v):.6g}"
            except (TypeError, ValueError):
                return str(v)

        return tuple(norm(row.get(k)) for k in ITERATION_KEY)

    def rows(self) -> list[dict]:
        """Every row; numeric columns as floats."""
        if not self.path.exists():
            return []
        with self.path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        for row in rows:
            for k, v in row.items():
                if k not in ("task", "algorithm", "seed_data", "init") and v not in ("", None):
                    try:
                        row[k] = float(v)
                    except ValueError:
                        pass
        return rows

    def has(self, row: dict) -> bool:
        key = self.key(row)
        return any(self.key(r) == key for r in self.rows())

    def append(self, row: dict) -> bool:
        """Appends ``row``; ``False`` (nothing written) when its iteration is already there."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path.with_suffix(".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if self.has(row):
                return False
            old = self.path.read_text() if self.path.exists() else ""
            out = io.StringIO()
            writer = csv.DictWriter(out, fieldnames=ITERATION_COLUMNS, extrasaction="ignore")
            if not old:
                writer.writeheader()
            writer.writerow({k: row.get(k, "") for k in ITERATION_COLUMNS})
            text = old + out.getvalue()
            atomic_write(self.path, lambda tmp: tmp.write_text(text))
        return True


@dataclass
class SelfImprovementLoop:
    """The self-improvement loop of one (task, algorithm, seed).

    The paper's choices are the defaults: 20 iterations of 1000 collected episodes (Section
    5.3), 1M updates per iteration (Appendix A, "All algorithms are trained for 1e6 learning
    steps"), and ``init="scratch"``: the paper does not say that an iteration starts from the
    previous one's weights, and it reads its self-improvement curves against SIBench, where
    every run starts from fresh weights on a fixed dataset ("for Hopper VfO-bin converges
    roughly where the zero-crossing of the performance lies in SIBench"): that correspondence
    holds when iteration ``k`` *is* a SIBench run on ``D_k``. ``init="previous"`` starts from
    the weights (and optimiser state) iteration ``k-1`` ended with. Iteration ``k`` trains on
    ``D_k`` alone ("a new dataset for the next iteration"), not on the union of the datasets.

    Args:
        task (str): the locomotion or robosuite task (a robosuite task's returns are successes).
        algorithm (str): a registered algorithm (:data:`~torchrl_vfo.trainers.algorithms.ALGORITHMS`).
        seed (int): the run's seed (initial weights, batches, episode seeds).
        expert (dict): ``{"observations": path, "actions": path}`` of the expert demonstrations
            (the actions only for algorithms with privileged expert actions).
        seed_dataset (path): ``D_0``, e.g. a SIBench rung.
        run_dir (path): the loop's directory.
        build (callable): ``build() -> (updater, actor)`` with fresh weights (drawn from the torch
            generator, which the loop seeds per iteration), e.g. a partial of
            :func:`~torchrl_vfo.trainers.algorithms.build_algorithm`.

    Keyword Args:
        make_discriminator (callable, optional): ``() -> TensorDictModule``, a fresh state
            discriminator, for the algorithms whose reward is one (VfO-disc, SMODICE).
        table (path): the table rows go to. Defaults to ``run_dir.parent / "iterations.csv"``.
        stop_after (int, optional): stop once this iteration is finished (the loop resumes from
            there when run again with ``stop_after=None``).
        carry_dir (path, optional): where the loop's carry goes (``carry_dir/<run_dir name>/``: the
            last finished iteration's checkpoint, evaluation and discriminator; removed once the
            loop has finished its last iteration), so that the loop continues on a machine without
            its run directory.
        settings (dict, optional): the settings that define the loop's results beyond its table
            key (networks, losses, episodes, updates, data, exploration...), JSON-serialisable.
            The first run records them beside the table (``<table dir>/loops/<run_dir name>.json``,
            which travels with the table); a later run of the same loop with other settings is
            refused, naming them, instead of mixing its iterations with the recorded ones, and so
            is a loop whose rows are in the table without a record. ``iterations`` is not one of
            them: a loop can be extended.
        exploration (str): how each iteration's policy is evaluated; ``collect_exploration``:
            how it collects the next dataset (both ``"random"``, the paper's stochastic policy).
        Everything else: see the attributes.

    Examples:
        >>> from torchrl_vfo.trainers.self_improvement import SelfImprovementLoop
        >>> loop = SelfImprovementLoop("Hopper-v5", "gail", 0, {}, "missing", "run", build=None)
        >>> loop.check()
        Traceback (most recent call last):
        ...
        ValueError: Unknown algorithm 'gail': expected one of vfo_bin, vfo_disc, awr, bc, bco, smodice, dilo, sqil.
    """

    task: str
    algorithm: str
    seed: int
    expert: dict
    seed_dataset: str | Path
    run_dir: str | Path
    build: Callable | None
    iterations: int = 20
    episodes: int = 1000
    updates: int = 1_000_000
    init: str = "scratch"
    alpha: float | None = None
    batch_size: int = 256
    make_discriminator: Callable | None = None
    discriminator_steps: int = 10_000
    lr: float = 3e-4
    checkpoint_every: int = 5_000
    eval_episodes: int = 100
    eval_num_envs: int = 16
    eval_seed: int = 2_000_000
    exploration: str = "random"
    collect_exploration: str = "random"
    collector: str = "rollout"
    collect_num_envs: int = 16
    chunk_episodes: int = 100
    collect_kwargs: dict = field(default_factory=dict)
    seed_data_name: str | None = None
    table: str | Path | None = None
    stop_after: int | None = None
    carry_dir: str | Path | None = None
    settings: dict | None = None

    def __post_init__(self):
        self.run_dir = Path(self.run_dir)
        self.seed_dataset = Path(self.seed_dataset)
        self.table = IterationTable(self.table if self.table is not None else self.run_dir.parent / "iterations.csv")
        if self.seed_data_name is None:
            self.seed_data_name = self.seed_dataset.name
        if self.carry_dir is not None:
            self.carry_dir = Path(self.carry_dir)

    # ------------------------------------------------------------------ layout
    def iteration_dir(self, k: int) -> Path:
        return self.run_dir / f"iter_{k:03d}"

    def dataset_path(self, k: int) -> Path:
        """``D_k``: the seed dataset for ``k = 0``, else what ``pi_{k-1}`` collected."""
        return self.seed_dataset if k == 0 else self.iteration_dir(k) / "data"

    def row_of(self, k: int) -> dict:
        return {"task": self.task, "algorithm": self.algorithm, "seed": self.seed, "seed_data": self.seed_data_name,
                "init": self.init, "iteration": k}

    def done(self, k: int) -> bool:
        """Iteration ``k`` is finished: its row is in the table and, unless it is the last, ``D_{k+1}``
        is complete or iteration ``k + 1`` has its row too (its dataset may have stayed on another
        machine)."""
        if not self.table.has(self.row_of(k)):
            return False
        return (k + 1 >= self.iterations or dataset_exists(self.dataset_path(k + 1))
                or self.table.has(self.row_of(k + 1)))

    CARRIED = ("checkpoint.pt", "evaluation.json", "discriminator.pt")

    def loop_carry(self) -> Path:
        """This loop's carry: ``carry_dir/<run_dir name>/``."""
        return self.carry_dir / self.run_dir.name

    def carry_path(self, k: int) -> Path:
        return self.loop_carry() / f"iter_{k:03d}"

    def settings_path(self) -> Path:
        """The record of the loop's settings, beside its table."""
        return self.table.path.parent / "loops" / f"{self.run_dir.name}.json"

    def _check_settings(self) -> None:
        if self.settings is None:
            return
        if not self.settings_path().exists():
            # rows without a record: nothing says what they were run with, so mixing is refused too
            mine = self.table.key(self.row_of(0))
            rows = [r for r in self.table.rows() if self.table.key({**r, "iteration": 0}) == mine]
            if rows:
                raise ValueError(
                    f"The {self.algorithm} seed {self.seed} loop has {len(rows)} row(s) in {self.table.path} but no "
                    f"record of the settings they were run with ({self.settings_path()}). Write that record (the "
                    f"JSON of these settings: {json.dumps(self.settings, sort_keys=True)}, changed where the rows' "
                    "run differed), or remove the loop's rows and run directory to run it again.")
            return
        recorded = load_json(self.settings_path())
        mine = json.loads(json.dumps(self.settings))
        differ = sorted(k for k in set(recorded) | set(mine) if recorded.get(k) != mine.get(k))
        if differ:
            detail = "; ".join(f"{k}: {recorded.get(k)!r} there, {mine.get(k)!r} here" for k in differ)
            raise ValueError(
                f"The {self.algorithm} seed {self.seed} loop in {self.table.path} was run with other settings "
                f"({detail}; recorded in {self.settings_path()}). Run these settings into another results "
                "directory, remove that loop's rows, record and run directory to run it again, or write these "
                "settings into the record to go on with them (the finished iterations keep theirs).")

    def _record_settings(self) -> None:
        if self.settings is not None and not self.settings_path().exists():
            text = json.dumps(self.settings, indent=1, sort_keys=True)
            atomic_write(self.settings_path(), lambda tmp: tmp.write_text(text))

    # ------------------------------------------------------------------ checks
    def check(self) -> None:
        """Every setting and every file the loop would read, checked before any work: raises
        ``ValueError`` (settings), :class:`~torchrl_vfo.data.store.DatasetError` (a missing or
        corrupt dataset) or :class:`~torchrl_vfo.checkpoint.CheckpointError` (a corrupt iteration
        checkpoint, naming it)."""
        spec = algorithm_spec(self.algorithm)
        for name in ("iterations", "episodes", "updates", "batch_size", "checkpoint_every", "eval_episodes",
                     "eval_num_envs", "collect_num_envs", "chunk_episodes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r}: expected an integer >= 1.")
        if self.init not in INITS:
            raise ValueError(f"init={self.init!r}: expected one of {', '.join(INITS)}.")
        for name in ("exploration", "collect_exploration"):
            if getattr(self, name) not in _EXPLORATION:
                raise ValueError(f"{name}={getattr(self, name)!r}: expected one of {', '.join(_EXPLORATION)}.")
        if self.collector not in COLLECTORS:
            raise ValueError(f"collector={self.collector!r}: expected one of {', '.join(COLLECTORS)}.")
        if self.stop_after is not None and not 0 <= self.stop_after:
            raise ValueError(f"stop_after={self.stop_after!r}: expected an iteration >= 0, or None.")
        if spec.reward in ("disc", "log_ratio") and self.make_discriminator is None:
            raise ValueError(f"{spec.label} needs make_discriminator (its reward is a discriminator's).")
        if not dataset_exists(self.seed_dataset):
            raise DatasetError(f"The seed dataset {self.seed_dataset} does not exist (build it with recipes/sibench.py).")
        load_dataset(self.seed_dataset, check_values=False, required_keys=("action", ("next", "reward")))
        needed = ["observations"] + (["actions"] if spec.expert_actions else [])
        for name in needed:
            if name not in self.expert or not dataset_exists(self.expert[name]):
                raise DatasetError(f"The expert {name} dataset {self.expert.get(name)} does not exist.")
        for k in range(self.iterations):
            for name in ("checkpoint.pt", "discriminator.pt"):
                path = self.iteration_dir(k) / name
                if path.exists():
                    state = load_checkpoint(path)  # CheckpointError names a corrupt one
                    if name == "checkpoint.pt" and not {"updater", "step"} <= set(state):
                        raise CheckpointError(f"Checkpoint {path} is not a training checkpoint (no updater/step).")
            if (self.iteration_dir(k) / "evaluation.json").exists():
                load_json(self.iteration_dir(k) / "evaluation.json")
            if k > 0 and dataset_exists(self.dataset_path(k)):
                load_dataset(self.dataset_path(k), check_values=False)
        self._check_settings()

    # ------------------------------------------------------------------ the loop
    def run(self) -> list[dict]:
        """Runs (or resumes) the loop; returns its rows of the table, in iteration order."""
        self.check()
        with exclusive_lock(self.run_dir, what="self-improvement run directory"):
            remove_temporaries(self.run_dir)
            self._check_settings()  # again under the lock: another run may have recorded its settings since
            self._record_settings()
            # a loop whose every iteration is in the table is finished, run directory or not (the
            # table travels with the results; the datasets and checkpoints may not)
            finished = all(self.table.has(self.row_of(k)) for k in range(self.iterations))
            if not finished:
                self._restore_carry()
            for k in range(self.iterations):
                if finished:
                    break
                if not self.done(k):
                    self._refuse_a_lost_iteration(k)
                    self._iteration(k)
                if self.stop_after is not None and k >= self.stop_after:
                    break
            if self.carry_dir is not None and self.carry_path(self.iterations - 1).is_dir() and all(
                    self.table.has(self.row_of(k)) for k in range(self.iterations)):
                # finished at its last iteration: the table says all. A carry of a later iteration
                # (a longer loop run here with fewer iterations) is kept
                shutil.rmtree(self.loop_carry(), ignore_errors=True)
        mine = {self.table.key(self.row_of(k)) for k in range(self.iterations)}
        rows = [r for r in self.table.rows() if self.table.key(r) in mine]
        return sorted(rows, key=lambda r: r["iteration"])

    def _refuse_a_lost_iteration(self, k: int) -> None:
        """Iteration ``k`` is in the table but the files that continuing from it needs are gone
        (its checkpoint and evaluation: another machine, or a deleted run directory). Training it
        again would give another policy than the one the table reports, and the loop would go on
        from that one: refused, naming what to do."""
        it_dir = self.iteration_dir(k)
        # the evaluation can be redone from the checkpoint; the policy and its reward cannot
        needed = ["checkpoint.pt"] + (["discriminator.pt"] if algorithm_spec(self.algorithm).reward in (
            "disc", "log_ratio") else [])
        missing = [name for name in needed if not (it_dir / name).exists()]
        if self.table.has(self.row_of(k)) and missing:
            raise CheckpointError(
                f"{self.table.path} holds iteration {k} of the {self.algorithm} seed {self.seed} loop, but "
                f"{it_dir} lacks its {' and '.join(missing)} (and the data of iteration {k + 1}), so the loop "
                "cannot continue from the policy the table reports. Bring its run directory or its carry "
                "(carry_dir), or remove this loop's rows from the table to run it again.")

    def _write_carry(self, k: int) -> None:
        """Iteration ``k``'s checkpoint, evaluation and discriminator copied (atomically) to the
        carry. Called before the iteration's row is appended, so that no kill leaves a table
        ahead of its carry (:meth:`_restore_carry` skips a carry ahead of the table)."""
        if self.carry_dir is None:
            return
        for name in self.CARRIED:
            src = self.iteration_dir(k) / name
            if src.exists():
                atomic_copy(src, self.carry_path(k) / name)

    def _prune_carry(self, k: int) -> None:
        """The carries of iterations other than ``k`` removed (once ``k`` is in the table)."""
        if self.carry_dir is None:
            return
        for old in self.loop_carry().glob("iter_*"):
            if old.name != self.carry_path(k).name:
                shutil.rmtree(old, ignore_errors=True)

    def _restore_carry(self) -> None:
        """The carried iteration copied into a run directory that lacks it (another machine). A
        carry whose iteration is not in the table (the table is older than the carry) is left
        unused, with a warning: the table is what says which policy the loop reports."""
        if self.carry_dir is None or not self.loop_carry().is_dir():
            return
        for carried in sorted(self.loop_carry().glob("iter_*")):
            k = int(carried.name.split("_")[1])
            if not self.table.has(self.row_of(k)):
                torchrl_logger.warning(f"{carried} is not in {self.table.path}: not used.")
                continue
            target = self.iteration_dir(k)
            if (target / "checkpoint.pt").exists() and (target / "evaluation.json").exists():
                continue
            for name in self.CARRIED:
                if (carried / name).exists():
                    load_checkpoint(carried / name) if name.endswith(".pt") else load_json(carried / name)
                    atomic_copy(carried / name, target / name)
            torchrl_logger.info(f"{self.run_dir.name}: iteration {k} restored from {carried}.")

    def _data(self, k: int):
        background, card = load_dataset(self.dataset_path(k), required_keys=("action",))
        return background, card

    def _iteration(self, k: int) -> None:
        t0 = time.time()
        spec = algorithm_spec(self.algorithm)
        it_dir = self.iteration_dir(k)
        it_dir.mkdir(parents=True, exist_ok=True)
        remove_temporaries(it_dir)
        if self.table.has(self.row_of(k)) and (it_dir / "evaluation.json").exists():
            # trained, evaluated and in the table (a kill during collection, or a carried iteration
            # whose D_k stayed elsewhere): only D_{k+1} is missing
            return self._collect_only(k)
        expert, expert_card = load_dataset(self.expert["observations"])
        actions = load_dataset(self.expert["actions"])[0] if spec.expert_actions else None
        background, card = self._data(k)
        torch.manual_seed(self.seed + 7919 * k)  # iteration k's initial weights and batches
        updater, actor = self.build()
        checkpoint = it_dir / "checkpoint.pt"
        if self.init == "previous" and k > 0 and not checkpoint.exists():
            updater.load_state_dict(load_checkpoint(self.iteration_dir(k - 1) / "checkpoint.pt")["updater"])
            # the weights and optimiser continue; the schedule starts again (BCO refits its
            # inverse model on D_k before training the policy)
            if hasattr(updater, "step_count"):
                updater.step_count = 0
        discriminator = None
        if spec.reward in ("disc", "log_ratio"):
            discriminator = self.make_discriminator()
            plain = make_sampler(algorithm_spec("vfo_disc"), expert, background, alpha=0.5, batch_size=self.batch_size)
            pretrained_discriminator(discriminator, it_dir / "discriminator.pt", plain.sample,
                                     self.discriminator_steps, lr=self.lr)
            # training the discriminator draws from the generator and loading a trained one does
            # not: reseed, so that a loop resumed after it trains on the same batches
            torch.manual_seed(self.seed + 7919 * k + 1)
        rb = make_sampler(spec, expert, background, alpha=self.alpha, batch_size=self.batch_size,
                          expert_actions=actions, discriminator=discriminator,
                          success_terminations=is_success_task(self.task))
        result = fit(updater, rb.sample, self.updates, checkpoint_path=checkpoint,
                     checkpoint_every=self.checkpoint_every, eval_every=self.updates,
                     desc=f"{spec.label} {self.task} s{self.seed} iteration {k}")
        evaluation_file = it_dir / "evaluation.json"
        if evaluation_file.exists():
            evaluation = load_json(evaluation_file)
        else:
            evaluation = evaluate_policy(self.task, actor, self.eval_episodes, seed=self.eval_seed,
                                         num_envs=self.eval_num_envs, exploration=self.exploration)
            evaluation.update(iteration=k, updates=result["step"], updates_per_s=result["updates_per_s"])
            write_json(evaluation_file, evaluation)
        row = {**self.row_of(k), "dataset_return": card["return_mean"], "dataset_return_std": card["return_std"],
               "policy_return_mean": evaluation["return_mean"], "policy_return_std": evaluation["return_std"],
               "updates": result["step"], "episodes": card["episodes"], "eval_episodes": evaluation["num_episodes"],
               "expert_return": expert_card.get("return_mean"),
               "wall_time_s": round(time.time() - t0 + result["resumed_time_s"], 1)}
        self._write_carry(k)
        if self.table.append(row):
            d = return_decimals(self.task)
            torchrl_logger.info(f"{spec.label} {self.task} seed {self.seed} iteration {k}: policy "
                                f"{row['policy_return_mean']:.{d}f} ± {row['policy_return_std']:.{d}f} "
                                f"(data {row['dataset_return']:.{d}f})")
        self._prune_carry(k)
        self._collect(k, actor, discriminator)

    def _collect_only(self, k: int) -> None:
        """``D_{k+1}`` collected by iteration ``k``'s policy as its checkpoint holds it."""
        spec = algorithm_spec(self.algorithm)
        checkpoint = self.iteration_dir(k) / "checkpoint.pt"
        if not checkpoint.exists():
            raise CheckpointError(f"{checkpoint} is missing: iteration {k}'s policy cannot collect D_{k + 1}.")
        torch.manual_seed(self.seed + 7919 * k)
        updater, actor = self.build()
        updater.load_state_dict(load_checkpoint(checkpoint)["updater"])
        discriminator = None
        if spec.reward in ("disc", "log_ratio"):
            path = self.iteration_dir(k) / "discriminator.pt"
            if not path.exists():
                raise CheckpointError(f"{path} is missing: the reward of D_{k + 1} needs iteration {k}'s discriminator.")
            discriminator = self.make_discriminator()
            pretrained_discriminator(discriminator, path, None, self.discriminator_steps, lr=self.lr)
        self._write_carry(k)
        self._prune_carry(k)
        self._collect(k, actor, discriminator)

    def _collect(self, k: int, actor, discriminator) -> None:
        spec = algorithm_spec(self.algorithm)
        if k + 1 < self.iterations:
            transform = None
            if discriminator is not None:
                from torchrl_vfo.transforms import ObservationRewardTransform

                form = "probability" if spec.reward == "disc" else "log_ratio"
                transform = ObservationRewardTransform(discriminator, disc_reward=form)
            collect_dataset(
                self.dataset_path(k + 1), self.task, actor, self.episodes,
                card={"source_policy": f"{spec.label} iteration {k} (seed {self.seed}, init {self.init})",
                      "iteration": k + 1, "algorithm": self.algorithm, "run_seed": self.seed,
                      "seed_data": self.seed_data_name},
                seed=self.seed * 1_000_003 + 104_729 * (k + 1), collector=self.collector,
                exploration=self.collect_exploration, num_envs=self.collect_num_envs, chunk_episodes=self.chunk_episodes,
                reward_transform=transform, desc=f"collect D_{k + 1}", **self.collect_kwargs,
            )


def load_json(path: str | Path) -> dict:
    """A JSON file this loop wrote; a corrupt one raises :class:`~torchrl_vfo.checkpoint.CheckpointError`."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{path} is corrupt ({err}); delete it to evaluate the iteration again.") from err


def _by_loop(rows: list[dict]) -> dict[tuple, dict[int, dict[int, dict]]]:
    """A table's rows as ``{(task, algorithm, seed data, init): {seed: {iteration: row}}}``."""
    groups: dict[tuple, dict[int, dict[int, dict]]] = {}
    for r in rows:
        key = (r["task"], r["algorithm"], r.get("seed_data", ""), r.get("init", ""))
        groups.setdefault(key, {}).setdefault(int(float(r["seed"])), {})[int(float(r["iteration"]))] = r
    return groups


def summarize_iterations(rows: list[dict]) -> list[dict]:
    """What a self-improvement table says per (task, algorithm, seed data, init): the seed
    data's return, the SIBench improvement at the seed rung (iteration 0's policy return minus
    ``D_0``'s: the paper's proxy, since iteration 0 is a SIBench run on ``D_0``), and the
    self-improvement (the last iteration's policy return minus ``D_0``'s), each as the mean and
    standard error over seeds, with the best iteration's mean.

    ``last`` is the last iteration every seed of the group has finished, so a loop still running
    never mixes iterations; ``seeds`` counts the seeds that reached it.

    Examples:
        >>> from torchrl_vfo.trainers.self_improvement import summarize_iterations
        >>> rows = [{"task": "Hopper-v5", "algorithm": "bc", "seed": s, "seed_data": "bc1", "init": "scratch",
        ...          "iteration": k, "dataset_return": 100.0 if k == 0 else 0.0,
        ...          "policy_return_mean": 100.0 + 10 * k + s}
        ...         for s in (0, 1) for k in (0, 1, 2)]
        >>> out = summarize_iterations(rows)[0]
        >>> out["last"], out["seeds"], out["improvement_mean"], out["proxy_mean"]
        (2, 2, 20.5, 0.5)
        >>> round(out["improvement_se"], 3)
        0.5
    """
    import math

    groups = _by_loop(rows)

    def mean_se(values):
        n = len(values)
        mean = sum(values) / n
        if n < 2:
            return mean, float("nan")
        var = sum((v - mean) ** 2 for v in values) / (n - 1)
        return mean, math.sqrt(var / n)

    out = []
    for (task, algorithm, seed_data, init), seeds in sorted(groups.items()):
        seeds = {s: its for s, its in seeds.items() if 0 in its}  # a seed without iteration 0 has no D_0
        if not seeds:
            continue
        last = min(max(its) for its in seeds.values())
        done = {s: its for s, its in seeds.items() if all(k in its for k in range(last + 1))}
        if not done:
            continue
        data = [float(its[0]["dataset_return"]) for its in done.values()]
        proxy = [float(its[0]["policy_return_mean"]) - d for its, d in zip(done.values(), data)]
        gain = [float(its[last]["policy_return_mean"]) - d for its, d in zip(done.values(), data)]
        by_iteration = [sum(float(its[k]["policy_return_mean"]) for its in done.values()) / len(done)
                        for k in range(last + 1)]
        best = max(range(last + 1), key=by_iteration.__getitem__)
        row = {"task": task, "algorithm": algorithm, "seed_data": seed_data, "init": init, "seeds": len(done),
               "last": last, "seed_data_return": sum(data) / len(data), "best_iteration": best,
               "best_return": by_iteration[best], "last_return": by_iteration[last]}
        row["proxy_mean"], row["proxy_se"] = mean_se(proxy)
        row["improvement_mean"], row["improvement_se"] = mean_se(gain)
        out.append(row)
    return out




def self_improvement_curves(rows: list[dict]) -> list[dict]:
    """The curves of a self-improvement table (the rows of :class:`IterationTable`), one per
    loop: ``task``, ``algorithm``, ``seed_data`` and ``init`` (blank where the rows lack them),
    its ``seeds`` (those holding every iteration from 0 to the loop's furthest, so that every
    point averages the same seeds), ``iterations`` (0 to the furthest), the ``mean`` and ``std``
    (over seeds, ``ddof=0``) of their policy returns, and ``running``: each other seed's
    ``{iteration: policy return}`` (a seed still under way, or one missing an iteration's row).

    Examples:
        >>> from torchrl_vfo.trainers.self_improvement import self_improvement_curves
        >>> rows = [{"task": "Hopper-v5", "algorithm": "bc", "seed": s, "iteration": k, "policy_return_mean": 10.0 * k + s}
        ...         for s, last in ((0, 2), (1, 2), (2, 0)) for k in range(last + 1)]
        >>> (curve,) = self_improvement_curves(rows)
        >>> curve["seeds"], curve["iterations"], curve["mean"], curve["running"]
        ([0, 1], [0, 1, 2], [0.5, 10.5, 20.5], [{0: 2.0}])
    """
    import math

    out = []
    for (task, algorithm, seed_data, init), by_seed in sorted(_by_loop(rows).items()):
        returns = {s: {k: float(r["policy_return_mean"]) for k, r in its.items()} for s, its in by_seed.items()}
        iterations = list(range(max(max(its) for its in returns.values()) + 1))
        complete = sorted(s for s, its in returns.items() if all(k in its for k in iterations))
        columns = [[returns[s][k] for s in complete] for k in iterations] if complete else []
        mean = [sum(c) / len(c) for c in columns]
        std = [math.sqrt(sum((v - m) ** 2 for v in c) / len(c)) for c, m in zip(columns, mean)]  # over seeds, ddof 0
        out.append({"task": task, "algorithm": algorithm, "seed_data": seed_data, "init": init, "seeds": complete,
                    "iterations": iterations, "mean": mean, "std": std,
                    "running": [returns[s] for s in sorted(returns) if s not in complete]})
    return out


__all__ = ["INITS", "ITERATION_COLUMNS", "IterationTable", "SelfImprovementLoop", "self_improvement_curves", "summarize_iterations"]
