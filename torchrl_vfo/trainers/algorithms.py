"""VfO and its baselines behind one interface, for benchmarks that compare them on the same data.

Every algorithm is a loss module (``torchrl_vfo.objectives``) plus what it needs from the data;
:class:`LossUpdater` turns any of those losses into an ``update(batch)`` step with one Adam
optimiser per ``loss_*`` output, which :func:`~torchrl_vfo.trainers.fit` then drives.
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded

from torchrl_vfo._torchrl_fixes import PeriodicHardUpdate, SingleForwardBCLoss
from torchrl_vfo.modules import (
    make_actor,
    make_inverse_dynamics_model,
    make_pair_value_network,
    make_value_network,
)
from torchrl_vfo.modules.networks import IMAGE_ENCODERS
from torchrl_vfo.objectives import BCOLoss, DILOLoss, OfflineSQILLoss, SMODICELoss
from torchrl_vfo.objectives.common import detach_output
from torchrl_vfo.trainers.finite import FiniteCheck
from torchrl_vfo.trainers.vfo import VfOUpdater, make_adam


@dataclass(frozen=True)
class AlgorithmSpec:
    """What an algorithm needs from the data pipeline.

    Attributes:
        name: registry name.
        label: name in tables and figures.
        reward: what ``("next", "reward")`` holds: ``"bin"`` (1 expert / 0 background),
            ``"disc"`` (``d(s')``), ``"log_ratio"`` (``log d/(1-d)``), ``"env"`` (the true reward)
            or ``None`` (not read).
        background_only: batches hold background rows only (``alpha = 1``).
        expert_actions: the expert rows carry their (privileged) actions.
        next_next: rows carry ``s''`` (:func:`~torchrl_vfo.data.pairs.with_next_next_observation`).
        initial_observation: batches carry ``"initial_observation"`` samples.
        default_alpha: the algorithm's background share when the benchmark gives none.
        terminal_bootstrap: the value of a terminal ``s'`` is ``r / (1 - gamma)`` (the paper's
            Appendix A convention for VfO's rewards, "continue receiving the same reward");
            otherwise ``0``. The AWR oracle's true reward has no such continuation (a Hopper fall
            is not worth running forward forever): its terminal states have value ``0``.
        no_images: why the algorithm cannot train on camera images (``encoder="conv"``), or
            ``None`` when its networks take them.
        uses_temperature: its loss weights actions by ``exp(A / temperature)`` (VfO, AWR, SQIL);
            the others ignore the temperature (DILO fixes its own).
    """

    name: str
    label: str
    reward: str | None
    background_only: bool = False
    expert_actions: bool = False
    next_next: bool = False
    initial_observation: bool = False
    default_alpha: float = 0.5
    terminal_bootstrap: bool = False
    no_images: str | None = None
    uses_temperature: bool = False


ALGORITHMS = {
    spec.name: spec
    for spec in (
        AlgorithmSpec("vfo_bin", "VfO-bin", "bin", terminal_bootstrap=True, uses_temperature=True),
        AlgorithmSpec("vfo_disc", "VfO-disc", "disc", terminal_bootstrap=True, uses_temperature=True),
        AlgorithmSpec("awr", "AWR (true reward)", "env", background_only=True, default_alpha=1.0,
                      uses_temperature=True),
        AlgorithmSpec("bc", "BC", None, background_only=True, default_alpha=1.0),
        AlgorithmSpec("bco", "BCO", None),
        AlgorithmSpec("smodice", "SMODICE", "log_ratio", initial_observation=True,
                      no_images="SMODICELoss evaluates its value network on one observation entry (s, s' and "
                                "the initial observations s_0 stacked), and its s_0 samples "
                                "(InitialObservationSampler) carry no images"),
        AlgorithmSpec("dilo", "DILO", None, next_next=True,
                      no_images="DILO's pair value V(s, s') reads two observation entries and its s'' "
                                "(with_next_next_observation) is built from the flat observation only"),
        AlgorithmSpec("sqil", "SQIL (expert actions)", "bin", expert_actions=True, default_alpha=0.9,
                      terminal_bootstrap=True, uses_temperature=True,
                      no_images="OfflineSQILLoss reads Q(s, a) from exactly (observation, action) and samples "
                                "the policy on the flat observation of s' alone"),
    )
}


def algorithm_spec(name: str) -> AlgorithmSpec:
    """The :class:`AlgorithmSpec` of ``name``; an unknown name lists the known ones."""
    if name not in ALGORITHMS:
        raise ValueError(f"Unknown algorithm {name!r}: expected one of {', '.join(ALGORITHMS)}.")
    return ALGORITHMS[name]


class LossUpdater:
    """One optimisation step of a loss module whose ``loss_*`` outputs each train their own
    parameter group (the gradient isolation every loss of this package guarantees and tests).

    Args:
        loss: a TorchRL loss module.
        groups (dict): ``{"loss_x": params}``: the parameters each output trains. An output
            not listed is computed but not optimised.

    Keyword Args:
        lr (float): Adam learning rate. Defaults to ``3e-4`` (paper).
        weight_decay (float): with ``weight_decay > 0`` the optimisers are AdamW with this
            decoupled weight decay, as :class:`~torchrl_vfo.trainers.VfOUpdater`'s (paper: 0 on
            D4RL, 0.1 on robomimic). Defaults to ``0`` (Adam).
        target_updater: e.g. :class:`~torchrl.objectives.HardUpdate`, stepped after each update.
        phases (list, optional): ``[(num_steps, ["loss_x", ...]), ...]``: which outputs are
            optimised during consecutive phases (BCO(0): the inverse model first, then the
            policy); after the last phase, the last phase's outputs.
        optimizer (str): the Adam implementation, ``"fused"`` (default), ``"foreach"`` or
            ``"for-loop"`` (:func:`~torchrl_vfo.trainers.vfo.make_adam`).

    A NaN or infinite ``loss_*`` output or gradient raises
    :class:`~torchrl_vfo.trainers.finite.NonFiniteError` naming it, before any optimiser steps.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo._torchrl_fixes import SingleForwardBCLoss
        >>> from torchrl_vfo.modules import make_discretized_actor
        >>> from torchrl_vfo.trainers.algorithms import LossUpdater
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> loss = SingleForwardBCLoss(make_discretized_actor(3, spec, (16,)))
        >>> upd = LossUpdater(loss, {"loss_bc": loss.actor_network_params})
        >>> out = upd.update(TensorDict(observation=torch.randn(4, 3), action=spec.rand((4,)), batch_size=[4]))
        >>> list(out.keys())
        ['loss_bc']
    """

    def __init__(self, loss, groups: dict, *, lr: float = 3e-4, weight_decay: float = 0.0, target_updater=None,
                 phases=None, optimizer: str = "fused") -> None:
        self.loss = loss
        self.optimizers = {k: make_adam(list(p.values(True, True)), lr=lr, weight_decay=weight_decay,
                                        optimizer=optimizer) for k, p in groups.items()}
        self.target_updater = target_updater
        self.phases = list(phases or [])
        self.step_count = 0
        self.check_finite = FiniteCheck({f"the parameters of {k}": p for k, p in groups.items()})

    def _active(self) -> list[str]:
        remaining = self.step_count
        for steps, keys in self.phases:
            if remaining < steps:
                return keys
            remaining -= steps
        return self.phases[-1][1] if self.phases else list(self.optimizers)

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        out = self.loss(batch)
        active = self._active()
        for key in active:
            self.optimizers[key].zero_grad(set_to_none=True)
        sum(out[key] for key in active).backward()
        self.check_finite({key: out[key] for key in out.keys() if key.startswith("loss")})
        for key in active:
            self.optimizers[key].step()
        if self.target_updater is not None:
            self.target_updater.step()
        self.step_count += 1
        return detach_output(out)

    def __deepcopy__(self, memo):
        # a TorchRL loss trains the tensors of its own parameter tensordicts, which a deep copy
        # duplicates apart from the optimisers' references: the copy would compute with one set
        # of tensors and step another, and never learn
        raise TypeError("A LossUpdater cannot be deep-copied (the copy's optimisers would step tensors "
                        "its loss does not read): build another one (build_algorithm) and load_state_dict "
                        "this one's state_dict() into it.")

    def state_dict(self) -> dict:
        return {
            "loss": self.loss.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "step_count": self.step_count,
            "target_counter": getattr(self.target_updater, "counter", None),
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        for key, opt in self.optimizers.items():  # copied: torch keeps the given moment tensors
            opt.load_state_dict(copy.deepcopy(state["optimizers"][key]))
        self.step_count = int(state["step_count"])
        if self.target_updater is not None and state.get("target_counter") is not None:
            self.target_updater.counter = int(state["target_counter"])


def check_schedule(name: str, num_steps: int, pretrain_steps: int = 10_000) -> None:
    """Rejects a training schedule in which algorithm ``name`` cannot train its policy.

    BCO's inverse-model phase (``pretrain_steps``) comes out of the ``num_steps`` updates; when
    it takes them all, the policy is never trained.

    Examples:
        >>> from torchrl_vfo.trainers.algorithms import check_schedule
        >>> check_schedule("bco", 10_000, pretrain_steps=3_000)
    """
    spec = algorithm_spec(name)
    if num_steps < 1:
        raise ValueError(f"num_steps must be a positive number of updates, got {num_steps}.")
    if spec.name == "bco" and not 0 <= pretrain_steps < num_steps:
        raise ValueError(
            f"BCO's inverse-model phase (pretrain_steps={pretrain_steps}) must be shorter than the "
            f"{num_steps} updates it comes out of, or the policy is never trained."
        )


def build_algorithm(
    name: str,
    obs_dim: int,
    action_spec: Bounded,
    *,
    head: str = "discrete",
    num_cells: Sequence[int] = (512, 512),
    encoder: str = "none",
    image_keys: Sequence = (),
    image_shape: Sequence[int] = (84, 84, 3),
    conv_kwargs: dict | None = None,
    gamma: float = 0.99,
    lr: float = 3e-4,
    weight_decay: float = 0.0,
    temperature: float = 1.0,
    max_weight: float | None = None,
    target_update_interval: int = 200,
    pretrain_steps: int = 10_000,
    num_steps: int | None = None,
    **actor_kwargs,
):
    """Builds ``(updater, actor)`` for algorithm ``name`` with the shared architecture.

    ``temperature``/``max_weight`` are the AWR weights of VfO, AWR and SQIL (DILO uses its own
    temperature, 10; ``max_weight=None``: the paper's unclipped weight); each algorithm's
    terminal convention is its :attr:`AlgorithmSpec.terminal_bootstrap`; ``pretrain_steps`` is BCO's inverse-model phase, which comes out of the
    ``num_steps`` updates (checked by :func:`check_schedule` when ``num_steps`` is given);
    ``weight_decay > 0`` makes every optimiser AdamW with that decay (paper: 0.1 on robomimic).

    With ``encoder="conv"`` every network (policy, value, BCO's inverse model) also reads the
    ``uint8`` camera images at ``image_keys`` (``[..., H, W, C]`` of ``image_shape``, through
    :class:`~torchrl_vfo.modules.encoders.ImageObservationEncoder` with ``conv_kwargs``); an
    algorithm whose :attr:`AlgorithmSpec.no_images` says why it cannot is refused.

    Examples:
        >>> from torchrl_vfo.data.generation import action_spec_for
        >>> from torchrl_vfo.trainers.algorithms import build_algorithm
        >>> updater, actor = build_algorithm("dilo", 17, action_spec_for("HalfCheetah-v5"), num_cells=(16,))
        >>> type(updater.loss).__name__
        'DILOLoss'
        >>> conv = {"num_cells": (4,), "kernel_sizes": (3,), "strides": (2,), "out_features": 8}
        >>> updater, actor = build_algorithm("vfo_bin", 19, action_spec_for("Lift"), num_cells=(16,), encoder="conv",
        ...                                  image_keys=["agentview_image"], image_shape=(16, 16, 3), conv_kwargs=conv)
        >>> actor.in_keys
        ['observation', 'agentview_image']
    """
    spec = algorithm_spec(name)
    if num_steps is not None:
        check_schedule(name, num_steps, pretrain_steps)
    images = {}
    if encoder in IMAGE_ENCODERS or image_keys:  # the network builders refuse a half-given image setting
        if spec.no_images:
            raise ValueError(f"{spec.label} cannot train on camera images (encoder={encoder!r}): {spec.no_images}.")
        images = {"image_keys": tuple(image_keys), "image_shape": tuple(image_shape), "conv_kwargs": conv_kwargs}
    act_dim = action_spec.shape[-1]
    cells = tuple(num_cells)
    actor = make_actor(head, obs_dim, action_spec, cells, encoder=encoder, **images, **actor_kwargs)
    if spec.name in ("vfo_bin", "vfo_disc", "awr"):
        value = make_value_network(obs_dim, cells, encoder=encoder, **images)
        return VfOUpdater(actor, value, gamma=gamma, temperature=temperature, max_weight=max_weight,
                          terminal_bootstrap=spec.terminal_bootstrap,
                          target_update_interval=target_update_interval, lr=lr,
                          weight_decay=weight_decay), actor
    if spec.name == "bc":
        loss = SingleForwardBCLoss(actor)
        return LossUpdater(loss, {"loss_bc": loss.actor_network_params}, lr=lr, weight_decay=weight_decay), actor
    if spec.name == "bco":
        inverse = make_inverse_dynamics_model(head, obs_dim, action_spec, cells, encoder=encoder, **images,
                                              **actor_kwargs)
        loss = BCOLoss(actor, inverse)
        groups = {"loss_inverse": loss.inverse_model_params, "loss_actor": loss.actor_network_params}
        phases = [(pretrain_steps, ["loss_inverse"]), (1, ["loss_actor"])]
        return LossUpdater(loss, groups, lr=lr, weight_decay=weight_decay, phases=phases), actor
    if spec.name == "smodice":
        loss = SMODICELoss(actor, make_value_network(obs_dim, cells, encoder=encoder), max_weight=max_weight)
        loss.make_value_estimator(gamma=gamma)
        groups = {"loss_value": loss.value_network_params, "loss_actor": loss.actor_network_params}
        return LossUpdater(loss, groups, lr=lr, weight_decay=weight_decay), actor
    if spec.name == "dilo":
        loss = DILOLoss(actor, make_pair_value_network(obs_dim, cells, encoder=encoder), max_weight=max_weight)
        loss.make_value_estimator(gamma=gamma)
        groups = {"loss_value": loss.value_network_params, "loss_actor": loss.actor_network_params}
        return LossUpdater(loss, groups, lr=lr, weight_decay=weight_decay), actor
    q = make_value_network(obs_dim + act_dim, cells, encoder=encoder, in_keys=["observation", "action"],
                           out_key="state_action_value")
    loss = OfflineSQILLoss(actor, q, temperature=temperature, max_weight=max_weight,
                           terminal_bootstrap=spec.terminal_bootstrap)
    loss.make_value_estimator(gamma=gamma)
    target = PeriodicHardUpdate(loss, value_network_update_interval=target_update_interval)
    groups = {"loss_qvalue": loss.value_network_params, "loss_actor": loss.actor_network_params}
    return LossUpdater(loss, groups, lr=lr, weight_decay=weight_decay, target_updater=target), actor


def make_sampler(
    spec: AlgorithmSpec,
    expert: TensorDictBase,
    background: TensorDictBase,
    *,
    alpha: float | None = None,
    batch_size: int = 256,
    expert_actions: TensorDictBase | None = None,
    discriminator=None,
    storage: str = "tensor",
    success_terminations: bool = False,
):
    """The :class:`~torchrl_vfo.data.MixtureReplayBuffer` an algorithm trains on, with its
    reward and input transforms (see :class:`AlgorithmSpec`).

    ``expert_actions`` (the expert demos' ``actions`` dataset, row-aligned) is required by
    algorithms with ``expert_actions``; ``discriminator`` (frozen) by ``disc``/``log_ratio``
    rewards. Without ``discriminator`` such an algorithm gets a buffer with no reward transform,
    which is what pre-training the discriminator needs.

    ``success_terminations``: the data's terminations are successes (the robosuite tasks,
    :func:`~torchrl_vfo.data.sibench.is_success_task`). For the algorithms with the terminal
    bootstrap ``r / (1 - gamma)`` they are then truncations in both datasets
    (:func:`~torchrl_vfo.data.terminations_as_truncations`, which says why); the AWR oracle keeps
    them, its true reward of 1 being the success.
    """
    from torchrl.envs import Compose

    from torchrl_vfo.data import MixtureReplayBuffer
    from torchrl_vfo.data.pairs import with_next_next_observation
    from torchrl_vfo.transforms import InitialObservationSampler, ObservationRewardTransform

    alpha = 1.0 if spec.background_only else (spec.default_alpha if alpha is None else float(alpha))
    if success_terminations and spec.terminal_bootstrap:
        from torchrl_vfo.data import terminations_as_truncations

        expert, background = terminations_as_truncations(expert), terminations_as_truncations(background)
    if spec.expert_actions:
        if expert_actions is None:
            raise ValueError(f"{spec.label} needs the expert actions (privileged): pass expert_actions.")
        if expert_actions.batch_size != expert.batch_size:
            raise ValueError("expert_actions is not row-aligned with the expert demonstrations.")
        expert = expert.to_tensordict()
        expert.set("action", torch.as_tensor(expert_actions["action"]).clone())
    if spec.next_next:
        expert, background = with_next_next_observation(expert), with_next_next_observation(background)
    transforms = []
    if spec.reward == "bin":
        transforms.append(ObservationRewardTransform())
    elif spec.reward in ("disc", "log_ratio") and discriminator is not None:
        form = "probability" if spec.reward == "disc" else "log_ratio"
        transforms.append(ObservationRewardTransform(discriminator, disc_reward=form))
    if spec.initial_observation:
        transforms.append(InitialObservationSampler(background))
    transform = None if not transforms else transforms[0] if len(transforms) == 1 else Compose(*transforms)
    return MixtureReplayBuffer(expert if alpha < 1 else None, background, alpha=alpha,
                               batch_size=batch_size, storage=storage, transform=transform)
