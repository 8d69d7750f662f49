"""The VfO update (Algorithm 1) assembled from the loss modules, and an offline training loop."""
from __future__ import annotations

import contextlib
import copy
import math
import time
from collections.abc import Callable
from pathlib import Path

import torch
import tqdm
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import logger as torchrl_logger

from torchrl_vfo._torchrl_fixes import PeriodicHardUpdate
from torchrl_vfo.checkpoint import CheckpointError, keep_aside, load_checkpoint, save_checkpoint
from torchrl_vfo.objectives import AWRPolicyLoss, StateValueTDLoss
from torchrl_vfo.objectives.common import row_means
from torchrl_vfo.threads import poll_threads
from torchrl_vfo.trainers.averaging import ActorWeightAverage
from torchrl_vfo.trainers.finite import FiniteCheck, NonFiniteError

OPTIMIZERS = ("fused", "foreach", "for-loop")
# torch.optim.Adam's keyword arguments for each implementation
ADAM_FLAGS = {"fused": {"fused": True}, "foreach": {"foreach": True}, "for-loop": {"foreach": False}}


def make_adam(params, *, lr: float, weight_decay: float = 0.0, optimizer: str = "fused") -> torch.optim.Optimizer:
    """Adam (AdamW with ``weight_decay > 0``) over ``params`` in one of its implementations:
    ``"fused"`` (one kernel per step for all tensors), ``"foreach"`` (one op per kind of
    update over all tensors) or ``"for-loop"`` (ops per tensor; what ``torch.optim.Adam`` picks
    by default on a CPU). The three give the same update up to float rounding.

    Examples:
        >>> import torch
        >>> from torchrl_vfo.trainers.vfo import make_adam
        >>> opt = make_adam(torch.nn.Linear(3, 2).parameters(), lr=1e-3)
        >>> type(opt).__name__, opt.defaults["fused"]
        ('Adam', True)
    """
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer={optimizer!r}: expected one of {', '.join(map(repr, OPTIMIZERS))}.")
    opt = torch.optim.AdamW if weight_decay > 0 else torch.optim.Adam
    return opt(params, lr=lr, weight_decay=float(weight_decay), **ADAM_FLAGS[optimizer])


class VfOUpdater:
    r"""One step of Algorithm 1 of https://arxiv.org/abs/2507.06701 (Bloesch et al., 2025).

    Both losses are computed with the parameters of step ``k-1``, then the value and policy take
    one Adam step each, then :class:`~torchrl.objectives.HardUpdate` counts the step (the
    target value network is refreshed every ``target_update_interval`` steps; it is the
    :class:`~torchrl_vfo._torchrl_fixes.PeriodicHardUpdate` subclass, which does not walk the
    parameters on the steps that do not copy). A NaN or infinite loss or gradient raises
    :class:`~torchrl_vfo.trainers.finite.NonFiniteError` naming it, before either network steps.

    Args:
        actor: a TorchRL probabilistic actor.
        value_network: ``v(s)`` (shared by both losses).

    Keyword Args:
        gamma, temperature, max_weight, weight_normalization, terminal_bootstrap: see
            :class:`~torchrl_vfo.objectives.AWRPolicyLoss` and
            :class:`~torchrl_vfo.objectives.StateValueTDLoss`.
        value_loss_function (str): ``"l2"`` (paper).
        target_update_interval (int): paper: ``200``.
        lr (float): Adam learning rate of both networks (paper: ``3e-4``).
        weight_decay (float): AdamW weight decay (paper: ``0`` on D4RL).
        optimizer (str): the Adam implementation (:func:`make_adam`): ``"fused"`` (default: one
            kernel per step, ~4x faster than the for-loop Adam PyTorch picks on a CPU, the same
            update up to float rounding), ``"foreach"`` or ``"for-loop"``. A checkpoint resumes
            with the implementation it was saved with.
        actor_ema (float, optional): decay of an
            :class:`~torchrl_vfo.trainers.ActorWeightAverage` of the actor's weights, updated
            after every step (``0.9999``: an average over the last ~10k steps). It leaves
            training unchanged: only :meth:`evaluation_actor` uses it, to evaluate or export a
            policy that does not swing with the last few updates. A checkpoint without an
            average (older, or trained without one) starts it from the actor's weights when
            loaded. ``None`` (default, the paper's): no average.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.modules import make_discretized_actor, make_value_network
        >>> from torchrl_vfo.trainers import VfOUpdater
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> upd = VfOUpdater(make_discretized_actor(3, spec, (16,)), make_value_network(3, (16,)))
        >>> batch = TensorDict({
        ...     "observation": torch.randn(8, 3), "action": spec.rand((8,)),
        ...     "is_expert": torch.arange(8).unsqueeze(-1) < 4,
        ...     ("next", "observation"): torch.randn(8, 3),
        ...     ("next", "reward"): (torch.arange(8).unsqueeze(-1) < 4).float(),
        ...     ("next", "done"): torch.zeros(8, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(8, 1, dtype=torch.bool)}, [8])
        >>> sorted(upd.update(batch).keys())[:3]
        ['advantage', 'clip_fraction', 'log_prob']
        >>> averaged = VfOUpdater(make_discretized_actor(3, spec, (16,)), make_value_network(3, (16,)),
        ...                       actor_ema=0.999)
        >>> _ = averaged.update(batch)
        >>> with averaged.evaluation_actor() as policy:  # the averaged weights, swapped in
        ...     policy(batch.select("observation"))["action"].shape
        torch.Size([8, 2])
    """

    def __init__(
        self,
        actor,
        value_network,
        *,
        gamma: float = 0.99,
        temperature: float = 1.0,
        max_weight: float | None = None,
        weight_normalization: str = "none",
        terminal_bootstrap: bool = True,
        value_loss_function: str = "l2",
        target_update_interval: int = 200,
        lr: float = 3e-4,
        weight_decay: float = 0.0,
        optimizer: str = "fused",
        actor_ema: float | None = None,
    ) -> None:
        if target_update_interval < 1:
            raise ValueError(f"target_update_interval must be >= 1, got {target_update_interval}.")
        self.value_loss = StateValueTDLoss(
            value_network, loss_function=value_loss_function, terminal_bootstrap=terminal_bootstrap
        )
        self.value_loss.make_value_estimator(gamma=gamma)
        self.actor_loss = AWRPolicyLoss(
            actor,
            value_network,
            temperature=temperature,
            max_weight=max_weight,
            weight_normalization=weight_normalization,
            terminal_bootstrap=terminal_bootstrap,
        )
        self.actor_loss.make_value_estimator(gamma=gamma)
        self.target_updater = PeriodicHardUpdate(
            self.value_loss, value_network_update_interval=target_update_interval
        )
        kwargs = {"lr": lr, "weight_decay": weight_decay, "optimizer": optimizer}
        self.value_optim = make_adam(self.value_loss.value_network_params.values(True, True), **kwargs)
        self.actor_optim = make_adam(self.actor_loss.actor_network_params.values(True, True), **kwargs)
        self.actor = actor
        self.value_network = value_network
        self.actor_average = ActorWeightAverage(actor, actor_ema) if actor_ema is not None else None
        self.check_finite = FiniteCheck({"the value network": self.value_loss.value_network_params,
                                         "the actor": self.actor_loss.actor_network_params})

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One VfO step on a mixed batch; returns the detached losses and diagnostics.

        The output holds what ``value_loss(batch)`` and ``actor_loss(batch)`` would return
        together; it is built once from the losses' ``value_loss``/``actor_loss`` methods
        rather than from two loss outputs merged (one tensordict and one call wrapper less
        per loss and step).
        """
        loss_value, value_meta = self.value_loss.value_loss(batch)
        loss_actor, actor_meta = self.actor_loss.actor_loss(batch)
        self.value_optim.zero_grad(set_to_none=True)
        self.actor_optim.zero_grad(set_to_none=True)
        loss_value.backward()
        loss_actor.backward()
        self.check_finite({"loss_value": loss_value, "loss_actor": loss_actor})
        self.value_optim.step()
        self.actor_optim.step()
        self.target_updater.step()
        if self.actor_average is not None:
            self.actor_average.step()
        out = {"loss_value": loss_value.detach(), "loss_actor": loss_actor.detach()}
        out.update(row_means(value_meta))
        out.update(actor_meta)
        return TensorDict(out, batch_size=[])

    def evaluation_actor(self):
        """Context giving the actor to evaluate: with ``actor_ema``, the actor holding its
        averaged weights for the duration of the ``with`` block (the trained weights are back
        afterwards); otherwise the actor itself."""
        if self.actor_average is None:
            return contextlib.nullcontext(self.actor)
        return self.actor_average.swapped_in()

    def __deepcopy__(self, memo):
        # the losses train the tensors of their own parameter tensordicts, which a deep copy
        # duplicates apart from the optimisers' references (those follow the networks'
        # parameters): the copy would compute with one set of tensors and step another
        raise TypeError("A VfOUpdater cannot be deep-copied (the copy's optimisers would step tensors "
                        "its losses do not read): build another one with the same networks' architecture "
                        "and load_state_dict this one's state_dict() into it.")

    def state_dict(self) -> dict:
        state = {
            "value_loss": self.value_loss.state_dict(),
            "actor_loss": self.actor_loss.state_dict(),
            "value_optim": self.value_optim.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "target_counter": self.target_updater.counter,
        }
        if self.actor_average is not None:
            state["actor_average"] = self.actor_average.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.value_loss.load_state_dict(state["value_loss"])
        self.actor_loss.load_state_dict(state["actor_loss"])
        # torch's Optimizer.load_state_dict keeps the given moment tensors (no copy): copied, so
        # that loading another live updater's state_dict() does not tie the two updaters' moments
        self.value_optim.load_state_dict(copy.deepcopy(state["value_optim"]))
        self.actor_optim.load_state_dict(copy.deepcopy(state["actor_optim"]))
        self.target_updater.counter = int(state["target_counter"])
        if self.actor_average is not None:
            if "actor_average" in state:
                self.actor_average.load_state_dict(state["actor_average"])
            else:  # a checkpoint trained without an average: start it from the loaded weights
                self.actor_average.reset()


def fit(
    updater,
    sample: Callable[[], TensorDictBase],
    num_steps: int,
    *,
    checkpoint_path: str | Path | None = None,
    checkpoint_every: int = 5_000,
    resume: bool = True,
    eval_every: int = 10_000,
    evaluate: Callable[[int], dict] | None = None,
    log: Callable[[dict, int], None] | None = None,
    log_every: int = 500,
    extra_state: dict | None = None,
    sampler=None,
    on_checkpoint: Callable[[int], None] | None = None,
    desc: str = "VfO",
) -> dict:
    """Runs ``num_steps`` updates with periodic evaluation, logging and resumable checkpoints.

    ``updater`` has ``update(batch)``, ``state_dict()`` and ``load_state_dict()`` (e.g.
    :class:`VfOUpdater`). The checkpoint holds the updater, the step, the evaluation history,
    the torch RNG state, ``extra_state`` (e.g. a discriminator's weights) and, when ``sampler``
    is given (an object with ``state_dict``/``load_state_dict`` whose generators ``sample``
    draws from, e.g. :class:`~torchrl_vfo.trainers.stacked.OneRunSampler`), the batch stream's
    state; with ``resume=True`` an existing checkpoint is continued. ``on_checkpoint(step)`` is
    called after each checkpoint is written (e.g. to copy it where another machine finds it).
    Returns ``{"history": [...], "step": ..., "updates_per_s": ..., "resumed_time_s": ...,
    "train_time_s": ...}``: the seconds of the training loop (updates and evaluations) that
    earlier starts spent up to the checkpoint this one resumed (0 for a fresh run, or for a
    checkpoint written before they were recorded), and that plus this start's, the training time
    of the updates the result is made of (work lost after a start's last checkpoint is not in it).

    A non-finite loss or gradient (raised by the updater's check) or evaluation result stops
    the run with a :class:`~torchrl_vfo.trainers.finite.NonFiniteError` naming the step and the
    quantity; nothing non-finite is applied, logged or checkpointed, and the last checkpoint is
    left as it was. Non-finite diagnostics are not logged. The thread count follows the free
    cores (:func:`~torchrl_vfo.threads.poll_threads`) when a governor is configured.

    A stacked job (:class:`~torchrl_vfo.trainers.multirun.StackedRuns`) is driven the same way:
    its ``[K]`` diagnostics reach ``log`` as one list of ``K`` floats per name, and ``evaluate``
    may return such lists (one value per run).
    """
    for name, value, low in (("num_steps", num_steps, 0), ("checkpoint_every", checkpoint_every, 1),
                             ("eval_every", eval_every, 1), ("log_every", log_every, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name}={value!r}: expected an integer >= {low}.")
    history: list[dict] = []
    step, resumed_time = 0, 0.0
    checkpoint_path = Path(checkpoint_path) if checkpoint_path is not None else None
    if checkpoint_path is not None and checkpoint_path.exists():
        if resume:
            state = load_checkpoint(checkpoint_path)
            try:
                updater.load_state_dict(state["updater"])
            except (KeyError, RuntimeError) as err:
                raise CheckpointError(
                    f"Checkpoint {checkpoint_path} does not match this run's networks: {err}. It "
                    "was left in place; use another output directory or resume=false."
                ) from err
            step, history = int(state["step"]), list(state["history"])
            resumed_time = float(state.get("train_time_s", 0.0))
            torch.set_rng_state(state["rng"])
            if sampler is not None:
                if "sampler" in state:
                    try:
                        sampler.load_state_dict(state["sampler"])
                    except (KeyError, ValueError) as err:
                        raise CheckpointError(
                            f"Checkpoint {checkpoint_path} holds another batch stream than this run's sampler: "
                            f"{err}. It was left in place; use another output directory or resume=false."
                        ) from err
                else:  # written without a sampler (an older checkpoint): the stream starts afresh
                    torchrl_logger.warning(f"{checkpoint_path} holds no batch-stream state: resuming at step "
                                           f"{step} with the sampler's stream from its start.")
        else:
            stamp = int(time.time())
            keep_aside(checkpoint_path, checkpoint_path.with_name(f"{checkpoint_path.name}.bak-{stamp}"))
    last_checkpoint = step if step else None

    def checkpoint() -> None:
        nonlocal last_checkpoint
        if checkpoint_path is not None:
            save_checkpoint(
                checkpoint_path,
                {
                    "updater": updater.state_dict(),
                    "step": step,
                    "history": history,
                    "rng": torch.get_rng_state(),
                    "train_time_s": resumed_time + time.perf_counter() - t0,  # over every start
                    **({"sampler": sampler.state_dict()} if sampler is not None else {}),
                    **(extra_state or {}),
                },
            )
            last_checkpoint = step
            if on_checkpoint is not None:
                on_checkpoint(step)

    def stop(err: Exception, what: str):
        kept = ("no checkpoint was written" if checkpoint_path is None or last_checkpoint is None
                else f"the last checkpoint ({checkpoint_path}, step {last_checkpoint}) is untouched")
        return NonFiniteError(f"Step {step + (what == 'update')} of {num_steps}: {err}. "
                              f"The {what} was not applied or recorded; {kept}.")

    pbar = tqdm.tqdm(total=num_steps, initial=step, desc=desc)
    t0, start = time.perf_counter(), step
    metrics = None
    warned: set[str] = set()
    while step < num_steps:
        try:
            metrics = updater.update(sample())
        except NonFiniteError as err:
            pbar.close()
            raise stop(err, "update") from err
        step += 1
        pbar.update(1)
        poll_threads()
        if log is not None and step % log_every == 0:
            values = _metric_values(metrics)
            bad = {k for k, v in values.items() if not isinstance(v, list) and not math.isfinite(v)}
            for key in bad - warned:
                torchrl_logger.warning(f"step {step}: {key} is {values[key]}; non-finite diagnostics are not logged.")
            warned |= bad
            log({k: v for k, v in values.items() if k not in bad}, step)
        if evaluate is not None and (step % eval_every == 0 or step == num_steps):
            result = {"step": step, **evaluate(step)}
            bad = [f"{k}={v}" for k, v in result.items() if not all(
                math.isfinite(x) for x in (v if isinstance(v, list) else [v]) if isinstance(x, float))]
            if bad:
                pbar.close()
                raise stop(f"the evaluation returned non-finite {', '.join(bad)}", "evaluation")
            history.append(result)
            ret = result.get("return_mean", float("nan"))
            pbar.set_postfix(ret=f"{sum(ret) / len(ret) if isinstance(ret, list) else ret:.0f}")
            if log is not None:
                log({f"eval/{k}": v for k, v in result.items() if isinstance(v, (int, float, list))}, step)
        if step % checkpoint_every == 0 or step == num_steps:
            checkpoint()
    pbar.close()
    elapsed = time.perf_counter() - t0
    return {
        "history": history,
        "step": step,
        "updates_per_s": (step - start) / elapsed if step > start else None,
        "resumed_time_s": resumed_time,
        "train_time_s": resumed_time + elapsed,
    }


def _metric_values(metrics) -> dict:
    """An update's diagnostics as floats, or as one float per run for a stacked job's ``[K]``
    outputs (whose failed runs are reported by the engine, not here)."""
    values = {}
    for key, value in metrics.items():
        value = torch.as_tensor(value)
        values[f"train/{key}"] = float(value) if value.numel() == 1 else [
            float(v) for v in value.reshape(-1)]
    return values


def train_discriminator(
    discriminator,
    sample: Callable[[], TensorDictBase],
    num_steps: int,
    *,
    lr: float = 3e-4,
    desc: str = "discriminator",
) -> dict:
    """Pre-trains a state discriminator with the ORIL loss (VfO-disc) on mixed batches.

    Returns the last step's diagnostics (floats). The discriminator is left in ``eval`` mode and
    its parameters frozen (``requires_grad=False``), ready for
    :class:`~torchrl_vfo.transforms.ObservationRewardTransform`.
    """
    from torchrl_vfo.objectives import DiscriminatorLoss

    loss = DiscriminatorLoss(discriminator)
    optim = torch.optim.Adam(loss.parameters(), lr=lr)
    out = None
    for _ in tqdm.trange(num_steps, desc=desc, leave=False):
        out = loss(sample())
        optim.zero_grad(set_to_none=True)
        out["loss_discriminator"].backward()
        optim.step()
    discriminator.eval()
    discriminator.requires_grad_(False)
    return {} if out is None else {k: float(v) for k, v in out.detach().items()}


def pretrained_discriminator(
    discriminator,
    path: str | Path,
    sample: Callable[[], TensorDictBase],
    num_steps: int,
    *,
    lr: float = 3e-4,
    resume: bool = True,
) -> dict:
    """The frozen discriminator of a run: loaded from ``path`` when it exists (and ``resume``),
    otherwise pre-trained with :func:`train_discriminator` and saved there. Returns the training
    diagnostics (empty when loaded). A checkpoint that does not fit ``discriminator`` raises
    :class:`~torchrl_vfo.checkpoint.CheckpointError` and is left in place."""
    path = Path(path)
    if path.exists() and resume:
        try:
            discriminator.load_state_dict(load_checkpoint(path))
        except RuntimeError as err:
            raise CheckpointError(
                f"{path} does not match this run's discriminator ({err}); it was left in place: "
                "use another output directory (output_dir, results_dir) or resume=false."
            ) from err
        discriminator.eval().requires_grad_(False)
        return {}
    stats = train_discriminator(discriminator, sample, num_steps, lr=lr)
    save_checkpoint(path, discriminator.state_dict())
    return stats
