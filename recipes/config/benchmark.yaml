# One cell of the benchmark grid (task x data x level x algorithm x seed): train, evaluate,
# append a row to results/<name>/runs.csv (a finished cell is skipped). Run a grid with Hydra's
# multirun, in parallel with the joblib launcher (README):
#   python recipes/benchmark.py -m hydra/launcher=joblib algorithm=vfo_bin,bc,dilo level=1,5,20 seed=0,1
# The datasets come from recipes/sibench.py with the same `datasets` settings; every cell of a
# grid is checked before any run starts.
# robosuite tasks (Lift, PickPlaceCan, NutAssemblySquare; the return is the success, 0/1): the
# paper's robomimic hyperparameters are the preset `+preset=robomimic` (config/preset/robomimic.yaml:
# network.num_cells=[1024,1024] loss.temperature=0.1 optim.weight_decay=0.1), e.g.
#   python recipes/benchmark.py +preset=robomimic task=Lift algorithm=vfo_bin level=5
# and from camera images (the datasets of recipes/sibench.py images.enabled=true):
#   MUJOCO_GL=egl python recipes/benchmark.py task=Lift images.enabled=true network.encoder=conv algorithm=vfo_bin level=5
name: cpu_small
algorithm: vfo_bin        # vfo_bin | vfo_disc | awr | bc | bco | smodice | dilo | sqil
task: HalfCheetah-v5      # a locomotion task, or Lift | PickPlaceCan | NutAssemblySquare (scripted demos)
data: sibench             # sibench (ladder level = d) | bimodal (level = expert fraction)
level: 2
seed: 0
seeds: null               # e.g. [0,1,2]: these seeds' cells in one stacked job (a -m sweep seed=0,1,2 becomes this when stack=true)
levels: null              # e.g. [1,5,20]: these levels' cells (x seeds) in one stacked job, one dataset per run (a -m sweep level=1,5,20 becomes this when stack=true)
stack: true               # group -m sweeps over seed and level into stacked jobs (seeds: over seed only; false: one job per cell);
                          # read from the command line, where it decides the launch before Hydra composes the config
precision: fp32           # fp32 | bf16: the stacked jobs' forward passes (bf16 autocast, fp32 master weights)
root: ${oc.env:TORCHRL_VFO_DATA,data_cache}
datasets:                 # how recipes/sibench.py built them (defaults = its defaults)
  demos_episodes: null    # null: the task's default (100; 200 scripted demos on a robosuite task)
  demos_seed: 0
  demos_exploration: deterministic
  ladder_episodes: 50
  ladder_seed: 0
  ladder_head: discrete
  bimodal_episodes: 50
  bimodal_seed: 0
  demos_source: null      # the ladder's demos.source (recipes/sibench.py), e.g. robomimic:<.hdf5>; null: the shipped expert's / scripted demos
  demos_robomimic_obs_keys: null   # its demos.robomimic_obs_keys
images:
  # robosuite tasks only: train on the datasets recorded with these cameras (recipes/sibench.py
  # images.enabled=true, directories ending _images-<cameras>), with network.encoder=conv; runs.csv's
  # data column then reads e.g. sibench_images-agentview-robot0_eye_in_hand. VfO-bin, VfO-disc, AWR,
  # BC and BCO take images (SMODICE, DILO and SQIL are refused); a sweep's cells train one at a time
  enabled: false
  cameras: [agentview, robot0_eye_in_hand]   # robomimic's; entries <camera>_image
network:
  head: discrete
  num_cells: [512, 512]
  encoder: multiscale     # the paper's (Appendix A) | none | conv (images.enabled=true: the multi-scale low-dimensional encoder and one convolution per camera)
  conv:                   # network.encoder=conv: each camera's convolution stack (the Nature-DQN stack, this project's choice: the paper names no image encoder)
    num_cells: [32, 64, 64]
    kernel_sizes: [8, 4, 3]
    strides: [4, 2, 1]
    out_features: 64      # features per camera (linear + LayerNorm + tanh after the convolutions)
loss:
  alpha: null             # background share; null: the algorithm's default (SQIL 0.9, AWR and BC 1.0, others 0.5)
  gamma: 0.99
  temperature: 1.0        # AWR temperature of VfO / AWR / SQIL (paper: 1.0); DILO uses 10
  max_weight: 10.0            # this project's clip of exp(A / lambda): the paper's unclipped weight diverged here (docs/results.md); null: unclipped
  target_update_interval: 200
optim:
  lr: 3.0e-4
  weight_decay: 0.0       # AdamW's decoupled weight decay when > 0 (paper: 0 on D4RL, 0.1 on robomimic)
  batch_size: 256
  steps: 20_000
discriminator:
  steps: 10_000           # VfO-disc and SMODICE (the paper's early stopping)
bco:
  pretrain_steps: 10_000  # inverse-model phase, then BC
eval:
  every: 10_000
  episodes: 5
  final_episodes: 20      # the final evaluation of the stochastic policy (the paper's protocol: 1000), runs.csv's return_mean
  mode_episodes: null     # the same episodes with the policy's mode, runs.csv's mode_return_mean; null: final_episodes; 0: none
  # the updates' diagnostics (value, TD error, advantage, AWR weights, clipped fraction, losses) read
  # every this many updates and averaged over each eval.every interval, with the policy's entropy on
  # 1024 background rows, into curves.csv's train_* columns; 0: none (the result is the same either way)
  diagnostics_every: 100
  exploration: random
  num_envs: 10
  max_episode_steps: null # the evaluation horizon; null: the task's (robomimic's 400 on robosuite, gymnasium's on locomotion)
checkpoint:
  every: 5_000
results_dir: results/${name}
# e.g. ${results_dir}/carry: each unfinished cell's (or stacked job's) last checkpoint and discriminator,
# copied at every checkpoint and removed once its rows are in, so that a machine with the committed
# repository but no runs/ directory continues the cell where it stopped; null: none
carry_dir: null
# the table the final evaluations go to; another table over the same results_dir re-evaluates
# finished cells from their checkpoints without training (e.g. with eval.exploration=deterministic)
runs_csv: ${results_dir}/runs.csv
# each finished run's evaluations during training (eval.every, eval.episodes), one line each:
# the learning curves of recipes/benchmark_curves.py; null: not kept
curves_csv: ${results_dir}/curves.csv
threads: 1
# a job whose directory another process holds (the same grid command run by several processes,
# e.g. one per core, or on machines that share results_dir on a local file system: flock is not
# reliable over NFS) is skipped, with that process's PID, so that the processes share the grid;
# false: refused with an error instead
skip_locked: true
hydra:
  run:
    dir: ${results_dir}/hydra/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${results_dir}/hydra/multirun_${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
