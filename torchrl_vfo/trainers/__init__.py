"""Training loops assembled from torchrl_vfo's losses."""
from torchrl_vfo.trainers.vfo import VfOUpdater, fit, train_discriminator

__all__ = ["VfOUpdater", "fit", "train_discriminator"]
