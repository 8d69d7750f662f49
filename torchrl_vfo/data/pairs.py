"""Two-step transitions ``(s, s', s'')``, for losses over pairs of adjacent states (DILO)."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

NEXT_NEXT = ("next", "next_observation")
NEXT_VALID = ("next", "next_valid")


def with_next_next_observation(data: TensorDictBase) -> TensorDictBase:
    """Adds ``("next", "next_observation")`` (``s''``, the next transition's next observation)
    and ``("next", "next_valid")`` to a flat TED dataset whose episodes are contiguous rows.

    For a row that ends its episode ``s''`` does not exist: it is filled with ``s'``, and
    ``next_valid`` is true only if the episode *terminated* there (a loss then never reads
    ``V(s', s'')``, since terminal rows are not bootstrapped); a truncated last row has
    ``next_valid`` false and should be skipped. Returns a new tensordict (the input is kept).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.data.pairs import with_next_next_observation
        >>> td = TensorDict({"observation": torch.arange(3.).unsqueeze(-1),
        ...                  ("next", "observation"): torch.arange(1., 4.).unsqueeze(-1),
        ...                  ("next", "done"): torch.tensor([[False], [False], [True]]),
        ...                  ("next", "terminated"): torch.zeros(3, 1, dtype=torch.bool)}, [3])
        >>> out = with_next_next_observation(td)
        >>> out["next", "next_observation"].view(-1).tolist(), out["next", "next_valid"].view(-1).tolist()
        ([2.0, 3.0, 3.0], [True, True, False])
    """
    for key in (("next", "observation"), ("next", "done"), ("next", "terminated")):
        if key not in data.keys(include_nested=True):
            raise KeyError(f"with_next_next_observation needs the entry {key!r}.")
    next_obs = data["next", "observation"]
    done = data["next", "done"].reshape(-1)
    terminated = data["next", "terminated"].reshape(-1)
    follows = ~done[:-1]  # row t+1 continues row t's episode
    if "episode" in data.keys():
        episode = data["episode"].reshape(-1)
        if bool((follows & (episode[1:] != episode[:-1])).any()):
            raise ValueError("Episodes are not contiguous rows ending with a done flag.")
    nn = next_obs.clone()
    nn[:-1][follows] = next_obs[1:][follows]
    valid = torch.zeros_like(done)
    valid[:-1] = follows
    valid = valid | terminated
    out = data.clone(False)
    out.set(NEXT_NEXT, nn)
    out.set(NEXT_VALID, valid.unsqueeze(-1))
    return out
