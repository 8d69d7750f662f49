"""Loss modules of torchrl_vfo (VfO first; baselines beside them)."""
from torchrl_vfo.objectives.awr import AWRPolicyLoss
from torchrl_vfo.objectives.bco import BCOLoss
from torchrl_vfo.objectives.common import advantage_weights, td_target
from torchrl_vfo.objectives.dilo import DILOLoss
from torchrl_vfo.objectives.discriminator import DiscriminatorLoss
from torchrl_vfo.objectives.smodice import SMODICELoss
from torchrl_vfo.objectives.sqil import OfflineSQILLoss
from torchrl_vfo.objectives.value import StateValueTDLoss

__all__ = [
    "AWRPolicyLoss",
    "BCOLoss",
    "DILOLoss",
    "DiscriminatorLoss",
    "OfflineSQILLoss",
    "SMODICELoss",
    "StateValueTDLoss",
    "advantage_weights",
    "td_target",
]
