"""Environment construction for torchrl_vfo (gymnasium MuJoCo locomotion)."""
from torchrl_vfo.envs.gym import LOCOMOTION_TASKS, make_env, make_gym_factory, task_spec

__all__ = ["LOCOMOTION_TASKS", "make_env", "make_gym_factory", "task_spec"]
