"""Evaluation of policies by their undiscounted return: one policy
(:func:`evaluate_policy`, with or without a robosuite task's cameras) or several at once in one
batched call per step (:func:`evaluate_policies`), over the rollout loop of
:mod:`torchrl_vfo.data.rollout`."""
from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from torchrl_vfo.data.image_rollout import rollout_image_episodes
from torchrl_vfo.data.rollout import _as_action_fn, _run_episodes, summarize_returns


def evaluate_policy(
    task: str,
    policy,
    num_episodes: int,
    *,
    seed: int = 1_000_000,
    num_envs: int = 16,
    exploration: str = "random",
    max_episode_steps: int | None = None,
    image_keys: Sequence[str] = (),
    camera_size: int | None = None,
) -> dict:
    """Mean, std, min and max undiscounted return of ``policy`` over ``num_episodes``.

    Episode ``i`` is reset with seed ``seed + i`` (:func:`~torchrl_vfo.data.rollout.rollout_episodes`).

    Args:
        task (str): gymnasium or robosuite task name.
        policy: a TorchRL policy module, a callable, or ``None`` (uniform random actions), as
            :func:`~torchrl_vfo.data.rollout.rollout_episodes` (with ``image_keys``:
            :func:`~torchrl_vfo.data.image_rollout.rollout_image_episodes`) takes it.
        num_episodes (int): episodes to roll out.

    Keyword Args:
        seed (int): base seed.
        num_envs (int): environments stepped in lockstep.
        exploration (str): ``"random"`` (sample the policy) or ``"deterministic"``.
        max_episode_steps (int, optional): the horizon (a truncation) instead of the task's
            (gymnasium's registered one; robomimic's 400 on robosuite).
        image_keys (sequence of str): a robosuite task's cameras (``"<camera>_image"``): the
            episodes are rolled out with them, and the policy reads the ``uint8`` images beside
            ``"observation"``, as it did in its image datasets. Default: none.
        camera_size (int, optional): the images' height and width (default robomimic's 84);
            with ``image_keys`` only.

    Examples:
        >>> from torchrl_vfo.data import evaluate_policy
        >>> sorted(evaluate_policy("HalfCheetah-v5", None, 2, num_envs=2))
        ['num_episodes', 'return_max', 'return_mean', 'return_min', 'return_std', 'returns']
        >>> evaluate_policy("HalfCheetah-v5", None, 1, max_episode_steps=5)["num_episodes"]
        1
    """
    if image_keys:
        kwargs = {} if camera_size is None else {"camera_size": camera_size}
        _, returns = rollout_image_episodes(
            task, policy, num_episodes, image_keys=image_keys, num_envs=num_envs, seed=seed,
            exploration=exploration, max_episode_steps=max_episode_steps, store=False, **kwargs,
        )
        return summarize_returns(returns)
    if camera_size is not None:
        raise ValueError(f"camera_size={camera_size} without image_keys: no camera is rendered.")
    if num_episodes <= 0:
        raise ValueError(f"num_episodes must be positive, got {num_episodes}.")
    _, returns = _run_episodes(task, _as_action_fn(policy), 1, num_episodes, num_envs=num_envs, seed=seed,
                               exploration=exploration, env_kwargs=_horizon(max_episode_steps))
    return summarize_returns(returns[0])


def _horizon(max_episode_steps: int | None) -> dict:
    """The environments' keyword of a horizon other than the task's (none for ``None``)."""
    if max_episode_steps is None:
        return {}
    if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, int) or max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be a positive integer or None, got {max_episode_steps!r}.")
    return {"max_episode_steps": max_episode_steps}


def evaluate_policies(
    task: str,
    policy: Callable[[torch.Tensor], torch.Tensor],
    num_policies: int,
    num_episodes: int,
    *,
    seed: int | Sequence[int] = 1_000_000,
    num_envs: int = 16,
    exploration: str = "random",
    max_episode_steps: int | None = None,
) -> list[dict]:
    """:func:`evaluate_policy` of ``num_policies`` policies at once, one batched call per step
    (``max_episode_steps``: a horizon other than the task's, as there).

    ``policy`` maps ``[num_policies, num_envs, O]`` observations to ``[num_policies, num_envs, A]``
    actions, e.g. a stacked engine's ``policy_action``
    (:class:`~torchrl_vfo.trainers.StackedVfOUpdater`): policy ``k`` runs on its own
    ``num_envs`` environments, and its episode ``i`` is reset with seed ``seed + i`` (``seed``:
    one base for every policy, or a sequence of one per policy), the episodes
    :func:`evaluate_policy` gives it. A deterministic policy therefore gets the returns
    of its own evaluation (up to the rounding of a batched product); a stochastic one draws its actions from the shared torch generator in
    another order (the same distribution, other samples).

    Examples:
        >>> import torch
        >>> from torchrl_vfo.data import evaluate_policies
        >>> zero = lambda obs: torch.zeros(*obs.shape[:2], 6)
        >>> res = evaluate_policies("HalfCheetah-v5", zero, 3, 2, num_envs=2)
        >>> len(res), res[0]["num_episodes"], res[0]["return_mean"] == res[2]["return_mean"]
        (3, 2, True)
        >>> res = evaluate_policies("HalfCheetah-v5", zero, 3, 2, num_envs=2, seed=[0, 0, 7])
        >>> res[0]["return_mean"] == res[1]["return_mean"] != res[2]["return_mean"]
        True
    """
    if num_episodes <= 0:
        raise ValueError(f"num_episodes must be positive, got {num_episodes}.")
    if isinstance(num_policies, bool) or not isinstance(num_policies, int) or num_policies < 1:
        raise ValueError(f"num_policies must be a positive integer, got {num_policies!r}.")
    if policy is None or not callable(policy):
        raise TypeError("evaluate_policies needs a callable obs [K, n, O] -> action [K, n, A].")

    def checked(obs: torch.Tensor) -> torch.Tensor:
        action = policy(obs)
        if action.shape[:2] != obs.shape[:2]:
            raise ValueError(f"The policy returned actions of shape {tuple(action.shape)} for "
                             f"observations {tuple(obs.shape)}: expected [{obs.shape[0]}, {obs.shape[1]}, A].")
        return action

    def act(obs: torch.Tensor) -> torch.Tensor:
        if num_policies == 1:  # the loop gives one policy its active envs' [n, O] observations
            return checked(obs.unsqueeze(0)).squeeze(0)
        return checked(obs)

    _, returns = _run_episodes(task, act, num_policies, num_episodes, num_envs=num_envs, seed=seed,
                               exploration=exploration, env_kwargs=_horizon(max_episode_steps))
    return [summarize_returns(r) for r in returns]
