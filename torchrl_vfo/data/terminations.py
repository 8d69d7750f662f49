"""Terminations that end a task successfully, bootstrapped through instead of absorbed."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

TERMINATED, TRUNCATED = ("next", "terminated"), ("next", "truncated")


def terminations_as_truncations(data: TensorDictBase) -> TensorDictBase:
    """A copy of a TED dataset whose terminated rows are truncated instead (``done`` unchanged).

    For the value losses with the terminal bootstrap ``v(s') = r / (1 - gamma)`` (VfO, the
    paper's Appendix A: "assuming the agent to continue receiving the same reward"; offline
    SQIL). On the D4RL tasks a termination is a fall, and a background fall worth ``0`` forever
    is what the rule is for. On the robosuite tasks a termination is a *success*
    (:class:`~torchrl_vfo.envs.RobosuiteEnv`'s ``terminate_on_success``): VfO-bin's background
    reward is ``0`` there too, so the rule would make a background success the least valuable
    state of the data and weigh the action that reached it by ``exp(-v(s) / lambda)``, about
    ``0``. Treated as a truncation, a success's target bootstraps from the learned ``v(s')``,
    whatever dataset the row comes from. This is the project's choice for success-terminated
    tasks; the paper does not say how its robomimic episodes end.

    ``data`` must hold ``("next", "terminated")``; ``("next", "truncated")`` is created from it
    when absent. The entries are new tensors in a shallow copy: ``data`` (possibly memory-mapped
    on disk) is not written.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.data.terminations import terminations_as_truncations
        >>> td = TensorDict({("next", "terminated"): torch.tensor([[False], [True]]),
        ...                  ("next", "truncated"): torch.tensor([[False], [False]]),
        ...                  ("next", "done"): torch.tensor([[False], [True]])}, [2])
        >>> out = terminations_as_truncations(td)
        >>> out["next", "terminated"].any().item(), out["next", "truncated"].view(-1).tolist()
        (False, [False, True])
        >>> td["next", "terminated"].view(-1).tolist()  # the input is kept
        [False, True]
    """
    keys = data.keys(include_nested=True)
    if TERMINATED not in keys:
        raise KeyError(f"terminations_as_truncations needs the entry {TERMINATED!r}; the data has "
                       f"{sorted(str(k) for k in data.keys(include_nested=True, leaves_only=True))}.")
    terminated = torch.as_tensor(data[TERMINATED]).to(torch.bool)
    truncated = (torch.as_tensor(data[TRUNCATED]).to(torch.bool) if TRUNCATED in keys
                 else torch.zeros_like(terminated))
    out = data.clone(False)
    if out.is_locked:
        out.unlock_()
    out.set(TERMINATED, torch.zeros_like(terminated))
    out.set(TRUNCATED, truncated | terminated)
    return out
