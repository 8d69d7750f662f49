# SAC expert for one locomotion task (TorchRL SACLoss). The shipped experts' cards
# (torchrl_vfo/data/experts/<task>.json) record the settings each was trained with.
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
  fused: true   # torch's fused Adam (no faster on a 2-core CPU); the HalfCheetah expert used false
  utd_ratio: 1.0
loss:
  gamma: 0.99
  target_update_polyak: 0.995
eval:
  every_frames: 25_000
  episodes: 5
  seed: 10_000          # evaluation episode i is reset with seed + i (never a training seed)
  final_episodes: 20
  final_seed: 20_000    # the card's evaluation: fresh seeds, unseen by the evaluations above
  # output.policy=validated: each of the checkpoint.candidates actors is evaluated again on
  # these episodes (seeds validation_seed + i, unseen by both other evaluations)
  validation_episodes: 20
  validation_seed: 30_000
  exploration: deterministic   # the policy's mode (what the card reports); "random" samples it
checkpoint:
  # everything (networks, optimiser, log_alpha, replay buffer, RNG, frames, evaluations) is
  # checkpointed under output.dir every every_frames frames; each chunk starts from a reset of
  # a fresh env seeded from (env.seed, chunk index), so a resumed run matches an uninterrupted one
  every_frames: 10_000
  # a file that each checkpoint is also copied to without the replay buffer (~3 MB); a run whose
  # output.dir holds no checkpoint continues from it (buffer refilled by the policy: not bit-exact)
  portable: null
  # the actors of this many highest training evaluations are kept (~0.4 MB each at 256 units), for
  # output.policy=validated; it does not change the training
  candidates: 5
resume: true   # re-running the same command continues a killed run; false: keep it aside, start afresh
output:
  dir: experts_out/${env.task}
  export_to: null   # e.g. torchrl_vfo/data/experts to install the checkpoint + card
  # the actor the card evaluates and the export holds: best (the weights of the highest eval.episodes
  # evaluation during training, on seeds eval.seed + i; the card's own evaluation is on the unseen
  # eval.final_seed + i, so the selection does not inflate it) | last (the actor at total_frames) |
  # validated (of the checkpoint.candidates best-evaluated actors, the one with the highest
  # mean - std over eval.validation_episodes fresh episodes: an expert that rarely falls)
  policy: best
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
