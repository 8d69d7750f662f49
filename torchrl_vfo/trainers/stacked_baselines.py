"""Many independent runs of VfO's baselines in one process: parameters stacked along a run dimension.

The baselines VfO is compared with in https://arxiv.org/abs/2507.06701 (BC, BCO, SMODICE and DILO,
Section 4, detailed in Appendix B; offline SQIL with privileged expert actions, Appendix F) are
trained here, as
:func:`~torchrl_vfo.trainers.algorithms.build_algorithm` builds them, by a
:class:`~torchrl_vfo.trainers.algorithms.LossUpdater` (one Adam per ``loss_*`` output). ``K``
such runs that differ only in values that do not change shapes (seed, learning rate, and the
AWR temperature/clip where the loss has them) are computed here at once, as
:class:`~torchrl_vfo.trainers.stacked.StackedVfOUpdater` computes ``K`` VfO runs: every network
is :func:`~torchrl_vfo.trainers.stacked.stack_modules` of the runs' networks (``[K, in, out]``
batched-matmul linear layers), batches are ``[K, B]`` (run ``k``'s at ``batch[k]``, drawn by
:class:`StackedBaselineSampler`), each loss is computed per run (a ``[K]`` tensor) with the
shared formulas (:func:`~torchrl_vfo.objectives.td_target`,
:func:`~torchrl_vfo.objectives.advantage_weights`,
:func:`~torchrl_vfo.objectives.dilo.chi_square_conjugate`), and one fused Adam per ``loss_*``
output steps all runs' parameters of that output (Adam is elementwise).

One class per algorithm (:class:`StackedBCUpdater`, :class:`StackedBCOUpdater`,
:class:`StackedSQILUpdater`, :class:`StackedSMODICEUpdater`, :class:`StackedDILOUpdater`) over one
base, :class:`StackedLossUpdater`, which holds what does not depend on the formula: the stacked
networks, target networks and optimisers built from the single-run updaters, BCO's phases,
per-run learning rates, the per-run non-finite isolation and the exports in the single-run
formats. A subclass is only its loss's formula, written per run, and the settings its loss
may vary between runs; one class parameterised by the loss kind would hold five formulas
behind one branch, which no shared code needs (:func:`stack_updaters` does the dispatch).

What each class reproduces is its loss's ``forward`` as it runs in ``LossUpdater.update``, with
the loss's default reduction (``"mean"``). TorchRL's validity masks (``loss_mask_key``) and
prioritised replay are not supported (a batch carrying a mask is refused); every run's batch must
flag the same expert rows (what :class:`StackedBaselineSampler` draws). Where the single-run loss
raises on a property of the batch layout shared by all runs (no background row), so does the
stacked one; where it raises on one run's values (a NaN, or a run of DILO whose batch has no
valid expert row), that run is stopped and reported, and the others go on.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import logger as torchrl_logger
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import HardUpdate

from torchrl_vfo._torchrl_fixes import SingleForwardBCLoss
from torchrl_vfo.objectives import BCOLoss, DILOLoss, OfflineSQILLoss, SMODICELoss
from torchrl_vfo.objectives._params import holds_module_tensors, is_plain_module, plain_actor_parts
from torchrl_vfo.objectives.common import (
    as_rows,
    check_max_weight,
    next_key,
    num_rows,
    td_target,
)
from torchrl_vfo.objectives.dilo import chi_square_conjugate
from torchrl_vfo.trainers.algorithms import LossUpdater
from torchrl_vfo.trainers.stacked import (
    StackedMixtureSampler,
    StackedVfOUpdater,
    _per_run,
    buffer_transforms,
    check_engine_options,
    check_run_index,
    check_stacked_batch,
    clip_groups,
    distinct_sources,
    per_run_advantage_weights,
    run_view,
    shared_expert_flag,
    source_offsets,
    stack_modules,
    stacked_policy_action,
)
from torchrl_vfo.trainers.vfo import ADAM_FLAGS, VfOUpdater
from torchrl_vfo.transforms import InitialObservationSampler

__all__ = [
    "StackedBCOUpdater",
    "StackedBCUpdater",
    "StackedBaselineSampler",
    "StackedDILOUpdater",
    "StackedLossUpdater",
    "StackedSMODICEUpdater",
    "StackedSQILUpdater",
    "stack_updaters",
]

_ADAM_SHARED = ("betas", "eps", "weight_decay", "amsgrad", "maximize")


def _key_name(key) -> str:
    return ".".join(key) if isinstance(key, tuple) else key


def _finite_rows(action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(ok, action)``: whether each run's ``[K, n, ...]`` actions are all finite, and the
    actions with their non-finite entries zeroed (a NaN action would index out of a discretised
    distribution's bins: that run computes on zeros and is reported)."""
    finite = torch.isfinite(action)
    return finite.flatten(1).all(1), torch.where(finite, action, 0.0)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The mean over dimension 1 of each run's masked entries (``NaN`` for a run with none)."""
    return torch.where(mask, x, 0.0).sum(1) / mask.sum(1)


def _default_generator(device: torch.device) -> torch.Generator:
    if device.type == "cpu":
        return torch.default_generator
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        return torch.cuda.default_generators[index]
    raise NotImplementedError(f"Per-run random streams are not implemented on {device.type}.")


@contextlib.contextmanager
def _drawing_from(generator: torch.Generator):
    """Runs the block with the global generator of ``generator``'s device in ``generator``'s
    state, and gives ``generator`` the state the block leaves (so a distribution's own
    ``sample()``, which draws from the global generator, draws from ``generator``)."""
    default = _default_generator(generator.device)
    saved = default.get_state()
    default.set_state(generator.get_state())
    try:
        yield
    finally:
        generator.set_state(default.get_state())
        default.set_state(saved)


class StackedLossUpdater:
    r"""``K`` independent :class:`~torchrl_vfo.trainers.algorithms.LossUpdater` runs of one loss
    type, updated as one stacked computation; the base of the per-algorithm classes.

    Built from ``K`` single-run updaters as :func:`~torchrl_vfo.trainers.algorithms.build_algorithm`
    returns them (:meth:`from_updaters`), from their current state: each network's weights
    (stacked by :func:`~torchrl_vfo.trainers.stacked.stack_modules`), target weights and
    target-update counter, Adam states and step counters (the updaters are left as they were).
    The runs must share everything but the learning rate and the loss's :attr:`per_run`
    settings; a shared setting that differs is named in the ``ValueError``.

    Each :meth:`update` is, for every run, what ``LossUpdater.update`` does on that run's batch:
    the losses from the parameters of the step before, the backward pass of the outputs active in
    the current phase (BCO: the inverse model first, then the policy), one Adam step of each
    active output's parameters, then the target refresh (``HardUpdate``'s: every
    ``value_network_update_interval``-th call, each run at its own counter). One fused Adam per
    ``loss_*`` output steps all runs (``"fused"``: one kernel for all tensors; ``"foreach"`` or
    ``"for-loop"``, the latter what the single-run Adam runs on a CPU); with per-run learning rates
    Adam steps with the largest and each run's step is scaled to its own rate (``torch.lerp``,
    exact for the runs at the largest rate, within a rounding for the others).

    A run whose losses, gradients or inputs (its actions, its policy's sampling distribution) are
    not finite (where ``LossUpdater`` raises) is reported by index in :attr:`failures` and in the
    ``"failed"`` entry of the output, with a warning; its weights stay those from before that
    step (:meth:`run_state_dict`, :meth:`policy_action`), its diagnostics are ``NaN`` from then
    on, and the other runs are not affected (no operation mixes runs). :meth:`load_run_state_dict`
    revives it.

    All runs take their steps together (BCO's phase and Adam's step count are one per engine):
    a run can be loaded only at the engine's step count (or into a one-run engine).

    Args:
        updaters (sequence of LossUpdater): ``K`` single-run updaters of the class's loss type.

    Keyword Args:
        precision (str): ``"fp32"`` (default) or ``"bf16"``: the forward passes under
            ``torch.autocast(dtype=torch.bfloat16)``; the weights Adam updates, the losses and
            the diagnostics stay float32.
        optimizer (str): ``"fused"`` (default), ``"foreach"`` or ``"for-loop"``.
        compile (bool): ``torch.compile`` the losses (forward and backward) on the first
            :meth:`update`. Defaults to ``False``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.trainers.algorithms import build_algorithm
        >>> from torchrl_vfo.trainers.stacked_baselines import StackedBCUpdater
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> engine = StackedBCUpdater.from_updaters(
        ...     [build_algorithm("bc", 3, spec, num_cells=(16,), lr=lr)[0] for lr in (1e-3, 3e-4)])
        >>> batch = TensorDict(observation=torch.randn(2, 8, 3), action=spec.rand((2, 8)), batch_size=[2, 8])
        >>> _ = engine.update(batch)
        >>> single, _ = build_algorithm("bc", 3, spec, num_cells=(16,), lr=3e-4)
        >>> single.load_state_dict(engine.run_state_dict(1))  # a single-run job resumes run 1
        >>> single.step_count, float(single.optimizers["loss_bc"].param_groups[0]["lr"])
        (1, 0.0003)
    """

    #: the single-run loss type (``type(updater.loss)``)
    loss_class: type = None
    #: the loss's networks (``loss.<name>`` with its parameters at ``loss.<name>_params``)
    networks: tuple = ()
    #: loss attributes that may differ between runs
    per_run: tuple = ()

    def __init__(self, updaters: Sequence[LossUpdater], *, precision: str = "fp32", optimizer: str = "fused",
                 compile: bool = False) -> None:
        updaters = list(updaters)
        name = type(self).__name__
        if not updaters:
            raise ValueError(f"{name} needs at least one updater.")
        for i, upd in enumerate(updaters):
            if type(upd) is not LossUpdater or type(upd.loss) is not self.loss_class:
                raise TypeError(f"{name} stacks LossUpdaters of {self.loss_class.__name__}; updater {i} is a "
                                f"{type(upd).__name__} of {type(getattr(upd, 'loss', None)).__name__}.")
        check_engine_options(precision, optimizer, next(iter(updaters[0].loss.parameters())).device)
        self.num_runs = k = len(updaters)
        self.precision = precision
        self.optimizer_impl = optimizer
        template = updaters[0]
        self._groups = self._group_networks(template)
        settings = [self._all_settings(u) for u in updaters]
        for i, got in enumerate(settings[1:], 1):
            diff = sorted(n for n in got
                          if n not in self.per_run and not n.startswith("lr ") and got[n] != settings[0][n])
            if diff:
                raise ValueError(f"Updater {i} differs from updater 0 in {diff}: stacked runs share every setting "
                                 f"but the learning rate{''.join(', ' + n for n in self.per_run)}.")
        self.settings = {n: [s[n] for s in settings] for n in self.per_run}
        self.lr = {key: [s[f"lr {key}"] for s in settings] for key in self._groups}
        self.phases = copy.deepcopy(template.phases)
        self.step_count = int(template.step_count)

        # the single-run loss of run 0, the template every run is exported through
        self._template_loss = copy.deepcopy(template.loss)
        self._adam_kwargs = {key: {n: template.optimizers[key].param_groups[0][n] for n in _ADAM_SHARED}
                             for key in self._groups}
        if any(kw["amsgrad"] or kw["maximize"] for kw in self._adam_kwargs.values()):
            raise NotImplementedError("Adam's amsgrad and maximize are not supported by the stacked updaters.")
        self._mask_keys = tuple(self._template_loss._loss_mask_keys())
        self._keys = self._template_loss.tensor_keys

        tu = template.target_updater
        self._target_type = None if tu is None else type(tu)
        self.target_update_interval = None if tu is None else int(tu.value_network_update_interval)
        self._target_nets = () if tu is None else tuple(n[len("target_"):-len("_params")] for n in tu._target_names)
        if tu is not None and (not isinstance(tu, HardUpdate) or not set(self._target_nets) <= set(self.networks)):
            raise NotImplementedError(f"Only HardUpdate target updaters of {self.networks} are supported, got "
                                      f"{type(tu).__name__} of {self._target_nets}.")

        self._names: dict[str, dict] = {}
        self._dists: dict[str, tuple] = {}
        self.nets: dict[str, torch.nn.Module] = {}
        self.targets: dict[str, torch.nn.Module] = {}
        for net in self.networks:
            self._names[net] = self._param_names(self._template_loss, net)
            self.nets[net] = stack_modules([self._module_from(u.loss, net, f"{net}_params") for u in updaters])
            if net in self._target_nets:
                self.targets[net] = stack_modules([
                    self._module_from(u.loss, net, f"target_{net}_params") for u in updaters
                ]).requires_grad_(False)
        self._params = {net: dict(m.named_parameters()) for net, m in self.nets.items()}
        self._all_params = [p for named in self._params.values() for p in named.values()]
        device = self._all_params[0].device
        self._device = device
        self.optimizers = {}
        self._lr_scale = {}
        for key, net in self._groups.items():
            params = list(self._params[net].values())
            # the template's class: AdamW's decoupled weight decay is not Adam's L2 term
            opt_class = type(template.optimizers[key])
            self.optimizers[key] = opt_class(params, lr=max(self.lr[key]), **self._adam_kwargs[key],
                                             **ADAM_FLAGS[optimizer])
            top = max(self.lr[key])
            self._lr_scale[key] = (None if len(set(self.lr[key])) == 1 else
                                   torch.tensor([r / top for r in self.lr[key]], device=device))
        self._group_steps = {key: 0 for key in self._groups}
        self._counters = [0] * k
        self._alive = torch.ones(k, dtype=torch.bool, device=device)
        self.failures: dict[int, str] = {}
        self._frozen: dict[int, dict] = {}
        self._setup(updaters)
        steps = {(u.step_count, tuple(self._optim_step(u, key) for key in self._groups)) for u in updaters}
        if len(steps) > 1:
            raise ValueError(f"The updaters have taken different numbers of steps ({sorted(steps)}): stacked runs "
                             "step together.")
        for run, upd in enumerate(updaters):
            self._load_run_from(run, upd, check_steps=False)
        self._losses_fn = torch.compile(self._losses, dynamic=False) if compile else self._losses

    @classmethod
    def from_updaters(cls, updaters: Sequence[LossUpdater], *, precision: str = "fp32", optimizer: str = "fused",
                      compile: bool = False):
        """An engine running the given single-run updaters from their current state (see the
        class docstring)."""
        return cls(updaters, precision=precision, optimizer=optimizer, compile=compile)

    # ------------------------------------------------------------------------------- settings
    def _setup(self, updaters) -> None:
        """Per-algorithm state built from the runs' settings (a subclass's hook)."""

    def _loss_settings(self, loss) -> dict:
        """The loss's settings (shared ones and :attr:`per_run` ones), by name."""
        return {}

    def _group_networks(self, upd: LossUpdater) -> dict:
        """``{loss output: network}``: which network's parameters each optimiser steps."""
        groups = {}
        for key, opt in upd.optimizers.items():
            params = opt.param_groups[0]["params"]
            for net in self.networks:
                leaves = list(getattr(upd.loss, f"{net}_params").values(True, True))
                if len(leaves) == len(params) and all(a is b for a, b in zip(leaves, params)):
                    groups[key] = net
                    break
            else:
                raise NotImplementedError(
                    f"The optimiser of {key!r} does not step exactly the parameters of one of the loss's networks "
                    f"{self.networks}: only LossUpdaters as build_algorithm makes them stack (a copy.deepcopy of a "
                    "LossUpdater is not one: its optimisers hold copies of the module's tensors, not the loss's).")
            if len(opt.param_groups) != 1:
                raise NotImplementedError(f"The optimiser of {key!r} has several parameter groups.")
        return groups

    def _all_settings(self, upd: LossUpdater) -> dict:
        loss = upd.loss
        out = {
            "networks": self._group_networks(upd),
            "tensor_keys": dataclasses.asdict(loss.tensor_keys),
            "reduction": getattr(loss, "reduction", None),
            "phases": [(int(n), list(keys)) for n, keys in upd.phases],
            "target_updater": None if upd.target_updater is None else (
                type(upd.target_updater).__name__, getattr(upd.target_updater, "value_network_update_interval", None),
                tuple(upd.target_updater._target_names)),
            "loss_mask_key": getattr(loss, "_loss_mask_key", None),
        }
        for net in self.networks:
            parts = plain_actor_parts(getattr(loss, net))
            if parts is not None:
                kwargs = {n: v.tolist() if isinstance(v, torch.Tensor) else v
                          for n, v in parts[1].distribution_kwargs.items()}
                out[f"distribution of {net}"] = (parts[1].distribution_class.__name__, kwargs)
        for key, opt in upd.optimizers.items():
            group = opt.param_groups[0]
            out[f"lr {key}"] = float(group["lr"])
            out[f"Adam of {key}"] = tuple(group[n] for n in _ADAM_SHARED)
        out.update(self._loss_settings(loss))
        return out

    def _inner(self, net: str, module):
        """The ``nn.Module`` inside a plain TorchRL network (an actor's distribution is recorded)."""
        parts = plain_actor_parts(module)
        if parts is not None:
            net_module, prob = parts
            dist_keys = [(d[-1] if isinstance(d, tuple) else d, t) for d, t in zip(prob.dist_keys, prob.in_keys)]
            self._dists[net] = (list(net_module.in_keys), list(net_module.out_keys), prob.distribution_class,
                                dict(prob.distribution_kwargs), dist_keys)
            return net_module.module
        if is_plain_module(module):
            return module.module
        raise NotImplementedError(f"The loss's {net} must be a plain TorchRL module (a TensorDictModule, or an actor "
                                  "made of one and its distribution module), as build_algorithm makes them.")

    def _param_names(self, loss, net: str) -> dict:
        """``{key of loss.<net>_params: name inside the network's inner module}``."""
        module = getattr(loss, net)
        inner = self._inner(net, module)
        prefix = next(n for n, m in module.named_modules() if m is inner)
        return {key: _key_name(key)[len(prefix) + 1:] for key in getattr(loss, f"{net}_params").keys(True, True)}

    def _module_from(self, loss, net: str, attr: str):
        """A copy of ``loss``'s network ``net``'s inner module holding ``loss.<attr>`` (its online
        or target parameters)."""
        names = self._param_names(loss, net)
        module = copy.deepcopy(self._inner(net, getattr(loss, net)))
        with torch.no_grad():
            for key, leaf in getattr(loss, attr).items(True, True):
                name = names[key]
                try:
                    module.get_parameter(name).copy_(leaf)
                except AttributeError:
                    module.get_buffer(name).copy_(leaf)
        return module

    # ------------------------------------------------------------------------------- forward
    def _autocast(self):
        return torch.autocast(self._device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16")

    def _run_net(self, net: str, *inputs, target: bool = False):
        """The stacked network's output(s) in float32 (a tuple for several outputs)."""
        module = self.targets[net] if target else self.nets[net]
        with self._autocast():
            out = module(*inputs)
        return tuple(o.float() for o in out) if isinstance(out, tuple) else out.float()

    def _dist(self, net: str, inputs: Sequence[torch.Tensor]):
        """The ``[K, n]`` distribution of the stacked actor ``net`` on its ``[K, n, ...]`` inputs."""
        return self._dist_of(net, self._run_net(net, *inputs))

    def _dist_of(self, net: str, outs):
        """The distribution of the stacked actor ``net`` from its outputs (:meth:`_run_net`'s)."""
        _, _, dist_class, dist_kwargs, _ = self._dists[net]
        return dist_class(**self._dist_params(net, outs), **dist_kwargs)

    def _dist_params(self, net: str, outs) -> dict:
        """The distribution's keyword arguments from the stacked actor ``net``'s outputs."""
        _, out_keys, _, _, dist_keys = self._dists[net]
        outs = dict(zip(out_keys, outs if isinstance(outs, tuple) else (outs,)))
        return {d: outs[t] for d, t in dist_keys}

    def _inputs(self, batch: TensorDictBase, net: str, rows=slice(None)) -> list:
        return [batch.get(key)[:, rows] for key in self._dists[net][0]]

    def _expert_flag(self, batch: TensorDictBase, required: bool = False) -> torch.Tensor | None:
        """The ``[B]`` expert flag (the same in every run's batch), or ``None`` without one."""
        key = self._keys.is_expert
        flag = shared_expert_flag(batch, key, self.num_runs, "StackedBaselineSampler")
        if flag is None and required:
            raise KeyError(f"{type(self).__name__} needs the bool expert flag {key!r} on every row.")
        return flag

    def _per_run_weights(self, advantage: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`~torchrl_vfo.objectives.advantage_weights` of each run's ``[n]`` advantages with
        its own temperature and clip (:func:`~torchrl_vfo.trainers.stacked.per_run_advantage_weights`)."""
        return per_run_advantage_weights(advantage, self._temperatures, self._weight_groups)

    def _setup_weights(self) -> None:
        """The per-run temperatures and clip groups :meth:`_per_run_weights` reads."""
        self._temperatures = torch.tensor(self.settings["temperature"], device=self._device)
        self._weight_groups = clip_groups([check_max_weight(c) for c in self.settings["max_weight"]], self._device)

    def _td_settings(self, loss) -> dict:
        """The settings of a loss's TD estimator, which the runs share: ``gamma``, the key of the
        multi-step counts and the loss's terminal convention (where it has one)."""
        out = {"gamma": float(loss.value_estimator.gamma),
               "steps_key": loss.value_estimator.tensor_keys.steps_to_next_obs}
        if hasattr(loss, "terminal_bootstrap"):
            out["terminal_bootstrap"] = bool(loss.terminal_bootstrap)
        return out

    def _setup_td(self) -> None:
        """``gamma`` (and ``terminal_bootstrap``, where the loss has one) of the runs' formulas."""
        loss = self._template_loss
        self.gamma = float(loss.value_estimator.gamma)
        if hasattr(loss, "terminal_bootstrap"):
            self.terminal_bootstrap = bool(loss.terminal_bootstrap)

    def _steps(self, batch: TensorDictBase) -> torch.Tensor | None:
        """The batch's multi-step counts (the estimator's ``steps_to_next_obs`` entry), or ``None``."""
        return batch.get(self._template_loss.value_estimator.tensor_keys.steps_to_next_obs, None)

    # -------------------------------------------------------------------------------- update
    def _compute(self, batch: TensorDictBase) -> tuple[dict, dict, list]:
        """``(losses, diagnostics, checks)`` of a step: ``[K]`` losses on the graph (the loss's
        ``loss_*`` names), detached ``[K]`` diagnostics, and ``(ok [K], reason)`` input checks."""
        raise NotImplementedError

    def _losses(self, *args):
        raise NotImplementedError

    def _active(self) -> list[str]:
        remaining = self.step_count
        for steps, keys in self.phases:
            if remaining < steps:
                return list(keys)
            remaining -= steps
        return list(self.phases[-1][1]) if self.phases else list(self.optimizers)

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One step of every run on a ``[K, B]`` batch (``batch[k]`` is run ``k``'s); returns a
        ``[K]`` tensordict of the detached per-run losses and diagnostics (the entries of the
        single-run ``LossUpdater.update``) and ``"failed"``."""
        k = self.num_runs
        check_stacked_batch(batch, k)
        for key in self._mask_keys:
            if batch.get(key, None) is not None:
                raise NotImplementedError(f"The stacked updaters do not support validity masks ({key!r}).")
        losses, diag, checks = self._compute(batch)
        active = self._active()
        for key in active:
            self.optimizers[key].zero_grad(set_to_none=True)
        sum(losses[key].sum() for key in active).backward()
        self._check_runs(losses, checks)
        self._optimizer_step(active)
        self._target_step()
        self.step_count += 1
        out = {name: v.detach() for name, v in losses.items()}
        out.update(diag)
        if self.failures:
            out = {name: torch.where(self._alive, v, float("nan")) for name, v in out.items()}
        out["failed"] = ~self._alive
        return TensorDict(out, batch_size=[k])

    def _check_runs(self, losses: dict, checks: list) -> None:
        """Finds the runs whose losses, gradients or checked inputs are not finite (one reduction
        per gradient tensor and one host sync); each newly failed run is recorded and frozen, and
        the gradients of every stopped run are zeroed."""
        k = self.num_runs
        sums = [p.grad.reshape(k, -1).sum(1) for p in self._all_params if p.grad is not None]
        total = torch.stack([*sums, *(v.detach() for v in losses.values())]).sum(0)
        ok = torch.isfinite(total)
        for check, _ in checks:
            ok = ok & check
        if bool((ok | ~self._alive).all()) and not self.failures:
            return
        for run in (~ok & self._alive).nonzero().squeeze(-1).tolist():
            self._fail(run, self._describe(run, losses, checks))
        dead = (~self._alive).nonzero().squeeze(-1)
        for p in self._all_params:
            if p.grad is not None:
                p.grad.index_fill_(0, dead, 0.0)

    def _describe(self, run: int, losses: dict, checks: list) -> str:
        parts = [f"non-finite {name}={float(v[run].detach())}" for name, v in losses.items()
                 if not math.isfinite(float(v[run].detach()))]
        parts += [reason for check, reason in checks if not bool(check[run])]
        for net, named in self._params.items():
            bad = [n for n, p in named.items() if p.grad is not None and not bool(torch.isfinite(p.grad[run]).all())]
            if bad:
                more = ", ..." if len(bad) > 3 else ""
                parts.append(f"non-finite gradient of the {net} ({', '.join(bad[:3])}{more})")
        return "; ".join(parts) or "the sum of its losses and gradients overflows float32"

    def _fail(self, run: int, reason: str) -> None:
        # the state before this step's (not yet applied) update: what LossUpdater leaves when it raises
        self._frozen[run] = self.run_state_dict(run)
        self.failures[run] = f"update {self.step_count + 1}: {reason}"
        self._alive[run] = False
        torchrl_logger.warning(f"Stacked {self.loss_class.__name__} run {run} stopped at {self.failures[run]}. "
                               "Its state before that update is kept; the other runs go on.")

    def _optimizer_step(self, active: list[str]) -> None:
        dead = ~self._alive if self.failures else None
        for key in active:
            opt, scale = self.optimizers[key], self._lr_scale[key]
            self._group_steps[key] += 1
            if scale is None and dead is None:
                opt.step()
                continue
            params = list(self._params[self._groups[key]].values())
            before = [p.detach().clone() for p in params]
            opt.step()
            with torch.no_grad():
                for old, p in zip(before, params):
                    shape = (-1, *([1] * (p.ndim - 1)))
                    new = p if scale is None else torch.lerp(old, p, scale.view(shape))
                    if dead is not None:  # a stopped run keeps its weights (its Adam state is not exported)
                        new = torch.where(dead.view(shape), old, new)
                    p.copy_(new)

    def _target_step(self) -> None:
        """``HardUpdate.step`` of every run: a run whose counter is due copies its online weights
        into its target weights and restarts its count, the others count."""
        if self._target_type is None:
            return
        interval = self.target_update_interval
        due = [run for run, c in enumerate(self._counters) if c + 1 >= interval]
        if due:
            index = torch.tensor(due, device=self._device)
            with torch.no_grad():
                for net in self._target_nets:
                    for src, dst in zip(self.nets[net].parameters(), self.targets[net].parameters()):
                        if len(due) == self.num_runs:
                            dst.copy_(src)
                        else:
                            dst.index_copy_(0, index, src.index_select(0, index))
        self._counters = [0 if c + 1 >= interval else c + 1 for c in self._counters]

    # -------------------------------------------------------------------------- runs and state
    @property
    def alive(self) -> list[bool]:
        """Whether each run is still training (``False``: it failed, see :attr:`failures`)."""
        return self._alive.tolist()

    def policy_action(self, obs: torch.Tensor, exploration="deterministic") -> torch.Tensor:
        """Every run's action at once: ``[K, *batch, obs_dim]`` observations (run ``k``'s at
        ``obs[k]``) -> ``[K, *batch, act_dim]``, from each run's policy as its exported actor
        (:meth:`export_actor`) computes it under ``set_exploration_type(exploration)``
        (``"random"``: a sample, from the global generator; ``"deterministic"``: the
        distribution's ``deterministic_sample``), in float32, without gradient. A failed run acts
        with its last finite weights."""
        return stacked_policy_action(self.nets["actor_network"], self._template_loss.actor_network, obs, exploration)

    def export_actor(self, run: int):
        """Run ``run``'s policy as a plain TorchRL actor (a copy; a failed run's last finite
        weights), as the single-run ``build_algorithm`` returns it."""
        return self.run_updater(run).loss.actor_network

    def run_updater(self, run: int) -> LossUpdater:
        """A :class:`~torchrl_vfo.trainers.algorithms.LossUpdater` holding run ``run``'s whole
        state (networks, target networks, Adam states, step and target counters): training it
        goes on where the run is."""
        run = self._check_run(run)
        upd = self._new_updater(run)
        if run in self._frozen:
            upd.load_state_dict(self._frozen[run])
            return upd
        with torch.no_grad():
            for net, params, stacked in self._run_tensors(upd.loss):
                for key, leaf in params.items(True, True):
                    p = stacked.get(self._names[net][key])
                    if p is not None:
                        leaf.copy_(run_view(self._names[net][key], p, run))
        for key, opt in upd.optimizers.items():
            names, stacked = self._opt_names(upd, key)
            for param in opt.param_groups[0]["params"]:
                name = names[id(param)]
                state = self.optimizers[key].state.get(stacked[name]) if name in stacked else None
                if state:
                    opt.state[param] = {
                        "step": torch.tensor(float(self._group_steps[key])),
                        "exp_avg": run_view(name, state["exp_avg"], run).clone(memory_format=torch.contiguous_format),
                        "exp_avg_sq": run_view(name, state["exp_avg_sq"], run).clone(
                            memory_format=torch.contiguous_format),
                    }
        upd.step_count = self.step_count
        if upd.target_updater is not None:
            upd.target_updater.counter = self._counters[run]
        return upd

    def run_state_dict(self, run: int) -> dict:
        """Run ``run``'s state in the ``LossUpdater.state_dict`` format (a single-run job resumes
        it with ``LossUpdater.load_state_dict``)."""
        return self.run_updater(run).state_dict()

    def load_run_state_dict(self, run: int, state: dict) -> None:
        """Loads a ``LossUpdater.state_dict`` (e.g. :meth:`run_state_dict`'s) into run ``run``,
        which trains again if it had failed. Its step count must be the engine's, unless the
        engine has one run."""
        run = self._check_run(run)
        upd = self._new_updater(run)
        upd.load_state_dict(state)
        self._load_run_from(run, upd, check_steps=True)

    def _new_updater(self, run: int) -> LossUpdater:
        """A single-run updater of the template's loss with run ``run``'s settings (its weights
        are still the template's)."""
        loss = copy.deepcopy(self._template_loss)
        for net in self.networks:  # a deep copy holds copies of the parameters: give them back
            getattr(loss, f"{net}_params").to_module(getattr(loss, net))
            if not holds_module_tensors(getattr(loss, net), getattr(loss, f"{net}_params")):
                raise RuntimeError(f"The copied loss's {net} does not hold its parameters.")
        loss.__dict__.pop("_params_bindings", None)
        for name in self.per_run:
            setattr(loss, name, self.settings[name][run])
        groups = {key: getattr(loss, f"{net}_params") for key, net in self._groups.items()}
        target = None
        if self._target_type is not None:
            target = self._target_type(loss, value_network_update_interval=self.target_update_interval)
        upd = LossUpdater(loss, groups, lr=self.lr[next(iter(self._groups))][run], target_updater=target,
                          phases=copy.deepcopy(self.phases))
        for key, opt in upd.optimizers.items():
            opt.param_groups[0].update(self._adam_kwargs[key], lr=self.lr[key][run])
        return upd

    def _run_tensors(self, loss):
        """``(network, its parameters in loss, the stacked tensors by name)`` for every online and
        target network."""
        out = [(net, getattr(loss, f"{net}_params"), self._params[net]) for net in self.networks]
        out += [(net, getattr(loss, f"target_{net}_params"), dict(self.targets[net].named_parameters()))
                for net in self._target_nets]
        return out

    def _opt_names(self, upd: LossUpdater, key: str) -> tuple[dict, dict]:
        """``({id(param of upd's optimiser key): stacked name}, {name: stacked parameter})``."""
        net = self._groups[key]
        names = {id(leaf): self._names[net][k] for k, leaf in getattr(upd.loss, f"{net}_params").items(True, True)}
        return names, self._params[net]

    @staticmethod
    def _optim_step(upd: LossUpdater, key: str) -> int:
        steps = {int(s["step"]) for s in upd.optimizers[key].state.values() if s}
        if len(steps) > 1:
            raise ValueError(f"The Adam state of {key!r} disagrees on the step count ({sorted(steps)}).")
        return steps.pop() if steps else 0

    def _load_run_from(self, run: int, upd: LossUpdater, *, check_steps: bool) -> None:
        steps = {key: self._optim_step(upd, key) for key in self._groups}
        if check_steps and (upd.step_count != self.step_count or steps != self._group_steps):
            if self.num_runs > 1:
                raise ValueError(f"Run {run}'s state has taken {upd.step_count} steps ({steps} Adam steps) and this "
                                 f"engine {self.step_count} ({self._group_steps}): stacked runs step together. "
                                 "Build the engine with from_updaters (all runs at one count) or load a whole "
                                 "state_dict.")
        if not check_steps or self.num_runs == 1:
            self.step_count, self._group_steps = int(upd.step_count), steps
        with torch.no_grad():
            for net, params, stacked in self._run_tensors(upd.loss):
                module = self.nets[net]
                for key, leaf in params.items(True, True):
                    name = self._names[net][key]
                    if name in stacked:
                        run_view(name, stacked[name], run).copy_(leaf)
                    elif not torch.equal(module.get_buffer(name), leaf):
                        raise ValueError(f"Buffer {name!r} of run {run}'s {net} differs from the engine's: stacked "
                                         "runs share their buffers.")
            for key, opt in upd.optimizers.items():
                names, stacked = self._opt_names(upd, key)
                mine_opt = self.optimizers[key]
                for param in opt.param_groups[0]["params"]:
                    name = names[id(param)]
                    if name not in stacked:
                        continue
                    target, state = stacked[name], opt.state.get(param)
                    if not state:
                        if self._group_steps[key] == 0:
                            mine_opt.state.pop(target, None)
                        continue
                    mine = mine_opt.state[target]
                    if not mine:
                        # where torch's Adam keeps it: on the parameter's device only when fused
                        device = target.device if self.optimizer_impl == "fused" else "cpu"
                        mine["step"] = torch.tensor(0.0, device=device, dtype=torch.float32)
                        mine["exp_avg"] = torch.zeros_like(target, memory_format=torch.preserve_format)
                        mine["exp_avg_sq"] = torch.zeros_like(target, memory_format=torch.preserve_format)
                    mine["step"].fill_(float(self._group_steps[key]))
                    run_view(name, mine["exp_avg"], run).copy_(state["exp_avg"])
                    run_view(name, mine["exp_avg_sq"], run).copy_(state["exp_avg_sq"])
        if upd.target_updater is not None:
            self._counters[run] = int(upd.target_updater.counter)
        self._frozen.pop(run, None)
        self.failures.pop(run, None)
        self._alive[run] = True

    def _check_run(self, run: int) -> int:
        return check_run_index(run, self.num_runs)

    def state_dict(self) -> dict:
        """The whole engine: stacked networks, target networks, Adam states, counters, failed runs."""
        return {
            "networks": {net: m.state_dict() for net, m in self.nets.items()},
            "targets": {net: m.state_dict() for net, m in self.targets.items()},
            "optimizers": {key: opt.state_dict() for key, opt in self.optimizers.items()},
            "step_count": self.step_count,
            "group_steps": dict(self._group_steps),
            "counters": list(self._counters),
            "failures": dict(self.failures),
            "frozen": dict(self._frozen),
        }

    def load_state_dict(self, state: dict) -> None:
        for net, m in self.nets.items():
            m.load_state_dict(state["networks"][net])
        for net, m in self.targets.items():
            m.load_state_dict(state["targets"][net])
        for key, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][key])
        self.step_count = int(state["step_count"])
        self._group_steps = {k: int(v) for k, v in state["group_steps"].items()}
        self._counters = [int(c) for c in state["counters"]]
        self.failures = {int(k): v for k, v in state["failures"].items()}
        self._frozen = {int(k): v for k, v in state["frozen"].items()}
        self._alive.fill_(True)
        for run in self.failures:
            self._alive[run] = False


# ------------------------------------------------------------------------------------------- BC
class StackedBCUpdater(StackedLossUpdater):
    r"""``K`` behavioural-cloning runs (:class:`~torchrl_vfo._torchrl_fixes.SingleForwardBCLoss`,
    ``loss_bc = -E[log pi(a|s)]`` over every row of the batch) as one stacked computation.

    The runs may differ in their learning rate only. A custom ``loss_function`` (which makes
    ``BCLoss`` regress a sampled action instead) is refused. See :class:`StackedLossUpdater`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.trainers.algorithms import build_algorithm
        >>> from torchrl_vfo.trainers.stacked_baselines import stack_updaters
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> updaters = []
        >>> for seed in range(3):
        ...     _ = torch.manual_seed(seed)
        ...     updaters.append(build_algorithm("bc", 3, spec, num_cells=(16,))[0])
        >>> engine = stack_updaters(updaters)
        >>> batch = TensorDict(observation=torch.randn(3, 8, 3), action=spec.rand((3, 8)), batch_size=[3, 8])
        >>> out = engine.update(batch)
        >>> type(engine).__name__, out["loss_bc"].shape, out["failed"].tolist()
        ('StackedBCUpdater', torch.Size([3]), [False, False, False])
        >>> engine.policy_action(torch.randn(3, 5, 3)).shape
        torch.Size([3, 5, 2])
    """

    loss_class = SingleForwardBCLoss
    networks = ("actor_network",)

    def _loss_settings(self, loss) -> dict:
        if loss.loss_function is not None or getattr(loss.tensor_keys, "pad_mask", None) is not None:
            raise NotImplementedError("The stacked BC computes -log pi(a|s): a custom loss_function or a padding "
                                      "mask (BCLoss's other forms) is not supported.")
        return {"reduction": loss.reduction}

    def _setup(self, updaters) -> None:
        if self._template_loss.reduction != "mean":
            raise NotImplementedError(f"The stacked BC supports reduction='mean' only, got "
                                      f"{self._template_loss.reduction!r}.")

    def _compute(self, batch):
        action = batch.get(self._keys.action)
        if not action.is_floating_point():
            raise NotImplementedError("The stacked BC needs continuous (floating-point) actions.")
        ok, action = _finite_rows(action)
        loss_bc = self._losses_fn(self._inputs(batch, "actor_network"), action)
        return {"loss_bc": loss_bc}, {}, [(ok, "non-finite action")]

    def _losses(self, obs, action):
        return -self._dist("actor_network", obs).log_prob(action).mean(1)


# ------------------------------------------------------------------------------------------ BCO
class StackedBCOUpdater(StackedLossUpdater):
    r"""``K`` BCO(0) runs (:class:`~torchrl_vfo.objectives.BCOLoss`) as one stacked computation.

    Per run: ``loss_inverse = -E_{D_B}[log p(a | s, s')]`` on the background rows; the expert rows
    labelled with the inverse model's most likely action (no gradient); ``loss_actor = -E[log
    pi(a|s)]`` on every row (background rows with their actions, expert rows with the labels);
    ``label_error`` the mean absolute error of the background rows' labels. The phases of the
    single-run updaters (``build_algorithm``'s: ``pretrain_steps`` updates of ``loss_inverse``,
    then ``loss_actor``) are shared by all runs. The runs may differ in their learning rate only.
    See :class:`StackedLossUpdater`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.trainers.algorithms import build_algorithm
        >>> from torchrl_vfo.trainers.stacked_baselines import stack_updaters
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> updaters = []
        >>> for seed in range(2):
        ...     _ = torch.manual_seed(seed)
        ...     updaters.append(build_algorithm("bco", 3, spec, num_cells=(16,), pretrain_steps=1)[0])
        >>> engine = stack_updaters(updaters)
        >>> action = spec.rand((2, 8))
        >>> action[:, :4] = float("nan")  # expert rows: no action
        >>> batch = TensorDict({"observation": torch.randn(2, 8, 3), ("next", "observation"): torch.randn(2, 8, 3),
        ...     "action": action, "is_expert": (torch.arange(8) < 4).expand(2, 8).unsqueeze(-1)}, [2, 8])
        >>> sorted(engine.update(batch).keys())  # the inverse-model phase
        ['failed', 'label_error', 'loss_actor', 'loss_inverse']
        >>> out = engine.update(batch)  # the policy phase
        >>> out["loss_actor"].shape, engine.step_count
        (torch.Size([2]), 2)
    """

    loss_class = BCOLoss
    networks = ("inverse_model", "actor_network")

    def _compute(self, batch):
        name = type(self).__name__
        flag = self._expert_flag(batch)
        n = batch.batch_size[1]
        background = torch.ones(n, dtype=torch.bool, device=batch.device) if flag is None else ~flag
        rows = as_rows(background)
        if num_rows(rows) == 0:
            raise ValueError(f"{name}: the batch has no background row to fit the inverse model on.")
        action = batch.get(self._keys.action, None)
        if action is None:
            raise KeyError(f"{name} needs {self._keys.action!r} on the background rows.")
        ok, action_bg = _finite_rows(action[:, rows])
        labelled = None if flag is None or not bool(flag.any()) else as_rows(flag)
        inv_lab = None if labelled is None else self._inputs(batch, "inverse_model", labelled)
        loss_inverse, loss_actor, label_error = self._losses_fn(
            self._inputs(batch, "inverse_model", rows), action_bg, action, rows, labelled, inv_lab,
            self._inputs(batch, "actor_network"))
        return ({"loss_inverse": loss_inverse, "loss_actor": loss_actor}, {"label_error": label_error},
                [(ok, "non-finite background action")])

    def _losses(self, inv_bg, action_bg, action, rows, labelled, inv_lab, actor_in):
        inverse_dist = self._dist("inverse_model", inv_bg)
        loss_inverse = -inverse_dist.log_prob(action_bg).mean(1)
        action = action.clone()
        action[:, rows] = action_bg
        label_error = loss_inverse.new_zeros(loss_inverse.shape).detach()
        if labelled is not None:
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                action[:, labelled] = BCOLoss._most_likely(self._dist("inverse_model", inv_lab))
            # the background rows' labels come from the distribution loss_inverse already built
            label_error = (BCOLoss._most_likely(inverse_dist) - action_bg).abs().flatten(1).mean(1)
        loss_actor = -self._dist("actor_network", actor_in).log_prob(action).mean(1)
        return loss_inverse, loss_actor, label_error


# ----------------------------------------------------------------------------------------- SQIL
class StackedSQILUpdater(StackedLossUpdater):
    r"""``K`` offline SQIL runs (:class:`~torchrl_vfo.objectives.OfflineSQILLoss`, with the
    ``HardUpdate`` target network of ``build_algorithm``) as one stacked computation.

    Per run, on every row: ``loss_qvalue = E[(Q(s, a) - td_target(r, Q_target(s', a')))^2]`` with
    ``a' ~ pi(s')``, and ``loss_actor = -E[w log pi(a|s)]`` with ``w = advantage_weights(Q(s, a) -
    Q(s, ã))``, ``ã ~ pi(s)`` (both samples without gradient); each run keeps its own target
    network and target counter. The per-row absolute TD error is written into the batch at the
    loss's ``priority`` key (``[K, B]``), as the single-run loss does. The runs may differ in
    their learning rate, ``temperature`` and ``max_weight``.

    The samples ``a'`` and ``ã`` are drawn from each run's own generator
    (:attr:`generators`, seeded by ``seeds``), by the policy distribution's own ``sample()``
    on that run's rows, ``a'`` first: the draws a single-run updater makes from the global
    generator in that generator's state. A run's updates therefore depend only on its own
    batches and seed, not on the runs stacked with it. The per-run draw costs one small
    distribution per run and sample (``2 K`` per update).

    Keyword Args:
        seeds (sequence of int, optional): one seed per run for the policy samples. Defaults to
            ``K`` seeds drawn from the global generator.

    See :class:`StackedLossUpdater` for the other arguments.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.trainers.algorithms import build_algorithm
        >>> from torchrl_vfo.trainers.stacked_baselines import stack_updaters
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> updaters = []
        >>> for seed, temperature in enumerate([0.5, 2.0]):
        ...     _ = torch.manual_seed(seed)
        ...     updaters.append(build_algorithm("sqil", 3, spec, num_cells=(16,), temperature=temperature)[0])
        >>> engine = stack_updaters(updaters, seeds=[0, 1])
        >>> batch = TensorDict({"observation": torch.randn(2, 8, 3), "action": spec.rand((2, 8)),
        ...     ("next", "observation"): torch.randn(2, 8, 3), ("next", "reward"): torch.ones(2, 8, 1),
        ...     ("next", "terminated"): torch.zeros(2, 8, 1, dtype=torch.bool)}, [2, 8])
        >>> out = engine.update(batch)
        >>> out["loss_qvalue"].shape, batch["td_error"].shape, engine.settings["temperature"]
        (torch.Size([2]), torch.Size([2, 8]), [0.5, 2.0])
    """

    loss_class = OfflineSQILLoss
    networks = ("value_network", "actor_network")
    per_run = ("temperature", "max_weight")

    def __init__(self, updaters: Sequence[LossUpdater], *, seeds: Sequence[int] | None = None,
                 precision: str = "fp32", optimizer: str = "fused", compile: bool = False) -> None:
        super().__init__(updaters, precision=precision, optimizer=optimizer, compile=compile)
        if seeds is None:
            seeds = torch.randint(2**62, (self.num_runs,)).tolist()
        self.seeds = _per_run("seeds", list(seeds), self.num_runs, int)
        self.generators = [torch.Generator(device=self._device).manual_seed(s) for s in self.seeds]

    @classmethod
    def from_updaters(cls, updaters: Sequence[LossUpdater], *, seeds: Sequence[int] | None = None,
                      precision: str = "fp32", optimizer: str = "fused", compile: bool = False):
        """An engine running the given single-run updaters from their current state; ``seeds``:
        the seeds of the runs' policy samples (see the class docstring)."""
        return cls(updaters, seeds=seeds, precision=precision, optimizer=optimizer, compile=compile)

    def _loss_settings(self, loss) -> dict:
        return {**self._td_settings(loss), "temperature": float(loss.temperature), "max_weight": loss.max_weight}

    def _setup(self, updaters) -> None:
        loss = self._template_loss
        if self._target_nets != ("value_network",):
            raise NotImplementedError("The stacked SQIL needs the HardUpdate target network of the Q-function "
                                      "(build_algorithm's PeriodicHardUpdate).")
        obs_key = loss.value_network.in_keys[0]
        if self._dists["actor_network"][0] != [obs_key]:
            raise NotImplementedError(f"The stacked SQIL needs a policy reading {obs_key!r} only, as the "
                                      "Q-function's observation.")
        self._setup_td()
        self._setup_weights()

    def _sample(self, obs: torch.Tensor, like: torch.Tensor, outs=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(ok, a)``: each run's sample of its policy at ``obs[k]``, drawn from its generator;
        a run whose distribution parameters are not finite (a distribution would refuse them)
        gets zeros and ``ok`` false. ``outs``: the actor's outputs at ``obs`` when already
        computed (their values are used, without gradient)."""
        _, _, dist_class, dist_kwargs, _ = self._dists["actor_network"]
        with torch.no_grad():
            if outs is None:
                outs = self._run_net("actor_network", obs)
            params = {d: v.detach() for d, v in self._dist_params("actor_network", outs).items()}
            ok = torch.stack([torch.isfinite(v).flatten(1).all(1) for v in params.values()]).all(0)
            samples = []
            for run, good in enumerate(ok.tolist()):
                if not good:
                    samples.append(torch.zeros_like(like[run]))
                    continue
                dist = dist_class(**{d: v[run] for d, v in params.items()}, **dist_kwargs)
                with _drawing_from(self.generators[run]):
                    samples.append(dist.sample())
        return ok, torch.stack(samples)

    def _compute(self, batch):
        keys = self._keys
        obs_key, _ = self._template_loss.value_network.in_keys
        obs, next_obs = batch.get(obs_key), batch.get(next_key(obs_key))
        ok, action = _finite_rows(batch.get(keys.action))
        ok_next, next_action = self._sample(next_obs, action)
        # the policy at s, with gradient, serves both the sample ã (drawn after a', as the single
        # run draws them) and the actor loss: one forward pass instead of two
        actor_outs = self._run_net("actor_network", obs)
        ok_now, sampled = self._sample(obs, action, actor_outs)
        steps = self._steps(batch)
        loss_q, loss_actor, diag, td_error = self._losses_fn(
            obs, action, next_obs, next_action, sampled, batch.get(next_key(keys.reward)),
            batch.get(next_key(keys.terminated)), steps, actor_outs)
        batch.set(keys.priority, td_error)
        checks = [(ok, "non-finite action (offline SQIL needs the expert actions)"),
                  (ok_next & ok_now, "non-finite policy distribution")]
        return {"loss_qvalue": loss_q, "loss_actor": loss_actor}, diag, checks

    def _losses(self, obs, action, next_obs, next_action, sampled, reward, terminated, steps, actor_outs):
        q = self._run_net("value_network", obs, action)
        with torch.no_grad():
            next_q = self._run_net("value_network", next_obs, next_action, target=True)
            target = td_target(reward, next_q, terminated, self.gamma, terminal_bootstrap=self.terminal_bootstrap,
                               steps=steps)
            baseline = self._run_net("value_network", obs, sampled)
            advantage = (q.detach() - baseline).squeeze(-1)
        td_error = (q.detach() - target).abs().squeeze(-1)
        loss_q = (q - target).pow(2).flatten(1).mean(1)
        weights, clipped = self._per_run_weights(advantage)
        loss_actor = -(weights * self._dist_of("actor_network", actor_outs).log_prob(action)).mean(1)
        diag = {"qvalue": q.detach().flatten(1).mean(1), "advantage": advantage.mean(1),
                "weight_mean": weights.mean(1), "clip_fraction": clipped.to(weights.dtype).mean(1)}
        return loss_q, loss_actor, diag, td_error

    def run_updater(self, run: int) -> LossUpdater:
        """See :meth:`StackedLossUpdater.run_updater`; the policy samples of the returned updater
        come from the global generator, as every single-run updater's do (:attr:`generators`
        holds run ``run``'s stream)."""
        return super().run_updater(run)

    def state_dict(self) -> dict:
        return {**super().state_dict(), "generators": [g.get_state() for g in self.generators]}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        for gen, s in zip(self.generators, state["generators"]):
            gen.set_state(s)


# -------------------------------------------------------------------------------------- SMODICE
class StackedSMODICEUpdater(StackedLossUpdater):
    r"""``K`` SMODICE runs (:class:`~torchrl_vfo.objectives.SMODICELoss`) as one stacked computation.

    Per run, on the background rows, with the residual ``e = td_target(r, V(s')) - V(s)`` (the
    loss's terminal convention): ``loss_value = (1 - gamma) E[V(s_0)] + E[f*(e)]`` (chi-square:
    ``f*(x) = x + x^2/2``; KL: ``log E[exp(e)]``), full gradient, no target network;
    ``loss_actor = -E[w log pi(a|s)]`` with ``w = f*'(e)`` detached (``relu(e + 1)`` or
    ``exp(e)``), clipped at the run's ``max_weight``. ``s_0`` is the batch's
    ``"initial_observation"`` (``[K, B, obs_dim]``: :class:`StackedBaselineSampler` draws it per
    run). The runs may differ in their learning rate and ``max_weight``.
    See :class:`StackedLossUpdater`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.trainers.algorithms import build_algorithm
        >>> from torchrl_vfo.trainers.stacked_baselines import stack_updaters
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> updaters = []
        >>> for seed in range(2):
        ...     _ = torch.manual_seed(seed)
        ...     updaters.append(build_algorithm("smodice", 3, spec, num_cells=(16,))[0])
        >>> engine = stack_updaters(updaters)
        >>> batch = TensorDict({"observation": torch.randn(2, 8, 3), "action": spec.rand((2, 8)),
        ...     "initial_observation": torch.randn(2, 8, 3), ("next", "observation"): torch.randn(2, 8, 3),
        ...     ("next", "reward"): torch.randn(2, 8, 1),
        ...     ("next", "terminated"): torch.zeros(2, 8, 1, dtype=torch.bool),
        ...     "is_expert": torch.zeros(2, 8, 1, dtype=torch.bool)}, [2, 8])
        >>> sorted(engine.update(batch).keys())
        ['failed', 'initial_value', 'loss_actor', 'loss_value', 'residual', 'weight_max', 'weight_mean']
    """

    loss_class = SMODICELoss
    networks = ("value_network", "actor_network")
    per_run = ("max_weight",)

    def _loss_settings(self, loss) -> dict:
        return {**self._td_settings(loss), "divergence": loss.divergence, "max_weight": loss.max_weight}

    def _setup(self, updaters) -> None:
        self._setup_td()
        self.divergence = self._template_loss.divergence
        clips = [check_max_weight(c) for c in self.settings["max_weight"]]
        self._clip = None if all(c is None for c in clips) else torch.tensor(
            [math.inf if c is None else c for c in clips], device=self._device).unsqueeze(-1)

    def _compute(self, batch):
        keys = self._keys
        flag = self._expert_flag(batch)
        rows = slice(None) if flag is None else as_rows(~flag)
        if num_rows(rows if flag is not None else slice(0, batch.batch_size[1])) == 0:
            raise ValueError(f"{type(self).__name__}: the batch has no background row left after masking "
                             "(alpha = 0?).")
        obs_key = self._template_loss.value_network.in_keys[0]
        sel = {name: batch.get(key)[:, rows] for name, key in (
            ("obs", obs_key), ("next_obs", next_key(obs_key)), ("initial", keys.initial_observation),
            ("reward", next_key(keys.reward)), ("terminated", next_key(keys.terminated)))}
        steps = self._steps(batch)
        ok, action = _finite_rows(batch.get(keys.action)[:, rows])
        loss_value, loss_actor, diag = self._losses_fn(
            sel["obs"], sel["next_obs"], sel["initial"], sel["reward"], sel["terminated"],
            None if steps is None else steps[:, rows], action, self._inputs(batch, "actor_network", rows))
        return {"loss_value": loss_value, "loss_actor": loss_actor}, diag, [(ok, "non-finite background action")]

    def _losses(self, obs, next_obs, initial, reward, terminated, steps, action, actor_in):
        n = obs.shape[1]
        # V(s), V(s'), V(s0) in one pass, all with gradient (SMODICE's full-gradient update)
        values = self._run_net("value_network", torch.cat([obs, next_obs, initial], 1))
        v, v_next, v0 = values[:, :n], values[:, n:2 * n], values[:, 2 * n:]
        target = td_target(reward, v_next, terminated, self.gamma, terminal_bootstrap=self.terminal_bootstrap,
                           steps=steps)
        residual = (target - v).squeeze(-1)
        initial_term = (1 - self.gamma) * v0.flatten(1).mean(1)
        if self.divergence == "chi":
            loss_value = initial_term + (residual + 0.5 * residual**2).mean(1)
        else:
            loss_value = initial_term + torch.logsumexp(residual, 1) - math.log(n)
        r = residual.detach()
        weights = torch.relu(r + 1.0) if self.divergence == "chi" else torch.exp(r)
        if self._clip is not None:
            weights = torch.minimum(weights, self._clip)
        loss_actor = -(weights * self._dist("actor_network", actor_in).log_prob(action)).mean(1)
        diag = {"initial_value": v0.detach().flatten(1).mean(1), "residual": r.mean(1),
                "weight_mean": weights.mean(1), "weight_max": weights.amax(1)}
        return loss_value, loss_actor, diag


# ----------------------------------------------------------------------------------------- DILO
class StackedDILOUpdater(StackedLossUpdater):
    r"""``K`` DILO runs (:class:`~torchrl_vfo.objectives.DILOLoss`) as one stacked computation.

    Per run, with ``delta = gamma (1 - terminated) V(s', s'') - V(s, s')`` and ``f*`` the
    chi-square conjugate: ``loss_value = (1 - lamda) E_B[V] + lamda (beta E_E[f*(delta)] +
    (1 - beta) E_B[f*(delta) - delta])`` (full gradient), and AWR on the background rows with
    weights ``advantage_weights(V(s, s'))``. The rows that count are each run's own: a row whose
    ``("next", "next_valid")`` is false (``s''`` unknown) is left out of that run's means (a
    masked mean over the run's rows) and of its weights' batch maximum. The runs may differ in
    their learning rate, ``temperature`` and ``max_weight``. A run whose batch has no valid
    expert or background row (where ``DILOLoss`` raises) is stopped. See
    :class:`StackedLossUpdater`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.trainers.algorithms import build_algorithm
        >>> from torchrl_vfo.trainers.stacked_baselines import stack_updaters
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> updaters = []
        >>> for seed in range(2):
        ...     _ = torch.manual_seed(seed)
        ...     updaters.append(build_algorithm("dilo", 3, spec, num_cells=(16,))[0])
        >>> engine = stack_updaters(updaters)
        >>> batch = TensorDict({"observation": torch.randn(2, 8, 3), "action": spec.rand((2, 8)),
        ...     "is_expert": (torch.arange(8) < 4).expand(2, 8).unsqueeze(-1),
        ...     ("next", "observation"): torch.randn(2, 8, 3), ("next", "next_observation"): torch.randn(2, 8, 3),
        ...     ("next", "next_valid"): torch.ones(2, 8, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(2, 8, 1, dtype=torch.bool)}, [2, 8])
        >>> out = engine.update(batch)
        >>> out["loss_value"].shape, out["failed"].tolist()
        (torch.Size([2]), [False, False])
    """

    loss_class = DILOLoss
    networks = ("value_network", "actor_network")
    per_run = ("temperature", "max_weight")

    def _loss_settings(self, loss) -> dict:
        return {**self._td_settings(loss), "lamda": loss.lamda, "beta": loss.beta,
                "temperature": float(loss.temperature), "max_weight": loss.max_weight}

    def _setup(self, updaters) -> None:
        self._setup_td()
        self.lamda, self.beta = self._template_loss.lamda, self._template_loss.beta
        self._setup_weights()

    def _compute(self, batch):
        keys = self._keys
        name = type(self).__name__
        k, n = batch.batch_size
        flag = self._expert_flag(batch, required=True)
        if not bool(flag.any()) or bool(flag.all()):
            raise ValueError(f"{name} needs expert and background rows in every batch (0 < alpha < 1).")
        s_key, next_s_key = self._template_loss.value_network.in_keys
        valid = batch.get(next_key(keys.next_valid)).reshape(k, n)
        expert = flag & valid
        background = ~flag & valid
        bg = as_rows(~flag)
        ok, action = _finite_rows(batch.get(keys.action)[:, bg])
        steps = self._steps(batch)
        loss_value, loss_actor, diag = self._losses_fn(
            batch.get(s_key), batch.get(next_s_key), batch.get(next_key(keys.next_next_observation)),
            batch.get(next_key(keys.terminated)), None if steps is None else steps.reshape(k, n), valid, expert,
            background, bg, action, self._inputs(batch, "actor_network", bg))
        checks = [(ok, "non-finite background action"), (expert.any(1), "no valid expert row in its batch"),
                  (background.any(1), "no valid background row in its batch")]
        return {"loss_value": loss_value, "loss_actor": loss_actor}, diag, checks

    def _losses(self, s, next_s, next_next, terminated, steps, valid, expert, background, bg, action, actor_in):
        k, n = valid.shape
        # an invalid row's s'' is replaced by s': it is masked out anyway, and a NaN there would
        # still poison the gradients of the shared forward pass
        next_next = torch.where(valid.unsqueeze(-1), next_next, next_s)
        values = self._run_net("value_network", torch.cat([s, next_s], 1), torch.cat([next_s, next_next], 1))
        values = values.squeeze(-1)
        v, v_next = values[:, :n], values[:, n:]
        not_terminal = (~terminated.reshape(k, n)).to(v.dtype)
        gamma = self.gamma if steps is None else self.gamma ** steps.to(v.dtype)
        residual = gamma * not_terminal * v_next - v
        conj = chi_square_conjugate(residual)
        loss_value = (1 - self.lamda) * _masked_mean(v, background) + self.lamda * (
            self.beta * _masked_mean(conj, expert) + (1 - self.beta) * _masked_mean(conj - residual, background))
        rows = background[:, bg]
        # a row left out gets log-weight -inf: weight 0, and no part in the run's batch maximum
        advantage = torch.where(rows, v[:, bg].detach(), -math.inf)
        weights, clipped = self._per_run_weights(advantage)
        log_prob = self._dist("actor_network", actor_in).log_prob(action)
        loss_actor = -_masked_mean(weights * log_prob, rows)
        v_d = v.detach()
        diag = {"expert_value": _masked_mean(v_d, expert), "background_value": _masked_mean(v_d, background),
                "weight_mean": _masked_mean(weights, rows), "weight_max": weights.amax(1),
                "clip_fraction": _masked_mean(clipped.to(weights.dtype), rows)}
        return loss_value, loss_actor, diag


_BY_LOSS = {cls.loss_class: cls for cls in (StackedBCUpdater, StackedBCOUpdater, StackedSQILUpdater,
                                            StackedSMODICEUpdater, StackedDILOUpdater)}


def stack_updaters(updaters: Sequence, **kwargs):
    """One stacked engine for ``K`` single-run updaters of one algorithm, as
    :func:`~torchrl_vfo.trainers.algorithms.build_algorithm` returns them: ``VfOUpdater`` s (VfO-bin,
    VfO-disc, the AWR oracle) -> :class:`~torchrl_vfo.trainers.stacked.StackedVfOUpdater`,
    ``LossUpdater`` s -> the class of their loss type (:class:`StackedBCUpdater`,
    :class:`StackedBCOUpdater`, :class:`StackedSQILUpdater`, :class:`StackedSMODICEUpdater`,
    :class:`StackedDILOUpdater`). ``kwargs`` go to its ``from_updaters`` (``precision``,
    ``optimizer``, ``compile``; ``seeds`` for SQIL).

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.trainers.algorithms import build_algorithm
        >>> from torchrl_vfo.trainers.stacked_baselines import stack_updaters
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> for name in ("vfo_bin", "bc", "bco", "smodice", "dilo", "sqil"):
        ...     engine = stack_updaters([build_algorithm(name, 3, spec, num_cells=(8,))[0] for _ in range(2)])
        ...     print(name, type(engine).__name__, engine.num_runs)
        vfo_bin StackedVfOUpdater 2
        bc StackedBCUpdater 2
        bco StackedBCOUpdater 2
        smodice StackedSMODICEUpdater 2
        dilo StackedDILOUpdater 2
        sqil StackedSQILUpdater 2
    """
    updaters = list(updaters)
    if not updaters:
        raise ValueError("stack_updaters needs at least one updater.")
    if all(isinstance(u, VfOUpdater) for u in updaters):
        return StackedVfOUpdater.from_updaters(updaters, **kwargs)
    kinds = {(type(u), type(getattr(u, "loss", None))) for u in updaters}
    if len(kinds) > 1:
        names = sorted(f"{a.__name__}({b.__name__})" for a, b in kinds)
        raise ValueError(f"The updaters are of different kinds ({', '.join(names)}): a stacked engine runs one "
                         "algorithm.")
    kind, loss_type = kinds.pop()
    if kind is not LossUpdater:
        raise NotImplementedError(f"No stacked engine for {kind.__name__} updaters.")
    if loss_type not in _BY_LOSS:
        raise NotImplementedError(f"No stacked engine for LossUpdaters of {loss_type.__name__}: stacked are "
                                  f"{', '.join(sorted(t.__name__ for t in _BY_LOSS))} (and VfOUpdater).")
    return _BY_LOSS[loss_type].from_updaters(updaters, **kwargs)


# -------------------------------------------------------------------------------------- sampler
class _BufferView:
    """A mixture buffer seen with another transform (everything else is the buffer's)."""

    def __init__(self, buffer, transform) -> None:
        self._buffer = buffer
        self.transform = transform

    def __getattr__(self, name):
        return getattr(self._buffer, name)


class StackedBaselineSampler(StackedMixtureSampler):
    """:class:`~torchrl_vfo.trainers.stacked.StackedMixtureSampler` for every algorithm of the
    registry: also the buffers of :func:`~torchrl_vfo.trainers.algorithms.make_sampler` whose
    transform ends with an :class:`~torchrl_vfo.transforms.InitialObservationSampler`
    (SMODICE's), which draws one initial observation per row of a ``[B]`` batch and cannot take
    a ``[K, B]`` one.

    The buffer's other transforms are applied to the ``[K, B]`` batch as
    ``StackedMixtureSampler`` applies them; the initial observations of run ``k``'s rows are
    then drawn uniformly with replacement (as ``InitialObservationSampler`` draws them) from
    ``initial_generators[k]``, a generator of its own seeded from ``seeds[k]`` (the single-run
    transform draws from the global generator, or its own ``generator``). Everything else, DILO's
    ``s''`` entries included (plain entries of both datasets), is ``StackedMixtureSampler``'s.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.trainers.algorithms import algorithm_spec, make_sampler
        >>> from torchrl_vfo.trainers.stacked_baselines import StackedBaselineSampler
        >>> def data(n, action):
        ...     td = TensorDict({"observation": torch.randn(n, 3), ("next", "observation"): torch.randn(n, 3),
        ...                      ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        ...                      ("next", "done"): torch.zeros(n, 1, dtype=torch.bool), "step": torch.arange(n) % 5,
        ...                      ("next", "reward"): torch.zeros(n, 1)}, [n])
        ...     if action:
        ...         td["action"] = torch.rand(n, 2)
        ...     return td
        >>> rb = make_sampler(algorithm_spec("smodice"), data(40, False), data(40, True), batch_size=8)
        >>> batch = StackedBaselineSampler(rb, seeds=[0, 1, 2]).sample()
        >>> batch["initial_observation"].shape
        torch.Size([3, 8, 3])
    """

    def __init__(self, buffer, *, seeds: Sequence[int]) -> None:
        buffers = list(buffer) if isinstance(buffer, (list, tuple)) else [buffer]
        views, initials = [], []
        for rb in buffers:
            view, initial = self._split_initial(rb)
            views.append(view)
            initials.append(initial)
        if len({i is None for i in initials}) > 1:
            raise ValueError("Some of the runs' buffers draw initial observations and others do not: "
                             "stacked runs need buffers of one algorithm.")
        self._initial = initials[0]
        super().__init__(views if isinstance(buffer, (list, tuple)) else views[0], seeds=seeds)
        # a stream of its own per run (a seed drawn from seeds[k], not seeds[k] itself, whose
        # stream the row indices already use)
        self.initial_generators = []
        self._pool = self._pool_offsets = self._pool_lengths = None
        if self._initial is not None:
            run_initials = initials * len(self.seeds) if len(initials) == 1 else initials
            pools, where = distinct_sources([init.initial_observations for init in run_initials],
                                            lambda a, b: a is b)
            if len({(tuple(p.shape[1:]), p.dtype) for p in pools}) > 1:
                raise ValueError("The runs' initial observations have different shapes or dtypes.")
            self._pool = pools[0] if len(pools) == 1 else torch.cat(pools)
            self._pool_offsets, self._pool_lengths = source_offsets([p.shape[0] for p in pools], where)
            device = self._pool.device
            for s in self.seeds:
                seed = int(torch.randint(2**62, (1,), generator=torch.Generator().manual_seed(s)))
                self.initial_generators.append(torch.Generator(device=device).manual_seed(seed))

    @staticmethod
    def _split_initial(buffer):
        """``(buffer seen without its InitialObservationSampler, that sampler or None)``."""
        parts = buffer_transforms(buffer)
        initial = [t for t in parts if isinstance(t, InitialObservationSampler)]
        if len(initial) > 1 or (initial and parts[-1] is not initial[0]):
            raise NotImplementedError("StackedBaselineSampler supports one InitialObservationSampler, as the last "
                                      "transform of the buffer (what make_sampler builds).")
        if not initial:
            return buffer, None
        rest = parts[:-1]

        def apply(batch, rest=tuple(rest)):
            for t in rest:
                batch = t(batch)
            return batch

        return _BufferView(buffer, apply if rest else None), initial[0]

    def sample(self) -> TensorDictBase:
        """The next ``[K, B]`` batch."""
        batch = super().sample()
        if self._initial is None:
            return batch
        pool = self._pool
        n = batch.batch_size[1]
        index = torch.stack([
            torch.randint(length, (n,), generator=g, device=pool.device) + offset
            for g, length, offset in zip(self.initial_generators, self._pool_lengths, self._pool_offsets)
        ])
        batch.set(self._initial.out_key, pool[index])
        return batch

    def state_dict(self) -> dict:
        return {**super().state_dict(), "initial_generators": [g.get_state() for g in self.initial_generators]}

    def run_state_dict(self, run: int) -> dict:
        initial = [self.initial_generators[run].get_state()] if self.initial_generators else []
        return {**super().run_state_dict(run), "initial_generators": initial}

    def load_state_dict(self, state: dict) -> None:
        initial = state.get("initial_generators", [])
        if len(initial) != len(self.initial_generators):
            # checked first: a state without these streams would resume the s_0 draws afresh
            raise ValueError(f"The state has {len(initial)} initial-observation streams, this sampler "
                             f"{len(self.initial_generators)}: it is another buffer's sampler state.")
        super().load_state_dict(state)
        for gen, s in zip(self.initial_generators, initial):
            gen.set_state(s)
