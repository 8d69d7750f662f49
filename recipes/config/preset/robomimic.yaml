# @package _global_
# The paper's robomimic hyperparameters (Bloesch et al. 2025, Appendix "Hyperparameters",
# Table "Shared Algorithmic Hyperparameters"): (1024, 1024) MLPs, temperature lambda = 0.1,
# weight decay 0.1 (learning rate, batch size, target period, alpha and gamma as on D4RL).
#   python recipes/benchmark.py +preset=robomimic task=Lift algorithm=vfo_bin level=5
# DILO keeps its own AWR temperature (10), as in the paper.
network:
  num_cells: [1024, 1024]
loss:
  temperature: 0.1
optim:
  weight_decay: 0.1
