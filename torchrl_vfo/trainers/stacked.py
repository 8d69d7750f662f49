"""Many independent VfO runs in one process: parameters stacked along a leading run dimension.

``K`` runs of Algorithm 1 of https://arxiv.org/abs/2507.06701 (Bloesch et al., 2025) that differ
only in values that do not change shapes (seed, temperature, AWR clip, learning rate) are the same
computation ``K`` times. :class:`StackedVfOUpdater` computes it once over ``[K, ...]`` tensors:
every network is one module whose linear layers hold ``[K, in, out]`` weights
(:class:`StackedLinear`, a batched matmul), the losses are computed per run on ``[K, B]`` batches
with the shared formulas (:func:`~torchrl_vfo.objectives.td_target`,
:func:`~torchrl_vfo.objectives.advantage_weights`), and one Adam steps all runs' parameters (Adam
is elementwise, so one Adam over stacked tensors is ``K`` Adams). :class:`StackedMixtureSampler`
draws each run's batch from its own generator.
"""
from __future__ import annotations

import copy
import functools
import math
import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl._utils import logger as torchrl_logger
from torchrl.data import RandomSampler
from torchrl.data.replay_buffers.storages import TensorStorage
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives.utils import distance_loss

from torchrl_vfo.objectives._params import is_plain_module, plain_actor_parts
from torchrl_vfo.objectives.common import (
    advantage_weights,
    as_rows,
    check_max_weight,
    check_positive,
    num_rows,
    td_target,
)
from torchrl_vfo.seeding import derived_seed
from torchrl_vfo.trainers.vfo import OPTIMIZERS, VfOUpdater, make_adam

PRECISIONS = ("fp32", "bf16")
# TorchRL's validity masks (``loss_mask_key="auto"``), which VfOUpdater's losses honour
_MASK_KEYS = (("collector", "mask"), "shifted_valid")


class StackedLinear(nn.Module):
    """``K`` linear layers as one batched matmul: ``y[k] = x[k] @ weight[k] + bias[k]``.

    The weights are stored ``[K, in, out]`` (the transpose of ``nn.Linear``'s ``[out, in]``), so
    that neither the forward GEMM nor the weight-gradient GEMM reads or writes a transposed
    operand; the bias is ``[K, 1, out]``, added inside the same ``baddbmm``. The input is
    ``[K, *batch, in]``.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from torchrl_vfo.trainers.stacked import StackedLinear
        >>> layers = [nn.Linear(3, 2) for _ in range(4)]
        >>> stacked = StackedLinear.from_linears(layers)
        >>> x = torch.randn(4, 5, 3)
        >>> y = stacked(x)
        >>> y.shape, torch.allclose(y[2], layers[2](x[2]), atol=1e-6)
        (torch.Size([4, 5, 2]), True)
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None) -> None:
        super().__init__()
        self.weight = nn.Parameter(weight)
        self.bias = nn.Parameter(bias) if bias is not None else None

    @classmethod
    def from_linears(cls, linears: Sequence[nn.Linear]) -> StackedLinear:
        weight = torch.stack([lin.weight.detach().T for lin in linears]).contiguous()
        bias = None
        if linears[0].bias is not None:
            bias = torch.stack([lin.bias.detach() for lin in linears]).unsqueeze(1).contiguous()
        return cls(weight, bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k, n_in = x.shape[0], x.shape[-1]
        flat = x.reshape(k, -1, n_in)
        if self.bias is None:
            out = torch.bmm(flat, self.weight)
        else:
            out = torch.baddbmm(self.bias, flat, self.weight)
        return out.reshape(*x.shape[:-1], out.shape[-1])

    def extra_repr(self) -> str:
        k, n_in, n_out = self.weight.shape
        return f"runs={k}, in_features={n_in}, out_features={n_out}, bias={self.bias is not None}"


def run_view(name: str, tensor: torch.Tensor, run: int) -> torch.Tensor:
    """The view of a :class:`StackedLinear` tensor (a parameter, its gradient or an Adam state)
    that is run ``run``'s ``nn.Linear`` tensor: ``weight[run].T`` or ``bias[run, 0]``."""
    if name.rsplit(".", 1)[-1] == "weight":
        return tensor[run].T
    return tensor[run, 0]


def stack_modules(modules: Sequence[nn.Module]) -> nn.Module:
    """One module computing ``K`` same-shaped modules at once on ``[K, *batch, ...]`` inputs.

    A copy of ``modules[0]`` in which every ``nn.Linear`` is replaced by the
    :class:`StackedLinear` of the ``K`` modules' layers at that place. Everything else is kept
    from ``modules[0]`` and must be parameter-free and act on the trailing dimensions (ReLU,
    ``Sequential``, TorchRL's ``MLP``, :class:`~torchrl_vfo.modules.MultiScaleEncoder`,
    :class:`~torchrl_vfo.modules.GaussianKernelHead`'s kernel): a parameter outside a linear
    layer is refused by name, and so is a buffer that differs between the modules. The stacked
    parameters have the same names as the modules' own (``"1.0.weight"``); :func:`run_view`
    maps one back to a run.

    Examples:
        >>> import torch
        >>> from torchrl_vfo.modules import make_mlp
        >>> from torchrl_vfo.trainers.stacked import stack_modules
        >>> nets = [make_mlp(3, 1, (8, 8), encoder="multiscale") for _ in range(3)]
        >>> stacked = stack_modules(nets)
        >>> x = torch.randn(3, 5, 3)
        >>> torch.allclose(stacked(x)[1], nets[1](x[1]), atol=1e-6)
        True
    """
    modules = list(modules)
    if not modules:
        raise ValueError("stack_modules needs at least one module.")
    first = modules[0]
    layout = [(name, type(m)) for name, m in first.named_modules()]
    shapes = {n: (p.shape, p.dtype) for n, p in first.named_parameters()}
    buffers = dict(first.named_buffers())
    for i, other in enumerate(modules[1:], 1):
        if [(name, type(m)) for name, m in other.named_modules()] != layout or {
            n: (p.shape, p.dtype) for n, p in other.named_parameters()
        } != shapes:
            raise ValueError(f"Module {i} does not have the architecture of module 0: runs can only "
                             "be stacked when their networks have the same layers and shapes.")
        for name, buf in other.named_buffers():
            if not torch.equal(buf, buffers[name]):
                raise ValueError(f"Buffer {name!r} of module {i} differs from module 0's: a stacked "
                                 "network shares its buffers between runs.")
    stacked = copy.deepcopy(first)
    linears = [name for name, m in first.named_modules() if type(m) is nn.Linear]
    for name in linears:
        layer = StackedLinear.from_linears([m.get_submodule(name) for m in modules])
        if name:
            stacked.set_submodule(name, layer)
        else:
            stacked = layer
    stacked_names = {f"{n}.{p}" if n else p for n in linears for p in ("weight", "bias")}
    loose = [n for n, _ in first.named_parameters() if n not in stacked_names]
    if loose:
        raise NotImplementedError(
            f"Only nn.Linear layers can be stacked; these parameters live elsewhere: {loose}."
        )
    return stacked


def _per_run(name: str, value, num_runs: int, check) -> list:
    values = list(value) if isinstance(value, (list, tuple)) else [value] * num_runs
    if len(values) != num_runs:
        raise ValueError(f"{name} has {len(values)} values for {num_runs} runs.")
    return [check(v) for v in values]


def check_engine_options(precision: str, optimizer: str, device: torch.device | str = "cpu") -> None:
    """Refuses a stacked engine's ``precision`` or ``optimizer`` that is not one of
    :data:`PRECISIONS` / :data:`OPTIMIZERS`; warns where bf16 on ``device`` would be slow."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}.")
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}.")
    if precision == "bf16" and torch.device(device).type == "cpu" and not cpu_has_bf16_matmul():
        warnings.warn(
            f"precision='bf16' on a CPU without bf16 matrix instructions (no AMX, no AVX512-BF16; "
            f"{torch.backends.cpu.get_cpu_capability()}): bf16 matmuls are emulated there, measured "
            "10-70x slower than fp32 (a 256x256x256 product on a 2-core AMD EPYC, AVX2). Use "
            "precision='fp32' on this machine.", stacklevel=2)


def cpu_has_bf16_matmul() -> bool:
    """Whether this CPU multiplies bf16 matrices in hardware (AMX tiles or AVX512-BF16), where
    ``precision="bf16"`` is the faster choice; without them bf16 is much slower than fp32."""
    probes = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    if not all(callable(p) for p in probes):  # private torch APIs: unknown is not slow
        return True
    return any(bool(p()) for p in probes)


def check_run_index(run: int, num_runs: int) -> int:
    """``int(run)``, or an ``IndexError`` where it is not a run of a ``num_runs``-run engine."""
    if not 0 <= int(run) < num_runs:
        raise IndexError(f"Run {run} out of range: this engine has {num_runs} runs.")
    return int(run)


def check_stacked_batch(batch: TensorDictBase, num_runs: int) -> None:
    """Refuses a batch that is not ``[num_runs, B]`` (run ``k``'s batch at ``batch[k]``)."""
    if batch.batch_dims != 2 or batch.batch_size[0] != num_runs:
        raise ValueError(f"Expected a [{num_runs}, B] batch (one row of batches per run), got "
                         f"{tuple(batch.batch_size)}.")


def shared_expert_flag(batch: TensorDictBase, key, num_runs: int, sampler: str) -> torch.Tensor | None:
    """The ``[B]`` expert flag of a ``[K, B]`` batch (``batch[key]``, ``[K, B, 1]`` bool, which
    must flag the same rows in every run's batch: the runs share one computation), or ``None``
    where the batch has none. ``sampler`` is named in the error (what draws such batches)."""
    flag = batch.get(key, None)
    if flag is None:
        return None
    if flag.dtype != torch.bool or flag.shape != (*batch.batch_size, 1):
        raise ValueError(f"{key!r} must be a bool tensor of shape {(*batch.batch_size, 1)}, got {flag.dtype} "
                         f"{tuple(flag.shape)}.")
    first = flag[0]
    if num_runs > 1 and not torch.equal(flag, first.expand_as(flag)):
        raise ValueError("Every run's batch must flag the same rows as expert rows (the runs share one "
                         f"computation): sample with {sampler}.")
    return first.squeeze(-1)


def clip_groups(max_weights: Sequence[float | None], device=None) -> list[tuple[float | None, torch.Tensor]]:
    """``[(clip, runs)]``: the runs (a tensor of indices) that share each AWR clip, in the order
    the clips first appear (what :func:`per_run_advantage_weights` vmaps over)."""
    groups: dict = {}
    for run, clip in enumerate(max_weights):
        groups.setdefault(clip, []).append(run)
    return [(clip, torch.tensor(runs, device=device)) for clip, runs in groups.items()]


def per_run_advantage_weights(advantage: torch.Tensor, temperatures: torch.Tensor, groups: Sequence,
                              normalization: str = "none") -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`~torchrl_vfo.objectives.advantage_weights` of each run's ``[n]`` advantages
    (``advantage`` is ``[K, n]``) with its own temperature (``temperatures[k]``), clip, batch
    maximum and mean: vmapped over the runs that share a clip (``groups``, from
    :func:`clip_groups`). Returns ``(weights, clipped)``, both ``[K, n]``.

    Examples:
        >>> import torch
        >>> from torchrl_vfo.objectives import advantage_weights
        >>> from torchrl_vfo.trainers.stacked import clip_groups, per_run_advantage_weights
        >>> a = torch.tensor([[0.0, 1.0, 5.0], [0.0, 2.0, 4.0]])
        >>> w, _ = per_run_advantage_weights(a, torch.tensor([1.0, 2.0]), clip_groups([None, 3.0]))
        >>> torch.allclose(w[1], advantage_weights(a[1], 2.0, max_weight=3.0)[0])
        True
    """
    if len(groups) == 1:
        fn = functools.partial(advantage_weights, max_weight=groups[0][0], normalization=normalization)
        return torch.vmap(fn)(advantage, temperatures)
    weights = torch.empty_like(advantage)
    clipped = torch.empty_like(advantage, dtype=torch.bool)
    for clip, runs in groups:
        fn = functools.partial(advantage_weights, max_weight=clip, normalization=normalization)
        weights[runs], clipped[runs] = torch.vmap(fn)(advantage[runs], temperatures[runs])
    return weights, clipped


class StackedVfOUpdater:
    r"""``K`` independent VfO runs updated as one stacked computation (one step of Algorithm 1 of
    https://arxiv.org/abs/2507.06701 per run per :meth:`update`).

    Each run is what :class:`~torchrl_vfo.trainers.VfOUpdater` computes: the TD(0) value loss
    with a target network refreshed every ``target_update_interval`` steps and the paper's
    terminal bootstrap (:func:`~torchrl_vfo.objectives.td_target`), the exponentiated AWR policy
    loss on background rows (:func:`~torchrl_vfo.objectives.advantage_weights`), both from the
    parameters of step ``k-1``, then one Adam step of each network. The runs share the
    architecture and ``gamma``; ``temperature``, ``max_weight`` and ``lr`` may be given per run.

    How it is stacked, and why: every linear layer of the ``K`` runs' networks becomes one
    :class:`StackedLinear` (``[K, in, out]`` weights, bias and product in one ``baddbmm``), the
    rest of the network (ReLU, the multi-scale encoder, the Gaussian-kernel head's kernel) acting
    on ``[K, B, ...]`` as it does on ``[B, ...]``. The TorchRL ensemble idiom
    (``TensorDict.from_modules`` of the runs' modules and ``torch.vmap`` over a functional call
    with ``randomness="different"``, as ``SACLoss._vmap_qnetworkN0``), put in this class in place
    of :class:`StackedLinear`, was measured against it in one process (1 thread of the 2-core
    CPU, blocks interleaved with the plain single-run fp32 loop of
    ``benchmarks/update_speed.py``): aggregate speed-up 1.33-1.47x against 2.23x at 512 units,
    ``K = 4``, bf16; 1.30x against 1.99x at 256 units, ``K = 8``, bf16; 1.00x against 1.22x at
    512 units, ``K = 4``, fp32. The profile says why: under ``vmap`` ``nn.Linear`` becomes a
    ``bmm`` and a separate bias ``add`` pass, its ``[out, in]`` weights are transposed in every
    product, and, the vmapped weights not being leaves, autocast's cast cache does not apply, so
    each forward casts its weights again (7 casts of each 512x512 weight stack per update instead
    of 4, each a strided copy). Here each weight is cast once per update, contiguously, and the
    target network's bf16 copy is made only when the target is refreshed.

    Where the time goes (``torch.profiler``, bf16, ``K = 4``, 512 units, per update of ~22 ms
    with ``compile=True``): the batched GEMMs ~8 ms, Adam's single fused kernel ~4 ms, the
    float32 <-> bf16 casts of the weights and of their gradients ~4 ms (memory-bound, as Adam),
    the remaining element-wise work (ReLU, the 101-bin log-softmax, the losses) ~2 ms, the
    per-run finite check ~1 ms. ``compile=True`` (``torch.compile`` of the losses and their
    backward; ~20-40 s to compile once) fuses the element-wise work: 2.09x -> 2.49x at 512 units,
    ``K = 4`` and 2.31x -> 2.77x at 256 units, ``K = 8`` (bf16, same measurement).

    The losses are the per-run equivalents of :class:`~torchrl_vfo.objectives.StateValueTDLoss`
    (``value_loss``) and :class:`~torchrl_vfo.objectives.AWRPolicyLoss` (``actor_loss``) with
    their default keys and reductions; ``v(s)`` of the advantage is the value loss's own forward
    pass (detached), so only ``v(s')`` of the background rows takes an extra pass. Every run's
    batch must have the same expert rows (what :class:`StackedMixtureSampler` gives); TorchRL's
    validity masks and prioritised replay are not supported here.

    Each run keeps its own target network, Adam state, target-update phase and (through
    :class:`StackedMixtureSampler`) batch stream. A run whose losses, gradients or background
    actions are not finite is reported by index in :attr:`failures` and in the ``"failed"``
    entry of the output, with a warning; the other runs are not affected (no operation mixes
    runs), and that run's state is kept as it was before the step that failed
    (:meth:`run_state_dict`), its diagnostics being ``NaN`` from then on. Where
    :class:`~torchrl_vfo.trainers.VfOUpdater` raises, a stacked job goes on with the other runs.

    All runs take their Adam steps together (Adam's step count is one tensor per stacked
    parameter): a run can be loaded (:meth:`load_run_state_dict`) only at the engine's update
    count (or into a one-run engine). Run ``k`` is exported as a plain TorchRL actor
    (:meth:`export_actor`) or as a :class:`~torchrl_vfo.trainers.VfOUpdater` holding its whole
    state (:meth:`run_updater`, :meth:`run_state_dict`: the ``VfOUpdater.state_dict`` format, so
    a single-run job can resume it).

    Args:
        actors (sequence): ``K`` TorchRL probabilistic actors of one architecture (plain: a
            network followed by its distribution module, as
            :func:`~torchrl_vfo.modules.make_discretized_actor` builds), one per run (their
            initial weights). They are read once: training does not change them.
        value_networks (sequence): ``K`` value networks ``v(s)`` (``ValueOperator``).

    Keyword Args:
        gamma, weight_normalization, terminal_bootstrap, value_loss_function,
            target_update_interval, weight_decay: shared by all runs; see
            :class:`~torchrl_vfo.trainers.VfOUpdater`.
        temperature (float or sequence): the AWR temperature, one value or one per run.
        max_weight (float, None or sequence): the AWR clip, one value or one per run (runs
            that share a value are computed together).
        lr (float or sequence): Adam's learning rate, one value or one per run. With several
            values, Adam steps with the largest and each run's step is scaled to its own rate
            (``torch.lerp`` from the previous parameters, exact for the runs at the largest rate,
            within a rounding of the others').
        precision (str): ``"fp32"`` (default) or ``"bf16"``: the forward passes under
            ``torch.autocast(dtype=torch.bfloat16)`` (AMX on recent Xeons); the weights Adam
            updates, the losses and the diagnostics stay float32.
        optimizer (str): Adam's implementation: ``"fused"`` (default, one kernel for all
            tensors: 26.7 ms per update against 39.1 ms for ``"foreach"`` at 512 units,
            ``K = 4``, bf16, measured in one process), ``"foreach"`` or ``"for-loop"`` (what
            ``torch.optim.Adam`` runs by default on a CPU).
        compile (bool or str): ``torch.compile`` the losses (forward and backward) on the first
            :meth:`update`; a string is ``torch.compile``'s ``mode`` (``"reduce-overhead"``:
            CUDA graphs on a GPU). Defaults to ``False``.

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> from torchrl_vfo.modules import make_discretized_actor, make_value_network
        >>> from torchrl_vfo.trainers import StackedVfOUpdater
        >>> from torchrl_vfo.trainers.stacked import StackedMixtureSampler
        >>> from torchrl_vfo.data import MixtureReplayBuffer
        >>> from torchrl_vfo.transforms import ObservationRewardTransform
        >>> from tensordict import TensorDict
        >>> spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
        >>> def data(n, action):
        ...     td = TensorDict({"observation": torch.randn(n, 3), ("next", "observation"): torch.randn(n, 3),
        ...                      ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
        ...     if action:
        ...         td["action"] = torch.rand(n, 2) * 2 - 1
        ...     return td
        >>> rb = MixtureReplayBuffer(data(64, False), data(64, True), batch_size=16,
        ...                          transform=ObservationRewardTransform())
        >>> sampler = StackedMixtureSampler(rb, seeds=[0, 1, 2])
        >>> engine = StackedVfOUpdater([make_discretized_actor(3, spec, (16,)) for _ in range(3)],
        ...                            [make_value_network(3, (16,)) for _ in range(3)],
        ...                            temperature=[0.5, 1.0, 2.0], precision="bf16")
        >>> out = engine.update(sampler.sample())
        >>> out.batch_size, out["loss_value"].dtype, out["failed"].tolist()
        (torch.Size([3]), torch.float32, [False, False, False])
        >>> policy = engine.export_actor(1)  # run 1 as a plain TorchRL actor
        >>> policy(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))["action"].shape
        torch.Size([5, 2])
    """

    def __init__(
        self,
        actors: Sequence,
        value_networks: Sequence,
        *,
        gamma: float = 0.99,
        temperature: float | Sequence[float] = 1.0,
        max_weight: float | None | Sequence[float | None] = None,
        weight_normalization: str = "none",
        terminal_bootstrap: bool = True,
        value_loss_function: str = "l2",
        target_update_interval: int = 200,
        lr: float | Sequence[float] = 3e-4,
        weight_decay: float = 0.0,
        precision: str = "fp32",
        optimizer: str = "fused",
        compile: bool | str = False,
    ) -> None:
        actors, value_networks = list(actors), list(value_networks)
        if not actors or len(actors) != len(value_networks):
            raise ValueError(f"Got {len(actors)} actors and {len(value_networks)} value networks: "
                             "give one of each per run (at least one run).")
        check_engine_options(precision, optimizer, next(iter(value_networks[0].parameters())).device)
        if target_update_interval < 1:
            raise ValueError(f"target_update_interval must be >= 1, got {target_update_interval}.")
        self.num_runs = k = len(actors)
        self.temperature = _per_run("temperature", temperature, k, functools.partial(check_positive, "temperature"))
        self.max_weight = _per_run("max_weight", max_weight, k, check_max_weight)
        self.lr = _per_run("lr", lr, k, functools.partial(check_positive, "lr"))
        self.precision = precision
        self.optimizer_impl = optimizer
        self._shared = {
            "gamma": gamma, "weight_normalization": weight_normalization,
            "terminal_bootstrap": terminal_bootstrap, "value_loss_function": value_loss_function,
            "target_update_interval": int(target_update_interval), "weight_decay": float(weight_decay),
        }
        # a single-run updater of run 0's networks: validates the hyperparameters, owns the
        # TD(0) estimator's gamma and keys, and is the template runs are exported through
        self._template = VfOUpdater(copy.deepcopy(actors[0]), copy.deepcopy(value_networks[0]),
                                    **self._run_kwargs(0))
        value_loss, actor_loss = self._template.value_loss, self._template.actor_loss
        self.gamma = float(value_loss.value_estimator.gamma)
        self.terminal_bootstrap = bool(terminal_bootstrap)
        self.loss_function = value_loss_function
        self.weight_normalization = weight_normalization
        self.target_update_interval = int(target_update_interval)

        if not is_plain_module(value_networks[0]):
            raise NotImplementedError("The value network must be a plain ValueOperator/TensorDictModule.")
        parts = [plain_actor_parts(a) for a in actors]
        if any(p is None for p in parts):
            raise NotImplementedError("The actors must be plain TorchRL actors (a network, then its "
                                      "distribution module), as make_discretized_actor builds.")
        self._value_in_keys = list(value_networks[0].in_keys)
        net, prob = parts[0]
        self._actor_in_keys = list(net.in_keys)
        self._actor_out_keys = list(net.out_keys)
        self._dist_class = prob.distribution_class
        self._dist_kwargs = dict(prob.distribution_kwargs)
        self._dist_keys = [
            (dist_key[-1] if isinstance(dist_key, tuple) else dist_key, td_key)
            for dist_key, td_key in zip(prob.dist_keys, prob.in_keys)
        ]
        keys = actor_loss.tensor_keys
        self._keys = {
            "action": keys.action, "is_expert": keys.is_expert,
            "reward": ("next", value_loss.tensor_keys.reward),
            "terminated": ("next", value_loss.tensor_keys.terminated),
            "steps": value_loss.value_estimator.tensor_keys.steps_to_next_obs,
        }

        self.value = stack_modules([v.module for v in value_networks])
        self.policy = stack_modules([p[0].module for p in parts])
        self.target_value = copy.deepcopy(self.value).requires_grad_(False)
        self._target_lowp = None  # the bf16 copy of the target network, made at each refresh
        self._value_params = list(self.value.named_parameters())
        self._policy_params = list(self.policy.named_parameters())
        self._params = [p for _, p in self._value_params + self._policy_params]
        device = self._params[0].device
        self._device_type = device.type
        self._lr_scale = None
        if len(set(self.lr)) > 1:
            top = max(self.lr)
            self._lr_scale = torch.tensor([r / top for r in self.lr], device=device)
        self.optim = make_adam(self._params, lr=max(self.lr), weight_decay=weight_decay, optimizer=optimizer)
        self.temperatures = torch.tensor(self.temperature, device=device)
        self._weight_groups = clip_groups(self.max_weight, device)
        self.num_updates = 0  # Adam steps taken by every run (one count for all: see above)
        self._phase = [0] * k  # target-update counter of each run at num_updates == 0
        self._copy_plan()
        self._alive = torch.ones(k, dtype=torch.bool, device=device)
        self.failures: dict[int, str] = {}
        self._frozen: dict[int, dict] = {}
        self._refresh_lowp()
        mode = compile if isinstance(compile, str) else None
        self._losses_fn = torch.compile(self._losses, dynamic=False, mode=mode) if compile else self._losses

    # ----------------------------------------------------------------------------- construction
    @classmethod
    def from_updaters(cls, updaters: Sequence[VfOUpdater], **kwargs) -> StackedVfOUpdater:
        """An engine running the given single-run updaters, from their current state: networks,
        target networks, Adam states and target-update counters (each is then left as it was).
        Their per-run hyperparameters (temperature, max_weight, lr) are kept; the shared ones must
        agree. ``kwargs``: ``precision``, ``optimizer``."""
        updaters = list(updaters)
        shared = [cls._updater_kwargs(u) for u in updaters]
        for i, got in enumerate(shared[1:], 1):
            diff = {n for n in got if n not in ("temperature", "max_weight", "lr") and got[n] != shared[0][n]}
            if diff:
                raise ValueError(f"Updater {i} differs from updater 0 in {sorted(diff)}: stacked runs "
                                 "share every setting but temperature, max_weight and lr.")
        if any(u.actor_average is not None for u in updaters):
            raise NotImplementedError("actor_ema is not supported by the stacked updater yet.")
        per = {n: [s[n] for s in shared] for n in ("temperature", "max_weight", "lr")}
        rest = {n: v for n, v in shared[0].items() if n not in per}
        engine = cls([u.actor for u in updaters], [u.value_network for u in updaters], **rest, **per, **kwargs)
        steps = {engine._optim_step(u) for u in updaters}
        if len(steps) > 1:
            raise ValueError(f"The updaters have taken different numbers of Adam steps ({sorted(steps)}): "
                             "stacked runs step together.")
        engine.num_updates = steps.pop()
        for run, upd in enumerate(updaters):
            engine._load_run_from(run, upd)
        return engine

    @staticmethod
    def _updater_kwargs(upd: VfOUpdater) -> dict:
        group = upd.value_optim.param_groups[0]
        return {
            "gamma": float(upd.value_loss.value_estimator.gamma),
            "temperature": upd.actor_loss.temperature,
            "max_weight": upd.actor_loss.max_weight,
            "weight_normalization": upd.actor_loss.weight_normalization,
            "terminal_bootstrap": upd.value_loss.terminal_bootstrap,
            "value_loss_function": upd.value_loss.loss_function,
            "target_update_interval": upd.target_updater.value_network_update_interval,
            "lr": group["lr"],
            "weight_decay": group["weight_decay"],
        }

    def _run_kwargs(self, run: int) -> dict:
        return {**self._shared, "temperature": self.temperature[run], "max_weight": self.max_weight[run],
                "lr": self.lr[run]}

    # ----------------------------------------------------------------------------------- update
    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One VfO step of every run on a ``[K, B]`` batch (run-major: ``batch[k]`` is run
        ``k``'s mixed batch); returns a ``[K]`` tensordict of detached per-run losses and
        diagnostics (the entries of ``VfOUpdater.update``) and ``"failed"``."""
        k = self.num_runs
        check_stacked_batch(batch, k)
        for key in _MASK_KEYS:
            if batch.get(key, None) is not None:
                raise NotImplementedError(f"The stacked updater does not support validity masks ({key!r}).")
        keys = self._keys
        rows = self._background_rows(batch)
        obs = [batch.get(key) for key in self._value_in_keys]
        next_obs = [batch.get(("next", key)) if isinstance(key, str) else batch.get(("next", *key))
                    for key in self._value_in_keys]
        reward, terminated = batch.get(keys["reward"]), batch.get(keys["terminated"])
        steps = batch.get(keys["steps"], None)
        bg = rows if rows is not None else slice(None)
        n_bg = batch.batch_size[1] if rows is None else num_rows(rows)
        action_ok = action = actor_obs = None
        if n_bg:
            action = batch.get(keys["action"])[:, bg]
            finite = torch.isfinite(action)
            action_ok = finite.flatten(1).all(1)
            # a non-finite action of a broken run would index out of the bins: that run computes
            # on zeros and is reported below
            action = torch.where(finite, action, 0.0)
            actor_obs = [batch.get(key)[:, bg] for key in self._actor_in_keys]

        losses = self._losses_fn(obs, next_obs, reward, terminated, steps, bg, n_bg, action, actor_obs)
        loss_value, loss_actor, value_meta, actor_meta, weight_max = losses

        self.optim.zero_grad(set_to_none=True)
        (loss_value.sum() + loss_actor.sum()).backward()
        self._check_runs(loss_value, loss_actor, action_ok)
        self._optimizer_step()
        self.num_updates += 1
        self._target_step()

        out = {"loss_value": loss_value.detach(), "loss_actor": loss_actor.detach()}
        out.update(zip(("value", "target_value", "td_error"), value_meta.unbind()))
        out.update(zip(("weight_mean", "clip_fraction", "advantage", "log_prob"), actor_meta.unbind()))
        out["weight_max"] = weight_max
        if self.failures:
            out = {name: torch.where(self._alive, v, float("nan")) for name, v in out.items()}
        out["failed"] = ~self._alive
        return TensorDict(out, batch_size=[k])

    def _losses(self, obs, next_obs, reward, terminated, steps, bg, n_bg, action, actor_obs):
        """The per-run losses (``[K]``, on the graph) and detached diagnostics of a step: the
        tensor part of :meth:`update` (what ``compile=True`` compiles)."""
        k = self.num_runs
        with torch.autocast(self._device_type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            value = self.value(*obs).float()
            with torch.no_grad():
                target_net = self.target_value if self._target_lowp is None else self._target_lowp
                next_value = target_net(*next_obs).float()
                next_value_bg = self.value(*[x[:, bg] for x in next_obs]).float() if n_bg else None
            outs = self.policy(*actor_obs) if n_bg else None
        with torch.no_grad():
            target = td_target(reward, next_value, terminated, self.gamma,
                               terminal_bootstrap=self.terminal_bootstrap, steps=steps)
        loss_value_rows = distance_loss(value, target, self.loss_function).squeeze(-1)
        loss_value = loss_value_rows.mean(1)
        value_d = value.detach()
        value_meta = torch.stack([value_d.squeeze(-1), target.squeeze(-1),
                                  (target - value_d).abs().squeeze(-1)]).mean(-1)
        if n_bg:
            with torch.no_grad():
                advantage = td_target(reward[:, bg], next_value_bg, terminated[:, bg], self.gamma,
                                      terminal_bootstrap=self.terminal_bootstrap,
                                      steps=None if steps is None else steps[:, bg]) - value_d[:, bg]
                advantage = advantage.squeeze(-1)
                weights, clipped = self._weights(advantage)
            outs = outs if isinstance(outs, tuple) else (outs,)
            outs = dict(zip(self._actor_out_keys, (o.float() for o in outs)))
            dist = self._dist_class(**{d: outs[t] for d, t in self._dist_keys}, **self._dist_kwargs)
            log_prob = dist.log_prob(action)
            loss_actor = -(weights * log_prob).mean(1)
            actor_meta = torch.stack([weights, clipped.to(weights.dtype), advantage, log_prob.detach()]).mean(-1)
            weight_max = weights.amax(-1)
        else:  # no background row: a zero loss still on the actor's graph, zero diagnostics
            loss_actor = sum(p.sum((1, 2)) * 0.0 for _, p in self._policy_params)
            actor_meta = value_meta.new_zeros(4, k)
            weight_max = value_meta.new_zeros(k)

        return loss_value, loss_actor, value_meta, actor_meta, weight_max

    def _background_rows(self, batch: TensorDictBase):
        """The background rows (the same in every run's batch), as ``as_rows`` gives them, or
        ``None`` without an expert flag."""
        flag = shared_expert_flag(batch, self._keys["is_expert"], self.num_runs, "StackedMixtureSampler")
        return None if flag is None else as_rows(~flag)

    def _weights(self, advantage: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``advantage_weights`` of each run (its own temperature, clip, batch maximum and mean)."""
        return per_run_advantage_weights(advantage, self.temperatures, self._weight_groups,
                                         self.weight_normalization)

    def _check_runs(self, loss_value, loss_actor, action_ok) -> None:
        """Finds the runs whose losses, gradients or actions are not finite (one reduction per
        gradient tensor and one host sync); each newly failed run is recorded and frozen."""
        k = self.num_runs
        sums = [p.grad.reshape(k, -1).sum(1) for p in self._params if p.grad is not None]
        total = torch.stack([*sums, loss_value.detach(), loss_actor.detach()]).sum(0)
        ok = torch.isfinite(total) if action_ok is None else torch.isfinite(total) & action_ok
        if bool((ok | ~self._alive).all()):
            return
        for run in (~ok & self._alive).nonzero().squeeze(-1).tolist():
            self._fail(run, self._describe(run, loss_value, loss_actor, action_ok))

    def _describe(self, run: int, loss_value, loss_actor, action_ok) -> str:
        parts = []
        for name, loss in (("loss_value", loss_value), ("loss_actor", loss_actor)):
            value = float(loss[run].detach())
            if not math.isfinite(value):
                parts.append(f"non-finite {name}={value}")
        if action_ok is not None and not bool(action_ok[run]):
            parts.append("non-finite background action")
        for group, named in (("the value network", self._value_params), ("the actor", self._policy_params)):
            bad = [n for n, p in named if p.grad is not None and not bool(torch.isfinite(p.grad[run]).all())]
            if bad:
                parts.append(f"non-finite gradient of {group} ({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''})")
        return "; ".join(parts) or "the sum of its losses and gradients overflows float32"

    def _fail(self, run: int, reason: str) -> None:
        # the state before this step's (not yet applied) update: what VfOUpdater leaves when it raises
        self._frozen[run] = self.run_state_dict(run)
        self.failures[run] = f"update {self.num_updates + 1}: {reason}"
        self._alive[run] = False
        for p in self._params:
            if p.grad is not None:
                p.grad[run].zero_()
        torchrl_logger.warning(f"Stacked VfO run {run} stopped at {self.failures[run]}. Its state "
                               "before that update is kept; the other runs go on.")

    def _optimizer_step(self) -> None:
        if self._lr_scale is None:
            self.optim.step()
            return
        before = [p.detach().clone() for p in self._params]
        self.optim.step()
        for old, p in zip(before, self._params):
            scale = self._lr_scale.view(-1, *([1] * (p.ndim - 1)))
            # lerp(old, new, 1) is exactly new: the runs at the largest rate are Adam's own step
            p.detach().copy_(torch.lerp(old, p.detach(), scale))

    # ----------------------------------------------------------------------- target network
    def _copy_plan(self) -> None:
        """Which runs refresh their target at each residue of ``num_updates`` (a run's counter
        is ``(phase + num_updates) % interval``; it copies when the counter reaches
        ``interval - 1``, as ``HardUpdate`` does), so that a step finds its runs in one lookup."""
        interval = self.target_update_interval
        plan: dict[int, list] = {}
        for run, phase in enumerate(self._phase):
            plan.setdefault((interval - 1 - phase) % interval, []).append(run)
        device = self._params[0].device
        self._plan = {
            r: (None if len(runs) == self.num_runs else torch.tensor(runs, device=device))
            for r, runs in plan.items()
        }

    def _counter(self, run: int, num_updates: int | None = None) -> int:
        n = self.num_updates if num_updates is None else num_updates
        return (self._phase[run] + n) % self.target_update_interval

    def _target_step(self) -> None:
        """Counts this step (``num_updates`` was just incremented) and refreshes the targets
        of the runs whose counter was due."""
        residue = (self.num_updates - 1) % self.target_update_interval
        if residue not in self._plan:
            return
        runs = self._plan[residue]
        with torch.no_grad():
            for (_, src), dst in zip(self._value_params, self.target_value.parameters()):
                if runs is None:
                    dst.copy_(src)
                else:
                    dst.index_copy_(0, runs, src.index_select(0, runs))
        self._refresh_lowp()

    def _refresh_lowp(self) -> None:
        if self.precision != "bf16":
            return
        with torch.no_grad():
            if self._target_lowp is None:
                # only the weights: a buffer (the encoder's gains) keeps its float32 values
                self._target_lowp = copy.deepcopy(self.target_value)
                for p in self._target_lowp.parameters():
                    p.data = p.data.to(torch.bfloat16)
            else:
                for src, dst in zip(self.target_value.parameters(), self._target_lowp.parameters()):
                    dst.copy_(src)

    # ------------------------------------------------------------------------- runs and state
    @property
    def alive(self) -> list[bool]:
        """Whether each run is still training (``False``: it failed, see :attr:`failures`)."""
        return self._alive.tolist()

    def export_actor(self, run: int):
        """Run ``run``'s actor as a plain TorchRL actor (a copy; a failed run's last finite
        weights)."""
        return self.run_updater(run).actor

    def policy_action(self, obs: torch.Tensor, exploration="deterministic") -> torch.Tensor:
        """Every run's action at once: ``[K, *batch, obs_dim]`` observations (run ``k``'s at
        ``obs[k]``) -> ``[K, *batch, act_dim]``, each run's policy under ``exploration``
        (:func:`stacked_policy_action`); a failed run acts as :meth:`export_actor` (its last
        finite weights)."""
        action = stacked_policy_action(self.policy, self._template.actor, obs, exploration)
        for run in self._frozen:
            action[run] = _actor_action(self.export_actor(run), obs[run], exploration)
        return action

    def run_updater(self, run: int) -> VfOUpdater:
        """A :class:`~torchrl_vfo.trainers.VfOUpdater` holding run ``run``'s whole state (networks,
        target network, Adam state, target-update counter): training it goes on where the run is."""
        run = self._check_run(run)
        upd = VfOUpdater(copy.deepcopy(self._template.actor), copy.deepcopy(self._template.value_network),
                         **self._run_kwargs(run))
        if run in self._frozen:
            upd.load_state_dict(self._frozen[run])
            return upd
        names = self._run_names(upd)
        stacked = dict(self._value_params + [("actor." + n, p) for n, p in self._policy_params])
        targets = dict(self.target_value.named_parameters())
        with torch.no_grad():
            for param, name in names.items():
                param.copy_(run_view(name, stacked[name], run))
            for key, tgt in upd.value_loss.target_value_network_params.items(True, True):
                name = _inner_name(key, "module")
                if name in targets:
                    tgt.copy_(run_view(name, targets[name], run))
        for opt in (upd.value_optim, upd.actor_optim):
            for param in opt.param_groups[0]["params"]:
                name = names.get(param)
                state = self.optim.state.get(stacked[name]) if name is not None else None
                if state:
                    opt.state[param] = {
                        "step": torch.tensor(float(self.num_updates)),
                        # contiguous like the parameter: the fused Adam pairs elements by memory order
                        "exp_avg": run_view(name, state["exp_avg"], run).clone(memory_format=torch.contiguous_format),
                        "exp_avg_sq": run_view(name, state["exp_avg_sq"], run).clone(
                            memory_format=torch.contiguous_format),
                    }
        upd.target_updater.counter = self._counter(run)
        return upd

    def run_state_dict(self, run: int) -> dict:
        """Run ``run``'s state in the :meth:`VfOUpdater.state_dict` format."""
        return self.run_updater(run).state_dict()

    def load_run_state_dict(self, run: int, state: dict) -> None:
        """Loads a ``VfOUpdater.state_dict`` (e.g. :meth:`run_state_dict`'s) into run ``run``,
        which trains again if it had failed. Its Adam step count must be the engine's
        (:attr:`num_updates`), unless the engine has one run."""
        run = self._check_run(run)
        upd = VfOUpdater(copy.deepcopy(self._template.actor), copy.deepcopy(self._template.value_network),
                         **self._run_kwargs(run))
        upd.load_state_dict(state)
        step = self._optim_step(upd)
        if step != self.num_updates:
            if self.num_runs > 1:
                raise ValueError(f"Run {run}'s state has taken {step} Adam steps and this engine "
                                 f"{self.num_updates}: stacked runs step together. Build the engine "
                                 "with from_updaters (all runs at one count) or load a whole state_dict.")
            self.num_updates = step
        self._load_run_from(run, upd)

    def _load_run_from(self, run: int, upd: VfOUpdater) -> None:
        names = self._run_names(upd)
        stacked = dict(self._value_params + [("actor." + n, p) for n, p in self._policy_params])
        targets = dict(self.target_value.named_parameters())
        with torch.no_grad():
            for param, name in names.items():
                run_view(name, stacked[name], run).copy_(param)
            for key, tgt in upd.value_loss.target_value_network_params.items(True, True):
                name = _inner_name(key, "module")
                if name in targets:
                    run_view(name, targets[name], run).copy_(tgt)
            for opt in (upd.value_optim, upd.actor_optim):
                for param in opt.param_groups[0]["params"]:
                    state = opt.state.get(param)
                    if param not in names or not state:
                        continue
                    name = names[param]
                    target = stacked[name]
                    mine = self.optim.state[target]
                    if not mine:
                        # where torch's Adam keeps it: on the parameter's device only when fused
                        device = target.device if self.optimizer_impl == "fused" else "cpu"
                        mine["step"] = torch.tensor(float(self.num_updates), device=device,
                                                    dtype=torch.float32)
                        mine["exp_avg"] = torch.zeros_like(target, memory_format=torch.preserve_format)
                        mine["exp_avg_sq"] = torch.zeros_like(target, memory_format=torch.preserve_format)
                    mine["step"].fill_(float(self.num_updates))
                    run_view(name, mine["exp_avg"], run).copy_(state["exp_avg"])
                    run_view(name, mine["exp_avg_sq"], run).copy_(state["exp_avg_sq"])
        counter = int(upd.target_updater.counter)
        self._phase[run] = (counter - self.num_updates) % self.target_update_interval
        self._copy_plan()
        self._refresh_lowp()
        self._frozen.pop(run, None)
        self.failures.pop(run, None)
        self._alive[run] = True

    @staticmethod
    def _optim_step(upd: VfOUpdater) -> int:
        steps = {int(s["step"]) for opt in (upd.value_optim, upd.actor_optim) for s in opt.state.values() if s}
        if len(steps) > 1:
            raise ValueError(f"The updater's Adam states disagree on the step count ({sorted(steps)}).")
        return steps.pop() if steps else 0

    def _run_names(self, upd: VfOUpdater) -> dict:
        """``{parameter of upd: name of the stacked parameter}`` (``"1.0.weight"`` for the
        value network, ``"actor.<name>"`` for the actor's network)."""
        names = {p: n for n, p in upd.value_network.module.named_parameters()}
        names.update({p: "actor." + n for n, p in plain_actor_parts(upd.actor)[0].module.named_parameters()})
        return names

    def _check_run(self, run: int) -> int:
        return check_run_index(run, self.num_runs)

    def state_dict(self) -> dict:
        """The whole engine: stacked networks, target networks, Adam, counters, failed runs."""
        return {
            "value": self.value.state_dict(),
            "policy": self.policy.state_dict(),
            "target_value": self.target_value.state_dict(),
            "optim": self.optim.state_dict(),
            "num_updates": self.num_updates,
            "phase": list(self._phase),
            "failures": dict(self.failures),
            "frozen": dict(self._frozen),
        }

    def load_state_dict(self, state: dict) -> None:
        self.value.load_state_dict(state["value"])
        self.policy.load_state_dict(state["policy"])
        self.target_value.load_state_dict(state["target_value"])
        self.optim.load_state_dict(state["optim"])
        self.num_updates = int(state["num_updates"])
        self._phase = [int(p) for p in state["phase"]]
        self._copy_plan()
        self._refresh_lowp()
        self.failures = {int(k): v for k, v in state["failures"].items()}
        self._frozen = {int(k): v for k, v in state["frozen"].items()}
        self._alive.fill_(True)
        for run in self.failures:
            self._alive[run] = False


def stacked_policy_action(policy: nn.Module, actor, obs: torch.Tensor, exploration="deterministic") -> torch.Tensor:
    """The actions of a stacked policy network (:func:`stack_modules` of the networks of plain
    TorchRL actors like ``actor``) on ``[K, *batch, obs_dim]`` observations, without gradient, in
    float32: ``actor``'s distribution module builds the ``[K, *batch]`` distribution and draws
    from it as a ``ProbabilisticActor`` does under ``set_exploration_type(exploration)``
    (``"random"``: a sample from the global generator, ``"deterministic"``: the distribution's
    ``deterministic_sample``; any ``ExplorationType``)."""
    parts = plain_actor_parts(actor)
    if parts is None or len(parts[0].in_keys) != 1:
        raise NotImplementedError("policy_action needs a plain TorchRL actor reading one observation entry.")
    net, prob = parts
    interaction = ExplorationType(exploration)
    with torch.no_grad():
        outs = policy(obs)
        outs = dict(zip(net.out_keys, outs if isinstance(outs, tuple) else (outs,)))
        dist = prob.distribution_class(**{(d[-1] if isinstance(d, tuple) else d): outs[t]
                                          for d, t in zip(prob.dist_keys, prob.in_keys)},
                                       **dict(prob.distribution_kwargs))
        return prob._dist_sample(dist, interaction)


def _actor_action(actor, obs: torch.Tensor, exploration) -> torch.Tensor:
    """A plain TorchRL actor's action on ``[*batch, obs_dim]`` observations."""
    net, prob = plain_actor_parts(actor)
    with torch.no_grad(), set_exploration_type(ExplorationType(exploration)):
        td = actor(TensorDict({net.in_keys[0]: obs}, batch_size=obs.shape[:-1]))
    return td.get(prob.out_keys[0])


def _inner_name(key, prefix: str) -> str:
    """``("module", "1", "0", "weight")`` -> ``"1.0.weight"``: a loss's parameter key as the name
    inside the network's inner module."""
    parts = key if isinstance(key, tuple) else tuple(key.split("."))
    if parts and parts[0] == prefix:
        parts = parts[1:]
    return ".".join(parts)


def _fill_value(dtype: torch.dtype):
    """What :class:`~torchrl_vfo.data.MixtureReplayBuffer` writes into the expert rows of a
    background-only entry (NaN, -1, False)."""
    if dtype.is_floating_point or dtype.is_complex:
        return float("nan")
    if dtype == torch.bool:
        return False
    return -1


def _gather(leaf: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``leaf[index]`` for ``[K, n]`` row indices, through ``index_select`` (the same rows,
    ~1.5x faster than advanced indexing on a CPU)."""
    return torch.index_select(leaf, 0, index.reshape(-1)).reshape(*index.shape, *leaf.shape[1:])


def distinct_sources(items: Sequence, same) -> tuple[list, list[int]]:
    """``(distinct items, index of each item among them)``, ``same(a, b)`` telling equal ones."""
    distinct, where = [], []
    for item in items:
        index = next((i for i, d in enumerate(distinct) if same(d, item)), None)
        if index is None:
            index = len(distinct)
            distinct.append(item)
        where.append(index)
    return distinct, where


def source_offsets(lengths: Sequence[int], where: Sequence[int]) -> tuple[list[int], list[int]]:
    """Where each run's source starts in the concatenation of the distinct sources of ``lengths``
    rows, and its length: ``([offset of run k], [length of run k])`` for run ``k`` on source
    ``where[k]``."""
    starts = [sum(lengths[:i]) for i in range(len(lengths))]
    return [starts[i] for i in where], [lengths[i] for i in where]


def _storage_leaves(name: str, rb) -> dict:
    """The entries of a TorchRL buffer's whole storage (refused: a buffer that is not a plain
    ``TensorStorage`` with a ``RandomSampler`` and no transform of its own)."""
    if type(rb.sampler) is not RandomSampler or not isinstance(rb.storage, TensorStorage):
        raise TypeError(f"The {name} buffer must have a TensorStorage and a RandomSampler for "
                        "per-run streams.")
    if len(getattr(rb, "_transform", ())):
        raise TypeError(f"The {name} buffer has its own transform: StackedMixtureSampler reads "
                        "its storage directly.")
    if len(rb) == 0:
        raise ValueError(f"The {name} buffer is empty: a run would draw no row from it.")
    data = rb.storage[: len(rb)]
    return {k: v for k, v in data.items(True, True) if k != "index"}


def _same_data(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        a[k].shape == b[k].shape and a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in a
    )


def _concatenate(name: str, datasets: list[dict]) -> dict:
    """One tensor per entry from several datasets' entries (the first as it is when alone)."""
    if len(datasets) == 1:
        return datasets[0]
    keys = set(datasets[0])
    for i, other in enumerate(datasets[1:], 1):
        if set(other) != keys:
            diff = sorted(map(str, keys ^ set(other)))
            raise ValueError(f"The {name} datasets of the runs' buffers have different entries "
                             f"(buffer {i} against the first differs in {diff}).")
    out = {}
    for key in keys:
        parts = [d[key] for d in datasets]
        shapes = {(tuple(p.shape[1:]), p.dtype) for p in parts}
        if len(shapes) > 1:
            raise ValueError(f"Entry {key!r} of the {name} datasets has different shapes or dtypes "
                             f"across the runs' buffers: {sorted(map(str, shapes))}.")
        out[key] = torch.cat(parts)
    return out


def _check_same_layout(buffers: list, split: tuple[int, int]) -> None:
    """Refuses runs' buffers whose batches would not share one ``[K, B]`` layout."""
    first = buffers[0]
    kinds = [type(t).__name__ for t in buffer_transforms(first)]
    for i, rb in enumerate(buffers[1:], 1):
        if rb.split() != split:
            raise ValueError(f"Buffer {i} gives {rb.split()} (expert, background) rows per batch and "
                             f"the first {split}: stacked runs need the same alpha and batch size.")
        if rb.is_expert_key != first.is_expert_key:
            raise ValueError(f"Buffer {i} writes the expert flag to {rb.is_expert_key!r}, the first to "
                             f"{first.is_expert_key!r}.")
        if (rb.expert is None) != (first.expert is None) or (rb.background is None) != (first.background is None):
            raise ValueError(f"Buffer {i} does not have the datasets (expert, background) the first has.")
        theirs = [type(t).__name__ for t in buffer_transforms(rb)]
        if theirs != kinds:
            raise ValueError(f"Buffer {i}'s transforms {theirs} are not the first's {kinds}: the first "
                             "buffer's transform is applied to every run's batch.")


def buffer_transforms(rb) -> list:
    """The transforms of a buffer, in order (a ``Compose``'s parts; ``[]`` without one)."""
    transform = getattr(rb, "transform", None)
    if transform is None:
        return []
    return list(getattr(transform, "transforms", [transform]))


def batch_stream_seed(seed: int) -> int:
    """The seed of the generator a run of seed ``seed`` draws its batch indices from.

    Derived from ``seed`` (NumPy's ``SeedSequence([seed, 0])``), not ``seed`` itself: a generator
    seeded ``seed`` would replay, as row indices, the very numbers ``torch.manual_seed(seed)``
    drew the run's initial weights from, tying the first thousands of batches to the weights.

    Examples:
        >>> from torchrl_vfo.trainers.stacked import batch_stream_seed
        >>> batch_stream_seed(0) != 0, batch_stream_seed(0) == batch_stream_seed(0)
        (True, True)
    """
    return derived_seed(seed, 0)


class StackedMixtureSampler:
    """``[K, B]`` batches for :class:`StackedVfOUpdater`: run ``k``'s batch is what a
    :class:`~torchrl_vfo.data.MixtureReplayBuffer` would draw with its own generator.

    Run ``k`` draws its expert indices then its background indices from ``generators[k]``
    (``torch.Generator().manual_seed(batch_stream_seed(seeds[k]))``: a stream apart from the one
    ``torch.manual_seed(seeds[k])`` initialised the run's networks from), exactly as the buffer's
    samplers draw them from a generator given by ``ReplayBuffer.set_rng`` (so run ``k``'s batches
    are those of that single-run buffer), then every entry of all runs is gathered at once from the buffer's
    storages (``[K, n]`` indices, one gather per entry) and the buffer's transform is applied to
    the ``[K, B]`` batch. The layout is the buffer's: expert rows first, background-only entries
    NaN (``-1``, ``False``) on expert rows, the ``"is_expert"`` flag. Per step the host work that
    grows with ``K`` is the ``2 K`` index draws.

    Runs may train on different datasets of one task (the rungs of a SIBench ladder, say): give
    one buffer per run. Run ``k`` then draws from ``buffer[k]``'s datasets with the same stream
    as above; the datasets of all runs are gathered from one concatenation per side (a dataset
    that several buffers hold, such as the expert demonstrations, is stored once). The buffers
    must give the same batch layout (expert and background rows per batch, entries, expert
    flag) and transforms of the same kinds; the first buffer's transform is applied to the whole
    ``[K, B]`` batch (for a learned reward, give it the stacked discriminator of all runs).

    Args:
        buffer (MixtureReplayBuffer or sequence of them): built from tensordicts (or TorchRL
            buffers whose storage is a ``TensorStorage`` with a ``RandomSampler``); one for all
            runs, or one per run.

    Keyword Args:
        seeds (sequence of int): one seed per run.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.data import MixtureReplayBuffer
        >>> from torchrl_vfo.trainers.stacked import StackedMixtureSampler
        >>> def data(n, action):
        ...     td = TensorDict({"observation": torch.randn(n, 3), ("next", "observation"): torch.randn(n, 3),
        ...                      ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
        ...     if action:
        ...         td["action"] = torch.rand(n, 2)
        ...     return td
        >>> rb = MixtureReplayBuffer(data(50, False), data(50, True), alpha=0.25, batch_size=8)
        >>> batch = StackedMixtureSampler(rb, seeds=[0, 1]).sample()
        >>> batch.batch_size, int(batch["is_expert"][1].sum())
        (torch.Size([2, 8]), 6)
        >>> # two runs on two background datasets, one expert set
        >>> expert = data(50, False)
        >>> rbs = [MixtureReplayBuffer(expert, data(n, True), alpha=0.25, batch_size=8) for n in (30, 70)]
        >>> StackedMixtureSampler(rbs, seeds=[0, 0]).sample().batch_size
        torch.Size([2, 8])
    """

    def __init__(self, buffer, *, seeds: Sequence[int]) -> None:
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("StackedMixtureSampler needs one seed per run (at least one).")
        k = len(self.seeds)
        buffers = list(buffer) if isinstance(buffer, (list, tuple)) else [buffer]
        if len(buffers) not in (1, k):
            raise ValueError(f"Got {len(buffers)} buffers for {k} runs: give one buffer for all runs, "
                             "or one per run.")
        self.buffer = buffers[0]
        self.buffers = buffers
        self.n_expert, self.n_background = self.buffer.split()
        _check_same_layout(buffers, (self.n_expert, self.n_background))
        # run k's buffer; each side's distinct datasets, concatenated, and run k's offset in it
        run_buffers = buffers * k if len(buffers) == 1 else buffers
        leaves, self._offsets, self._run_lengths = {}, {}, {}
        for name, n in (("expert", self.n_expert), ("background", self.n_background)):
            rbs = [getattr(b, name) for b in run_buffers]
            if rbs[0] is None or n == 0:
                leaves[name] = None
                continue
            # the same buffer, or a copy of the same data, is stored once
            unique = list({id(rb): rb for rb in rbs}.values())
            datasets, where = distinct_sources([_storage_leaves(name, rb) for rb in unique], _same_data)
            source = {id(rb): i for rb, i in zip(unique, where)}
            where = [source[id(rb)] for rb in rbs]
            leaves[name] = _concatenate(name, datasets)
            self._offsets[name], self._run_lengths[name] = source_offsets(
                [next(iter(d.values())).shape[0] for d in datasets], where)
        exp, bg = leaves["expert"], leaves["background"]
        if exp is not None and bg is not None:
            self._common = sorted(set(exp) & set(bg), key=str)
            self._background_only = sorted(set(bg) - set(exp), key=str)
        else:
            self._common = sorted(exp or bg, key=str)
            self._background_only = []
        self._expert, self._background = exp, bg
        device = next(iter((exp or bg).values())).device
        self._device = device
        self.generators = [torch.Generator(device=device).manual_seed(batch_stream_seed(s)) for s in self.seeds]
        flag = torch.zeros(self.n_expert + self.n_background, 1, dtype=torch.bool, device=device)
        flag[: self.n_expert] = True
        self._flag = flag.expand(k, *flag.shape)

    @property
    def num_runs(self) -> int:
        return len(self.seeds)

    def indices(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The next ``[K, n_expert]`` and ``[K, n_background]`` row indices of every run (into
        each side's concatenated datasets: run ``k``'s draws plus its dataset's offset)."""
        exp, bg = [], []
        for run, gen in enumerate(self.generators):
            for name, n, out, present in (("expert", self.n_expert, exp, self._expert is not None),
                                          ("background", self.n_background, bg, self._background is not None)):
                if present:
                    draw = torch.randint(0, self._run_lengths[name][run], (n,), generator=gen, device=self._device)
                    offset = self._offsets[name][run]
                    out.append(draw + offset if offset else draw)
        return (torch.stack(exp) if exp else None), (torch.stack(bg) if bg else None)

    def sample(self) -> TensorDictBase:
        """The next ``[K, B]`` batch."""
        ie, ib = self.indices()
        k = self.num_runs
        data = {}
        for key in self._common:
            parts = [_gather(src[key], idx) for src, idx in ((self._expert, ie), (self._background, ib))
                     if idx is not None]
            data[key] = parts[0] if len(parts) == 1 else torch.cat(parts, 1)
        for key in self._background_only:
            rows = _gather(self._background[key], ib)
            if self.n_expert:
                fill = rows.new_full((k, self.n_expert, *rows.shape[2:]), _fill_value(rows.dtype))
                rows = torch.cat([fill, rows], 1)
            data[key] = rows
        data[self.buffer.is_expert_key] = self._flag.clone()
        batch = TensorDict(data, batch_size=[k, self.n_expert + self.n_background])
        transform = self.buffer.transform
        return batch if transform is None else transform(batch)

    def state_dict(self) -> dict:
        return {"seeds": list(self.seeds), "generators": [g.get_state() for g in self.generators]}

    def run_state_dict(self, run: int) -> dict:
        """Run ``run``'s stream as the :meth:`state_dict` of a one-seed sampler of its seed (what
        its exported single-run checkpoint resumes from)."""
        return {"seeds": [self.seeds[run]], "generators": [self.generators[run].get_state()]}

    def load_state_dict(self, state: dict) -> None:
        if len(state["generators"]) != self.num_runs:
            raise ValueError(f"The state has {len(state['generators'])} runs, this sampler {self.num_runs}.")
        for gen, s in zip(self.generators, state["generators"]):
            gen.set_state(s)


class OneRunSampler:
    """The ``[B]`` batches of a one-seed stacked sampler: how a run trained on its own draws the
    very batches that the run of its seed draws inside a stacked job.

    ``sample()`` is ``sampler.sample()[0]``: with :class:`StackedMixtureSampler` (or
    :class:`~torchrl_vfo.trainers.stacked_baselines.StackedBaselineSampler`) of one seed, a
    one-seed run and the stacked run of that seed train on the same batches, and differ only by
    the rounding of the stacked computation (none at ``K = 1``). Its state, the run's
    generators, is what :func:`~torchrl_vfo.trainers.fit` checkpoints (``fit(..., sampler=)``).

    Args:
        sampler (StackedMixtureSampler): a stacked sampler of one seed.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_vfo.data import MixtureReplayBuffer
        >>> from torchrl_vfo.trainers.stacked import OneRunSampler, StackedMixtureSampler
        >>> def data(n, action):
        ...     td = TensorDict({"observation": torch.randn(n, 3), ("next", "observation"): torch.randn(n, 3),
        ...                      ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
        ...     if action:
        ...         td["action"] = torch.rand(n, 2)
        ...     return td
        >>> rb = MixtureReplayBuffer(data(50, False), data(50, True), batch_size=8)
        >>> one = OneRunSampler(StackedMixtureSampler(rb, seeds=[3]))
        >>> stacked = StackedMixtureSampler(rb, seeds=[5, 3])
        >>> torch.equal(one.sample()["observation"], stacked.sample()[1]["observation"])
        True
    """

    def __init__(self, sampler) -> None:
        if sampler.num_runs != 1:
            raise ValueError(f"OneRunSampler takes a sampler of one seed, got {sampler.num_runs} "
                             f"(seeds {sampler.seeds}).")
        self.sampler = sampler

    def sample(self) -> TensorDictBase:
        """The next ``[B]`` batch."""
        return self.sampler.sample()[0]

    def state_dict(self) -> dict:
        return self.sampler.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.sampler.load_state_dict(state)
