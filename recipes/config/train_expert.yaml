# SAC expert for one locomotion task (TorchRL SACLoss). The committed HalfCheetah expert
# under torchrl_vfo/data/experts/ was produced with these defaults.
env:
  task: HalfCheetah-v5
  seed: 0
collector:
  total_frames: 120_000
  init_random_frames: 5_000
  frames_per_batch: 1_000
replay_buffer:
  size: 1_000_000
  batch_size: 256
network:
  num_cells: [256, 256]
optim:
  lr: 3.0e-4
  utd_ratio: 1.0
loss:
  gamma: 0.99
  target_update_polyak: 0.995
eval:
  every_frames: 25_000
  episodes: 5
  final_episodes: 20
output:
  dir: experts_out/${env.task}
  export_to: null   # e.g. torchrl_vfo/data/experts to install the checkpoint + card
logger:
  backend: csv
  project_name: torchrl_vfo
  exp_name: sac_expert
threads: 1
hydra:
  run:
    dir: outputs/train_expert/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
