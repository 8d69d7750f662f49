"""Initial-state samples for the DICE-family objectives (SMODICE's ``(1 - gamma) E[V(s_0)]``)."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform


class InitialObservationSampler(Transform):
    """Replay-buffer transform adding ``"initial_observation"``: one initial observation of
    ``dataset`` per batch row, drawn uniformly with replacement.

    The initial observations are the rows whose ``"step"`` is 0 (TED datasets built by this
    package), or else the first row and every row following a ``("next", "done")``.

    Args:
        dataset (TensorDictBase): transitions with ``"observation"`` (and ``"step"`` or
            ``("next", "done")``).

    Keyword Args:
        out_key (NestedKey): where the samples go. Defaults to ``"initial_observation"``.
        generator (torch.Generator, optional): for reproducible draws.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.transforms import InitialObservationSampler
        >>> data = TensorDict({"observation": torch.arange(6.).unsqueeze(-1),
        ...                    "step": torch.tensor([0, 1, 2, 0, 1, 2])}, [6])
        >>> batch = TensorDict({"observation": torch.zeros(64, 1)}, [64])
        >>> sampler = InitialObservationSampler(data, generator=torch.Generator().manual_seed(0))
        >>> sorted(set(sampler(batch)["initial_observation"].view(-1).tolist()))
        [0.0, 3.0]
    """

    def __init__(self, dataset: TensorDictBase, *, out_key: NestedKey = "initial_observation",
                 generator: torch.Generator | None = None) -> None:
        super().__init__(in_keys=[], out_keys=[out_key])
        if "step" in dataset.keys():
            first = dataset["step"].reshape(-1) == 0
        elif ("next", "done") in dataset.keys(include_nested=True):
            done = dataset["next", "done"].reshape(-1)
            first = torch.cat([torch.ones(1, dtype=torch.bool), done[:-1]])
        else:
            raise KeyError("InitialObservationSampler needs a 'step' or ('next', 'done') entry to find episode starts.")
        observations = dataset["observation"][first]
        if observations.shape[0] == 0:
            raise ValueError("The dataset has no initial observation (no row with step 0).")
        self.register_buffer("initial_observations", torch.as_tensor(observations).clone())
        self.out_key = out_key
        self.generator = generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = tensordict.batch_size[0]
        index = torch.randint(self.initial_observations.shape[0], (n,), generator=self.generator)
        tensordict.set(self.out_key, self.initial_observations[index])
        return tensordict
