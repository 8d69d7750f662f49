"""Training diagnostics along a learning curve: interval means of the updates' outputs and the
policy's entropy, recorded beside each evaluation (the benchmark's ``curves.csv``).

What a run's final return cannot say (is the value function fitting, are the advantages
informative, are the AWR weights clipped, has the policy collapsed) these columns say at every
evaluation point, so a grid that does not reproduce a finding carries its own evidence.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase


class IntervalMeans:
    """Means of the training diagnostics that :func:`~torchrl_vfo.trainers.fit` logs (its
    ``log`` callback, every ``log_every`` updates), one mean per interval between two
    evaluations.

    ``log(values, step)`` takes fit's ``{"train/<name>": float or [K floats]}`` (other keys,
    such as ``eval/...``, and ``train/failed`` are ignored); :meth:`pop` returns
    ``{"train_<name>": mean}`` (a list of ``K`` means for a stacked job's lists) over the values
    logged since the last ``pop`` and starts a new interval. Non-finite values (a stacked
    member's once it failed) are left out of their run's mean; a mean with no finite value is
    ``None``, written blank. The means are not checkpointed: after a resume, the interval's
    mean covers the updates since the resume.

    Examples:
        >>> from torchrl_vfo.evaluation.diagnostics import IntervalMeans
        >>> means = IntervalMeans()
        >>> means.log({"train/advantage": 1.0, "train/weight_mean": [1.0, 3.0], "eval/return_mean": 5.0}, 100)
        >>> means.log({"train/advantage": 3.0, "train/weight_mean": [2.0, float("nan")]}, 200)
        >>> means.pop()
        {'train_advantage': 2.0, 'train_weight_mean': [1.5, 3.0]}
        >>> means.pop()
        {}
    """

    def __init__(self) -> None:
        self._sums: dict[str, list[float]] = {}
        self._counts: dict[str, list[int]] = {}
        self._scalar: dict[str, bool] = {}

    def log(self, values: dict, step: int) -> None:
        for key, value in values.items():
            if not key.startswith("train/") or key == "train/failed":
                continue
            name = "train_" + key[len("train/"):]
            scalar = not isinstance(value, (list, tuple))
            vals = [float(value)] if scalar else [float(v) for v in value]
            if len(self._sums.get(name, ())) != len(vals):
                self._sums[name], self._counts[name] = [0.0] * len(vals), [0] * len(vals)
            for i, v in enumerate(vals):  # a run's non-finite value is left out of its mean alone
                if math.isfinite(v):
                    self._sums[name][i] += v
                    self._counts[name][i] += 1
            self._scalar[name] = scalar

    def pop(self) -> dict:
        out = {}
        for name, sums in self._sums.items():
            means = [s / n if n else None for s, n in zip(sums, self._counts[name])]
            out[name] = means[0] if self._scalar[name] else means
        self._sums, self._counts, self._scalar = {}, {}, {}
        return out


def probe_observations(data: TensorDictBase, keys: Sequence, size: int = 1024) -> TensorDictBase:
    """``size`` rows of a dataset at evenly spaced indices (a dataset is stored episode after
    episode, so its first rows would be one episode's), holding ``keys`` only: the fixed inputs
    on which :func:`policy_entropy` is measured through training.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.evaluation.diagnostics import probe_observations
        >>> data = TensorDict({"observation": torch.arange(10.).unsqueeze(-1), "action": torch.zeros(10, 1)}, [10])
        >>> probe_observations(data, ["observation"], size=3)["observation"].squeeze(-1)
        tensor([0., 4., 9.])
    """
    if len(data) == 0:
        raise ValueError("probe_observations: the dataset is empty")
    index = torch.linspace(0, len(data) - 1, min(size, len(data))).round().long()
    return data.select(*keys)[index].clone()


def policy_entropy(actor, probe: TensorDictBase) -> float | None:
    """The mean entropy of ``actor``'s action distribution (a TorchRL ``ProbabilisticActor``:
    its ``get_dist``) over the rows of ``probe``, without gradient; summed over the action's
    dimensions for the discretised head (at most ``act_dim * log(bins)``). ``None`` for a
    distribution without a closed-form entropy (TorchRL's ``TanhNormal``).

    Examples:
        >>> import math
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.evaluation.diagnostics import policy_entropy
        >>> from torchrl_vfo.modules import make_discretized_actor
        >>> actor = make_discretized_actor(3, Bounded(-torch.ones(2), torch.ones(2), (2,)), (8,), num_bins=11)
        >>> entropy = policy_entropy(actor, TensorDict({"observation": torch.randn(4, 3)}, [4]))
        >>> 0 < entropy <= 2 * math.log(11)  # two action dimensions of 11 bins
        True
    """
    with torch.no_grad():
        try:
            entropy = actor.get_dist(probe.select(*actor.in_keys)).entropy()
        except NotImplementedError:
            return None
    value = float(entropy.float().mean())
    return value if math.isfinite(value) else None
