"""Environment construction for torchrl_vfo (gymnasium MuJoCo locomotion, robosuite manipulation)."""
from torchrl_vfo.envs.gym import LOCOMOTION_TASKS, make_env, make_gym_factory, task_spec
from torchrl_vfo.envs.robosuite import (
    ROBOSUITE_TASKS,
    RobosuiteEnv,
    RobosuiteGymEnv,
    RobosuiteWrapper,
)

__all__ = [
    "LOCOMOTION_TASKS",
    "ROBOSUITE_TASKS",
    "RobosuiteEnv",
    "RobosuiteGymEnv",
    "RobosuiteWrapper",
    "make_env",
    "make_gym_factory",
    "task_spec",
]
