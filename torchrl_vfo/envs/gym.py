"""Gymnasium MuJoCo (v5) environments as TorchRL envs, and the task registry.

Observations are cast to ``float32`` (gymnasium MuJoCo returns ``float64``) so that the
networks, the datasets on disk and the environments agree on one dtype.

The registry also knows the robosuite tasks of the paper's robomimic experiments
(:data:`~torchrl_vfo.envs.robosuite.ROBOSUITE_TASKS`: ``"Lift"``, ``"PickPlaceCan"``,
``"NutAssemblySquare"``): :func:`task_spec`, :func:`make_gym_factory` and :func:`make_env`
dispatch them to :mod:`torchrl_vfo.envs.robosuite` (robosuite is imported only when one of
their environments is built).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
from torchrl.envs import Compose, DoubleToFloat, GymEnv, RewardSum, TransformedEnv

from torchrl_vfo.envs.robosuite import ROBOSUITE_TASKS, robosuite_task

# Tasks of the paper's D4RL experiments, in their gymnasium v5 form.
LOCOMOTION_TASKS = ("HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "Ant-v5")


@dataclass(frozen=True)
class TaskSpec:
    """Static facts about a task: dimensions, horizon and whether it terminates."""

    name: str
    obs_dim: int
    action_dim: int
    max_episode_steps: int
    terminates: bool


def _check_task(task: str) -> None:
    if task not in LOCOMOTION_TASKS and task not in ROBOSUITE_TASKS:
        raise ValueError(
            f"Unknown task {task!r}: expected one of {', '.join(LOCOMOTION_TASKS + ROBOSUITE_TASKS)}."
        )


def task_spec(task: str) -> TaskSpec:
    """Returns the :class:`TaskSpec` of a locomotion or robosuite task.

    A robosuite task's spec is static (robomimic's low-dimensional observation, the
    ``OSC_POSE`` action, robomimic's horizon; success terminates), so it needs no robosuite.

    Examples:
        >>> from torchrl_vfo.envs import task_spec
        >>> task_spec("HalfCheetah-v5").obs_dim
        17
        >>> task_spec("PickPlaceCan").obs_dim, task_spec("PickPlaceCan").max_episode_steps
        (23, 400)
    """
    _check_task(task)
    if task in ROBOSUITE_TASKS:
        spec = robosuite_task(task)
        return TaskSpec(name=task, obs_dim=spec.obs_dim, action_dim=spec.action_dim,
                        max_episode_steps=spec.horizon, terminates=True)
    env = gym.make(task)
    try:
        return TaskSpec(
            name=task,
            obs_dim=int(env.observation_space.shape[-1]),
            action_dim=int(env.action_space.shape[-1]),
            max_episode_steps=int(env.spec.max_episode_steps),
            terminates=task != "HalfCheetah-v5",
        )
    finally:
        env.close()


def make_gym_factory(task: str, **gym_kwargs) -> Callable[[], gym.Env]:
    """Returns a picklable-free factory of plain gymnasium environments for ``task``.

    Used by the batched rollout engine (:mod:`torchrl_vfo.data.rollout`), which steps
    gymnasium envs directly and writes TorchRL tensordicts. For a robosuite task the envs are
    :class:`~torchrl_vfo.envs.robosuite.RobosuiteGymEnv` (``gym_kwargs`` go to it).
    """
    _check_task(task)
    if task in ROBOSUITE_TASKS:
        from torchrl_vfo.envs.robosuite import RobosuiteGymEnv

        def robosuite_factory() -> gym.Env:
            return RobosuiteGymEnv(task, **gym_kwargs)

        return robosuite_factory

    def factory() -> gym.Env:
        return gym.make(task, **gym_kwargs)

    return factory


def make_base_env(task: str, *, device: str = "cpu", **gym_kwargs):
    """The untransformed TorchRL env of a task: :class:`~torchrl.envs.GymEnv` for a locomotion
    task, :class:`~torchrl_vfo.envs.robosuite.RobosuiteEnv` for a robosuite one (robosuite has
    no gymnasium id), with ``gym_kwargs`` forwarded. :func:`make_env` and the self-improvement
    collection env (:func:`~torchrl_vfo.data.collect.make_collection_env`) add their transforms.

    Examples:
        >>> from torchrl_vfo.envs.gym import make_base_env
        >>> type(make_base_env("Hopper-v5")).__name__
        'GymEnv'
    """
    _check_task(task)
    if task in ROBOSUITE_TASKS:
        from torchrl_vfo.envs.robosuite import RobosuiteEnv

        return RobosuiteEnv(task, device=device, **gym_kwargs)
    return GymEnv(task, device=device, **gym_kwargs)


def make_env(task: str, *, seed: int | None = None, device: str = "cpu", **gym_kwargs):
    """Builds a TorchRL :class:`~torchrl.envs.GymEnv` for a locomotion task.

    The env is a :class:`~torchrl.envs.TransformedEnv` with :class:`~torchrl.envs.DoubleToFloat`
    (float32 observations) and :class:`~torchrl.envs.RewardSum` (``"episode_reward"``). A
    robosuite task gives a :class:`~torchrl_vfo.envs.robosuite.RobosuiteEnv` (already float32)
    with :class:`~torchrl.envs.RewardSum`.

    Args:
        task (str): one of :data:`LOCOMOTION_TASKS` or
            :data:`~torchrl_vfo.envs.robosuite.ROBOSUITE_TASKS`.

    Keyword Args:
        seed (int, optional): seed of the environment.
        device (str): device of the env. Defaults to ``"cpu"``.
        **gym_kwargs: forwarded to ``gymnasium.make`` (to
            :class:`~torchrl_vfo.envs.robosuite.RobosuiteEnv` for a robosuite task).

    Examples:
        >>> from torchrl_vfo.envs import make_env
        >>> env = make_env("HalfCheetah-v5", seed=0)
        >>> env.rollout(3)["next", "observation"].dtype
        torch.float32
    """
    base = make_base_env(task, device=device, **gym_kwargs)
    # robosuite's env is float32 already; gymnasium MuJoCo's observations are float64
    env = TransformedEnv(base, RewardSum() if task in ROBOSUITE_TASKS else Compose(DoubleToFloat(), RewardSum()))
    if seed is not None:
        env.set_seed(seed)
    return env
