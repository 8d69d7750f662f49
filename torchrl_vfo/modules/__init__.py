"""Networks and policy heads of torchrl_vfo."""
from torchrl_vfo.modules.distributions import DiscretizedActionDistribution
from torchrl_vfo.modules.encoders import MultiScaleEncoder
from torchrl_vfo.modules.networks import (
    GaussianKernelHead,
    make_actor,
    make_discretized_actor,
    make_discriminator,
    make_encoder,
    make_mlp,
    make_tanh_normal_actor,
    make_value_network,
)

__all__ = [
    "DiscretizedActionDistribution",
    "GaussianKernelHead",
    "MultiScaleEncoder",
    "make_actor",
    "make_discretized_actor",
    "make_discriminator",
    "make_encoder",
    "make_mlp",
    "make_tanh_normal_actor",
    "make_value_network",
]
