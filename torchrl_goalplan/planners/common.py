"""Pieces shared by the planners: model / cost protocols, built-in costs, correlated noise.

A planner of this package scores candidate action sequences with two callables:

* a **predictive model** ``model(observation, actions) -> predicted``: from the current
  observation ``(M, *obs_shape)`` and ``h`` actions ``(M, h, A)`` it predicts the ``h`` future
  observations ``(M, h, *obs_shape)`` at once, as the action-conditioned video / state
  prediction models of MBOLD (Tian et al., ICLR 2021, https://arxiv.org/abs/2012.15373) do;
* a **cost** ``cost(predicted, goal) -> (M,)``: lower is better, e.g. a learned dynamical
  distance on the last predicted state (MBOLD's Eq. 3), the MSE to the goal, or a latent
  distance.

``M = B * N`` is the number of environments times the number of candidates: both callables see
one flat batch and must not mix rows. :class:`~tensordict.nn.TensorDictModuleBase` instances are
accepted too (see :func:`as_tensor_callable`).

The correlated-noise filter is the one of Nagabandi et al., "Deep Dynamics Models for Learning
Dexterous Manipulation" (PDDM, CoRL 2019 / PMLR 2020, https://arxiv.org/abs/1909.11652), that
MBOLD uses both to collect its data and to sample its CEM candidates.
"""

from __future__ import annotations

import functools
import time
import warnings
from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torchrl.data import Bounded, TensorSpec

from torchrl_goalplan._sampling import (
    correlated_noise_filter_matrix,
    correlated_noise_start_scale,
    draw,
    filter_correlated_noise,
)

__all__ = [
    "PredictiveModel",
    "PlanningCost",
    "TensorDictCallable",
    "as_tensor_callable",
    "LastStateMSECost",
    "CallableCost",
    "QValueCost",
    "CorrelatedNoiseSampler",
    "correlated_noise_filter_matrix",
    "bfloat16_matmul_speedup",
    "cached_to",
    "check_finite",
    "cpu_has_native_bfloat16",
    "planner_autocast",
    "project_action",
]


@runtime_checkable
class PredictiveModel(Protocol):
    """Protocol of the predictive models the planners call.

    ``model(observation, actions)`` with ``observation`` of shape ``(M, *obs_shape)`` (a state
    ``(M, D)`` or an image ``(M, H, W, C)``, whatever the model reads) and ``actions`` of shape
    ``(M, h, A)`` returns the ``h`` predicted future observations ``(M, h, *obs_shape)``, the
    ``t``-th one being the prediction after executing ``actions[:, : t + 1]``. Rows are
    independent (``M = B * N``: environments times candidates).

    Two optional shortcuts, declared by attributes that
    :class:`~torchrl_goalplan.planners.GoalConditionedCEMPlanner` reads:

    * ``accepts_candidates = True``: the model also takes ``observation (B, *obs_shape)`` with
      ``actions (B, N, h, A)`` (``N`` candidate sequences per observation) and returns
      ``(B, N, h, *obs_shape)``, so that it can encode each observation once;
    * ``supports_last_only = True``: ``model(..., last_only=True)`` returns only the last
      prediction, ``(M, 1, *obs_shape)``; the planner asks for it when its cost declares
      ``reads_last_only = True`` (it reads ``predicted[:, -1]`` only).

    :class:`~torchrl_goalplan.modules.ConvLatentActionPredictor` has both.

    Examples:
        >>> def point_mass(obs, actions):  # s_{t+1} = s_t + a_t, h steps at once
        ...     return obs.unsqueeze(1) + actions.cumsum(1)
        >>> isinstance(point_mass, PredictiveModel)
        True
        >>> point_mass(torch.zeros(6, 2), torch.ones(6, 13, 2)).shape
        torch.Size([6, 13, 2])
    """

    def __call__(self, observation: Tensor, actions: Tensor) -> Tensor:  # noqa: D102
        ...


@runtime_checkable
class PlanningCost(Protocol):
    """Protocol of planning costs: ``cost(predicted, goal) -> (M,)``, lower is better.

    ``predicted`` is the model's output ``(M, h, *obs_shape)`` and ``goal`` the goal of each row
    ``(M, *goal_shape)``. A cost may read only the last prediction (MBOLD's Eq. 3) or the whole
    predicted sequence. Any ``nn.Module`` or function with this signature is accepted; so is a
    value-like score turned into a cost by :class:`CallableCost` with ``negate=True``.

    Examples:
        >>> def distance(predicted, goal):  # L2 distance of the last prediction to the goal
        ...     return (predicted[:, -1] - goal).norm(dim=-1)
        >>> isinstance(distance, PlanningCost)
        True
        >>> distance(torch.zeros(6, 13, 2), torch.ones(6, 2)).shape
        torch.Size([6])
    """

    def __call__(self, predicted: Tensor, goal: Tensor) -> Tensor:  # noqa: D102
        ...


class TensorDictCallable(nn.Module):
    """Calls a :class:`~tensordict.nn.TensorDictModuleBase` with positional tensors.

    The ``i``-th positional argument is written to the module's ``i``-th in-key in a
    :class:`~tensordict.TensorDict` of batch size ``[M]`` (the first dimension of the first
    argument), the module is called, and ``out_key`` (default: its first out-key) is returned.

    Args:
        module: the TensorDict module; its ``in_keys`` give the order of the positional inputs
            (e.g. ``["observation", "action"]`` for a model, ``[pred, goal]`` for a cost).
        out_key: the key to return; defaults to ``module.out_keys[0]``.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> tdm = TensorDictModule(lambda o, a: o[:, None] + a.cumsum(1),
        ...     in_keys=["observation", "action"], out_keys=["predicted"])
        >>> model = TensorDictCallable(tdm)
        >>> model(torch.zeros(3, 2), torch.ones(3, 4, 2)).shape
        torch.Size([3, 4, 2])
    """

    def __init__(self, module: TensorDictModuleBase, out_key=None):
        super().__init__()
        self.module = module
        self.out_key = module.out_keys[0] if out_key is None else out_key

    def forward(self, *tensors: Tensor) -> Tensor:
        """Writes ``tensors`` to the in-keys, calls the module and returns ``out_key``."""
        keys = self.module.in_keys
        if len(tensors) != len(keys):
            raise ValueError(
                f"{type(self.module).__name__} has in_keys {keys} but got {len(tensors)} tensors."
            )
        td = TensorDict(dict(zip(keys, tensors, strict=True)), batch_size=tensors[0].shape[:1])
        return self.module(td).get(self.out_key)

    def __getattr__(self, name: str):
        # forward other attributes (e.g. an ensemble's ``predict_all``) to the wrapped module
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(self.module, name)


def as_tensor_callable(fn: Callable | TensorDictModuleBase) -> Callable:
    """Returns ``fn`` itself, or a :class:`TensorDictCallable` if it is a TensorDict module.

    Args:
        fn: a model or cost taking positional tensors, or a TensorDict module whose in-keys list
            the positional inputs in order.

    Returns:
        A callable taking positional tensors.

    Examples:
        >>> as_tensor_callable(torch.add) is torch.add
        True
    """
    if isinstance(fn, TensorDictModuleBase):
        return TensorDictCallable(fn)
    if not callable(fn):
        raise TypeError(f"expected a callable or a TensorDictModuleBase, got {type(fn)}")
    return fn


def _select(x: Tensor, indices: Sequence[int] | slice | None) -> Tensor:
    if indices is None:
        return x
    if isinstance(indices, slice):
        return x[..., indices]
    return x[..., list(indices)]


class LastStateMSECost(nn.Module):
    """Mean squared error between the last predicted observation and the goal.

    ``cost = mean((predicted[:, -1][..., indices] - goal) ** 2)`` over all non-batch dimensions,
    in float32 (so ``uint8`` images work). ``indices`` picks the goal-relevant part of a flat
    state (e.g. the end-effector coordinates when the goal is ``achieved_goal``-like).

    Args:
        indices: optional indices (or a slice) of the last dimension of the prediction that the
            goal is about; ``None`` compares the whole prediction with the goal.
        reduction: ``"mean"`` (default) or ``"sum"`` over the non-batch dimensions.

    Keyword Args:
        goal_indices: the same as ``indices``, under the name every goal-slice argument of the
            package uses (:class:`~torchrl_goalplan.planners.AchievedGoalThresholdReward`, the
            task table's ``achieved_indices``).

    Examples:
        >>> cost = LastStateMSECost(goal_indices=[0, 1])
        >>> pred = torch.zeros(5, 13, 3)   # (M, h, D)
        >>> goal = torch.ones(5, 2)        # (M, goal_dim)
        >>> cost(pred, goal)
        tensor([1., 1., 1., 1., 1.])
    """

    #: reads only ``predicted[:, -1]``: a model may decode only the last state for it.
    reads_last_only: bool = True

    def __init__(
        self,
        indices: Sequence[int] | slice | None = None,
        reduction: str = "mean",
        *,
        goal_indices: Sequence[int] | slice | None = None,
    ):
        super().__init__()
        if reduction not in ("mean", "sum"):
            raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
        if goal_indices is not None:
            if indices is not None:
                raise ValueError("pass goal_indices= or indices= (its older name), not both")
            indices = goal_indices
        self.indices = indices
        self.reduction = reduction

    def forward(self, predicted: Tensor, goal: Tensor) -> Tensor:
        """Computes the cost.

        Args:
            predicted: ``(M, h, *obs_shape)`` predicted observations.
            goal: ``(M, *goal_shape)`` goals, ``goal_shape`` matching the selected prediction.

        Returns:
            ``(M,)`` float cost.
        """
        last = _select(predicted[:, -1], self.indices).float()
        sq = (last - goal.float()).pow(2).flatten(1)
        return sq.mean(-1) if self.reduction == "mean" else sq.sum(-1)


class CallableCost(nn.Module):
    """Turns any ``fn(state, goal) -> (M,) or (M, 1)`` into a planning cost.

    With ``last_only=True`` (default), ``fn`` receives the last predicted observation
    ``(M, *obs_shape)``, as in MBOLD's Eq. 3; otherwise the whole prediction
    ``(M, h, *obs_shape)``. ``negate=True`` turns a score (higher is better: a Q-value, a
    log-likelihood) into a cost. A trailing singleton dimension of the output is dropped.

    This is the plug for learned distances: e.g. ``CallableCost(distance_fn)`` with
    ``distance_fn(s, g)`` estimating the number of steps from ``s`` to ``g``, or
    ``CallableCost(lambda s, g: q(s, actor(s, g), g), negate=True)`` (see also
    :class:`QValueCost`). ``nn.Module`` functions are registered as sub-modules, so that
    ``.to(device)`` and ``state_dict`` cover them.

    Args:
        fn: the function; an ``nn.Module`` or a TensorDict module with in-keys
            ``[state_key, goal_key]`` is also accepted.
        last_only: pass only the last prediction to ``fn``.
        negate: return ``-fn(...)``.

    Examples:
        >>> cost = CallableCost(lambda s, g: (s - g).norm(dim=-1))
        >>> cost(torch.zeros(4, 13, 2), torch.full((4, 2), 3.0)).shape
        torch.Size([4])
    """

    def __init__(
        self,
        fn: Callable[[Tensor, Tensor], Tensor] | TensorDictModuleBase,
        *,
        last_only: bool = True,
        negate: bool = False,
    ):
        super().__init__()
        self.fn = as_tensor_callable(fn)
        self.last_only = last_only
        self.negate = negate

    @property
    def reads_last_only(self) -> bool:
        """Whether only ``predicted[:, -1]`` is read (``last_only``)."""
        return self.last_only

    def forward(self, predicted: Tensor, goal: Tensor) -> Tensor:
        """Computes the cost.

        Args:
            predicted: ``(M, h, *obs_shape)`` predicted observations.
            goal: ``(M, *goal_shape)`` goals.

        Returns:
            ``(M,)`` cost.
        """
        state = predicted[:, -1] if self.last_only else predicted
        out = self.fn(state, goal)
        if out.dim() == 2 and out.shape[-1] == 1:
            out = out.squeeze(-1)
        return -out if self.negate else out


class QValueCost(nn.Module):
    """MBOLD's planning cost: ``-Q(s_h, pi(s_h, g), g)`` on the last predicted state ``s_h``.

    Eq. 3 of MBOLD (Tian et al., ICLR 2021, https://arxiv.org/abs/2012.15373) maximises the
    goal-conditioned Q-value over the action, using the TD3 actor as the maximiser (appendix
    A.2); the cost is its negation. With MBOLD's reward of 1 per step until the goal (10 at the
    goal) the Q-value is a (negative) dynamical distance. For a twin critic returning
    ``(..., 2)`` or ``(2, M, 1)``, pass ``reduce="min"`` to take the minimum of the two heads
    over the last dimension after the squeeze, or wrap the critic yourself.

    Args:
        qvalue: ``qvalue(state, action, goal) -> (M,) or (M, 1)``.
        actor: ``actor(state, goal) -> (M, A)``.
        reduce: ``None`` (default) or ``"min"`` / ``"mean"`` over a trailing head dimension.

    Examples:
        >>> q = lambda s, a, g: -(s - g).pow(2).sum(-1, keepdim=True) - a.pow(2).sum(-1, True)
        >>> actor = lambda s, g: torch.zeros(s.shape[0], 4)
        >>> QValueCost(q, actor)(torch.zeros(3, 13, 2), torch.ones(3, 2))
        tensor([2., 2., 2.])
    """

    #: reads only ``predicted[:, -1]``: a model may decode only the last state for it.
    reads_last_only: bool = True

    def __init__(self, qvalue: Callable, actor: Callable, reduce: str | None = None):
        super().__init__()
        if reduce not in (None, "min", "mean"):
            raise ValueError(f"reduce must be None, 'min' or 'mean', got {reduce!r}")
        self.qvalue = qvalue
        self.actor = actor
        self.reduce = reduce

    def forward(self, predicted: Tensor, goal: Tensor) -> Tensor:
        """Computes ``-Q(s_h, pi(s_h, g), g)``.

        Args:
            predicted: ``(M, h, *obs_shape)`` predicted observations.
            goal: ``(M, *goal_shape)`` goals.

        Returns:
            ``(M,)`` cost.
        """
        last = predicted[:, -1]
        q = self.qvalue(last, self.actor(last, goal), goal)
        if q.dim() == 2 and q.shape[-1] == 1:
            q = q.squeeze(-1)
        if self.reduce == "min":
            q = q.amin(-1)
        elif self.reduce == "mean":
            q = q.mean(-1)
        return -q


def check_finite(name: str, value: Tensor) -> None:
    """Refuse NaN or infinite planner inputs (a NaN goal would silently give arbitrary plans).

    On the CPU the check raises at once and names the first bad row. On an accelerator it is a
    device-side assertion (:func:`torch._assert_async`), so the planner never waits on the
    device for it; a failure then stops the program at the next synchronisation.

    Args:
        name: what the tensor is (``"goal"``, ``"observation"``), for the message.
        value: the tensor, batch dimensions first.

    Raises:
        ValueError: on the CPU, if ``value`` holds a NaN or an infinity.

    Examples:
        >>> check_finite("goal", torch.zeros(2, 3))
        >>> check_finite("goal", torch.tensor([[0.0, float("nan")]]))
        Traceback (most recent call last):
        ...
        ValueError: the goal holds NaN or inf values (first in row 0 of 1): planners need ...
    """
    if not value.is_floating_point():
        return
    finite = torch.isfinite(value)
    if value.device.type != "cpu":
        torch._assert_async(finite.all(), f"the {name} holds NaN or inf values")
        return
    if not bool(finite.all()):
        rows = finite.reshape(finite.shape[0], -1).all(-1) if finite.ndim else finite.reshape(1)
        first = int((~rows).nonzero()[0, 0])
        raise ValueError(
            f"the {name} holds NaN or inf values (first in row {first} of {rows.numel()}): "
            "planners need finite inputs"
        )


def _version(tensor: Tensor) -> int:
    try:
        return tensor._version
    except RuntimeError:  # inference tensors have no version counter (and cannot change)
        return -1


def cached_to(
    cache: dict,
    key: str,
    tensor: Tensor,
    device: torch.device,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """``tensor.to(device, dtype)``, copied once and reused at the next calls.

    A planner's bounds live on the host when the planner itself was not moved with
    ``.to(device)``; a blocking host-to-device copy at every planning step waits for the device
    each time. The copy is kept in ``cache`` under ``key`` and reused while ``tensor`` is the
    same object, unmodified (same version counter), and ``device`` / ``dtype`` do not change.

    Args:
        cache: a dict owned by the caller (one per planner).
        key: the entry of ``tensor`` in ``cache``.
        tensor: the source tensor.
        device: the target device.
        dtype: the target dtype; default ``tensor.dtype``.

    Returns:
        ``tensor`` itself when it already matches, else the (cached) copy.

    Examples:
        >>> cache, low = {}, torch.zeros(2)
        >>> cached_to(cache, "low", low, torch.device("cpu")) is low
        True
        >>> a = cached_to(cache, "low", low, torch.device("cpu"), torch.float64)
        >>> a is cached_to(cache, "low", low, torch.device("cpu"), torch.float64)
        True
        >>> _ = low.add_(1.0)  # an in-place change invalidates the copy
        >>> cached_to(cache, "low", low, torch.device("cpu"), torch.float64).tolist()
        [1.0, 1.0]
    """
    dtype = tensor.dtype if dtype is None else dtype
    if tensor.device == device and tensor.dtype == dtype:
        return tensor
    hit = cache.get(key)
    if hit is not None:
        source, version, out = hit
        if (
            source is tensor
            and version == _version(tensor)
            and out.device == device
            and out.dtype == dtype
        ):
            return out
    out = tensor.to(device=device, dtype=dtype)
    cache[key] = (tensor, _version(tensor), out)
    return out


def project_action(spec: TensorSpec | None, action: Tensor, cache: dict) -> Tensor:
    """``spec.project(action)`` without TorchRL's host synchronisation for bounded boxes.

    :meth:`~torchrl.data.TensorSpec.project` first evaluates ``spec.is_in(action)``, a Python
    ``bool`` of a comparison on the action's device: one host-device synchronisation per call,
    i.e. per environment step in a planner. For a :class:`~torchrl.data.Bounded` spec the
    projection is a clamp to the box, which leaves in-box actions unchanged, so clamping
    directly gives the same values without the check; the bounds are moved to the action's
    device once (:func:`cached_to`). Other specs go through ``spec.project``.

    Args:
        spec: the action spec, or ``None`` (no projection).
        action: the planned action, ``spec``'s shape (or broadcastable to it).
        cache: the caller's dict for the moved bounds.

    Returns:
        The projected action.

    Examples:
        >>> from torchrl.data import Bounded
        >>> spec = Bounded(-1.0, 1.0, shape=(2,))
        >>> project_action(spec, torch.tensor([[0.5, 3.0]]), {})
        tensor([[0.5000, 1.0000]])
    """
    if spec is None:
        return action
    if not isinstance(spec, Bounded):
        return spec.project(action)
    low = cached_to(cache, "spec_low", spec.space.low, action.device)
    high = cached_to(cache, "spec_high", spec.space.high, action.device)
    return torch.clamp(action, low.expand_as(action), high.expand_as(action))


def _best_matmul_seconds(dtype: torch.dtype, rows: int, width: int, repeats: int) -> float:
    gen = torch.Generator().manual_seed(0)  # never the global RNG: callers' draws stay the same
    x = torch.randn(rows, width, generator=gen).to(dtype)
    w = torch.randn(width, width, generator=gen).to(dtype)
    x @ w  # warm-up: first-call kernel selection
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(4):
            x @ w
        best = min(best, (time.perf_counter() - t0) / 4)
    return best


@functools.cache
def bfloat16_matmul_speedup(rows: int = 1024, width: int = 256, repeats: int = 3) -> float:
    """Measured float32 / bfloat16 time of a planner-sized CPU matmul (> 1: bfloat16 is faster).

    Times ``(rows, width) @ (width, width)`` in both dtypes, best of ``repeats`` rounds of 4
    calls, with the current torch thread count; cached per process (about 10 ms where bfloat16
    is native, up to ~0.4 s where it is emulated).

    Args:
        rows: rows of the left operand (a planner's candidates x envs).
        width: hidden width of the networks.
        repeats: timing rounds.

    Returns:
        The speed-up of bfloat16 over float32.

    Examples:
        >>> bfloat16_matmul_speedup() > 0
        True
    """
    fp32 = _best_matmul_seconds(torch.float32, rows, width, repeats)
    bf16 = _best_matmul_seconds(torch.bfloat16, rows, width, repeats)
    return fp32 / bf16


@functools.cache
def cpu_has_native_bfloat16() -> bool:
    """Whether bfloat16 matmuls are at least as fast as float32 on this CPU, as measured.

    oneDNN's own flag (``torch.ops.mkldnn._is_mkldnn_bf16_supported``) is not enough: it is True
    on AVX-512 CPUs without AVX512-BF16 or AMX (it counts the AVX-512 emulation), where the
    planners run bfloat16 slower than float32. So the flag must hold *and*
    :func:`bfloat16_matmul_speedup` must be >= 1. On AVX2-only CPUs PyTorch emulates bfloat16,
    which makes a planner many times slower, not faster (``docs/planners.md``).

    Examples:
        >>> isinstance(cpu_has_native_bfloat16(), bool)
        True
    """
    try:
        flag = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # no oneDNN in this build
        return False
    return flag and bfloat16_matmul_speedup() >= 1.0


def planner_autocast(device: torch.device | str, dtype: torch.dtype | None) -> torch.autocast:
    """The :func:`torch.autocast` context a planner wraps its network calls in.

    Disabled when ``dtype`` is ``None``. Warns (once per call site) when bfloat16 is asked for
    on a CPU without native bfloat16 matmuls, where it is far slower than float32
    (:func:`cpu_has_native_bfloat16`).

    Args:
        device: the device the networks run on.
        dtype: the autocast dtype, or ``None`` for full precision.

    Examples:
        >>> with planner_autocast("cpu", None):
        ...     y = torch.ones(2, 3) @ torch.ones(3, 4)
        >>> y.dtype
        torch.float32
    """
    device_type = torch.device(device).type
    if dtype == torch.bfloat16 and device_type == "cpu" and not cpu_has_native_bfloat16():
        warnings.warn(
            "autocast_dtype=torch.bfloat16 on a CPU without native bfloat16 matmuls "
            f"(measured {1 / bfloat16_matmul_speedup():.1f}x slower than float32 here; no "
            "AVX512-BF16 / AMX): planning is slower than in float32; pass autocast_dtype=None.",
            RuntimeWarning,
            stacklevel=3,
        )
    return torch.autocast(device_type, dtype=dtype or torch.bfloat16, enabled=dtype is not None)


class CorrelatedNoiseSampler(nn.Module):
    r"""Temporally correlated Gaussian noise over a planning horizon (PDDM's filter).

    Draws ``n_t ~ N(0, diag(std_t^2))`` i.i.d. over time and filters it along the horizon
    (the second-to-last dimension) with ``u_0 = n_0``, ``u_t = beta n_t + (1 - beta) u_{t-1}``
    (Nagabandi et al. 2020, https://arxiv.org/abs/1909.11652; beta = 0.5 in MBOLD), by
    :func:`~torchrl_goalplan._sampling.filter_correlated_noise`, the package's one
    implementation of that filter. The filter is one ``(h, h)`` matrix product, so the sampler
    is batched over any leading dimensions and traceable by ``torch.compile``. Away from
    ``t = 0`` the filtered noise is stationary with ``std(u) = std * beta / sqrt(1 - (1 - beta)^2)``
    (``std / sqrt(3)`` for ``beta = 0.5``) and lag-1 autocorrelation ``1 - beta``.

    Args:
        beta: filter coefficient in ``(0, 1]``; ``1`` disables the correlation.

    Examples:
        >>> sampler = CorrelatedNoiseSampler(beta=0.5)
        >>> std = torch.tensor([0.6, 0.6, 0.3, 0.3])
        >>> sampler((2, 200, 13, 4), std).shape     # (B, N, h, A)
        torch.Size([2, 200, 13, 4])
        >>> round(sampler.stationary_autocorrelation, 2)
        0.5
    """

    def __init__(self, beta: float = 0.5):
        super().__init__()
        if not 0.0 < beta <= 1.0:
            raise ValueError(f"beta must be in (0, 1], got {beta}")
        self.beta = float(beta)

    @property
    def stationary_autocorrelation(self) -> float:
        """Lag-1 autocorrelation of the filtered noise away from ``t = 0``: ``1 - beta``."""
        return 1.0 - self.beta

    @property
    def stationary_std_factor(self) -> float:
        """Ratio ``std(u_t) / std(n_t)`` away from ``t = 0``: ``beta / sqrt(1 - (1-beta)^2)``."""
        return correlated_noise_start_scale(self.beta, "stationary")

    def filter(self, noise: Tensor) -> Tensor:
        """Filters white noise ``(..., h, A)`` along ``h``.

        Args:
            noise: ``(..., h, A)`` noise (already scaled by its standard deviation).

        Returns:
            ``(..., h, A)`` correlated noise.
        """
        return filter_correlated_noise(noise, self.beta)

    def forward(
        self,
        shape: Sequence[int],
        std: Tensor | float = 1.0,
        *,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> Tensor:
        """Samples correlated noise.

        Args:
            shape: ``(..., h, A)`` output shape.
            std: standard deviation of ``n_t``, broadcastable to ``shape`` (e.g. ``(A,)`` per
                action dimension or ``(B, 1, h, A)`` per env and time step).
            generator: optional random generator, on any device (a CPU generator gives the
                same noise on every device).
            device: device of the result (default: that of ``std`` if a tensor, else CPU).
            dtype: dtype of the result.

        Returns:
            Noise of shape ``shape``.
        """
        if device is None and isinstance(std, Tensor):
            device = std.device
        white = draw(torch.randn, tuple(shape), generator=generator, device=device, dtype=dtype)
        return self.filter(white * std)
