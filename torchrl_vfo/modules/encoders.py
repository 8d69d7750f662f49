"""Input encoders.

The multi-scale encoder follows Appendix A of Bloesch et al. (2025), "Value from Observations"
(https://arxiv.org/abs/2507.06701), which borrows it from Perceiver Actor-Critic (Springenberg
et al., 2024).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

DEFAULT_SCALES = (0.01, 0.1, 1.0, 10.0, 100.0)


class MultiScaleEncoder(nn.Module):
    r"""Encodes each input scalar at several amplitudes: ``[x, tanh(s_1 x), ..., tanh(s_K x)]``.

    Interpretation of the paper's "multi-scale encoder similar to the one used in the Perceiver
    Actor-Critic model that circumvents issues with saturation of non-linearities or
    insensitivity to lower amplitude signals": every feature is passed through ``tanh`` at a
    geometric ladder of gains. Small gains keep large signals out of saturation, large gains
    make low-amplitude signals visible, so the network no longer depends on an exact input
    normalisation. The raw input is kept as well (``include_raw=True``). The output has
    ``in_features * (len(scales) + include_raw)`` features.

    Paper: "Value from Observations: Towards Large-Scale Imitation Learning via
    Self-Improvement", https://arxiv.org/abs/2507.06701.

    Args:
        in_features (int): size of the last input dimension.

    Keyword Args:
        scales (sequence of float): positive gains. Defaults to ``(0.01, 0.1, 1, 10, 100)``.
        include_raw (bool): also pass the input through unchanged. Defaults to ``True``.

    Examples:
        >>> import torch
        >>> from torchrl_vfo.modules import MultiScaleEncoder
        >>> enc = MultiScaleEncoder(3)
        >>> enc(torch.randn(4, 3)).shape
        torch.Size([4, 18])
    """

    def __init__(
        self,
        in_features: int,
        *,
        scales: Sequence[float] = DEFAULT_SCALES,
        include_raw: bool = True,
    ) -> None:
        super().__init__()
        if in_features <= 0:
            raise ValueError(f"in_features must be positive, got {in_features}.")
        scales = tuple(float(s) for s in scales)
        if not scales or any(s <= 0 for s in scales):
            raise ValueError(f"scales must be a non-empty list of positive gains, got {scales}.")
        self.in_features = in_features
        self.include_raw = include_raw
        self.register_buffer("scales", torch.tensor(scales), persistent=False)
        self.out_features = in_features * (len(scales) + int(include_raw))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scaled = torch.tanh(x.unsqueeze(-1) * self.scales)
        if self.include_raw:
            scaled = torch.cat([x.unsqueeze(-1), scaled], dim=-1)
        return scaled.flatten(-2)
