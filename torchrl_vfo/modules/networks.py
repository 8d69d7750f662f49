"""Networks of VfO: value, discriminator, and the two policy heads.

Paper: Bloesch et al. (2025), "Value from Observations", Appendix A,
https://arxiv.org/abs/2507.06701. Defaults follow its Table 3: two 512-unit hidden layers.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

from torchrl_vfo.modules.distributions import DiscretizedActionDistribution
from torchrl_vfo.modules.encoders import ImageObservationEncoder, MultiScaleEncoder

ENCODERS = ("none", "multiscale")
# encoders of observations with camera images (``image_keys``): the low-dimensional vector
# multi-scale encoded, each image through a convolutional encoder (ImageObservationEncoder)
IMAGE_ENCODERS = ("conv",)


def make_encoder(in_features: int, encoder: str = "none", **kwargs) -> tuple[nn.Module, int]:
    """Returns ``(module, out_features)`` for an encoder name: ``"none"`` or ``"multiscale"``."""
    if encoder == "none":
        return nn.Identity(), in_features
    if encoder == "multiscale":
        enc = MultiScaleEncoder(in_features, **kwargs)
        return enc, enc.out_features
    raise ValueError(f"Unknown encoder {encoder!r}: expected one of {ENCODERS}.")


def make_mlp(
    in_features: int,
    out_features: int,
    num_cells: Sequence[int] = (512, 512),
    *,
    encoder: str = "none",
    activation_class: type[nn.Module] = nn.ReLU,
) -> nn.Module:
    """An (optionally encoded) MLP: ``encoder -> Linear/ReLU x len(num_cells) -> Linear``.

    Examples:
        >>> import torch
        >>> from torchrl_vfo.modules import make_mlp
        >>> make_mlp(3, 1, (8, 8), encoder="multiscale")(torch.randn(2, 3)).shape
        torch.Size([2, 1])
    """
    enc, width = make_encoder(in_features, encoder)
    mlp = MLP(
        in_features=width,
        out_features=out_features,
        num_cells=list(num_cells),
        activation_class=activation_class,
    )
    return nn.Sequential(enc, mlp)


class EncodedNetwork(nn.Module):
    """``head(encoder(*inputs))``: a network whose encoder reads several entries of different
    shapes (a low-dimensional observation and camera images), which cannot be concatenated
    before encoding as :class:`ConcatInputs` does.

    Keyword Args:
        low_dim_inputs (int): how many leading inputs are low-dimensional vectors, concatenated
            along their last dimension into the encoder's first input (``(s, s')`` of an inverse
            model); the remaining inputs are passed on as they are. Defaults to ``1``.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from torchrl_vfo.modules.encoders import ImageObservationEncoder
        >>> from torchrl_vfo.modules.networks import EncodedNetwork
        >>> enc = ImageObservationEncoder(3, 1, (8, 8, 3), num_cells=(4,), kernel_sizes=(3,), strides=(2,))
        >>> net = EncodedNetwork(enc, nn.Linear(enc.out_features, 1))
        >>> net(torch.randn(2, 3), torch.zeros(2, 8, 8, 3, dtype=torch.uint8)).shape
        torch.Size([2, 1])
    """

    def __init__(self, encoder: nn.Module, head: nn.Module, *, low_dim_inputs: int = 1) -> None:
        super().__init__()
        if low_dim_inputs < 0:
            raise ValueError(f"low_dim_inputs must be >= 0, got {low_dim_inputs}.")
        self.encoder = encoder
        self.head = head
        self.low_dim_inputs = int(low_dim_inputs)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        k = self.low_dim_inputs
        if k > 1:
            inputs = (torch.cat(inputs[:k], -1), *inputs[k:])
        return self.head(self.encoder(*inputs))


def _image_encoder(obs_dim: int, image_keys: Sequence, image_shape: Sequence[int], conv_kwargs: dict | None):
    if not image_keys:
        raise ValueError("encoder='conv' needs image_keys: the tensordict entries holding the camera images "
                         "(e.g. ['agentview_image']).")
    return ImageObservationEncoder(obs_dim, len(image_keys), image_shape, **(conv_kwargs or {}))


def _check_no_images(encoder: str, image_keys: Sequence) -> None:
    if image_keys:
        raise ValueError(f"image_keys={list(image_keys)} needs an image encoder ({', '.join(IMAGE_ENCODERS)}), "
                         f"got encoder={encoder!r}.")


def _network(obs_dim: int, out_features: int, num_cells: Sequence[int], encoder: str, in_keys: Sequence,
             image_keys: Sequence, image_shape: Sequence[int], conv_kwargs: dict | None) -> tuple[nn.Module, list]:
    """``(module, in_keys)``: :func:`make_mlp` read from ``in_keys``, or with ``encoder="conv"``
    an :class:`EncodedNetwork` reading ``in_keys + image_keys``."""
    if encoder in IMAGE_ENCODERS:
        enc = _image_encoder(obs_dim, image_keys, image_shape, conv_kwargs)
        mlp = MLP(in_features=enc.out_features, out_features=out_features, num_cells=list(num_cells),
                  activation_class=nn.ReLU)
        return EncodedNetwork(enc, mlp, low_dim_inputs=len(in_keys)), list(in_keys) + list(image_keys)
    _check_no_images(encoder, image_keys)
    return _reads(make_mlp(obs_dim, out_features, num_cells, encoder=encoder), in_keys), list(in_keys)


class ConcatInputs(nn.Module):
    """Calls ``module`` on its inputs concatenated along the last dimension, so that a network
    can read several tensordict entries (``V(s, s')``, ``p(a | s, s')``, ``Q(s, a)``).

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from torchrl_vfo.modules import ConcatInputs
        >>> ConcatInputs(nn.Linear(5, 1))(torch.zeros(2, 3), torch.zeros(2, 2)).shape
        torch.Size([2, 1])
    """

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.module(inputs[0] if len(inputs) == 1 else torch.cat(inputs, -1))


def _reads(net: nn.Module, in_keys: Sequence) -> nn.Module:
    """``net`` itself for one input key, else wrapped to read the keys concatenated."""
    return net if len(in_keys) == 1 else ConcatInputs(net)


class GaussianKernelHead(nn.Module):
    r"""Last layer of the discretised policy: a linear layer smoothed along the bin axis.

    Interpretation of Appendix A's "we apply a Gaussian kernel on the last layer to provide
    sufficient inductive bias in the low data regime": the linear layer produces raw logits
    ``z[..., d, j]`` for each action dimension ``d`` and bin ``j``; the output logits are
    ``sum_j K[i, j] z[..., d, j]`` with a fixed row-normalised kernel
    ``K[i, j] ∝ exp(-(i - j)^2 / (2 sigma^2))`` (``sigma`` in bins). Neighbouring bins therefore
    share evidence: a demonstrated action raises the log-probability of the bins around it, and
    the distribution over a few hundred samples is smooth rather than a set of spikes.
    ``kernel_width=0`` disables the kernel (a plain linear head).

    Args:
        in_features (int): input width.
        action_dim (int): number of action dimensions.
        num_bins (int): bins per dimension.

    Keyword Args:
        kernel_width (float): kernel standard deviation in bins. Defaults to ``2.0``.

    Examples:
        >>> import torch
        >>> from torchrl_vfo.modules import GaussianKernelHead
        >>> GaussianKernelHead(8, 2, 101)(torch.randn(4, 8)).shape
        torch.Size([4, 2, 101])
    """

    def __init__(
        self, in_features: int, action_dim: int, num_bins: int, *, kernel_width: float = 2.0
    ) -> None:
        super().__init__()
        if num_bins < 2:
            raise ValueError(f"num_bins must be >= 2, got {num_bins}.")
        if kernel_width < 0:
            raise ValueError(f"kernel_width must be >= 0, got {kernel_width}.")
        self.action_dim = action_dim
        self.num_bins = num_bins
        self.linear = nn.Linear(in_features, action_dim * num_bins)
        if kernel_width > 0:
            pos = torch.arange(num_bins, dtype=torch.float32)
            dist = pos[:, None] - pos[None, :]
            kernel = torch.exp(-(dist**2) / (2 * kernel_width**2))
            # truncated at 4 sigma: the far tails are denormal floats, which slow CPU GEMMs ~50x
            kernel = torch.where(dist.abs() <= 4 * kernel_width, kernel, 0.0)
            kernel = kernel / kernel.sum(-1, keepdim=True)
        else:
            kernel = torch.eye(num_bins)
        # stored transposed, so that the forward pass is a single matmul
        self.register_buffer("kernel_t", kernel.T.contiguous())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        raw = self.linear(x)
        # one 2-D GEMM: a batched matmul against a broadcast kernel is ~10x slower on CPU
        smoothed = raw.reshape(-1, self.num_bins) @ self.kernel_t
        return smoothed.reshape(*raw.shape[:-1], self.action_dim, self.num_bins)


def _check_action_spec(action_spec: Bounded) -> None:
    if not isinstance(action_spec, Bounded):
        raise TypeError(
            f"action_spec must be a torchrl.data.Bounded spec, got {type(action_spec).__name__}."
        )


def make_value_network(
    obs_dim: int,
    num_cells: Sequence[int] = (512, 512),
    *,
    encoder: str = "none",
    in_keys: Sequence = ("observation",),
    out_key: str = "state_value",
    image_keys: Sequence = (),
    image_shape: Sequence[int] = (84, 84, 3),
    conv_kwargs: dict | None = None,
) -> ValueOperator:
    """State-value network ``v(s)`` as a :class:`~torchrl.modules.ValueOperator`.

    With ``encoder="conv"`` the network also reads the ``uint8`` camera images at
    ``image_keys`` (``[..., H, W, C]`` of ``image_shape``), through an
    :class:`~torchrl_vfo.modules.encoders.ImageObservationEncoder` (``conv_kwargs``: its
    convolution keywords).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.modules import make_value_network
        >>> v = make_value_network(3, (16, 16))
        >>> v(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))["state_value"].shape
        torch.Size([5, 1])
    """
    net, keys = _network(obs_dim, 1, num_cells, encoder, in_keys, image_keys, image_shape, conv_kwargs)
    return ValueOperator(net, in_keys=keys, out_keys=[out_key])


def make_discriminator(
    obs_dim: int,
    num_cells: Sequence[int] = (512, 512),
    *,
    encoder: str = "none",
    in_keys: Sequence = ("observation",),
    out_key: str = "logits",
    image_keys: Sequence = (),
    image_shape: Sequence[int] = (84, 84, 3),
    conv_kwargs: dict | None = None,
) -> TensorDictModule:
    """State discriminator writing the logit of ``d(s)`` (probability of "expert") at ``out_key``.

    With ``encoder="conv"`` the network also reads the ``uint8`` camera images at
    ``image_keys`` (``[..., H, W, C]`` of ``image_shape``), through an
    :class:`~torchrl_vfo.modules.encoders.ImageObservationEncoder` (``conv_kwargs``: its
    convolution keywords).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.modules import make_discriminator
        >>> d = make_discriminator(3, (16,))
        >>> d(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))["logits"].shape
        torch.Size([5, 1])
    """
    net, keys = _network(obs_dim, 1, num_cells, encoder, in_keys, image_keys, image_shape, conv_kwargs)
    return TensorDictModule(net, in_keys=keys, out_keys=[out_key])


def make_discretized_actor(
    obs_dim: int,
    action_spec: Bounded,
    num_cells: Sequence[int] = (512, 512),
    *,
    num_bins: int = 101,
    kernel_width: float = 2.0,
    encoder: str = "none",
    in_keys: Sequence = ("observation",),
    image_keys: Sequence = (),
    image_shape: Sequence[int] = (84, 84, 3),
    conv_kwargs: dict | None = None,
) -> ProbabilisticActor:
    """The paper's policy: 101 bins per action dimension with a Gaussian-kernel last layer.

    With ``encoder="conv"`` the network also reads the ``uint8`` camera images at
    ``image_keys`` (``[..., H, W, C]`` of ``image_shape``), through an
    :class:`~torchrl_vfo.modules.encoders.ImageObservationEncoder` (``conv_kwargs``: its
    convolution keywords).

    Returns a :class:`~torchrl.modules.ProbabilisticActor` over
    :class:`DiscretizedActionDistribution`; its deterministic action is the centre of the most
    likely bin in each dimension.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.modules import make_discretized_actor
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> actor = make_discretized_actor(3, spec, (16,))
        >>> td = actor(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))
        >>> td["action"].shape, bool((td["action"].abs() <= 1).all())
        (torch.Size([5, 2]), True)
    """
    _check_action_spec(action_spec)
    action_dim = action_spec.shape[-1]
    # built in the order encoder, trunk, head: the order their initial weights are drawn in
    # (changing it changes every seed's initial actor, and so every BC background dataset)
    def head():
        return GaussianKernelHead(num_cells[-1], action_dim, num_bins, kernel_width=kernel_width)

    if encoder in IMAGE_ENCODERS:
        enc = _image_encoder(obs_dim, image_keys, image_shape, conv_kwargs)
        trunk = MLP(in_features=enc.out_features, out_features=num_cells[-1], num_cells=list(num_cells[:-1]),
                    activation_class=nn.ReLU, activate_last_layer=True)
        net = EncodedNetwork(enc, nn.Sequential(trunk, head()), low_dim_inputs=len(in_keys))
        keys = list(in_keys) + list(image_keys)
    else:
        _check_no_images(encoder, image_keys)
        enc, width = make_encoder(obs_dim, encoder)
        trunk = MLP(
            in_features=width,
            out_features=num_cells[-1],
            num_cells=list(num_cells[:-1]),
            activation_class=nn.ReLU,
            activate_last_layer=True,
        )
        net, keys = _reads(nn.Sequential(enc, trunk, head()), in_keys), list(in_keys)
    module = TensorDictModule(net, in_keys=keys, out_keys=["logits"])
    return ProbabilisticActor(
        module,
        in_keys=["logits"],
        spec=action_spec,
        distribution_class=DiscretizedActionDistribution,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=False,
    )


def make_tanh_normal_actor(
    obs_dim: int,
    action_spec: Bounded,
    num_cells: Sequence[int] = (512, 512),
    *,
    encoder: str = "none",
    in_keys: Sequence = ("observation",),
    image_keys: Sequence = (),
    image_shape: Sequence[int] = (84, 84, 3),
    conv_kwargs: dict | None = None,
) -> ProbabilisticActor:
    """A continuous :class:`~torchrl.modules.TanhNormal` actor (used by SAC experts, and as an
    alternative VfO head).

    With ``encoder="conv"`` the network also reads the ``uint8`` camera images at
    ``image_keys`` (``[..., H, W, C]`` of ``image_shape``), through an
    :class:`~torchrl_vfo.modules.encoders.ImageObservationEncoder` (``conv_kwargs``: its
    convolution keywords).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.modules import make_tanh_normal_actor
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> actor = make_tanh_normal_actor(3, spec, (16,))
        >>> actor(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))["action"].shape
        torch.Size([5, 2])
    """
    _check_action_spec(action_spec)
    action_dim = action_spec.shape[-1]
    extractor = NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4)
    if encoder in IMAGE_ENCODERS:
        inner, keys = _network(obs_dim, 2 * action_dim, num_cells, encoder, in_keys, image_keys, image_shape,
                               conv_kwargs)
        net = EncodedNetwork(inner.encoder, nn.Sequential(inner.head, extractor), low_dim_inputs=inner.low_dim_inputs)
    else:
        _check_no_images(encoder, image_keys)
        net = nn.Sequential(make_mlp(obs_dim, 2 * action_dim, num_cells, encoder=encoder), extractor)
        net, keys = _reads(net, in_keys), list(in_keys)
    module = TensorDictModule(net, in_keys=keys, out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=False,
    )


POLICY_HEADS = {"discrete": make_discretized_actor, "tanh_normal": make_tanh_normal_actor}


def make_actor(head: str, obs_dim: int, action_spec: Bounded, num_cells=(512, 512), **kwargs):
    """Builds a policy by head name: ``"discrete"`` (101 bins) or ``"tanh_normal"``."""
    if head not in POLICY_HEADS:
        raise ValueError(f"Unknown policy head {head!r}: expected one of {tuple(POLICY_HEADS)}.")
    if head == "tanh_normal":
        kwargs.pop("num_bins", None)
        kwargs.pop("kernel_width", None)
    return POLICY_HEADS[head](obs_dim, action_spec, num_cells, **kwargs)


def make_pair_value_network(
    obs_dim: int,
    num_cells: Sequence[int] = (512, 512),
    *,
    encoder: str = "none",
    in_keys: Sequence = ("observation", ("next", "observation")),
    out_key: str = "pair_value",
) -> ValueOperator:
    """``V(s, s')`` over a pair of adjacent observations (DILO's value), as a ``ValueOperator``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.modules import make_pair_value_network
        >>> v = make_pair_value_network(3, (16,))
        >>> td = TensorDict({"observation": torch.randn(4, 3), ("next", "observation"): torch.randn(4, 3)}, [4])
        >>> v(td)["pair_value"].shape
        torch.Size([4, 1])
    """
    return make_value_network(2 * obs_dim, num_cells, encoder=encoder, in_keys=in_keys, out_key=out_key)


def make_inverse_dynamics_model(
    head: str,
    obs_dim: int,
    action_spec: Bounded,
    num_cells: Sequence[int] = (512, 512),
    **kwargs,
) -> ProbabilisticActor:
    """``p(a | s, s')``, BCO's inverse dynamics model, with the policy's architecture (Appendix B
    of the VfO paper): an actor of head ``head`` reading ``observation`` and
    ``("next", "observation")``.

    With ``encoder="conv"`` and ``image_keys`` it also reads the cameras at both steps: every
    key and its ``("next", key)``, each through its own convolution (keywords as
    :func:`make_discretized_actor`'s).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.modules import make_inverse_dynamics_model
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> model = make_inverse_dynamics_model("discrete", 3, spec, (16,))
        >>> td = TensorDict({"observation": torch.randn(4, 3), ("next", "observation"): torch.randn(4, 3)}, [4])
        >>> model(td)["action"].shape
        torch.Size([4, 2])
    """
    image_keys = tuple(kwargs.pop("image_keys", ()))
    if image_keys:  # the cameras at s, then at s'
        kwargs["image_keys"] = (*image_keys, *(("next", key) for key in image_keys))
    return make_actor(head, 2 * obs_dim, action_spec, num_cells,
                      in_keys=("observation", ("next", "observation")), **kwargs)
