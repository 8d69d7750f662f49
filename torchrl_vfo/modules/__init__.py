"""Networks and policy heads of torchrl_vfo."""
from torchrl_vfo.modules.distributions import DiscretizedActionDistribution
from torchrl_vfo.modules.encoders import MultiScaleEncoder
from torchrl_vfo.modules.networks import (
    ConcatInputs,
    GaussianKernelHead,
    make_actor,
    make_discretized_actor,
    make_discriminator,
    make_encoder,
    make_inverse_dynamics_model,
    make_mlp,
    make_pair_value_network,
    make_tanh_normal_actor,
    make_value_network,
)

__all__ = [
    "ConcatInputs",
    "DiscretizedActionDistribution",
    "GaussianKernelHead",
    "MultiScaleEncoder",
    "make_actor",
    "make_discretized_actor",
    "make_discriminator",
    "make_encoder",
    "make_inverse_dynamics_model",
    "make_mlp",
    "make_pair_value_network",
    "make_tanh_normal_actor",
    "make_value_network",
]
