env:
  task: HalfCheetah-v5
  seed: 0
  seeds: null
data:
  root: /work/runs/default_v3/data_cache
  expert_dir: null
  expert_source: null
  minari_root: null
  d4rl_root: null
  robomimic_obs_keys: null
  expert_episodes: 50
  expert_seed: 0
  expert_exploration: deterministic
  bc_demos: 2
  bc_head: discrete
  bc_steps: 5000
  background_episodes: 100
  background_seed: 0
  storage: tensor
  num_envs: 16
network:
  head: discrete
  num_cells:
  - 512
  - 512
  num_bins: 101
  kernel_width: 2.0
  encoder: multiscale
loss:
  reward: bin
  alpha: 0.5
  gamma: 0.99
  temperature: 1.0
  max_weight: 10.0
  weight_normalization: none
  terminal_bootstrap: auto
  value_loss_function: l2
  target_update_interval: 200
discriminator:
  num_cells:
  - 512
  - 512
  encoder: multiscale
  steps: 10000
optim:
  lr: 0.0003
  weight_decay: 0.0
  batch_size: 256
  steps: 80000
  actor_ema: null
eval:
  every: 10000
  episodes: 10
  final_episodes: 100
  final_seed: 2000000
  exploration: random
  final_deterministic: true
  num_envs: 16
logger:
  backend: csv
  project_name: torchrl_vfo
  log_every: 500
checkpoint:
  every: 5000
resume: true
threads: 0
precision: fp32
flush_denormal: true
keep_freed_memory: true
compile:
  enabled: false
  mode: null
exp_name: HalfCheetah-v5_vfo-bin_bc2_s0
output_dir: outputs/vfo_offline/HalfCheetah-v5_vfo-bin_bc2_s0
