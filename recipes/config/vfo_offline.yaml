# VfO offline on one SIBench-style rung: expert demos (actions dropped) + background rolled out
# from a BC policy trained on a few demos. Defaults are sized to finish in < 20 min on 2 CPU cores.
env:
  task: HalfCheetah-v5       # a MuJoCo task, or a robosuite one (Lift | PickPlaceCan | NutAssemblySquare, with
                              # +preset=robomimic; its scripted demonstrations are the expert set: docs/robosuite.md)
  seed: 0
  seeds: null                 # e.g. [0, 1, 2]: train these seeds together in one process (stacked
                              # engine, one output directory per seed under output_dir); null: env.seed alone
data:
  root: ${oc.env:TORCHRL_VFO_DATA,data_cache}
  expert_dir: null            # null: the expert shipped in torchrl_vfo/data/experts
  expert_source: null         # null: roll out the expert above; or an external expert dataset:
                              # minari:<id> | d4rl:<id or .hdf5> | robomimic:<.hdf5> | dataset:<dir>
  minari_root: null           # null: $MINARI_DATASETS_PATH or ~/.minari/datasets
  d4rl_root: null             # null: TorchRL's D4RL cache (~/.cache/torchrl/d4rl)
  robomimic_obs_keys: null    # null: every low-dimensional obs key, sorted
  expert_episodes: 50
  expert_seed: 0              # seeds the demo rollouts; env.seed only seeds training
  expert_exploration: deterministic
  bc_demos: 2                 # the background policy is BC on this many demos
  bc_head: discrete
  bc_steps: 5_000
  background_episodes: 100
  background_seed: 0
  storage: tensor             # tensor | memmap | inplace
  num_envs: 16
network:
  head: discrete              # discrete (101 bins, Gaussian kernel) | tanh_normal
  num_cells: [512, 512]
  num_bins: 101
  kernel_width: 2.0
  encoder: multiscale         # multiscale (the paper's, Appendix A) | none
loss:
  reward: bin                 # bin (VfO-bin) | disc (VfO-disc) | env (AWR oracle: the env reward, background only)
  alpha: 0.5                  # background share of each batch
  gamma: 0.99
  temperature: 1.0            # the paper's (D4RL)
  max_weight: 10.0            # this project's clip of exp(A / lambda): the paper's unclipped weight diverged here (docs/results.md); null: unclipped
  weight_normalization: none  # none (paper) | batch_mean
  terminal_bootstrap: auto    # auto: r / (1 - gamma) for bin/disc (Appendix A), 0 for the env reward
  value_loss_function: l2
  target_update_interval: 200
discriminator:
  num_cells: [512, 512]
  encoder: multiscale
  steps: 10_000
optim:
  lr: 3.0e-4
  weight_decay: 0.0
  batch_size: 256
  steps: 80_000              # ~20 min at 2 threads here; the paper's 10^6 ~4 h
  actor_ema: null             # e.g. 0.9999: evaluate an average of the actor's weights (training unchanged)
eval:
  every: 10_000
  episodes: 10
  final_episodes: 100
  final_seed: 2_000_000        # seeds the final evaluation's environments (the same for every run)
  exploration: random         # random (the paper's stochastic policy) | deterministic
  final_deterministic: true   # also evaluate the policy's mode at the end (same episode seeds)
  num_envs: 16
logger:
  backend: csv                # csv | wandb (offline, no account) | tensorboard | ""
  project_name: torchrl_vfo
  log_every: 500
checkpoint:
  every: 5_000
resume: true
threads: 0                    # 0: one thread per core other processes leave free, re-measured every 2 s (docs/speed.md); N: N threads (bitwise reproducible)
precision: fp32               # fp32 | bf16 (autocast, fp32 master weights; needs env.seeds, docs/speed.md)
flush_denormal: true          # flush denormal floats to zero (2x faster late in training on CPU)
keep_freed_memory: true       # glibc malloc keeps freed blocks: no page faults per update (torchrl_vfo.allocator)
compile:
  enabled: false              # torch.compile the update step
  mode: null                  # e.g. reduce-overhead, max-autotune
exp_name: ${env.task}_vfo-${loss.reward}_bc${data.bc_demos}_${seed_tag:${env.seed},${env.seeds}}
output_dir: outputs/vfo_offline/${exp_name}
hydra:
  run:
    dir: ${output_dir}
  job:
    chdir: false
