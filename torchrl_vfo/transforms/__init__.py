"""Reward transforms of torchrl_vfo."""
from torchrl_vfo.transforms.observation_reward import ObservationRewardTransform

__all__ = ["ObservationRewardTransform"]
