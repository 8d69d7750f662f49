"""Datasets, replay buffers and rollouts of torchrl_vfo."""
from torchrl_vfo.data.evaluate import evaluate_policies, evaluate_policy
from torchrl_vfo.data.experts import load_expert, save_expert
from torchrl_vfo.data.image_rollout import rollout_image_episodes
from torchrl_vfo.data.mixture import MixtureReplayBuffer
from torchrl_vfo.data.rollout import rollout_episodes, summarize_returns
from torchrl_vfo.data.terminations import terminations_as_truncations

__all__ = [
    "MixtureReplayBuffer",
    "evaluate_policies",
    "evaluate_policy",
    "load_expert",
    "rollout_episodes",
    "rollout_image_episodes",
    "save_expert",
    "summarize_returns",
    "terminations_as_truncations",
]
