"""An exponential moving average of a policy's weights, for evaluation."""
from __future__ import annotations

import contextlib
from collections.abc import Iterator

from tensordict import TensorDict
from torch import nn


class ActorWeightAverage:
    r"""Exponential moving average of a module's floating-point weights (parameters and buffers).

    After each optimiser step, :meth:`step` moves the average towards the current weights:
    :math:`\bar\theta_k = \text{decay}\,\bar\theta_{k-1} + (1 - \text{decay})\,\theta_k`, so it
    averages roughly the last :math:`1 / (1 - \text{decay})` steps. Training never reads it:
    :meth:`swapped_in` puts it into the module for the duration of a ``with`` block, to evaluate
    or export a policy whose return does not swing with its last few updates (the offline
    policies of :class:`~torchrl_vfo.trainers.VfOUpdater` move by several hundred return from
    one checkpoint to the next on HalfCheetah; README). The weights are read in place, so the
    average follows any optimiser that updates them in place (all of ``torch.optim``); build it
    after the module is on its device (``module.to`` replaces the tensors it reads).

    Args:
        module (nn.Module): the policy, e.g. a TorchRL ``ProbabilisticActor``.
        decay (float): in ``(0, 1)``; ``0.9999`` averages over ~10k steps.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from torchrl_vfo.trainers import ActorWeightAverage
        >>> net = nn.Linear(2, 1)
        >>> average = ActorWeightAverage(net, decay=0.5)
        >>> with torch.no_grad():
        ...     _ = net.weight.add_(2.0)
        >>> start = net.weight.detach().clone()
        >>> average.step()  # half-way from the starting weights to the new ones
        >>> with average.swapped_in():
        ...     torch.testing.assert_close(net.weight, start - 1.0)
        >>> torch.equal(net.weight, start)  # the trained weights are back
        True
    """

    def __init__(self, module: nn.Module, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"The weight average's decay must be in (0, 1), got {decay}.")
        self.module = module
        self.decay = float(decay)
        weights = TensorDict.from_module(module).data
        # the module's own tensors (views, no copy): they follow its in-place updates
        self._weights = weights.select(*(k for k, v in weights.items(True, True) if v.is_floating_point()))
        self.average = self._weights.clone()

    def step(self) -> None:
        """Moves the average towards the module's current weights (one foreach ``lerp_``)."""
        self.average.lerp_(self._weights, 1.0 - self.decay)

    def reset(self) -> None:
        """Restarts the average from the module's current weights."""
        self.average.update_(self._weights)

    @contextlib.contextmanager
    def swapped_in(self) -> Iterator[nn.Module]:
        """The module, holding the averaged weights inside the ``with`` block (its trained
        weights are put back on exit, also on an exception)."""
        with self.average.to_module(self.module):
            yield self.module

    def state_dict(self) -> dict:
        return {"decay": self.decay, "average": self.average.to_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Loads an average saved by :meth:`state_dict`; one over other weights raises a
        ``KeyError`` naming the difference (the average is left as it was)."""
        average = TensorDict(state["average"], batch_size=[])
        saved, own = set(average.keys(True, True)), set(self.average.keys(True, True))
        if saved != own:
            raise KeyError(
                f"the saved weight average does not match this module's weights (missing: "
                f"{sorted(map(str, own - saved))}, unexpected: {sorted(map(str, saved - own))})"
            )
        shapes = {k for k in own if average.get(k).shape != self.average.get(k).shape}
        if shapes:
            raise KeyError(f"the saved weight average has other shapes for {sorted(map(str, shapes))}")
        self.average.update_(average)
