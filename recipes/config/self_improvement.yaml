# Iterative self-improvement (paper Section 4.6): train on the seed dataset, let the policy collect
# the next iteration's dataset, train on that, and so on; one row per iteration in
# ${table}, one figure of policy return against iteration (recipes/self_improvement.py).
#   python recipes/self_improvement.py algorithm=vfo_bin seed=0
#   python recipes/self_improvement.py 'algorithm=[vfo_bin,smodice,awr]' 'seed=[0,1,2]' launcher=ray
# The seed rung and the expert demos come from recipes/sibench.py with the same `datasets` settings.
name: self_improvement
algorithm: vfo_bin        # a registered algorithm (vfo_bin | vfo_disc | awr | bc | bco | smodice | dilo | sqil), or a list: the grid's
seed: 0                   # or a list of seeds: the grid is algorithms x seeds, one loop each
task: Hopper-v5           # a locomotion task, or a robosuite one (Lift | PickPlaceCan | NutAssemblySquare;
                          # with +preset=robomimic, the paper's robomimic hyperparameters); its SIBench ladder
seed_level: 1             # the SIBench rung d of the seed dataset D_0. Paper: "seed with data with bad but
                          # non-zero performance" -> d = 1, BC on one demonstration (docs/sibench.md has each rung's return)
seed_bc_steps: 5_000      # the BC steps the seed rung must have been built with (its card is checked; null: any):
                          # this project's, the rung of results/self_improvement/ (recipes/sibench.py ladder.bc_steps=5000;
                          # BC on one demonstration scores alike at 5,000 and 50,000 steps, docs/sibench.md)
iterations: 20            # paper: "We perform 20 iterations in total"
episodes: 1000            # collected per iteration; paper: "we collect 1,000 episodes to form a new dataset"
updates: 20_000           # per iteration; paper: 1e6 (Appendix A), this project's CPU budget (benchmark's)
init: scratch             # scratch (fresh weights every iteration, the SIBench proxy's reading) | previous
stop_after: null          # stop after this iteration (run again with null to continue)
carry_dir: null           # e.g. ${results_dir}/carry: the last finished iteration's checkpoint, evaluation and
                          # discriminator per loop (small), so a machine with the table and the carry but no
                          # run directory continues the loop; removed once the loop is finished
collector: rollout        # rollout (the batched gymnasium stepper, fastest on CPU) | torchrl (Collector) | ray (RayCollector)
root: ${oc.env:TORCHRL_VFO_DATA,data_cache}
datasets:                 # how recipes/sibench.py built them (defaults = its defaults)
  demos_episodes: null    # null: the task's default (100; 200 scripted demos on a robosuite task)
  demos_seed: 0
  demos_exploration: deterministic
  ladder_episodes: 50
  ladder_seed: 0
  ladder_head: discrete
network:
  head: discrete
  num_cells: [512, 512]
  encoder: multiscale     # the paper's (Appendix A) | none
loss:
  alpha: null             # background share; null: the algorithm's default
  gamma: 0.99
  temperature: 1.0
  max_weight: 10.0        # this project's clip of exp(A / lambda) (docs/results.md); null: unclipped
  target_update_interval: 200
optim:
  lr: 3.0e-4
  batch_size: 256
  weight_decay: 0.0       # paper: 0 on D4RL, 0.1 on robomimic (+preset=robomimic)
discriminator:
  steps: 10_000           # VfO-disc and SMODICE, retrained on every iteration's data
bco:
  pretrain_steps: 10_000
eval:
  episodes: 100           # each iteration's policy (the paper: 1000 stochastic rollouts)
  num_envs: 16
  exploration: random
collect:
  num_envs: 16            # envs stepped together (per Ray worker with collector=ray)
  chunk_episodes: 100     # episodes per resumable shard
  exploration: random     # the policy collects with its stochastic actions
  parallel: false         # collector=torchrl: ParallelEnv instead of SerialEnv
  ray_workers: 2          # collector=ray: remote collectors
  ray_worker_cpus: 1.0
checkpoint:
  every: 5_000
launcher: local           # local (the grid's loops one after the other) | ray (one remote task per loop)
ray:
  address: null           # null: start a local Ray instance (num_cpus below); or a cluster's address
  num_cpus: null
  cpus_per_task: 1
results_dir: results/${name}
table: ${results_dir}/iterations.csv
figure: ${results_dir}/self_improvement.png
threads: 1
hydra:
  run:
    dir: ${results_dir}/hydra/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${results_dir}/hydra/multirun_${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
