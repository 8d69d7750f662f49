"""Batched policy rollouts into TorchRL tensordicts (TED layout).

One policy call serves ``num_envs`` gymnasium environments stepped in lockstep, which is what
makes dataset generation and evaluation fast on a CPU: the per-call overhead of a TorchRL
module is paid once per ``num_envs`` transitions instead of once per transition.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_vfo.data.store import return_stats
from torchrl_vfo.envs.gym import make_gym_factory

_EXPLORATION = {
    "deterministic": ExplorationType.DETERMINISTIC,
    "random": ExplorationType.RANDOM,
}


def _exploration(mode: str) -> ExplorationType:
    if mode not in _EXPLORATION:
        raise ValueError(f"Unknown exploration mode {mode!r}: expected one of {tuple(_EXPLORATION)}.")
    return _EXPLORATION[mode]


def _as_action_fn(policy, obs_key: str = "observation") -> Callable[[torch.Tensor], torch.Tensor]:
    if policy is None or callable(policy) and not isinstance(policy, torch.nn.Module):
        return policy

    def act(obs: torch.Tensor) -> torch.Tensor:
        td = TensorDict({obs_key: obs}, batch_size=obs.shape[:1])
        return policy(td)["action"]

    return act


@torch.no_grad()
def rollout_episodes(
    task: str,
    policy,
    num_episodes: int,
    *,
    num_envs: int = 16,
    seed: int = 0,
    exploration: str = "random",
    action_noise: float = 0.0,
    store: bool = True,
    progress: bool = False,
    desc: str = "rollout",
) -> tuple[TensorDict | None, np.ndarray]:
    """Rolls out ``num_episodes`` episodes of ``policy`` on ``task``.

    Episode ``i`` is reset with seed ``seed + i`` whichever env runs it, so its start state does
    not depend on ``num_envs``; its actions may (a sampled policy's or the uniform-random
    policy's draws are shared by the envs stepped together, and a batch of another size rounds
    differently), so the episodes are reproducible for a given ``num_envs``.

    Args:
        task (str): gymnasium task name.
        policy: a TorchRL policy module (reads ``"observation"``, writes ``"action"``), a callable
            ``obs [B, O] -> action [B, A]``, or ``None`` for uniform random actions.
        num_episodes (int): episodes to collect.

    Keyword Args:
        num_envs (int): environments stepped in lockstep (one batched policy call per step).
        seed (int): base seed.
        exploration (str): ``"random"`` (sample the policy) or ``"deterministic"``.
        action_noise (float): std of Gaussian noise added to the actions (clipped to the box).
        store (bool): keep the transitions; with ``False`` only the returns are computed.
        progress (bool): show a tqdm bar over episodes.

    Returns:
        ``(transitions, returns)``: a flat ``TensorDict`` of transitions (``observation``,
        ``action``, ``episode``, ``("next", "observation" | "reward" | "done" | "terminated" |
        "truncated")``) or ``None`` when ``store=False``, and the ``[num_episodes]`` array of
        undiscounted episode returns.

    Examples:
        >>> from torchrl_vfo.data import rollout_episodes
        >>> data, returns = rollout_episodes("HalfCheetah-v5", None, 2, num_envs=2)
        >>> data.batch_size, returns.shape
        (torch.Size([2000]), (2,))
    """
    if num_episodes <= 0:
        raise ValueError(f"num_episodes must be positive, got {num_episodes}.")
    episodes, returns = _run_episodes(
        task, _as_action_fn(policy), 1, num_episodes, num_envs=num_envs, seed=seed,
        exploration=exploration, action_noise=action_noise, store=store, progress=progress, desc=desc,
    )
    if not store:
        return None, returns[0]
    return _episodes_to_td(episodes[0]), returns[0]


@torch.no_grad()
def _run_episodes(task, act_fn, num_policies, num_episodes, *, num_envs, seed, exploration,
                  action_noise=0.0, store=False, progress=False, desc="rollout", env_kwargs=None,
                  extras=None):
    """The stepping loop of :func:`rollout_episodes` (one policy),
    :func:`~torchrl_vfo.data.evaluate.evaluate_policies` (``num_policies`` of them, each with its own ``num_envs``
    environments and its own episodes ``seed + i``, ``seed`` one int or one per policy) and
    :func:`~torchrl_vfo.data.image_rollout.rollout_image_episodes`.

    With one policy, ``act_fn`` gets the ``[n_active, O]`` observations of the environments
    still running; with several, the ``[num_policies, num_envs, O]`` observations of all (a
    finished environment repeats its last observation and its action is dropped), so that a
    stacked policy is called on a fixed shape.

    ``env_kwargs`` go to the environments' factory (:func:`~torchrl_vfo.envs.make_gym_factory`).
    ``extras`` (one policy only) maps a reset's or step's ``info`` to more observation entries
    ``{key: array}`` (the camera images): they are kept with their dtype under ``key`` and
    ``("next", key)``, and ``act_fn(obs, extra)`` gets them as ``{key: [n_active, ...]}`` tensors.
    """
    if extras is not None and num_policies != 1:
        raise ValueError("Extra observation entries are only rolled out for one policy.")
    # one base seed for every policy, or one per policy (policy k's episode i: seeds[k] + i)
    seeds = [int(seed)] * num_policies if isinstance(seed, (int, np.integer)) else [int(s) for s in seed]
    if len(seeds) != num_policies:
        raise ValueError(f"{len(seeds)} episode seeds for {num_policies} policies: give one, or one per policy.")
    seed = seeds[0]
    num_envs = max(1, min(num_envs, num_episodes))
    factory = make_gym_factory(task, **(env_kwargs or {}))
    total = num_policies * num_envs
    envs = [factory() for _ in range(total)]
    low, high = envs[0].action_space.low, envs[0].action_space.high
    rng = np.random.default_rng(seed)
    returns = np.zeros((num_policies, num_episodes))
    episodes = [[None] * num_episodes for _ in range(num_policies)]
    obs = np.zeros((total, envs[0].observation_space.shape[-1]), dtype=np.float32)
    extra: list[dict] = [{} for _ in range(total)]
    ep_of_env = [-1] * total
    buffers: list[dict[str, list]] = [{} for _ in range(total)]
    next_episode = [0] * num_policies

    def start(k: int) -> None:
        group = k // num_envs
        if next_episode[group] >= num_episodes:
            ep_of_env[k] = -1
            return
        ep_of_env[k] = next_episode[group]
        o, info = envs[k].reset(seed=seeds[group] + next_episode[group])
        obs[k] = o
        buffers[k] = {n: [] for n in ("obs", "act", "rew", "nobs", "term", "trunc")}
        if extras is not None:
            extra[k] = extras(info)
            buffers[k].update({(n, key): [] for key in extra[k] for n in ("obs", "nobs")})
        next_episode[group] += 1

    for k in range(total):
        start(k)
    pbar = None
    if progress:
        import tqdm

        pbar = tqdm.tqdm(total=num_episodes * num_policies, desc=desc, leave=False)
    with set_exploration_type(_exploration(exploration)):
        while any(e >= 0 for e in ep_of_env):
            active = [k for k in range(total) if ep_of_env[k] >= 0]
            if act_fn is None:
                actions = rng.uniform(low, high, size=(len(active), low.shape[0]))
            elif extras is not None:
                images = {key: torch.from_numpy(np.stack([extra[k][key] for k in active])) for key in extra[active[0]]}
                actions = act_fn(torch.from_numpy(obs[active]), images).numpy().astype(np.float64)
            elif num_policies == 1:
                actions = act_fn(torch.from_numpy(obs[active])).numpy().astype(np.float64)
            else:
                batched = torch.from_numpy(obs).reshape(num_policies, num_envs, -1)
                actions = act_fn(batched).reshape(total, -1).numpy().astype(np.float64)[active]
            if action_noise > 0:
                actions = actions + rng.normal(0.0, action_noise, size=actions.shape)
            # the actions stepped are the float32 actions stored (a replay of the data is the episode)
            actions = np.clip(actions, low, high).astype(np.float32).astype(np.float64)
            for a, k in zip(actions, active):
                o2, r, term, trunc, info = envs[k].step(a)
                group, ep = k // num_envs, ep_of_env[k]
                returns[group, ep] += r
                extra2 = extras(info) if extras is not None else {}
                if store:
                    b = buffers[k]
                    b["obs"].append(obs[k].copy())
                    b["act"].append(a.astype(np.float32))
                    b["rew"].append(r)
                    b["nobs"].append(o2.astype(np.float32))
                    b["term"].append(term)
                    b["trunc"].append(trunc)
                    for key, value in extra2.items():  # step t's next entry is step t+1's (no copy)
                        b["obs", key].append(extra[k][key])
                        b["nobs", key].append(value)
                obs[k] = o2
                extra[k] = extra2
                if term or trunc:
                    if store:
                        episodes[group][ep] = buffers[k]
                    if pbar is not None:
                        pbar.update(1)
                    start(k)
    if pbar is not None:
        pbar.close()
    for env in envs:
        env.close()
    return episodes, returns


def _episodes_to_td(episodes: list[dict]) -> TensorDict:
    """The flat TED tensordict of the episodes :func:`_run_episodes` stored; the extra entries
    (its ``("obs", key)`` / ``("nobs", key)`` buffers) go under ``key`` and ``("next", key)``
    with their own dtype, written straight into one array (images are the bulk of the memory)."""
    def cat(name, dtype=None):
        first = np.asarray(episodes[0][name][0], dtype=dtype)
        out = np.empty((n, *first.shape), dtype=first.dtype)
        start = 0
        for e in episodes:
            rows = e[name]
            out[start:start + len(rows)] = np.stack(rows) if first.ndim else np.asarray(rows, dtype=dtype)
            start += len(rows)
        return torch.from_numpy(out)

    lengths = [len(e["rew"]) for e in episodes]
    n = sum(lengths)
    term = cat("term", bool).unsqueeze(-1)
    trunc = cat("trunc", bool).unsqueeze(-1)
    episode = torch.repeat_interleave(torch.arange(len(episodes)), torch.tensor(lengths))
    step = torch.cat([torch.arange(length) for length in lengths])
    extra_keys = [name[1] for name in episodes[0] if isinstance(name, tuple) and name[0] == "obs"]
    out = TensorDict(
        {
            "observation": cat("obs", np.float32),
            "action": cat("act", np.float32),
            "episode": episode,
            "step": step,
            "next": {
                "observation": cat("nobs", np.float32),
                "reward": cat("rew", np.float32).unsqueeze(-1),
                "terminated": term,
                "truncated": trunc,
                "done": term | trunc,
            },
        },
        batch_size=[n],
    )
    for key in extra_keys:
        out[key] = cat(("obs", key))
        out["next", key] = cat(("nobs", key))
    return out


def summarize_returns(returns) -> dict:
    """Summary statistics of a set of episode returns."""
    returns = np.asarray(returns, dtype=np.float64)
    if returns.size == 0:
        raise ValueError("Cannot summarise an empty set of returns.")
    return {**return_stats(returns), "num_episodes": int(returns.size), "returns": [float(r) for r in returns]}
