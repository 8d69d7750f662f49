"""Training loops assembled from torchrl_vfo's losses."""
from torchrl_vfo.trainers.algorithms import ALGORITHMS, LossUpdater, algorithm_spec, build_algorithm
from torchrl_vfo.trainers.averaging import ActorWeightAverage
from torchrl_vfo.trainers.finite import FiniteCheck, NonFiniteError
from torchrl_vfo.trainers.stacked import OneRunSampler, StackedMixtureSampler, StackedVfOUpdater  # noqa: F401  (public)
from torchrl_vfo.trainers.vfo import VfOUpdater, fit, pretrained_discriminator, train_discriminator

__all__ = ["ALGORITHMS", "ActorWeightAverage", "FiniteCheck", "LossUpdater", "NonFiniteError", "VfOUpdater",
           "algorithm_spec", "build_algorithm", "fit", "pretrained_discriminator", "train_discriminator"]
