"""Formulas shared by every torchrl_vfo loss: one definition each.

- :func:`td_target`: the TD(0) target ``r + gamma * v(s')`` with the paper's terminal convention.
- :func:`advantage_weights`: exponentiated, clipped (optionally normalised) advantage weights.

Paper: Bloesch et al. (2025), "Value from Observations", https://arxiv.org/abs/2507.06701.
"""
from __future__ import annotations

import contextlib
import copy
import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
)
from torch.compiler import is_compiling
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator
from torchrl.objectives.value.functional import td0_return_estimate

WEIGHT_NORMALIZATIONS = ("none", "batch_mean")


def require_keys(tensordict: TensorDictBase, keys, loss_name: str) -> None:
    """Raises a ``KeyError`` naming every missing key (and how to rename keys)."""
    missing = [k for k in keys if k not in tensordict.keys(include_nested=True)]
    if missing:
        raise KeyError(
            f"{loss_name} needs the entries {missing}, which are missing from the input "
            f"tensordict (it has {sorted(map(str, tensordict.keys(True, True)))}). "
            "Rename the keys the loss reads with `loss.set_keys(...)`."
        )


def check_finite(tensor: torch.Tensor, what: str) -> None:
    """Raises a ``ValueError`` when ``tensor`` holds NaN or inf (skipped under torch.compile).

    NaN and inf propagate through a sum, so a finite sum proves every entry finite with one
    reduction (``isfinite(...).all()`` issues five ops, and losses check every step); only a
    non-finite sum, which finite entries can also give by overflowing, is checked entry by entry.
    """
    if is_compiling() or math.isfinite(tensor.detach().sum()):
        return
    if not bool(torch.isfinite(tensor).all()):
        raise ValueError(
            f"{what} contains NaN or inf. Check the dataset, and that a reward was written for "
            "every row (expert rows have no reward until ObservationRewardTransform sets one)."
        )


def next_key(key):
    """``("next", key)`` for a string or nested key."""
    return ("next", key) if isinstance(key, str) else ("next", *key)


def gather(tensordict: TensorDictBase, keys, loss_name: str, index=None) -> dict:
    """``{key: tensordict[key][index]}`` (``index``: a tensor, a slice or ``None``, all rows); a
    missing key raises a ``KeyError`` naming every one."""
    out = {k: tensordict.get(k, None) for k in keys}
    if any(v is None for v in out.values()):
        require_keys(tensordict, keys, loss_name)
    if index is not None:
        out = {k: v[index] for k, v in out.items()}
    return out


def background_index(tensordict: TensorDictBase, is_expert_key) -> torch.Tensor | None:
    """Indices of the background rows (``None``: every row, as there is no expert flag)."""
    flag = tensordict.get(is_expert_key, None)
    if flag is None:
        return None
    if flag.dtype != torch.bool or flag.shape != (*tensordict.batch_size, 1):
        raise ValueError(
            f"{is_expert_key!r} must be a bool tensor of shape "
            f"{(*tensordict.batch_size, 1)}, got {flag.dtype} {tuple(flag.shape)}."
        )
    return (~flag.squeeze(-1)).nonzero().squeeze(-1)


def background_rows(tensordict: TensorDictBase, is_expert_key) -> torch.Tensor | slice | None:
    """:func:`background_index`, as a ``slice`` when the background rows are one contiguous
    block (how :class:`~torchrl_vfo.data.MixtureReplayBuffer` lays out a batch): the rows of a
    slice are views, where an index copies every entry it gathers. Use :func:`num_rows` for
    its length."""
    index = background_index(tensordict, is_expert_key)
    if index is None or index.numel() == 0:
        return index
    first, last = index[[0, -1]].tolist()
    if last - first + 1 == index.numel():
        return slice(first, last + 1)
    return index


def num_rows(rows: torch.Tensor | slice) -> int:
    """How many rows a :func:`background_rows` result selects."""
    return rows.stop - rows.start if isinstance(rows, slice) else rows.numel()


def row_means(metadata: dict) -> dict:
    """``{key: value.mean()}`` of same-shaped per-row tensors, in one reduction (a diagnostic
    mean costs three ops on a CPU, and losses report several every step)."""
    if not metadata:
        return {}
    means = torch.stack(list(metadata.values())).flatten(1).mean(1)
    return dict(zip(metadata, means.unbind()))


def check_reduction(reduction: str | None, allowed=("mean", "sum", "none")) -> str:
    """``None`` -> ``"mean"``; anything outside ``allowed`` is refused by name."""
    reduction = "mean" if reduction is None else reduction
    if reduction not in allowed:
        raise ValueError(f"reduction must be one of {allowed}, got {reduction!r}.")
    return reduction


def reduce_rows(loss: torch.Tensor, reduction: str, batch_size, index=None) -> torch.Tensor:
    """Reduces per-row losses; with ``"none"`` rows outside ``index`` (a tensor or a slice) are
    zeros of the input's batch."""
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        return loss.mean()
    if index is None:
        return loss
    out = torch.zeros(batch_size, dtype=loss.dtype, device=loss.device)
    out[index] = loss
    return out


def policy_log_prob(loss_module, data: dict) -> torch.Tensor:
    """``log pi(a|s)`` of ``data``'s rows for a loss with ``actor_network(_params)`` and an
    ``action`` key; the actions must be finite (an expert row's NaN action fails here)."""
    action = data[loss_module.tensor_keys.action]
    check_finite(action, "The background actions of the policy loss")
    dist = actor_dist_on(
        loss_module.actor_network, loss_module.actor_network_params,
        {k: data[k] for k in loss_module.actor_network.in_keys},
        swap=loss_module._swap_actor,
    )
    log_prob = dist.log_prob(action)
    if log_prob.shape != action.shape[:1]:
        raise RuntimeError(
            f"log_prob of shape {tuple(log_prob.shape)} does not match the batch "
            f"{tuple(action.shape[:1])}: the actor's distribution must have the action as event."
        )
    return log_prob


def holds_module_tensors(module: torch.nn.Module, params: TensorDictBase) -> bool:
    """Whether every leaf of ``params`` *is* the module's own parameter or buffer (and vice versa).

    ``LossModule.convert_to_functional`` keeps a loss's online parameters as the module's own
    ``Parameter`` objects; swapping them in with ``to_module`` is then a no-op that still costs
    ~0.1 ms per call on a CPU. Losses check this once, at construction, and skip that swap.
    """
    own = dict(module.named_parameters())
    own.update(module.named_buffers())
    leaves = dict(params.items(True, True))
    if len(own) != len(leaves):
        return False
    for key, value in leaves.items():
        mine = own.get(key if isinstance(key, str) else ".".join(key))
        if mine is value:
            continue
        # buffers are held as other tensor objects over the same storage
        same_view = (
            mine is not None
            and not isinstance(mine, torch.nn.Parameter)
            and mine.data_ptr() == value.data_ptr()
            and mine.shape == value.shape
            and mine.stride() == value.stride()
        )
        if not same_view:
            return False
    return True


def params_in(module, params: TensorDictBase, *, swap: bool = True):
    """Context putting ``params`` into ``module`` (``swap=False``: they already are its tensors)."""
    if not swap:
        return contextlib.nullcontext()
    return params.to_module(module, preserve_module_state=False)


def run_value_on(
    value_network: TensorDictModule,
    params: TensorDictBase,
    inputs: dict,
    value_key,
    *,
    swap: bool = True,
    shadow: ShadowModule | None = None,
) -> torch.Tensor:
    """Evaluates a functional value network on ``{in_key: tensor}`` inputs (no TD indexing);
    with a :class:`ShadowModule`, ``params`` are evaluated in a copy that holds them."""
    if is_plain_module(value_network) and value_network.out_keys[0] == value_key:
        # exactly what TensorDictModule.forward computes, without building a tensordict
        args = [inputs[k] for k in value_network.in_keys]
        if shadow is not None:
            return shadow(value_network, params)(*args)
        with params_in(value_network, params, swap=swap):
            return value_network.module(*args)
    batch = next(iter(inputs.values())).shape[:1]
    td = TensorDict(inputs, batch_size=batch)
    with params_in(value_network, params, swap=swap):
        value_network(td)
    return td.get(value_key)


def is_plain_module(module, *, single_output: bool = True) -> bool:
    """A bare ``TensorDictModule``/``ValueOperator``: no hooks, plain ``forward`` (and, with
    ``single_output``, one output)."""
    return (
        type(module) in (TensorDictModule, ValueOperator)
        and (len(module.out_keys) == 1 or not single_output)
        and not module._forward_hooks
        and not module._forward_pre_hooks
        and getattr(module, "method", None) in (None, "forward")
        and not getattr(module, "out_to_in_map", None)
    )


def plain_actor_parts(actor):
    """``(network, probabilistic_module)`` when ``actor`` is exactly a TorchRL
    ``ProbabilisticActor`` of one plain ``TensorDictModule`` whose outputs are the distribution's
    parameters, followed by its ``ProbabilisticTensorDictModule`` (what ``make_actor`` builds and
    the usual TorchRL actors are); ``None`` otherwise."""
    if type(actor) not in (ProbabilisticActor, ProbabilisticTensorDictSequential):
        return None
    if actor._forward_hooks or actor._forward_pre_hooks or len(actor.module) != 2:
        return None
    net, prob = actor.module
    if not is_plain_module(net, single_output=False) or not isinstance(prob, ProbabilisticTensorDictModule):
        return None
    if not set(prob.in_keys) <= set(net.out_keys) or prob._forward_hooks or prob._forward_pre_hooks:
        return None
    return net, prob


def actor_dist_on(actor, params: TensorDictBase, inputs: dict, *, swap: bool = True):
    """``actor.get_dist`` on ``{in_key: tensor}`` inputs. For a plain actor
    (:func:`plain_actor_parts`, checked on every call so that hooks added later are honoured)
    the network runs on tensors and the distribution is built from its outputs, exactly as
    ``get_dist`` does, without the tensordict round trip (~0.3 ms per call on a CPU); any other
    actor goes through ``get_dist``."""
    parts = plain_actor_parts(actor)
    if parts is None:
        batch = next(iter(inputs.values())).shape[:1]
        with params_in(actor, params, swap=swap):
            return actor.get_dist(TensorDict(inputs, batch_size=batch))
    net, prob = parts
    with params_in(actor, params, swap=swap):
        out = net.module(*[inputs[k] for k in net.in_keys])
    outs = dict(zip(net.out_keys, out if isinstance(out, tuple) else (out,)))
    kwargs = {
        (dist_key[-1] if isinstance(dist_key, tuple) else dist_key): outs[td_key]
        for dist_key, td_key in zip(prob.dist_keys, prob.in_keys)
    }
    return prob.distribution_class(**kwargs, **dict(prob.distribution_kwargs))


class ShadowModule:
    """A copy of a plain value network whose tensors *are* a loss's target parameters.

    ``HardUpdate``/``SoftUpdate`` and ``load_state_dict`` write target parameters in place, so
    the copy stays in sync; it is rebuilt when the parameters are replaced: the owning loss calls
    :meth:`reset` from ``_apply`` (``.to(device)``, ``.double()``...), and every call compares
    the storage of the first and last parameter with the copy's (walking every leaf of a
    ``TensorDictParams`` costs ~100 Python calls). Evaluating it costs one plain forward, where
    swapping the target parameters into the online module with ``to_module`` costs ~0.15 ms more
    per call on a CPU. Not a submodule: it adds nothing to ``state_dict`` or ``parameters()``.
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Forgets the copy: the next call rebuilds it from the parameters it is given."""
        self._module = None
        self._ends = None
        self._ptrs = None

    def _end_ptrs(self, params: TensorDictBase) -> tuple:
        return tuple(params.get(key).data_ptr() for key in self._ends)

    def __call__(self, value_network: TensorDictModule, params: TensorDictBase) -> torch.nn.Module:
        if self._module is None or self._end_ptrs(params) != self._ptrs:
            shadow = copy.deepcopy(value_network)
            params.to_module(shadow)
            keys = list(params.keys(True, True))
            self._module, self._ends = shadow.module, (keys[0], keys[-1])
            self._ptrs = self._end_ptrs(params)
        return self._module


def td_target(
    reward: torch.Tensor,
    next_value: torch.Tensor,
    terminated: torch.Tensor,
    gamma,
    *,
    terminal_bootstrap: bool,
) -> torch.Tensor:
    r"""The TD(0) target of VfO, used by every loss that needs one.

    ``target = r + gamma * v(s')`` for non-terminal transitions (a truncated transition is not a
    terminal one). For a transition whose ``("next", terminated)`` is true, the value of ``s'`` is
    ``r / (1 - gamma)`` when ``terminal_bootstrap`` (Appendix A: "continue receiving the same
    reward"), so ``target = r / (1 - gamma)``; otherwise it is ``0`` and ``target = r``.

    Without the bootstrap this is TorchRL's
    :func:`~torchrl.objectives.value.functional.td0_return_estimate`; with it, the value of a
    terminal ``s'`` is replaced rather than zeroed, in one ``torch.where``. ``gamma`` comes from
    the loss's :class:`~torchrl.objectives.value.TD0Estimator`
    (``loss.make_value_estimator(gamma=...)``).

    Examples:
        >>> import torch
        >>> from torchrl_vfo.objectives import td_target
        >>> r, v, term = torch.ones(2, 1), torch.zeros(2, 1), torch.tensor([[False], [True]])
        >>> td_target(r, v, term, 0.5, terminal_bootstrap=True).squeeze(-1)
        tensor([1., 2.])
    """
    if not (reward.shape == next_value.shape == terminated.shape):
        raise ValueError(
            f"reward {tuple(reward.shape)}, next value {tuple(next_value.shape)} and terminated "
            f"{tuple(terminated.shape)} must have the same shape."
        )
    if terminal_bootstrap:
        return reward + gamma * torch.where(terminated, reward / (1 - gamma), next_value)
    return td0_return_estimate(gamma, next_value, reward, terminated)


def advantage_weights(
    advantage: torch.Tensor,
    temperature: float,
    max_weight: float,
    normalization: str = "none",
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""``w = min(exp(A / temperature), max_weight)``, the weight of exponentiated AWR.

    With ``normalization="batch_mean"`` the weights are divided by their batch mean (after
    clipping), so that the policy loss keeps the scale of behaviour cloning whatever the
    advantage scale. Returns ``(weights, clipped)`` where ``clipped`` flags the clipped rows.
    """
    if normalization not in WEIGHT_NORMALIZATIONS:
        raise ValueError(
            f"Unknown weight normalization {normalization!r}: expected one of {WEIGHT_NORMALIZATIONS}."
        )
    log_w = advantage / temperature
    log_max = math.log(max_weight)
    clipped = log_w > log_max
    weights = torch.exp(log_w.clamp_max(log_max))
    if normalization == "batch_mean" and weights.numel():
        weights = weights / weights.mean().clamp_min(1e-8)
    return weights, clipped


def check_positive(name: str, value: float) -> float:
    """Validates a strictly positive, finite hyperparameter."""
    value = float(value)
    if not (value > 0 and value < float("inf")):
        raise ValueError(f"{name} must be a positive finite number, got {value}.")
    return value


def loss_output(loss: torch.Tensor, metadata: dict, batch_size, reduction: str) -> TensorDict:
    """The output of a loss: ``loss_*`` entries plus detached diagnostics.

    With ``reduction="none"`` it has the input's batch size and per-row (or broadcast)
    diagnostics; otherwise it is a scalar tensordict.
    """
    batch_size = batch_size if reduction == "none" else []
    out = TensorDict(loss, batch_size=batch_size)
    for key, value in metadata.items():
        if value.requires_grad:
            value = value.detach()
        if value.ndim == 0 and len(batch_size):
            value = value.expand(batch_size)
        out.set(key, value)
    return out


def detach_output(out: TensorDictBase) -> TensorDictBase:
    """``out`` with every entry that carries a graph detached, in place (an update's output:
    its ``loss_*`` entries; the diagnostics of :func:`loss_output` are already detached, and
    detaching them again would cost one op per entry per update)."""
    for key, value in list(out.items(True, True)):
        if value.requires_grad:
            out.set(key, value.detach())
    return out


class TD0KeysMixin:
    """What the TD(0)-based VfO losses share: ``in_keys``, key forwarding to the value
    estimator, and ``make_value_estimator`` (the only place ``gamma`` is set).

    A subclass defines ``_set_in_keys`` and ``SUPPORTED_VALUE_ESTIMATORS``; its
    ``tensor_keys`` have ``value``, ``reward``, ``done`` and ``terminated``.
    """

    _in_keys = None
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)

    def _estimator_keys(self) -> dict:
        keys = self.tensor_keys
        return {
            "value": keys.value,
            "reward": keys.reward,
            "done": keys.done,
            "terminated": keys.terminated,
        }

    def _value_keys(self) -> list:
        """What the TD target reads: ``s``, ``s'``, ``("next", reward)``, ``("next", terminated)``."""
        obs_keys = list(self.value_network.in_keys)
        keys = self.tensor_keys
        return [*obs_keys, *map(next_key, obs_keys), next_key(keys.reward), next_key(keys.terminated)]

    def _apply(self, fn, *args, **kwargs):
        # new parameter tensors (.to(device), .double()...): target copies are rebuilt on next use
        for value in vars(self).values():
            if isinstance(value, ShadowModule):
                value.reset()
        return super()._apply(fn, *args, **kwargs)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(**self._estimator_keys())
        self._set_in_keys()

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """Builds the TD(0) estimator that owns ``gamma`` (``make_value_estimator(gamma=0.99)``)."""
        if value_type is None:
            value_type = self.default_value_estimator
        gamma = hyperparams.get("gamma", 0.99)
        if not 0 <= gamma < 1:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}.")
        dispatch_value_estimator(
            self,
            value_type,
            supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys=self._estimator_keys(),
            **hyperparams,
        )
