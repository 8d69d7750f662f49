"""Replay-buffer and environment transforms of torchrl_vfo."""
from torchrl_vfo.transforms.initial_observation import InitialObservationSampler
from torchrl_vfo.transforms.observation_reward import ObservationRewardTransform

__all__ = ["InitialObservationSampler", "ObservationRewardTransform"]
