"""GOPlan's policy-proposal MPC planner (exponentially weighted candidate first actions).

Wang et al., "GOPlan: Goal-conditioned Offline Reinforcement Learning by Planning with Learned
Models", TMLR 2024, https://arxiv.org/abs/2310.20025, section 4.2 ("Model-based Planning") and
Algorithm 2. The planner follows PlanGAN (Charlesworth & Montana, NeurIPS 2020):

1. from the state ``s_t`` and the goal ``g``, the prior policy proposes ``C`` candidate first
   actions ``a^c`` and a randomly chosen ensemble member predicts ``C`` next states
   ``s^c_{t+1}``;
2. every next state is copied ``H`` times (``copies``) and each copy is rolled out ``K`` steps
   (``horizon``) with the policy and a random ensemble member per row and step;
3. the return of a rollout is the (optionally discounted, by default undiscounted as in the
   paper and its code) sum of the 0/1 goal rewards of the ``K + 1`` predicted states
   ``s_{t+1}, ..., s_{t+K+1}``; ``R(a^c)`` is its mean over the ``H`` copies;
4. the output is ``a_t = sum_c exp(kappa R(a^c)) a^c / sum_c exp(kappa R(a^c))`` (the paper's
   denominator ``sum_c e^kappa`` is a typo for this normalisation; computed as a softmax, i.e.
   with the maximum subtracted).

Defaults are the paper's: ``C = 20``, ``H = 10``, ``K = 20``, ``kappa = 2`` (values of the
authors' code, MianchuWang/GOPlan ``agents/goplan.py``). **GOPlan2** (the paper's test-time
variant) is this planner with the *finetuned* policy as ``policy`` instead of the pretrained
prior: nothing else changes.

The planner only needs three callables, so that any implementation plugs in:

* **proposal policy** ``policy(observation (M, D), goal (M, G)) -> action (M, A)``, stochastic:
  a CGAN generator draws its own noise at every call. A
  :class:`~tensordict.nn.TensorDictModuleBase` reading ``observation_key`` / ``goal_key`` and
  writing ``action_key`` is accepted too.
* **dynamics ensemble** ``dynamics(observation (M, D), action (M, A)) -> next_observation
  (M, D)``, each row predicted by a randomly chosen member (e.g. :class:`FunctionEnsemble`). The
  reanalysis (:mod:`torchrl_goalplan.reanalysis`) additionally calls
  ``dynamics.predict_all(observation, action) -> (N, M, D)``, all members' predictions, for
  the disagreement of Eq. 4.
* **goal reward** ``reward(next_observation (M, D), goal (M, G)) -> (M,)`` in ``{0, 1}``, e.g.
  :class:`AchievedGoalThresholdReward`.

A TensorDict module is accepted for the dynamics and the reward too: its ``in_keys`` give the
order of the positional inputs and its first ``out_key`` is read.

Everything is batched: all environments, candidates and copies form one flat batch
``M = B * C * H`` that goes through the policy and the dynamics in **one call per step**, with
no Python loop over environments or candidates and no host synchronisation.

Why :class:`~tensordict.nn.TensorDictModuleBase` and not TorchRL's
:class:`~torchrl.modules.MPCPlannerBase`: the latter wraps a (model-based) *environment* whose
``step`` it calls, takes every observation key of that environment as in-key and requires it to
be ``batch_locked=False``; GOPlan plans with a stochastic policy, an ensemble and a goal reward,
none of which is an environment step. :class:`GOPlanPlanner` keeps ``MPCPlannerBase``'s
contract otherwise: ``planning(td) -> action`` and ``forward`` projecting the action onto the
action spec, so it works in ``env.rollout`` and collectors.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from torchrl_goalplan.planners.common import (
    _select,
    as_tensor_callable,
    cached_to,
    check_finite,
    planner_autocast,
)
from torchrl_goalplan.planners.compose import as_step_model

__all__ = [
    "ProposalPolicy",
    "EnsembleDynamics",
    "GoalReward",
    "AchievedGoalThresholdReward",
    "FunctionEnsemble",
    "GOPlanPlanner",
    "as_policy_fn",
]


@runtime_checkable
class ProposalPolicy(Protocol):
    """Protocol of the proposal (prior) policy.

    ``policy(observation, goal)`` with ``observation`` ``(M, D)`` and ``goal`` ``(M, G)`` returns
    a *sampled* action ``(M, A)`` per row (a CGAN generator draws its noise inside). Rows are
    independent.
    """

    def __call__(self, observation: Tensor, goal: Tensor) -> Tensor:  # noqa: D102
        ...


@runtime_checkable
class EnsembleDynamics(Protocol):
    """Protocol of the dynamics ensemble.

    ``dynamics(observation, action)`` with ``observation`` ``(M, D)`` and ``action`` ``(M, A)``
    returns the next observation ``(M, D)``, each row predicted by a randomly chosen member
    (GOPlan's ``M_{psi_i}, i ~ U{1..N}``). The reanalysis also needs
    ``predict_all(observation, action) -> (N, M, D)``: the prediction of every member.
    """

    def __call__(self, observation: Tensor, action: Tensor) -> Tensor:  # noqa: D102
        ...


@runtime_checkable
class GoalReward(Protocol):
    """Protocol of the goal reward: ``reward(next_observation (M, D), goal (M, G)) -> (M,)``.

    GOPlan's rewards are sparse: ``1.0`` when the goal is reached, else ``0.0``.
    """

    def __call__(self, next_observation: Tensor, goal: Tensor) -> Tensor:  # noqa: D102
        ...


class AchievedGoalThresholdReward(nn.Module):
    """0/1 goal reward: ``1`` when ``||phi(s') - g||_2 <= threshold``.

    ``phi(s) = s[..., goal_indices]`` is the state-to-goal mapping of the paper (e.g. the object
    position inside a Fetch observation). Fetch, Hand and the other WGCSL tasks use a threshold
    of 0.05.

    Args:
        goal_indices: indices (or a slice) of the achieved-goal part of the observation;
            ``None`` when the observation *is* the achieved goal.
        threshold: success distance.

    Examples:
        >>> reward = AchievedGoalThresholdReward(goal_indices=[0, 1], threshold=0.1)
        >>> obs = torch.tensor([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0]])
        >>> reward(obs, torch.zeros(2, 2))
        tensor([1., 0.])
        >>> reward.achieved_goal(obs)
        tensor([[0., 0.],
                [1., 0.]])
    """

    def __init__(self, goal_indices: Sequence[int] | slice | None = None, threshold: float = 0.05):
        super().__init__()
        if not threshold >= 0:
            raise ValueError(f"threshold must be >= 0, got {threshold}.")
        self.goal_indices = goal_indices
        self.threshold = float(threshold)

    def achieved_goal(self, observation: Tensor) -> Tensor:
        """The state-to-goal mapping ``phi``: ``(..., D) -> (..., G)``."""
        return _select(observation, self.goal_indices)

    def forward(self, next_observation: Tensor, goal: Tensor) -> Tensor:
        """Computes the reward.

        Args:
            next_observation: ``(..., D)`` predicted or observed next states.
            goal: ``(..., G)`` goals.

        Returns:
            ``(...)`` float tensor in ``{0, 1}``.
        """
        dist = (self.achieved_goal(next_observation) - goal).norm(dim=-1)
        return (dist <= self.threshold).to(next_observation.dtype)


class FunctionEnsemble(nn.Module):
    """Adapter turning ``N`` member networks into the :class:`EnsembleDynamics` protocol.

    Each member is ``member(observation, action) -> next_observation`` (a residual model adds
    ``observation`` itself; pass ``residual=True`` when members return ``s' - s`` as GOPlan's
    Eq. 3). ``forward`` draws a member per row; ``predict_all`` evaluates every member. This is
    the reference used by the tests and the benchmark; a vmapped ensemble module (e.g. with
    :class:`~tensordict.nn.EnsembleModule`) implementing the same two methods plugs in the same
    way.

    Args:
        members: the member networks or functions.
        residual: members predict ``s' - s``.

    Examples:
        >>> ens = FunctionEnsemble([lambda s, a: s + a, lambda s, a: s + 2 * a])
        >>> s, a = torch.zeros(4, 1), torch.ones(4, 1)
        >>> ens.predict_all(s, a).squeeze(-1)
        tensor([[1., 1., 1., 1.],
                [2., 2., 2., 2.]])
        >>> out = ens(s, a)                                  # a random member per row
        >>> bool(((out == 1) | (out == 2)).all())
        True
    """

    def __init__(self, members: Sequence[Callable[[Tensor, Tensor], Tensor]], residual=False):
        super().__init__()
        if len(members) == 0:
            raise ValueError("An ensemble needs at least one member.")
        self._members = list(members)
        # register nn.Module members so that .to() / state_dict cover them
        self.modules_list = nn.ModuleList([m for m in members if isinstance(m, nn.Module)])
        self.residual = residual

    @property
    def num_members(self) -> int:
        """Number of members ``N``."""
        return len(self._members)

    def predict_all(self, observation: Tensor, action: Tensor) -> Tensor:
        """Every member's prediction, ``(N, M, D)``."""
        out = torch.stack([m(observation, action) for m in self._members])
        return out + observation if self.residual else out

    def forward(self, observation: Tensor, action: Tensor) -> Tensor:
        """Next observations ``(M, D)``, each row from a uniformly drawn member."""
        preds = self.predict_all(observation, action)
        idx = torch.randint(preds.shape[0], (observation.shape[0],), device=observation.device)
        return preds.gather(0, idx.view(1, -1, 1).expand(1, *preds.shape[1:])).squeeze(0)


class _PolicyFromModule(nn.Module):
    def __init__(self, module: TensorDictModuleBase, obs_key, goal_key, action_key):
        super().__init__()
        self.module = module
        self.keys = (obs_key, goal_key, action_key)

    def forward(self, observation: Tensor, goal: Tensor) -> Tensor:
        obs_key, goal_key, action_key = self.keys
        td = TensorDict({obs_key: observation, goal_key: goal}, batch_size=observation.shape[:1])
        return self.module(td).get(action_key)


def as_policy_fn(
    policy: Callable | TensorDictModuleBase,
    observation_key: NestedKey = "observation",
    goal_key: NestedKey = "desired_goal",
    action_key: NestedKey = "action",
) -> Callable[[Tensor, Tensor], Tensor]:
    """Returns ``policy`` as a ``(observation, goal) -> action`` tensor function.

    Args:
        policy: a callable on tensors, or a TensorDict module reading ``observation_key`` and
            ``goal_key`` and writing ``action_key``.
        observation_key: the observation key of a TensorDict policy.
        goal_key: the goal key of a TensorDict policy.
        action_key: the action key of a TensorDict policy.

    Returns:
        A tensor function (``policy`` itself when it already is one, the wrapped network of a
        plain :class:`~tensordict.nn.TensorDictModule` on exactly these keys).

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> tdm = TensorDictModule(lambda o, g: g - o, ["observation", "desired_goal"], ["action"])
        >>> as_policy_fn(tdm)(torch.zeros(2, 1), torch.ones(2, 1)).squeeze(-1)
        tensor([1., 1.])
    """
    if (
        isinstance(policy, TensorDictModule)
        and type(policy).forward is TensorDictModule.forward
        and list(policy.in_keys) == [observation_key, goal_key]
        and list(policy.out_keys) == [action_key]
    ):
        # a plain TensorDictModule calls module(*in_keys): skip building a TensorDict per step
        return policy.module
    if isinstance(policy, TensorDictModuleBase):
        return _PolicyFromModule(policy, observation_key, goal_key, action_key)
    if not callable(policy):
        raise TypeError(f"policy must be callable or a TensorDictModuleBase, got {type(policy)}.")
    return policy


def _bounds_from_spec(action_spec) -> tuple[Tensor, Tensor] | None:
    space = getattr(action_spec, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None:
        return None
    a = action_spec.shape[-1]
    # a batched env's spec is (*B, A); GOPlan's bounds are the same for every env
    return low.reshape(-1, a)[0].clone(), high.reshape(-1, a)[0].clone()


class GOPlanPlanner(TensorDictModuleBase):
    """GOPlan's planner (section 4.2, Algorithm 2) as a TorchRL policy.

    Reads ``observation_key`` ``(*B, D)`` and ``goal_key`` ``(*B, G)`` and writes
    ``action_key`` ``(*B, A)``, projected onto ``action_spec``; the planner itself is
    :meth:`plan` on tensors. With ``B`` environments it calls the policy and the dynamics once on
    ``B * C`` rows (candidates) and then ``horizon`` times on ``B * C * H`` rows (copies).

    For GOPlan2, pass the finetuned policy as ``policy`` (the planner is unchanged).

    Args:
        policy: proposal policy ``(observation (M, D), goal (M, G)) -> action (M, A)``
            (stochastic), or a TensorDict module on ``observation_key``/``goal_key`` ->
            ``action_key``. Used both for the candidates and inside the rollouts.
        model: the dynamics: ensemble ``(observation (M, D), action (M, A)) ->
            next_observation (M, D)`` with a random member per row, or any model adapter of
            :mod:`~torchrl_goalplan.planners.compose` (a multi-step model such as
            ``ResidualStatePredictor`` is stepped, see
            :func:`~torchrl_goalplan.planners.compose.as_step_model`).
        reward: goal reward ``(next_observation (M, D), goal (M, G)) -> (M,)`` in ``{0, 1}``
            (or a TensorDict module with two in-keys), summed over the rollout (the paper's).

    Keyword Args:
        cost: instead of ``reward``, a planning cost ``cost(states (M, K + 1, D), goal (M, G))
            -> (M,)`` on each rollout's predicted states ``s_{t+1} .. s_{t+K+1}`` (e.g. MBOLD's
            learned distance of the last state); ``R(a^c)`` is then minus its mean over the
            copies. Not in the paper: the cross-breeds of ``docs/planners.md``.
        dynamics: the older name of ``model``.
        action_spec: the env's action spec; its bounds (shared by all envs) clip both the
            candidate actions and the output. ``None``: no clipping.
        num_candidates: ``C``, candidate first actions per env (paper: 20).
        num_copies: ``H``, rollouts per candidate (paper: 10).
        horizon: ``K``, rollout steps after the first predicted state (paper: 20).
        kappa: temperature of the exponential weights (paper code: 2). ``0`` gives the plain
            mean of the candidates.
        discount: per-step discount of the rewards, ``r(s_{t+1+h})`` weighted by
            ``discount ** h``; ``1.0`` (default) is the paper's undiscounted sum.
        observation_key: key of the observation.
        goal_key: key of the goal.
        action_key: key written with the action.
        autocast_dtype: run the policy and the dynamics under :func:`torch.autocast` with this
            dtype (e.g. ``torch.bfloat16``: ~2x faster on CPUs with AMX, see
            ``benchmarks/bench_goplan_planner.py``); their outputs are cast back, so states,
            rewards, returns and weights stay in the observation's dtype. ``None`` (default):
            full precision. A speed option not in the paper: it perturbs the predictions at the
            level of bfloat16's resolution (~0.4%).

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> planner = GOPlanPlanner(
        ...     policy=lambda s, g: torch.rand(s.shape[0], 1) * 2 - 1,    # uniform proposals
        ...     dynamics=lambda s, a: s + a,                               # 1-D point mass
        ...     reward=AchievedGoalThresholdReward(threshold=0.5),
        ...     action_spec=Bounded(-1.0, 1.0, shape=(1,)),
        ...     num_candidates=8, num_copies=2, horizon=3)
        >>> td = TensorDict({"observation": torch.zeros(4, 1),
        ...                  "desired_goal": torch.full((4, 1), 2.0)}, batch_size=[4])
        >>> planner(td)["action"].shape
        torch.Size([4, 1])
        >>> bool((planner(td)["action"].abs() <= 1).all())
        True
    """

    def __init__(
        self,
        policy: Callable | TensorDictModuleBase,
        model: Callable | TensorDictModuleBase | None = None,
        reward: Callable | TensorDictModuleBase | None = None,
        *,
        cost: Callable | TensorDictModuleBase | None = None,
        dynamics: Callable | TensorDictModuleBase | None = None,
        action_spec=None,
        num_candidates: int = 20,
        num_copies: int = 10,
        horizon: int = 20,
        kappa: float = 2.0,
        discount: float = 1.0,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "desired_goal",
        action_key: NestedKey = "action",
        autocast_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        for name, value in (("num_candidates", num_candidates), ("num_copies", num_copies)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}.")
        if int(horizon) < 0:
            raise ValueError(f"horizon must be >= 0, got {horizon}.")
        if not kappa >= 0:
            raise ValueError(f"kappa must be >= 0, got {kappa}.")
        if not 0 < discount <= 1:
            raise ValueError(f"discount must be in (0, 1], got {discount}.")
        if dynamics is not None:
            if model is not None:
                raise ValueError("pass the model as model= (dynamics= is its older name), not both")
            model = dynamics
        if model is None:
            raise ValueError("GOPlanPlanner needs a model (the dynamics ensemble)")
        if (reward is None) == (cost is None):
            raise ValueError(
                "GOPlanPlanner needs exactly one of reward= (summed over the rollout, the "
                "paper's) and cost= (on the rollout's predicted states)"
            )
        self.policy = as_policy_fn(policy, observation_key, goal_key, action_key)
        self.dynamics = as_step_model(model)
        self.reward = None if reward is None else as_tensor_callable(reward)
        self.cost = None if cost is None else as_tensor_callable(cost)
        self.action_spec = action_spec
        bounds = _bounds_from_spec(action_spec) if action_spec is not None else None
        self.register_buffer("action_low", None if bounds is None else bounds[0])
        self.register_buffer("action_high", None if bounds is None else bounds[1])
        self._bounds_cache: dict = {}  # the bounds on the actions' device and dtype
        self.num_candidates = int(num_candidates)
        self.num_copies = int(num_copies)
        self.horizon = int(horizon)
        self.kappa = float(kappa)
        self.discount = float(discount)
        self.observation_key = observation_key
        self.goal_key = goal_key
        self.action_key = action_key
        self.in_keys = [observation_key, goal_key]
        self.out_keys = [action_key]
        self.autocast_dtype = autocast_dtype

    def _autocast(self, device: torch.device) -> torch.autocast:
        # one context around a whole rollout: autocast caches the casts of the weights
        return planner_autocast(device, self.autocast_dtype)

    def _clip(self, action: Tensor) -> Tensor:
        if self.action_low is None:
            return action
        # K + 2 clips per decision: a planner left on the host copies its bounds once, not at
        # every clip (a blocking copy to an accelerator waits for it)
        dev, dtype, cache = action.device, action.dtype, self._bounds_cache
        low = cached_to(cache, "low", self.action_low, dev, dtype)
        high = cached_to(cache, "high", self.action_high, dev, dtype)
        return torch.clamp(action, low, high)

    def score_candidates(self, observation: Tensor, goal: Tensor) -> tuple[Tensor, Tensor]:
        """Samples the candidate first actions and estimates their returns.

        Args:
            observation: ``(B, D)`` current observations.
            goal: ``(B, G)`` goals.

        Returns:
            ``(candidates, returns)``: ``(B, C, A)`` clipped candidate first actions and their
            ``(B, C)`` returns ``R(a^c)``, averaged over the ``H`` copies.
        """
        with self._autocast(observation.device):
            return self._score_candidates(observation, goal)

    def _score_candidates(self, observation: Tensor, goal: Tensor) -> tuple[Tensor, Tensor]:
        b, c, h = observation.shape[0], self.num_candidates, self.num_copies
        dtype = observation.dtype  # network outputs are cast back to it (autocast)
        # (B*C, .): candidate c of env b at row b*C + c
        obs_c = observation.repeat_interleave(c, dim=0)
        goal_c = goal.repeat_interleave(c, dim=0)
        cand = self._clip(self.policy(obs_c, goal_c).to(dtype))  # (B*C, A)
        first = self.dynamics(obs_c, cand).to(dtype)  # (B*C, D): s_{t+1}^c
        # (B*C*H, .): copy j of candidate c of env b at row (b*C + c)*H + j
        s = first.repeat_interleave(h, dim=0)
        g = goal_c.repeat_interleave(h, dim=0)
        if self.cost is not None:  # a cost on the K + 1 predicted states of every rollout
            states = [s]
            for _ in range(self.horizon):
                s = self.dynamics(s, self._clip(self.policy(s, g).to(dtype))).to(dtype)
                states.append(s)
            cost = self.cost(torch.stack(states, dim=1), g).to(dtype)
            return cand.reshape(b, c, -1), -cost.reshape(b, c, h).mean(-1)
        ret_first = self.reward(first, goal_c).reshape(b, c)  # r(s_{t+1}^c)
        ret = torch.zeros(b * c * h, dtype=first.dtype, device=first.device)
        weight = 1.0
        for _ in range(self.horizon):
            a = self._clip(self.policy(s, g).to(dtype))
            s = self.dynamics(s, a).to(dtype)
            weight = weight * self.discount
            ret = ret + weight * self.reward(s, g).reshape(-1)
        returns = ret_first + ret.reshape(b, c, h).mean(-1)  # (B, C)
        return cand.reshape(b, c, -1), returns

    def weighted_action(self, candidates: Tensor, returns: Tensor) -> Tensor:
        """``sum_c softmax(kappa R)_c a^c``: ``(B, C, A), (B, C) -> (B, A)``."""
        w = torch.softmax(self.kappa * returns, dim=-1)  # max subtracted inside
        return (w.unsqueeze(-1) * candidates).sum(-2)

    def plan(self, observation: Tensor, goal: Tensor) -> Tensor:
        """Plans one action per row.

        Args:
            observation: ``(*B, D)`` observations (``*B`` may be empty).
            goal: ``(*B, G)`` goals.

        Returns:
            ``(*B, A)`` actions, clipped to the action bounds.

        Raises:
            ValueError: if the observation or the goal holds NaN or inf values (CPU; a
                device-side assertion elsewhere, see :func:`~.common.check_finite`).
        """
        check_finite("observation", observation)
        check_finite("goal", goal)
        batch_shape = observation.shape[:-1]
        obs = observation.reshape(-1, observation.shape[-1])
        g = goal.reshape(-1, goal.shape[-1]).to(obs.dtype)
        cand, returns = self.score_candidates(obs, g)
        action = self._clip(self.weighted_action(cand, returns))
        return action.reshape(*batch_shape, action.shape[-1])

    def planning(self, tensordict: TensorDictBase) -> Tensor:
        """:class:`~torchrl.modules.MPCPlannerBase`'s entry point: the planned action."""
        return self.plan(tensordict.get(self.observation_key), tensordict.get(self.goal_key))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the planned action, projected onto ``action_spec``, to ``action_key``."""
        action = self.planning(tensordict)
        if self.action_spec is not None and self.action_low is None:
            action = self.action_spec.project(action)
        tensordict.set(self.action_key, action)
        return tensordict
