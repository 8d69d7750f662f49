"""Batched rollouts of a robosuite task with its cameras: the TED transitions of
:func:`~torchrl_vfo.data.rollout.rollout_episodes` plus ``uint8`` images.

The VfO paper's robomimic experiments learn from images as well as from low-dimensional
states (Bloesch et al., 2025, https://arxiv.org/abs/2507.06701). This module records the
datasets for that: every transition keeps robomimic's camera images (``"<camera>_image"``,
``uint8`` ``[H, W, 3]``, upright) under their key and under ``("next", key)``, beside the flat
float32 ``"observation"``. Images stay ``uint8`` everywhere (in memory, in the dataset store,
in the replay buffer); :class:`~torchrl_vfo.modules.encoders.ImageEncoder` converts them to
float inside the network.

Rendering is offscreen (``MUJOCO_GL=egl``) and dominates the cost of a step (about 150 ms for
the two 84x84 cameras on a CPU without a GPU, against a few ms without them).
"""
from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_vfo.data.rollout import _episodes_to_td, _run_episodes
from torchrl_vfo.envs.robosuite import IMAGE_KEYS, ROBOSUITE_TASKS, _cameras, _require_robosuite

__all__ = ["IMAGE_SIZE", "check_image_keys", "image_rollout", "image_settings", "rollout_image_episodes"]

# robomimic's image datasets render 84x84 cameras
IMAGE_SIZE = 84


def _image_action_fn(policy) -> Callable | None:
    """``(obs [B, O], images {key: [B, H, W, 3]}) -> action [B, A]`` from a TorchRL module (its
    output's ``"action"``) or a callable (its return value), both called on one tensordict."""
    if policy is None:
        return None
    if not callable(policy):
        raise TypeError(f"The policy must be a TorchRL module, a callable or None, got {type(policy).__name__}.")
    module = isinstance(policy, torch.nn.Module)

    def act(obs: torch.Tensor, images: dict) -> torch.Tensor:
        td = TensorDict({"observation": obs, **images}, batch_size=obs.shape[:1])
        out = policy(td)
        action = out["action"] if module else out
        if not isinstance(action, torch.Tensor) or action.shape[:1] != obs.shape[:1]:
            shape = tuple(action.shape) if isinstance(action, torch.Tensor) else type(action).__name__
            raise ValueError(f"The policy returned {shape} for a batch of {obs.shape[0]}: expected "
                             "actions [B, A].")
        return action

    return act


def check_image_keys(image_keys: Sequence[str]) -> tuple[str, ...]:
    """``image_keys`` as a tuple, refused with a clear error when empty, repeated, or not
    robomimic's ``"<camera>_image"`` names (a camera the task lacks is named when its env is
    built).

    Examples:
        >>> from torchrl_vfo.data.image_rollout import check_image_keys
        >>> check_image_keys(["agentview_image"])
        ('agentview_image',)
    """
    if isinstance(image_keys, str):
        image_keys = (image_keys,)
    keys = tuple(image_keys)
    if not keys:
        raise ValueError("An image rollout needs at least one camera image key, e.g. "
                         f"{list(IMAGE_KEYS)}.")
    if len(set(keys)) != len(keys):
        raise ValueError(f"Image keys repeat: {list(keys)}.")
    _cameras(keys)
    return keys


@torch.no_grad()
def rollout_image_episodes(
    task: str,
    policy,
    num_episodes: int,
    *,
    image_keys: Sequence[str] = IMAGE_KEYS,
    camera_size: int = IMAGE_SIZE,
    num_envs: int = 4,
    seed: int = 0,
    exploration: str = "random",
    action_noise: float = 0.0,
    max_episode_steps: int | None = None,
    store: bool = True,
    progress: bool = False,
    desc: str = "image rollout",
) -> tuple[TensorDict | None, np.ndarray]:
    """Rolls out ``num_episodes`` episodes of ``policy`` on a robosuite task, rendering its
    cameras at every step.

    The stepping loop is :func:`~torchrl_vfo.data.rollout.rollout_episodes`' (the same
    environments, :class:`~torchrl_vfo.envs.robosuite.RobosuiteGymEnv`, here with cameras), so
    the seeding contract is the same: episode ``i`` is reset with seed ``seed + i`` whichever
    env runs it, and the result depends on ``seed``, not on ``num_envs`` (for a policy that
    draws no random numbers of its own; uniform random actions come from one stream shared by
    the envs in lockstep). Rendering leaves the simulation untouched: the low-dimensional part
    of an episode is the one a rollout without cameras gives.

    Args:
        task (str): a robosuite task (:data:`~torchrl_vfo.envs.robosuite.ROBOSUITE_TASKS`).
        policy: what chooses the actions, from a :class:`~tensordict.TensorDict` of the
            batch of running envs holding ``"observation"`` (float32 ``[B, O]``) and every
            image key (uint8 ``[B, H, W, 3]``): a TorchRL module (e.g. a
            :class:`~tensordict.nn.TensorDictModule` or a probabilistic actor; it reads the
            keys it needs and writes ``"action"``), a callable returning the ``[B, A]``
            actions, or ``None`` for uniform random actions.
        num_episodes (int): episodes to collect.

    Keyword Args:
        image_keys (sequence of str): the cameras, robomimic names ``"<camera>_image"``.
            Defaults to :data:`~torchrl_vfo.envs.robosuite.IMAGE_KEYS` (``agentview_image``,
            ``robot0_eye_in_hand_image``).
        camera_size (int): image height and width. Defaults to 84 (robomimic's).
        num_envs (int): environments stepped in lockstep (one batched policy call per step).
            Defaults to 4: rendering, not the policy call, is the cost of a step, and each env
            holds its own offscreen context.
        seed (int): base seed.
        exploration (str): ``"random"`` (sample the policy) or ``"deterministic"``.
        action_noise (float): std of Gaussian noise added to the actions (clipped to the box).
        max_episode_steps (int, optional): the horizon; defaults to robomimic's (400).
        store (bool): keep the transitions; with ``False`` only the returns are computed.
        progress (bool): show a tqdm bar over episodes.
        desc (str): the bar's label.

    Returns:
        ``(transitions, returns)``: the flat ``TensorDict`` of
        :func:`~torchrl_vfo.data.rollout.rollout_episodes` (``observation``, ``action``,
        ``episode``, ``step``, ``("next", "observation" | "reward" | "done" | "terminated" |
        "truncated")``) plus every image key and its ``("next", key)``, ``uint8`` ``[N, H, W,
        3]`` (``None`` when ``store=False``), and the ``[num_episodes]`` episode returns. As
        in the low-dimensional rollouts there is no ``"success"`` entry: a success ends the
        episode with the sparse reward 1, so an episode's return is its success.

    Examples:
        >>> import pytest
        >>> _ = pytest.importorskip("robosuite")
        >>> from torchrl_vfo.data import rollout_image_episodes
        >>> data, returns = rollout_image_episodes("Lift", None, 1, max_episode_steps=2)
        >>> data["agentview_image"].shape, data["next", "robot0_eye_in_hand_image"].dtype
        (torch.Size([2, 84, 84, 3]), torch.uint8)
        >>> data["observation"].shape, returns.shape
        (torch.Size([2, 19]), (1,))
    """
    if task not in ROBOSUITE_TASKS:
        raise ValueError(f"Image rollouts render a robosuite task's cameras: expected one of "
                         f"{', '.join(ROBOSUITE_TASKS)}, got {task!r}.")
    if num_episodes <= 0:
        raise ValueError(f"num_episodes must be positive, got {num_episodes}.")
    if isinstance(camera_size, bool) or not isinstance(camera_size, int) or camera_size < 1:
        raise ValueError(f"camera_size must be a positive integer, got {camera_size!r}.")
    keys = check_image_keys(image_keys)
    _require_robosuite()
    env_kwargs = {"image_keys": keys, "camera_size": camera_size}
    if max_episode_steps is not None:
        env_kwargs["max_episode_steps"] = max_episode_steps
    episodes, returns = _run_episodes(
        task, _image_action_fn(policy), 1, num_episodes, num_envs=num_envs, seed=seed,
        exploration=exploration, action_noise=action_noise, store=store, progress=progress, desc=desc,
        env_kwargs=env_kwargs, extras=lambda info: info["images"],
    )
    if not store:
        return None, returns[0]
    return _episodes_to_td(episodes[0]), returns[0]


def image_settings(image_keys: Sequence[str]) -> dict:
    """What an image dataset's card and build settings record of its cameras:
    ``{"image_keys": [...], "image_size": 84}``, or ``{}`` without images (so that the
    settings of a low-dimensional build, and its cache, are those it always had).

    Examples:
        >>> from torchrl_vfo.data.image_rollout import image_settings
        >>> image_settings(()), image_settings(["agentview_image"])
        ({}, {'image_keys': ['agentview_image'], 'image_size': 84})
    """
    if not image_keys:
        return {}
    return {"image_keys": list(check_image_keys(image_keys)), "image_size": IMAGE_SIZE}


def image_rollout(image_keys: Sequence[str]) -> Callable | None:
    """The shard rollout of :func:`~torchrl_vfo.data.generation.rollout_into` for a dataset
    with these cameras (:func:`rollout_image_episodes` with ``image_keys``), or ``None`` (its
    default, the low-dimensional :func:`~torchrl_vfo.data.rollout.rollout_episodes`) without
    images."""
    if not image_keys:
        return None
    return functools.partial(rollout_image_episodes, image_keys=check_image_keys(image_keys))
