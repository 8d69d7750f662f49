"""Workarounds for TorchRL 0.15 issues hit by this project, each in one named place.

1. ``torchrl.objectives.BCLoss.forward`` (0.15.0) runs the whole actor on the batch (computing
   the distribution *and sampling an action*) and then calls ``actor.get_dist`` again to score
   the expert action, so a stochastic actor is evaluated twice per step (about 1.6x the cost of
   one forward+backward at paper sizes). :class:`SingleForwardBCLoss` scores the action from a
   single ``get_dist`` call. ``tests/test_torchrl_fixes.py`` shows the double call.
2. ``torchrl.data.datasets.MinariExperienceReplay`` (0.15.0) ends its conversion of a Minari
   dataset with ``td_data = td_data.memmap_like(path)``: that allocates *empty* memmaps instead
   of writing the tensordict it has just filled, so every value it returns, and stores for the
   next load, is zero (the specs look right). This project therefore reads Minari datasets with
   Minari's own API, in one place: :func:`torchrl_vfo.data.interop.read_minari`.
   ``tests/test_torchrl_fixes.py::test_minari_experience_replay_returns_zeros`` shows the bug
   (upstream fix: ``td_data.memmap(path)``).
3. ``torchrl.objectives.HardUpdate.step`` (0.15.0) does its whole walk on every call: it
   touches the loss's target attributes, looks up each target tensordict, checks its leaves'
   ``requires_grad`` and calls ``_step``, although it copies only on every
   ``value_network_update_interval``-th call. That costs ~40 µs per update on a CPU, 0.4% of a VfO
   update at paper sizes. :class:`PeriodicHardUpdate` only counts the calls in between and does
   the walk on the calls that copy.
   ``tests/test_torchrl_fixes.py::test_hard_update_walks_the_targets_on_every_step`` shows the
   walk (upstream fix: return early from ``step`` when no copy is due).
4. ``torchrl.data.datasets.D4RLExperienceReplay`` (0.15.0) loads its local memmap with
   ``TensorDict.load_memmap(path)``, whose default ``allow_pickle`` unpickles any non-tensor
   entry found in the directory: a planted ``other.pickle`` runs code on load (and
   ``MinariExperienceReplay`` loads the same way). This project never calls those loaders on
   data it did not write; it reads TorchRL memmap directories in one place,
   :func:`torchrl_vfo.data.store.read_memmap` (only ``*.memmap``/``meta.json`` files,
   ``allow_pickle=False``).
   ``tests/test_torchrl_fixes.py::test_d4rl_experience_replay_unpickles_what_its_directory_holds``
   shows the payload running (upstream fix: ``load_memmap(path, allow_pickle=False)``).
5. ``copy.deepcopy`` of a TorchRL loss module (0.15.0) copies its parameter tensordicts
   (``value_network_params``, ...) apart from the networks it holds: in the original,
   ``loss.value_network``'s parameters are the tensors the loss computes with; in the copy they
   are other tensors. An object holding a loss and an optimiser over those networks' parameters
   (an updater) therefore deep-copies into one whose optimiser steps tensors its loss never reads:
   it trains nothing, silently. ``VfOUpdater`` and ``LossUpdater`` refuse a deep copy and say to
   build another and ``load_state_dict`` into it.
   ``tests/test_torchrl_fixes.py::test_a_deep_copied_loss_no_longer_shares_its_networks_parameters``
   shows it (upstream fix: a ``__deepcopy__`` that keeps the sharing through ``memo``).
"""
from __future__ import annotations

from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from torchrl.objectives import BCLoss, HardUpdate


class SingleForwardBCLoss(BCLoss):
    """:class:`torchrl.objectives.BCLoss` with one actor evaluation per step for stochastic actors.

    Identical results to ``BCLoss`` (``-log pi(a|s)``, same reduction and output key
    ``"loss_bc"``); falls back to ``BCLoss.forward`` whenever a custom ``loss_function`` or a
    padding mask is configured, or the actions are integers.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo._torchrl_fixes import SingleForwardBCLoss
        >>> from torchrl_vfo.modules import make_discretized_actor
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> loss = SingleForwardBCLoss(make_discretized_actor(3, spec, (16,)))
        >>> td = TensorDict(observation=torch.randn(4, 3), action=spec.rand((4,)), batch_size=[4])
        >>> loss(td)["loss_bc"].shape
        torch.Size([])
    """

    target_actor_network_params: TensorDictParams

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.tensor_keys.action, None)
        if (
            self.loss_function is not None
            or getattr(self.tensor_keys, "pad_mask", None) is not None
            or action is None
            or not action.is_floating_point()
        ):
            return super().forward(tensordict)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            dist = self.actor_network.get_dist(tensordict.select(*self.actor_network.in_keys))
        loss = self._reduce_loss(-dist.log_prob(action), tensordict=tensordict)
        self._clear_weakrefs(tensordict, "actor_network_params")
        return TensorDict({"loss_bc": loss}, batch_size=tensordict.batch_size if loss.ndim else [])


class PeriodicHardUpdate(HardUpdate):
    """:class:`torchrl.objectives.HardUpdate` that touches the parameters only when it copies.

    The same copies at the same calls, the same ``counter`` and the same checks on the calls that
    copy; the calls in between only count (see item 3 of this module's notes).

    Examples:
        >>> import torch
        >>> from torchrl_vfo._torchrl_fixes import PeriodicHardUpdate
        >>> from torchrl_vfo.modules import make_value_network
        >>> from torchrl_vfo.objectives import StateValueTDLoss
        >>> loss = StateValueTDLoss(make_value_network(3, (8,)))
        >>> updater = PeriodicHardUpdate(loss, value_network_update_interval=3)
        >>> with torch.no_grad():
        ...     _ = loss.value_network_params.apply(lambda p: p.add_(1.0))
        >>> updater.step(); updater.step()
        >>> bool((loss.target_value_network_params == loss.value_network_params).all())
        False
        >>> updater.step()  # the third call copies
        >>> bool((loss.target_value_network_params == loss.value_network_params).all())
        True
    """

    def step(self) -> None:
        if self.initialized and not self._copy_due:
            self.counter += 1
            return
        super().step()
