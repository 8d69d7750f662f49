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


# TorchRL's ConvNet with the Nature-DQN stack (Mnih et al., 2015), which fits robomimic's 84x84
# cameras: 84 -> 20 -> 9 -> 7. The VfO paper trains on images (its "SIBench image data") but
# names no encoder; this is an assumption of this package.
DEFAULT_CONV = {"num_cells": (32, 64, 64), "kernel_sizes": (8, 4, 3), "strides": (4, 2, 1)}


class ImageEncoder(nn.Module):
    r"""A convolutional encoder of ``uint8`` camera images: ``[..., H, W, C]`` bytes (the layout
    robosuite/robomimic and TorchRL's pixel entries use) -> ``[..., out_features]`` floats.

    The bytes are converted in the network (``x / 255``, channels moved first), so datasets keep
    their images as ``uint8`` (4x smaller than float32); a float input is taken as already in
    ``[0, 1]``. The stack is TorchRL's :class:`~torchrl.modules.ConvNet` (ReLU, flattened output,
    any number of leading batch dimensions) followed by a linear projection to
    ``out_features`` and a ``LayerNorm`` + ``tanh``, so that the image features stay bounded
    next to the low-dimensional ones.

    Args:
        image_shape (sequence of int): ``(H, W, C)`` of one image.

    Keyword Args:
        num_cells, kernel_sizes, strides (sequence of int): the convolution stack
            (default :data:`DEFAULT_CONV`, the Nature-DQN stack).
        out_features (int): feature width. Defaults to ``64``.

    Examples:
        >>> import torch
        >>> from torchrl_vfo.modules.encoders import ImageEncoder
        >>> enc = ImageEncoder((84, 84, 3))
        >>> enc(torch.randint(0, 256, (2, 5, 84, 84, 3), dtype=torch.uint8)).shape
        torch.Size([2, 5, 64])
    """

    def __init__(
        self,
        image_shape: Sequence[int],
        *,
        num_cells: Sequence[int] = DEFAULT_CONV["num_cells"],
        kernel_sizes: Sequence[int] = DEFAULT_CONV["kernel_sizes"],
        strides: Sequence[int] = DEFAULT_CONV["strides"],
        out_features: int = 64,
    ) -> None:
        super().__init__()
        from torchrl.modules import ConvNet

        image_shape = tuple(int(s) for s in image_shape)
        if len(image_shape) != 3 or min(image_shape) <= 0:
            raise ValueError(f"image_shape must be (H, W, C) with positive sizes, got {image_shape}.")
        self.image_shape = image_shape
        self.conv = ConvNet(num_cells=list(num_cells), kernel_sizes=list(kernel_sizes), strides=list(strides),
                            activation_class=nn.ReLU)
        height, width, channels = image_shape
        with torch.no_grad():
            try:
                conv_features = self.conv(torch.zeros(1, channels, height, width)).shape[-1]
            except RuntimeError as err:
                raise ValueError(
                    f"The convolution stack (kernel_sizes={list(kernel_sizes)}, strides={list(strides)}) "
                    f"leaves no output for {height}x{width} images: use smaller kernels or strides, or fewer "
                    f"layers (the default Nature-DQN stack needs images of at least 36x36)."
                ) from err
        self.project = nn.Sequential(nn.Linear(conv_features, out_features), nn.LayerNorm(out_features), nn.Tanh())
        self.out_features = int(out_features)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.shape[-3:] != self.image_shape:
            raise ValueError(f"Expected images of shape [..., {', '.join(map(str, self.image_shape))}] (H, W, C), "
                             f"got {tuple(image.shape)}.")
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        x = x.movedim(-1, -3)  # [..., C, H, W]
        return self.project(self.conv(x))


class ImageObservationEncoder(nn.Module):
    r"""The encoder of an observation made of a low-dimensional vector and camera images:
    ``forward(observation, *images)`` -> ``[encode(observation), conv(image_1), ...]``
    concatenated; the vector goes through ``low_dim`` (the paper's multi-scale encoder by
    default) and each camera through its own :class:`ImageEncoder`.

    Args:
        obs_dim (int): width of the low-dimensional ``observation`` (``0``: images only).
        num_images (int): number of cameras.
        image_shape (sequence of int): ``(H, W, C)`` of every camera.

    Keyword Args:
        low_dim (str): ``"multiscale"`` (default) or ``"none"``.
        **conv_kwargs: :class:`ImageEncoder`'s keywords.

    Examples:
        >>> import torch
        >>> from torchrl_vfo.modules.encoders import ImageObservationEncoder
        >>> enc = ImageObservationEncoder(4, 2, (16, 16, 3), kernel_sizes=(3,), strides=(2,), num_cells=(4,))
        >>> image = torch.randint(0, 256, (5, 16, 16, 3), dtype=torch.uint8)
        >>> enc(torch.randn(5, 4), image, image).shape, enc.out_features
        (torch.Size([5, 152]), 152)
    """

    def __init__(self, obs_dim: int, num_images: int, image_shape: Sequence[int], *, low_dim: str = "multiscale",
                 **conv_kwargs) -> None:
        super().__init__()
        if num_images < 1:
            raise ValueError(f"num_images must be >= 1, got {num_images}.")
        if low_dim not in ("none", "multiscale"):
            raise ValueError(f"low_dim must be 'none' or 'multiscale', got {low_dim!r}.")
        self.obs_dim = int(obs_dim)
        if self.obs_dim > 0 and low_dim == "multiscale":
            self.low_dim = MultiScaleEncoder(self.obs_dim)
            low_width = self.low_dim.out_features
        else:
            self.low_dim, low_width = nn.Identity(), self.obs_dim
        self.images = nn.ModuleList(ImageEncoder(image_shape, **conv_kwargs) for _ in range(num_images))
        self.out_features = low_width + sum(e.out_features for e in self.images)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        low, images = (inputs[0], inputs[1:]) if self.obs_dim > 0 else (None, inputs)
        if len(images) != len(self.images):
            raise ValueError(f"Expected {len(self.images)} images, got {len(images)}.")
        parts = [enc(image) for enc, image in zip(self.images, images)]
        if low is not None:
            parts.insert(0, self.low_dim(low))
        return torch.cat(parts, -1)
