# SIBench (paper Section 4.1): expert demos + a ladder of BC policies trained on d demos, each
# rolled out into a background dataset, + the bimodal expert/random mixtures.
# Defaults build one task's ladder in ~2.5-3 h of one core, nearly all of it BC at 50,000 steps per rung
# (~24 min each, docs/sibench.md); ladder.bc_steps=5000: minutes. The paper's scale is
# demos.episodes=1000 ladder.levels=[1,2,5,10,20,50,100,200,500,1000] ladder.episodes=1000
# bimodal.episodes=1000 (README: measured time and disk size).
# a task name, "all" (HalfCheetah, Hopper, Walker2d, Ant v5) or "robomimic" (Lift, PickPlaceCan,
# NutAssemblySquare: robosuite, no expert policy: the expert set is scripted demonstrations)
task: HalfCheetah-v5
root: ${oc.env:TORCHRL_VFO_DATA,data_cache}
expert_dir: null              # null: the experts shipped in torchrl_vfo/data/experts
demos:
  episodes: null              # expert demonstrations (observations-only + actions apart); null: 100, or 200 scripted ones on a robosuite task
  seed: 0
  exploration: deterministic   # the shipped expert's (a robosuite task's demonstrator has its own noise)
  source: null                # null: roll out the expert; or minari:<id> | d4rl:<id or .hdf5> | robomimic:<.hdf5> | dataset:<dir>
  robomimic_obs_keys: null    # a robomimic source's low-dimensional keys, concatenated in this order
                              # (null: every one, sorted); the robosuite env's: [object,robot0_eef_pos,robot0_eef_quat,robot0_gripper_qpos]
  minari_root: null
  d4rl_root: null
ladder:
  levels: null                # d; null: [1, 2, 5, 10, 20, 50, 100], or up to 200 on a robosuite task; levels above demos.episodes are refused
  episodes: 50                # background episodes per level (paper: 1000)
  seeds: [0]                  # one ladder per seed (BC training + rollouts)
  head: discrete              # BC policy head: discrete (101 bins) | tanh_normal
  num_cells: [512, 512]
  bc_steps: null              # BC steps per policy; null: the task's default (50,000; Lift 5,000: docs/sibench.md, docs/robosuite.md)
  exploration: random         # the BC policy is sampled, as a stochastic behaviour policy
  policy_carry: null          # a directory (e.g. results/budget/ladder_carry) that keeps each rung's trained BC policy
                              # (~2.3 MB at 512 units): a machine without the root rolls the rungs out again
                              # without training BC (a carried policy of other settings or demos is not used)
bimodal:
  enabled: true
  points: 5                   # expert fractions linspace(0, 1, points) (paper: 11)
  episodes: 50                # episodes per point (paper: 1000)
  seed: 0
  # the expert half is expert demonstrations, as in the paper ("expert demonstrations and
  # trajectories generated with a random policy"): rolled out like demos.* (other episodes);
  # on a robosuite task, scripted-demonstrator episodes (failures kept)
  exploration: ${demos.exploration}
images:
  # robosuite tasks only: also record the cameras' uint8 images, in datasets of their own
  # (names ending _images-<cameras>; the low-dimensional datasets are left as they are).
  # ~150 ms of rendering per step here; a shard holds chunk_episodes x up to 400 steps x 85 kB
  # (two 84x84 cameras, observation and next) in memory, so use chunk_episodes=10 or so
  enabled: false
  cameras: [agentview, robot0_eye_in_hand]   # robomimic's; entries <camera>_image
num_envs: 16                  # environments stepped in lockstep per batched policy call
chunk_episodes: 100           # episodes per shard (resume granularity, memory bound)
threads: 0                    # 0: one thread per core other processes leave free, re-measured every 2 s (docs/speed.md); N: N threads (bitwise reproducible)
figure: ${root}/sibench_returns.png
hydra:
  run:
    dir: outputs/sibench/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
