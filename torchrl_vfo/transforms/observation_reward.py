"""The observation-based reward of VfO, as a TorchRL transform."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_vfo.objectives.common import check_finite


class ObservationRewardTransform(Transform):
    r"""Writes the imitation reward ``r(s', z)`` of VfO into ``("next", "reward")``.

    Presented in "Value from Observations: Towards Large-Scale Imitation Learning via
    Self-Improvement" (Bloesch et al., ICML 2025), https://arxiv.org/abs/2507.06701,
    Algorithm 1:

    - **VfO-bin** (``discriminator=None``): ``expert_reward`` (``1.0``) on expert rows, whose
      ``"is_expert"`` flag is true, and ``background_reward`` (``0.0``) elsewhere (SQIL-style).
    - **VfO-disc**: ``d(s')`` from a frozen discriminator evaluated on the next observation
      (no gradient flows through the transform).

    The reward overwrites ``("next", "reward")`` (no second reward leaf is added), so the true
    environment reward of a background dataset never reaches a loss.

    The same transform works in a replay buffer (``forward`` sees whole transitions, with
    ``"next"``) and in a :class:`~torchrl.envs.TransformedEnv` (``_step``), where every
    transition is background: the reward is ``background_reward``, or ``d(s')``. The reward spec
    becomes a :class:`~torchrl.data.Bounded` spec in ``[0, 1]`` (or between the two constants).

    Args:
        discriminator (TensorDictModule, optional): reads ``in_keys`` (the observation) and
            writes a logit (``discriminator_output="logits"``) or a probability
            (``"probs"``) at its first out key.

    Keyword Args:
        expert_reward (float): VfO-bin reward of expert rows. Defaults to ``1.0``.
        background_reward (float): VfO-bin reward of background rows. Defaults to ``0.0``.
        discriminator_output (str): ``"logits"`` (default) or ``"probs"``.
        disc_reward (str): what is written with a discriminator: ``"probability"`` (VfO-disc:
            ``d(s')``, default) or ``"log_ratio"`` (``log d(s') - log(1 - d(s'))``, the reward of
            SMODICE and ORIL-style methods; its spec is then unbounded).
        is_expert_key (NestedKey): the expert flag. Defaults to ``"is_expert"``.
        reward_key (NestedKey): the reward written under ``"next"``. Defaults to ``"reward"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.transforms import ObservationRewardTransform
        >>> t = ObservationRewardTransform()
        >>> batch = TensorDict({
        ...     "observation": torch.zeros(4, 3),
        ...     "is_expert": torch.tensor([[True], [True], [False], [False]]),
        ...     ("next", "observation"): torch.zeros(4, 3),
        ... }, batch_size=[4])
        >>> t(batch)["next", "reward"].squeeze(-1)
        tensor([1., 1., 0., 0.])
    """

    def __init__(
        self,
        discriminator: TensorDictModule | None = None,
        *,
        expert_reward: float = 1.0,
        background_reward: float = 0.0,
        discriminator_output: str = "logits",
        disc_reward: str = "probability",
        is_expert_key: NestedKey = "is_expert",
        reward_key: NestedKey = "reward",
    ) -> None:
        if discriminator_output not in ("logits", "probs"):
            raise ValueError(
                f"discriminator_output must be 'logits' or 'probs', got {discriminator_output!r}."
            )
        if disc_reward not in ("probability", "log_ratio"):
            raise ValueError(f"disc_reward must be 'probability' or 'log_ratio', got {disc_reward!r}.")
        if discriminator is not None and not isinstance(discriminator, TensorDictModule):
            raise TypeError(
                "discriminator must be a TensorDictModule reading the observation, got "
                f"{type(discriminator).__name__}."
            )
        in_keys = list(discriminator.in_keys) if discriminator is not None else []
        super().__init__(in_keys=in_keys, out_keys=[reward_key])
        self.discriminator = discriminator
        self.expert_reward = float(expert_reward)
        self.background_reward = float(background_reward)
        self.discriminator_output = discriminator_output
        self.disc_reward = disc_reward
        self.is_expert_key = is_expert_key
        self.reward_key = reward_key

    @property
    def mode(self) -> str:
        """``"bin"`` or ``"disc"``."""
        return "bin" if self.discriminator is None else "disc"

    def _reward_dtype(self, td: TensorDictBase) -> torch.dtype:
        old = td.get(self.reward_key, None)
        return old.dtype if old is not None and old.is_floating_point() else torch.float32

    @torch.no_grad()
    def _disc_reward(self, next_td: TensorDictBase) -> torch.Tensor:
        td = next_td.select(*self.discriminator.in_keys)
        out = self.discriminator(td).get(self.discriminator.out_keys[0])
        if self.disc_reward == "log_ratio":
            if self.discriminator_output == "logits":
                reward = out
            else:
                p = out.clamp(1e-6, 1 - 1e-6)
                reward = torch.log(p) - torch.log1p(-p)
        else:
            reward = torch.sigmoid(out) if self.discriminator_output == "logits" else out
        check_finite(reward, "The discriminator reward")
        return reward

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Replay-buffer form: writes ``("next", reward)`` of a batch of transitions."""
        if "next" not in tensordict.keys():
            raise KeyError(
                "ObservationRewardTransform.forward needs whole transitions with a 'next' "
                "sub-tensordict (replay-buffer data in the TED layout)."
            )
        next_td = tensordict.get("next")
        dtype = self._reward_dtype(next_td)
        if self.discriminator is not None:
            reward = self._disc_reward(next_td).to(dtype)
        else:
            flag = tensordict.get(self.is_expert_key, None)
            if flag is None:
                raise KeyError(
                    f"VfO-bin needs the expert flag {self.is_expert_key!r} on every row: sample "
                    "with torchrl_vfo.data.MixtureReplayBuffer, or set the flag yourself."
                )
            if flag.dtype != torch.bool:
                raise ValueError(f"{self.is_expert_key!r} must be bool, got {flag.dtype}.")
            reward = torch.where(flag, self.expert_reward, self.background_reward).to(dtype)
            expected = (*tensordict.batch_size, 1)
            if reward.shape != expected:
                raise ValueError(
                    f"{self.is_expert_key!r} has shape {tuple(flag.shape)}, expected {expected}."
                )
        next_td.set(self.reward_key, reward)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Environment form: every transition is background."""
        if self.discriminator is not None:
            reward = self._disc_reward(next_tensordict)
        else:
            shape = (*next_tensordict.batch_size, 1)
            reward = torch.full(shape, self.background_reward, device=next_tensordict.device)
        next_tensordict.set(self.reward_key, reward.to(self._reward_dtype(next_tensordict)))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset

    def transform_reward_spec(self, reward_spec: TensorSpec) -> TensorSpec:
        if isinstance(reward_spec, Composite):
            sub = reward_spec.get(self.reward_key, None)
            if sub is None:
                raise KeyError(f"The env has no reward {self.reward_key!r} to overwrite.")
            reward_spec.set(self.reward_key, self._bounded_like(sub))
            return reward_spec
        return self._bounded_like(reward_spec)

    def _bounded_like(self, spec: TensorSpec) -> TensorSpec:
        dtype = spec.dtype if spec.dtype.is_floating_point else torch.float32
        if self.discriminator is not None and self.disc_reward == "log_ratio":
            return Unbounded(shape=spec.shape, device=spec.device, dtype=dtype)
        if self.discriminator is None:
            low = min(self.expert_reward, self.background_reward)
            high = max(self.expert_reward, self.background_reward)
        else:
            low, high = 0.0, 1.0
        return Bounded(low, high, shape=spec.shape, device=spec.device, dtype=dtype)
