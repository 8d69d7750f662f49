# Scripted demonstrations of the robosuite tasks of the paper's robomimic experiments
# (Lift, PickPlaceCan, NutAssemblySquare; 200 demonstrations per task, as robomimic's PH sets),
# recorded into the dataset store: <root>/<task>/scripted_n<episodes>_s<seed>/{observations,actions}.
# To use robomimic's own HDF5 files instead, point a recipe's expert source at them:
# data.expert_source=robomimic:/path/to/lift/ph/low_dim_v15.hdf5 with
# 'data.robomimic_obs_keys=[object,robot0_eef_pos,robot0_eef_quat,robot0_gripper_qpos]'
# (robomimic's files hold more keys; these are the env's "observation", in this order).
tasks: [Lift, PickPlaceCan, NutAssemblySquare]
root: ${oc.env:TORCHRL_VFO_DATA,data_cache}
episodes: 200                 # successful demonstrations per task (failed attempts are dropped)
seed: 0
noise: 1.0                    # scale of the demonstrator's action noise (0: noiseless)
chunk_episodes: 50            # demonstrations per shard (resume granularity)
robomimic_hdf5: false         # also write <dir>/demo.hdf5 in robomimic's layout (needs h5py)
images:
  # also record the cameras' uint8 images (84x84x3, under each key and ("next", key)) into
  # <root>/<task>/scripted_n<episodes>_s<seed>_images-<cameras>/ (~150 ms of rendering per step here)
  enabled: false
  cameras: [agentview, robot0_eye_in_hand]   # robomimic's; entries <camera>_image
hydra:
  run:
    dir: outputs/robosuite_demos/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
