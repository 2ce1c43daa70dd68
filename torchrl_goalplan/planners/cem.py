"""Goal-conditioned cross-entropy method (CEM) planner, as in MBOLD.

MBOLD (Tian et al., "Model-Based Visual Planning with Self-Supervised Functional Distances",
ICLR 2021, https://arxiv.org/abs/2012.15373, Sec. 4 and appendix A.2) plans with CEM over
``h = 13`` actions: ``N = 200`` candidate sequences sampled with the correlated-noise filter of
Nagabandi et al. (2020, https://arxiv.org/abs/1909.11652, beta = 0.5) around a Gaussian with
per-dimension std ``[0.6, 0.6, 0.3, 0.3]``, scored by a learned distance on the *last* state
predicted by an action-conditioned model, refit on the ``K = 10`` elites for ``I = 3``
iterations; the best sequence found is executed for ``k = 6`` steps before replanning.

Unlike TorchRL's :class:`~torchrl.modules.CEMPlanner` (which steps a
:class:`~torchrl.envs.model_based.ModelBasedEnvBase` one action at a time, sums rewards,
restarts from ``N(0, I)`` at every call and writes a hard-coded ``"action"`` key), this planner
calls a multi-step predictive model once per iteration on all ``B * N`` candidates, scores them
with a goal-conditioned cost, caches its plan per environment, and warm-starts from the previous
solution.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import Bounded, Composite, TensorSpec
from torchrl.modules import SafeModule
from torchrl.modules.planners.common import MPCPlannerBase

from torchrl_goalplan._sampling import draw
from torchrl_goalplan.planners.common import (
    CorrelatedNoiseSampler,
    as_tensor_callable,
    check_finite,
    correlated_noise_filter_matrix,
    planner_autocast,
    project_action,
)
from torchrl_goalplan.planners.compose import as_rollout_model

__all__ = ["MBOLD_INIT_STD", "CEMResult", "GoalConditionedCEMPlanner"]

#: MBOLD's initial CEM standard deviation per action dimension (Sawyer reach / push, Table 4).
MBOLD_INIT_STD: tuple[float, ...] = (0.6, 0.6, 0.3, 0.3)


class CEMResult(NamedTuple):
    """Output of :meth:`GoalConditionedCEMPlanner.plan` (``B`` envs, ``I`` iterations).

    Attributes:
        actions: ``(B, h, A)`` the plan to execute (best sequence or final mean).
        mean: ``(B, h, A)`` mean of the final elite distribution (used for warm starts).
        std: ``(B, h, A)`` std of the final elite distribution.
        best_cost: ``(B,)`` cost of the best sequence evaluated.
        best_cost_history: ``(B, I)`` best cost found up to each iteration (non-increasing).
        elite_cost_history: ``(B, I)`` mean cost of the elites of each iteration.

    Examples:
        >>> from torchrl.data import Bounded
        >>> from torchrl_goalplan.planners import LastStateMSECost
        >>> planner = GoalConditionedCEMPlanner(
        ...     lambda o, a: o.unsqueeze(1) + a.cumsum(1), LastStateMSECost(),
        ...     Bounded(-1.0, 1.0, shape=(2,)), init_std=0.5, num_candidates=32)
        >>> result = planner.plan(torch.zeros(4, 2), torch.ones(4, 2))
        >>> result.actions.shape, result.best_cost_history.shape
        (torch.Size([4, 13, 2]), torch.Size([4, 3]))
    """

    actions: Tensor
    mean: Tensor
    std: Tensor
    best_cost: Tensor
    best_cost_history: Tensor
    elite_cost_history: Tensor


class _PlanningPieces(nn.Module):
    """Holds the model and the cost so that ``nn.Module`` ones are registered sub-modules."""

    def __init__(self, model: Callable, cost: Callable):
        super().__init__()
        self.model = model
        self.cost = cost

    def forward(self, *args, **kwargs):  # pragma: no cover - never called
        raise RuntimeError("_PlanningPieces is a container")


def _action_spec_from(env, action_spec: TensorSpec | None, action_key: NestedKey) -> TensorSpec:
    if action_spec is None:
        if env is None:
            raise ValueError("pass an action_spec or an env to take it from")
        action_spec = env.full_action_spec
    if isinstance(action_spec, Composite):
        action_spec = action_spec[action_key]
    return action_spec


def _flat_bounds(spec: TensorSpec, action_dim: int) -> tuple[Tensor, Tensor]:
    if not isinstance(spec, Bounded):
        inf = torch.full((action_dim,), float("inf"))
        return -inf, inf
    low = spec.space.low.reshape(-1, action_dim).float()
    high = spec.space.high.reshape(-1, action_dim).float()
    if not (
        torch.equal(low, low[:1].expand_as(low)) and torch.equal(high, high[:1].expand_as(high))
    ):
        raise ValueError("per-environment action bounds are not supported: use one box for all")
    return low[0].clone(), high[0].clone()


def _per_dim(value: float | Sequence[float] | Tensor, action_dim: int, name: str) -> Tensor:
    t = torch.as_tensor(value, dtype=torch.float32).flatten()
    if t.numel() == 1:
        return t.expand(action_dim).clone()
    if t.numel() != action_dim:
        raise ValueError(
            f"{name} has {t.numel()} entries but the action spec has {action_dim} "
            f"dimensions: pass {name}= a float or {action_dim} values."
        )
    return t.clone()


class GoalConditionedCEMPlanner(MPCPlannerBase):
    r"""Goal-conditioned CEM over a multi-step predictive model, MBOLD's MPC controller.

    At each planning call, for every env ``b`` of the batch, CEM (De Boer et al. 2005; MBOLD,
    Tian et al. ICLR 2021, https://arxiv.org/abs/2012.15373, Sec. 4 and appendix A.2) runs
    ``num_iterations`` rounds of:

    1. sample ``N`` action sequences ``a = clip(mu + F (sigma * eps), low, high)``, ``eps`` white
       Gaussian of shape ``(B, N, h, A)`` and ``F`` the correlated-noise filter of Nagabandi et
       al. 2020 (https://arxiv.org/abs/1909.11652) along the horizon
       (:class:`~torchrl_goalplan.planners.CorrelatedNoiseSampler`);
    2. predict ``model(obs, a) -> (B*N, h, *obs_shape)`` in one call and score
       ``cost(pred, goal) -> (B*N,)``;
    3. refit ``mu, sigma`` (per env, time step and action dimension) to the ``K`` lowest-cost
       sequences and keep the best sequence seen so far.

    The plan (the best sequence, as MBOLD's "returns the best action found so far", or the final
    mean) is cached per env and executed for ``replan_every`` steps; the next optimisation starts
    from the previous final mean shifted by the executed steps (warm start; the tail is filled
    with ``init_mean``) and from ``init_std``. Envs whose ``is_init`` entry is ``True`` (TorchRL's
    :class:`~torchrl.envs.InitTracker`) or that were passed to :meth:`reset` replan from the prior.

    Everything is batched over envs and candidates; the optimisation (:meth:`plan`) has no host
    synchronisation and can be compiled (``compile=True``). :meth:`planning` makes one host sync
    per env step (``need_replan.any()``) so that the model is not called between replans (none
    with ``replan_every=1``, where every step replans); the projection onto a
    :class:`~torchrl.data.Bounded` spec is a clamp, without the sync of ``spec.project``. On an
    accelerator, move the planner with the models (``planner.to(device)``): its buffers (bounds,
    prior mean and std) are otherwise copied to the observation's device at every call.

    Args:
        model: predictive model ``model(obs (M, *obs_shape), actions (M, h, A)) -> (M, h,
            *obs_shape)`` (:class:`~torchrl_goalplan.planners.PredictiveModel`), a plain callable,
            ``nn.Module`` or TensorDict module with in-keys ``[obs, action]``; a one-step
            ensemble (``DynamicsEnsemble``) is rolled out
            (:func:`~torchrl_goalplan.planners.compose.as_rollout_model`).
        cost: ``cost(predicted (M, h, ...), goal (M, ...)) -> (M,)``, lower is better
            (:class:`~torchrl_goalplan.planners.PlanningCost`), e.g.
            :class:`~torchrl_goalplan.planners.LastStateMSECost`,
            :class:`~torchrl_goalplan.planners.QValueCost` or
            :class:`~torchrl_goalplan.planners.CallableCost` wrapping a learned distance.
        action_spec: the env's action spec (a :class:`~torchrl.data.Bounded` box clips the
            samples; any spec is used to project the output). A
            :class:`~torchrl.data.Composite` is indexed with ``action_key``.

    Keyword Args:
        env: alternatively, an env whose ``full_action_spec[action_key]`` is used. The env is not
            stored and may be batch-locked (unlike TorchRL's planners, which need a stateless one).
        num_candidates: ``N`` samples per iteration (MBOLD: 200).
        num_iterations: ``I`` CEM iterations (MBOLD: 3).
        num_elites: ``K`` elites (MBOLD: 10, fraction 0.05).
        horizon: ``h`` planned actions (MBOLD: 13).
        replan_every: ``k`` actions executed per plan (MBOLD: 6); ``1 <= k <= h``.
        beta: correlated-noise coefficient (MBOLD: 0.5; 1.0 = independent noise).
        init_std: initial std per action dimension; a float broadcasts. Default ``None``: a
            quarter of each dimension's range (0.5 for actions in ``[-1, 1]``), 1.0 where the
            action spec is unbounded, which fits any action spec. MBOLD's values belong to
            its recipe: :data:`MBOLD_INIT_STD` ``[0.6, 0.6, 0.3, 0.3]`` for the Sawyer's 4-d
            actions (the door task ``[0.3, 0.3, 0.3, 0.15]``).
        init_mean: initial mean per action dimension (default 0).
        min_std: lower bound on the refitted std (default 0: MBOLD does not clamp).
        warm_start: start each optimisation from the shifted previous mean (default ``True``).
        return_mode: ``"best"`` (default, the best sequence evaluated) or ``"mean"`` (the final
            elite mean).
        sync_replan: if ``True``, whenever one env replans (reset or cadence) all envs do, which
            keeps batched envs in phase and the model calls at one per ``k`` steps.
        observation_key: key of the current observation (``"pixels"`` for images).
        goal_key: key of the goal (``"goal_pixels"`` for images).
        action_key: key written with the action.
        is_init_key: key of the reset flag; absent keys are ignored (use :meth:`reset`).
        compile: ``False``, ``True`` or a dict of :func:`torch.compile` kwargs for the
            optimisation core.
        autocast_dtype: if given (e.g. ``torch.bfloat16``), the model and cost calls run under
            :func:`torch.autocast` with this dtype on the observation's device: their matmuls
            run in low precision (on CPUs with AMX / AVX-512 BF16, or GPUs, 3-5x the float32
            matmul throughput) while the sampling, the elite refit and whatever the model keeps
            in float32 (e.g. the residual state sum of
            :class:`~torchrl_goalplan.modules.state_predictor.ResidualStatePredictor`) stay in
            float32; costs are cast back to float32 before ranking. Default ``None`` (float32
            throughout, MBOLD's setting).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_goalplan.planners import LastStateMSECost
        >>> model = lambda obs, act: obs.unsqueeze(1) + act.cumsum(1)   # s' = s + a
        >>> planner = GoalConditionedCEMPlanner(
        ...     model, LastStateMSECost(), Bounded(-1.0, 1.0, shape=(2,)),
        ...     init_std=0.5, num_candidates=64, horizon=5, replan_every=2)
        >>> td = TensorDict({"observation": torch.zeros(3, 2),
        ...                  "desired_goal": torch.full((3, 2), 2.0)}, batch_size=[3])
        >>> planner(td)["action"].shape
        torch.Size([3, 2])
    """

    def __init__(
        self,
        model: Callable | TensorDictModuleBase,
        cost: Callable | TensorDictModuleBase,
        action_spec: TensorSpec | None = None,
        *,
        env=None,
        num_candidates: int = 200,
        num_iterations: int = 3,
        num_elites: int = 10,
        horizon: int = 13,
        replan_every: int = 6,
        beta: float = 0.5,
        init_std: float | Sequence[float] | Tensor | None = None,
        init_mean: float | Sequence[float] | Tensor = 0.0,
        min_std: float = 0.0,
        warm_start: bool = True,
        return_mode: str = "best",
        sync_replan: bool = False,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "desired_goal",
        action_key: NestedKey = "action",
        is_init_key: NestedKey = "is_init",
        compile: bool | dict = False,
        autocast_dtype: torch.dtype | None = None,
    ):
        if num_elites < 2 or num_elites > num_candidates:
            raise ValueError(
                f"need 2 <= num_elites <= num_candidates, got {num_elites} and {num_candidates}"
            )
        if num_iterations < 1 or horizon < 1:
            raise ValueError(
                f"need num_iterations >= 1 and horizon >= 1, got {num_iterations}, {horizon}"
            )
        if not 1 <= replan_every <= horizon:
            raise ValueError(f"need 1 <= replan_every <= horizon, got {replan_every}, {horizon}")
        if return_mode not in ("best", "mean"):
            raise ValueError(f"return_mode must be 'best' or 'mean', got {return_mode!r}")
        if min_std < 0:
            raise ValueError(f"min_std must be >= 0, got {min_std}")
        if autocast_dtype is not None and not (
            isinstance(autocast_dtype, torch.dtype) and autocast_dtype.is_floating_point
        ):
            raise ValueError(f"autocast_dtype must be a floating torch.dtype, got {autocast_dtype}")
        spec = _action_spec_from(env, action_spec, action_key)
        action_dim = spec.shape[-1] if len(spec.shape) else 1
        pieces = _PlanningPieces(as_rollout_model(model), as_tensor_callable(cost))
        # MPCPlannerBase.__init__ requires a non batch-locked env and reads every observation
        # key; we only need the spec, so initialise the SafeModule part directly.
        SafeModule.__init__(
            self,
            pieces,
            in_keys=[observation_key, goal_key],
            out_keys=[action_key],
            spec=spec,
        )
        self.action_spec = spec
        self.action_dim = action_dim
        self.num_candidates = num_candidates
        self.num_iterations = num_iterations
        self.num_elites = num_elites
        self.horizon = horizon
        self.replan_every = replan_every
        self.sampler = CorrelatedNoiseSampler(beta)
        self.min_std = float(min_std)
        self.warm_start = warm_start
        self.return_mode = return_mode
        self.sync_replan = sync_replan
        self.observation_key = observation_key
        self.goal_key = goal_key
        self.action_key = action_key
        self.is_init_key = is_init_key
        self.autocast_dtype = autocast_dtype
        low, high = _flat_bounds(spec, action_dim)
        self.register_buffer("low", low, persistent=False)
        self.register_buffer("high", high, persistent=False)
        if init_std is None:  # a quarter of the range: 2 std inside the box from its centre
            span = high - low
            init_std = torch.where(span.isfinite(), span / 4, torch.ones_like(span))
        self.register_buffer(
            "init_std", _per_dim(init_std, action_dim, "init_std"), persistent=False
        )
        self.register_buffer(
            "init_mean", _per_dim(init_mean, action_dim, "init_mean"), persistent=False
        )
        self._spec_cache: dict = {}  # the spec's bounds on the actions' device
        if compile:
            kwargs = compile if isinstance(compile, dict) else {}
            self._optimize_fn = torch.compile(self._optimize, **kwargs)
        else:
            self._optimize_fn = self._optimize
        self.reset()

    # ------------------------------------------------------------------ properties
    @property
    def model(self) -> Callable:
        """The predictive model (as a positional-tensor callable)."""
        return self.module.model

    @property
    def cost(self) -> Callable:
        """The planning cost (as a positional-tensor callable)."""
        return self.module.cost

    @property
    def beta(self) -> float:
        """Correlated-noise coefficient."""
        return self.sampler.beta

    # ------------------------------------------------------------------ cache
    def reset(self, mask: Tensor | None = None) -> None:
        """Forgets the cached plans, for all envs or where ``mask`` is ``True``.

        The next call then replans those envs from the prior (``init_mean``, ``init_std``).
        Call it between rollouts when the env does not write ``is_init``.

        Args:
            mask: optional bool tensor of the env batch shape (or flat ``(B,)``).
        """
        if mask is None or self._plan is None:
            self._plan: Tensor | None = None
            self._mean: Tensor | None = None
            self._steps: Tensor | None = None
            self._cold: Tensor | None = None
            self.last_result: CEMResult | None = None
            return
        self._cold = self._cold | mask.reshape(-1).to(self._cold.device)

    def _init_cache(self, batch: int, device: torch.device, dtype: torch.dtype) -> None:
        shape = (batch, self.horizon, self.action_dim)
        self._plan = torch.zeros(shape, device=device, dtype=dtype)
        self._mean = torch.zeros(shape, device=device, dtype=dtype)
        self._steps = torch.zeros(batch, device=device, dtype=torch.long)
        self._cold = torch.ones(batch, device=device, dtype=torch.bool)

    @staticmethod
    def _shift(mean: Tensor, shift: Tensor, fill: Tensor) -> Tensor:
        """``out[b, t] = mean[b, t + shift[b]]`` where defined, else ``fill``; ``(B, h, A)``."""
        b, h, a = mean.shape
        idx = torch.arange(h, device=mean.device)[None, :] + shift[:, None]  # (B, h)
        gathered = mean.gather(1, idx.clamp(max=h - 1)[..., None].expand(b, h, a))
        return torch.where((idx < h)[..., None], gathered, fill.to(mean.dtype))

    # ------------------------------------------------------------------ optimisation
    def _optimize(
        self, obs: Tensor, goal: Tensor, mean: Tensor, std: Tensor, eps: Tensor
    ) -> CEMResult:
        # obs (B, *obs_shape), goal (B, *goal_shape), mean / std (B, h, A), eps (B, I, N, h, A)
        b, _, n, h, a = eps.shape
        # a model that takes (B, N, h, A) candidates reads each env's observation once; one
        # that decodes only the last state does so when the cost reads nothing else
        candidates = bool(getattr(self.model, "accepts_candidates", False))
        kwargs = {}
        if getattr(self.model, "supports_last_only", False) and getattr(
            self.cost, "reads_last_only", False
        ):
            kwargs["last_only"] = True
        if not candidates:  # one copy of the observation per candidate
            obs_rep = obs.unsqueeze(1).expand(b, n, *obs.shape[1:]).reshape(b * n, *obs.shape[1:])
        goal_rep = goal.unsqueeze(1).expand(b, n, *goal.shape[1:]).reshape(b * n, *goal.shape[1:])
        filt = correlated_noise_filter_matrix(
            h, self.sampler.beta, device=eps.device, dtype=eps.dtype
        )
        low = self.low.to(device=eps.device, dtype=eps.dtype)
        high = self.high.to(device=eps.device, dtype=eps.dtype)
        best_cost = torch.full((b,), float("inf"), device=eps.device, dtype=eps.dtype)
        best_actions = mean
        best_hist, elite_hist = [], []
        for i in range(self.num_iterations):
            noise = torch.matmul(filt, eps[:, i] * std.unsqueeze(1))  # (B, N, h, A)
            actions = torch.clamp(mean.unsqueeze(1) + noise, low, high)  # (B, N, h, A)
            with planner_autocast(eps.device, self.autocast_dtype):
                if candidates:
                    pred = self.model(obs, actions, **kwargs)  # (B, N, h or 1, *obs_shape)
                    pred = pred.reshape(b * n, *pred.shape[2:])
                else:
                    pred = self.model(obs_rep, actions.reshape(b * n, h, a), **kwargs)
                cost = self.cost(pred, goal_rep)
            cost = cost.reshape(b, n).to(eps.dtype)  # (B, N)
            cost = torch.where(torch.isnan(cost), torch.full_like(cost, float("inf")), cost)
            elite_cost, idx = cost.topk(self.num_elites, dim=1, largest=False)  # (B, K) sorted
            elites = actions.gather(1, idx[:, :, None, None].expand(b, self.num_elites, h, a))
            mean = elites.mean(1)  # (B, h, A)
            std = elites.std(1, correction=0).clamp_min(self.min_std)
            improved = elite_cost[:, 0] < best_cost
            best_cost = torch.where(improved, elite_cost[:, 0], best_cost)
            best_actions = torch.where(improved[:, None, None], elites[:, 0], best_actions)
            best_hist.append(best_cost)
            elite_hist.append(elite_cost.mean(1))
        out = best_actions if self.return_mode == "best" else mean
        return CEMResult(
            out, mean, std, best_cost, torch.stack(best_hist, 1), torch.stack(elite_hist, 1)
        )

    def plan(
        self,
        observation: Tensor,
        goal: Tensor,
        init_mean: Tensor | None = None,
        init_std: Tensor | None = None,
        *,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> CEMResult:
        """Runs the CEM optimisation for a flat batch of envs (no caching, no replanning).

        Args:
            observation: ``(B, *obs_shape)`` current observations.
            goal: ``(B, *goal_shape)`` goals.
            init_mean: ``(B, h, A)`` (or broadcastable) initial mean; default ``init_mean``.
            init_std: ``(B, h, A)`` (or broadcastable) initial std; default ``init_std``.
            noise: optional white noise ``(B, I, N, h, A)`` to use instead of sampling (the
                filter and the std are applied to it).
            generator: optional random generator for the noise, on any device (a CPU
                generator draws the same noise whatever the observation's device).

        Returns:
            A :class:`CEMResult`.

        Raises:
            ValueError: if the observation or the goal holds NaN or inf values (CPU; a
                device-side assertion elsewhere, see :func:`~.common.check_finite`).
        """
        check_finite("observation", observation)
        check_finite("goal", goal)
        b = observation.shape[0]
        h, a = self.horizon, self.action_dim
        dtype = self.init_std.dtype
        device = observation.device
        shape = (b, h, a)
        mean = (self.init_mean if init_mean is None else init_mean).to(device, dtype).expand(shape)
        std = (self.init_std if init_std is None else init_std).to(device, dtype).expand(shape)
        if noise is None:
            noise = draw(
                torch.randn,
                (b, self.num_iterations, self.num_candidates, h, a),
                generator=generator,
                device=device,
                dtype=dtype,
            )
        return self._optimize_fn(observation, goal, mean, std, noise)

    # ------------------------------------------------------------------ MPC step
    def planning(self, td: TensorDictBase) -> Tensor:
        """Returns the action to execute for every env of ``td`` (replanning where due).

        Args:
            td: TensorDict of batch shape ``batch`` (``()`` for a single env) holding
                ``observation_key`` ``(*batch, *obs_shape)``, ``goal_key``
                ``(*batch, *goal_shape)`` and optionally ``is_init_key`` ``(*batch, 1)``.

        Returns:
            ``(*batch, A)`` actions (projected on the spec by :meth:`forward`).
        """
        batch = td.batch_size
        b = batch.numel()
        obs = td.get(self.observation_key)
        goal = td.get(self.goal_key)
        obs = obs.reshape(b, *obs.shape[len(batch) :])
        goal = goal.reshape(b, *goal.shape[len(batch) :])
        device = obs.device
        if self._plan is None or self._plan.shape[0] != b or self._plan.device != device:
            self._init_cache(b, device, self.init_std.dtype)
        cold = self._cold
        is_init = td.get(self.is_init_key, None)
        if is_init is not None:
            cold = cold | is_init.reshape(b, -1).any(-1).to(device)
        need = cold | (self._steps >= self.replan_every)
        if self.sync_replan:
            need = need | need.any()
        # one host sync per env step, none inside the optimisation; with replan_every=1 every
        # step replans (``need`` is all True), so the check is skipped
        if self.replan_every == 1 or bool(need.any()):
            mean0 = self.init_mean.to(device).expand(b, self.horizon, self.action_dim)
            if self.warm_start:
                shifted = self._shift(self._mean, self._steps, self.init_mean.to(device))
                mean0 = torch.where(cold[:, None, None], mean0, shifted)
            result = self.plan(obs, goal, mean0)
            replan = need[:, None, None]
            self._plan = torch.where(replan, result.actions, self._plan)
            self._mean = torch.where(replan, result.mean, self._mean)
            self._steps = torch.where(need, torch.zeros_like(self._steps), self._steps)
            self._cold = torch.zeros_like(self._cold)
            self.last_result = result
        step = self._steps.clamp(max=self.horizon - 1)
        action = self._plan.gather(1, step[:, None, None].expand(b, 1, self.action_dim))
        self._steps = self._steps + 1
        return action.reshape(*batch, self.action_dim)

    def forward(
        self,
        tensordict: TensorDictBase,
        tensordict_out: TensorDictBase | None = None,
        **kwargs,
    ) -> TensorDictBase:
        """Writes the action of :meth:`planning`, projected onto the action spec.

        As :meth:`torchrl.modules.MPCPlannerBase.forward`, except that a
        :class:`~torchrl.data.Bounded` spec is applied as a clamp (the same values) instead of
        ``spec.project``, whose ``is_in`` check synchronises with the device at every step.

        Args:
            tensordict: the input (see :meth:`planning`).
            tensordict_out: optional output TensorDict.
            **kwargs: refused (``params`` / ``vmap``: no functional calls).

        Returns:
            The TensorDict holding ``action_key``.
        """
        if "params" in kwargs or "vmap" in kwargs:
            raise ValueError("MPCPlannerBase does not currently support functional programming.")
        action = project_action(self.action_spec, self.planning(tensordict), self._spec_cache)
        return self._write_to_tensordict(tensordict, (action,), tensordict_out)
