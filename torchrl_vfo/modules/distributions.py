"""A factorised categorical distribution over a discretised continuous action box."""
from __future__ import annotations

import torch
from torch import distributions as D


class DiscretizedActionDistribution(D.Distribution):
    r"""Independent categoricals over ``num_bins`` uniformly spaced values per action dimension.

    The action is continuous (a point of ``[low, high]^A``); each dimension is a categorical over
    the bin centres ``low + (high - low) * k / (num_bins - 1)``. ``log_prob(a)`` maps each action
    component to its nearest bin and sums the per-dimension log-probabilities, so behaviour
    cloning with it is a per-dimension cross-entropy. ``deterministic_sample`` (and ``mode``) is
    the centre of the most likely bin; ``sample`` draws bins and returns their centres.

    Paper: Appendix A of https://arxiv.org/abs/2507.06701 (101 uniformly spaced bins).

    Args:
        logits (torch.Tensor): ``[..., A, num_bins]`` unnormalised log-probabilities.
        low (torch.Tensor or float): lower bound of the action box (broadcast to ``[A]``).
        high (torch.Tensor or float): upper bound of the action box.

    Examples:
        >>> import torch
        >>> from torchrl_vfo.modules import DiscretizedActionDistribution
        >>> dist = DiscretizedActionDistribution(torch.zeros(2, 3, 5), low=-1.0, high=1.0)
        >>> dist.sample().shape
        torch.Size([2, 3])
        >>> dist.log_prob(torch.zeros(2, 3))
        tensor([-4.8283, -4.8283])
    """

    arg_constraints = {}
    has_rsample = False

    def __init__(self, logits: torch.Tensor, low, high, validate_args=None) -> None:
        if logits.ndim < 2:
            raise ValueError(
                f"logits must have shape [..., action_dim, num_bins], got {tuple(logits.shape)}."
            )
        self.num_bins = logits.shape[-1]
        if self.num_bins < 2:
            raise ValueError(f"num_bins must be >= 2, got {self.num_bins}.")
        self.logits = torch.log_softmax(logits, -1)
        low = torch.as_tensor(low, dtype=logits.dtype, device=logits.device)
        high = torch.as_tensor(high, dtype=logits.dtype, device=logits.device)
        action_dim = logits.shape[-2]
        self.low = low.expand(action_dim)
        self.high = high.expand(action_dim)
        self._centres = None
        super().__init__(
            batch_shape=logits.shape[:-2],
            event_shape=logits.shape[-2:-1],
            validate_args=False,
        )

    @property
    def centres(self) -> torch.Tensor:
        """``[A, num_bins]`` bin centres (built on first use: a training step never needs them)."""
        if self._centres is None:
            steps = torch.linspace(0, 1, self.num_bins, dtype=self.logits.dtype, device=self.logits.device)
            self._centres = self.low.unsqueeze(-1) + (self.high - self.low).unsqueeze(-1) * steps
        return self._centres

    def bin_index(self, action: torch.Tensor) -> torch.Tensor:
        """Nearest bin of each action component (actions outside the box go to the edge bin)."""
        frac = (action - self.low) / (self.high - self.low)
        idx = torch.round(frac * (self.num_bins - 1))
        return idx.clamp(0, self.num_bins - 1).long()

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        idx = self.bin_index(value)
        logits = self.logits.expand(*idx.shape, self.num_bins)
        return logits.gather(-1, idx.unsqueeze(-1)).squeeze(-1).sum(-1)

    def _centres_of(self, idx: torch.Tensor) -> torch.Tensor:
        centres = self.centres.expand(*idx.shape, self.num_bins)
        return centres.gather(-1, idx.unsqueeze(-1)).squeeze(-1)

    def sample(self, sample_shape=()) -> torch.Tensor:  # noqa: D102
        probs = self.logits.exp()
        flat = probs.reshape(-1, self.num_bins)
        n = int(torch.Size(sample_shape).numel())
        idx = torch.multinomial(flat, n, replacement=True)  # [B*A, n]
        idx = idx.T.reshape(*sample_shape, *probs.shape[:-1])
        return self._centres_of(idx)

    @property
    def mode(self) -> torch.Tensor:
        return self._centres_of(self.logits.argmax(-1))

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.mode

    @property
    def mean(self) -> torch.Tensor:
        return (self.logits.exp() * self.centres).sum(-1)

    def entropy(self) -> torch.Tensor:
        return -(self.logits.exp() * self.logits).sum(-1).sum(-1)
