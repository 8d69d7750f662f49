"""torchrl_vfo: TorchRL-native offline imitation learning from observation.

Implements VfO, "Value from Observations: Towards Large-Scale Imitation Learning via
Self-Improvement" (Bloesch et al., ICML 2025), https://arxiv.org/abs/2507.06701.
"""
from torchrl_vfo.data import MixtureReplayBuffer
from torchrl_vfo.objectives import AWRPolicyLoss, DiscriminatorLoss, StateValueTDLoss
from torchrl_vfo.transforms import ObservationRewardTransform

__version__ = "0.1.0"

__all__ = [
    "AWRPolicyLoss",
    "DiscriminatorLoss",
    "MixtureReplayBuffer",
    "ObservationRewardTransform",
    "StateValueTDLoss",
]
