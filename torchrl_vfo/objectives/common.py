"""Formulas shared by every torchrl_vfo loss: one definition each.

- :func:`td_target`: the TD(0) target ``r + gamma * v(s')`` with the paper's terminal convention.
- :func:`advantage_weights`: exponentiated, clipped (optionally normalised) advantage weights.

Paper: Bloesch et al. (2025), "Value from Observations", https://arxiv.org/abs/2507.06701.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch.compiler import is_compiling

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
    """Raises a ``ValueError`` when ``tensor`` holds NaN or inf (skipped under torch.compile)."""
    if not is_compiling() and not bool(torch.isfinite(tensor).all()):
        raise ValueError(
            f"{what} contains NaN or inf. Check the dataset, and that a reward was written for "
            "every row (expert rows have no reward until ObservationRewardTransform sets one)."
        )


def run_value(
    value_network: TensorDictModule,
    params: TensorDictBase,
    tensordict: TensorDictBase,
    value_key,
) -> torch.Tensor:
    """Evaluates a functional value network on the ``in_keys`` of ``tensordict``."""
    td = tensordict.select(*value_network.in_keys)
    with params.to_module(value_network, preserve_module_state=False):
        value_network(td)
    return td.get(value_key)


def td_target(
    value_estimator,
    tensordict: TensorDictBase,
    next_value: torch.Tensor,
    *,
    terminal_bootstrap: bool,
) -> torch.Tensor:
    r"""The TD(0) target of VfO, used by every loss that needs one.

    ``target = r + gamma * v(s')`` for non-terminal transitions (a truncated transition is not a
    terminal one). For a transition whose ``("next", terminated)`` is true, the value of ``s'`` is
    ``r / (1 - gamma)`` when ``terminal_bootstrap`` (Appendix A: "continue receiving the same
    reward"), so ``target = r / (1 - gamma)``; otherwise it is ``0`` and ``target = r``.

    The TD(0) part is computed by TorchRL's :class:`~torchrl.objectives.value.TD0Estimator`
    (``value_estimator``), which owns ``gamma`` and the reward/terminated keys.
    """
    target = value_estimator.value_estimate(tensordict, next_value=next_value)
    if terminal_bootstrap:
        keys = value_estimator.tensor_keys
        reward = tensordict.get(("next", keys.reward))
        terminated = tensordict.get(("next", keys.terminated))
        gamma = value_estimator.gamma
        target = target + torch.where(terminated, gamma * reward / (1 - gamma), 0.0)
    return target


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
    log_max = torch.log(torch.as_tensor(max_weight, dtype=advantage.dtype))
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
