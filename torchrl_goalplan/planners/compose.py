r"""Mix and match: one protocol per planning part, the adapters, and which planner takes what.

Every planner of the package is built from the same few parts, passed under the same argument
names; each part is a plain tensor function (or an ``nn.Module`` / TensorDict module with the
same signature), and rows are independent (``M`` = environments x candidates):

=================  ==========================================================  ===============
argument           protocol                                                    taken by
=================  ==========================================================  ===============
``model``          one step, :class:`StepModel`:                               GOPlan, MPPI /
                   ``model(observation (M, D), action (M, A)) -> (M, D)``      TorchRL CEM
                                                                               (through
                                                                               :class:`GoalModelEnv`)
``model``          many steps, :class:`~.common.PredictiveModel`:              CEM
                   ``model(observation (M, D), actions (M, h, A)) -> (M, h,
                   D)``
``cost``           :class:`~.common.PlanningCost`: ``cost(predicted (M, h, D),  CEM, GOPlan, TAP
                   goal (M, G)) -> (M,)``, lower is better
``policy``         :class:`~.goplan.ProposalPolicy`: ``policy(observation,     GOPlan
                   goal) -> action`` (sampled)
``reward``         :class:`~.goplan.GoalReward`: ``reward(next_observation,    GOPlan,
                   goal) -> (M,)`` in ``{0, 1}``                               :class:`GoalModelEnv`
=================  ==========================================================  ===============

The planners convert what they are given with :func:`as_step_model` /
:func:`as_rollout_model`: a one-step model given to CEM is rolled out (:class:`RolloutModel`),
a multi-step model given to GOPlan is stepped, so that every model adapter works with every
planner. TAP's latent beam search plans over the codes of its VQ-VAE, whose decoder *is* its
model (codes, not actions, go in); it takes any ``cost`` on the decoded states
(:class:`TrajectoryCostScore`), but no action model, and CEM / GOPlan refuse the VQ-VAE as a
model with that reason.

Models provided: :class:`~torchrl_goalplan.modules.ResidualStatePredictor` (many steps; its
``step`` is the one-step form), :class:`~torchrl_goalplan.modules.DynamicsEnsemble` (one step, a
random member per row, ``mode`` as set on the ensemble), and :class:`SimulatorModel`, the true
simulator as an oracle model. Costs provided: :class:`LearnedDistanceCost` (MBOLD's learned
distance), :class:`GoalValueCost` (GOPlan's goal value ``-V(s_h, g)``),
:class:`~.common.LastStateMSECost` (state MSE), :class:`RewardSumCost` (the 0/1 goal reward,
summed as GOPlan does) and :class:`~torchrl_goalplan.modules.VAELatentDistance` (the VAE latent
distance of MBOLD's RIG baseline).

Why not TorchRL's planners directly: :class:`~torchrl.modules.CEMPlanner` and
:class:`~torchrl.modules.MPPIPlanner` plan through a
:class:`~torchrl.envs.model_based.ModelBasedEnvBase` and maximise a sum of per-step rewards
(MPPI adds a value estimate at the end). :class:`GoalModelEnv` is that env, built from a
``model`` and a ``reward`` or ``cost`` of the protocols above, so both run with the package's
parts (tested); they cost one env step (TensorDict plumbing) per planned step, see
``docs/planners.md``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from torchrl_goalplan.planners.common import as_tensor_callable

__all__ = [
    "StepModel",
    "RolloutModel",
    "StepOfRolloutModel",
    "as_step_model",
    "as_rollout_model",
    "SimulatorModel",
    "LearnedDistanceCost",
    "GoalValueCost",
    "RewardSumCost",
    "TrajectoryCostScore",
    "GoalModelEnv",
]


@runtime_checkable
class StepModel(Protocol):
    """Protocol of one-step models: ``model(observation (M, D), action (M, A)) -> (M, D)``.

    Examples:
        >>> step = lambda s, a: s + a
        >>> isinstance(step, StepModel)
        True
    """

    def __call__(self, observation: Tensor, action: Tensor) -> Tensor:  # noqa: D102
        ...


def _planning_model_error(model: Any) -> str | None:
    """Why ``model`` cannot be an action model, or ``None``."""
    if all(hasattr(model, a) for a in ("decode_indices", "latent_step", "num_codes")):
        return (
            f"{type(model).__name__} decodes latent codes into trajectories, it does not map "
            "actions to states: plan with LatentBeamPlanner(vqvae, prior, cost=...) instead"
        )
    return None


class _EnsembleStep(nn.Module):
    """``ensemble.predict(s, a, ensemble.mode)``, plus ``predict_all`` for the reanalysis."""

    def __init__(self, ensemble: TensorDictModuleBase) -> None:
        super().__init__()
        self.module = ensemble

    def forward(self, observation: Tensor, action: Tensor) -> Tensor:
        return self.module.predict(observation, action, self.module.mode)

    def predict_all(self, observation: Tensor, action: Tensor) -> Tensor:
        return self.module.predict_all(observation, action)


class _BoundStep(nn.Module):
    """``owner.step`` as a module (so that ``.to()`` and ``state_dict`` reach the owner)."""

    def __init__(self, owner: nn.Module) -> None:
        super().__init__()
        self.owner = owner

    def forward(self, observation: Tensor, action: Tensor) -> Tensor:
        return self.owner.step(observation, action)


def _is_ensemble(model: Any) -> bool:
    return isinstance(model, TensorDictModuleBase) and all(
        hasattr(model, a) for a in ("predict", "predict_all", "mode")
    )


def _is_rollout_model(model: Any) -> bool:
    # the package's multi-step models: ResidualStatePredictor, SimulatorModel, RolloutModel
    return isinstance(model, nn.Module) and callable(getattr(model, "step", None))


class RolloutModel(nn.Module):
    """A one-step model rolled ``h`` steps: the :class:`~.common.PredictiveModel` form.

    Args:
        step: ``step(observation (M, D), action (M, A)) -> (M, D)`` (a TensorDict module with
            in-keys ``[observation, action]`` is accepted too).

    Examples:
        >>> model = RolloutModel(lambda s, a: s + a)
        >>> model(torch.zeros(4, 2), torch.ones(4, 3, 2))[:, -1]
        tensor([[3., 3.],
                [3., 3.],
                [3., 3.],
                [3., 3.]])
    """

    def __init__(self, step: Callable[[Tensor, Tensor], Tensor] | TensorDictModuleBase) -> None:
        super().__init__()
        self.step_fn = _EnsembleStep(step) if _is_ensemble(step) else as_tensor_callable(step)

    def step(self, observation: Tensor, action: Tensor) -> Tensor:
        """One step: ``(M, D), (M, A) -> (M, D)``."""
        return self.step_fn(observation, action)

    def forward(self, observation: Tensor, actions: Tensor) -> Tensor:
        """``h`` steps: ``(M, D), (M, h, A) -> (M, h, D)``."""
        state, preds = observation, []
        for k in range(actions.shape[-2]):
            state = self.step_fn(state, actions[..., k, :])
            preds.append(state)
        return torch.stack(preds, dim=-2)


class StepOfRolloutModel(nn.Module):
    """A multi-step model called with one action: the :class:`StepModel` form.

    Args:
        model: ``model(observation (M, D), actions (M, h, A)) -> (M, h, D)``.

    Examples:
        >>> step = StepOfRolloutModel(lambda s, a: s[:, None] + a.cumsum(1))
        >>> step(torch.zeros(2, 1), torch.ones(2, 1))
        tensor([[1.],
                [1.]])
    """

    def __init__(self, model: Callable[[Tensor, Tensor], Tensor]) -> None:
        super().__init__()
        self.model = model

    def forward(self, observation: Tensor, action: Tensor) -> Tensor:
        """``(M, D), (M, A) -> (M, D)``."""
        return self.model(observation, action.unsqueeze(-2)).squeeze(-2)


def as_step_model(model: Any) -> Callable[[Tensor, Tensor], Tensor]:
    """The one-step form of any model adapter.

    ``DynamicsEnsemble`` (and any TensorDict ensemble with ``predict`` / ``predict_all`` /
    ``mode``) predicts with its ``mode``; a model with a ``step`` method
    (``ResidualStatePredictor``, :class:`SimulatorModel`, :class:`RolloutModel`) is stepped; other
    TensorDict modules are called on their in-keys; other callables are taken as one-step models.

    Args:
        model: the model.

    Returns:
        ``step(observation (M, D), action (M, A)) -> (M, D)``.

    Raises:
        TypeError: for a model that does not map actions to states (TAP's VQ-VAE), or a
            non-callable.

    Examples:
        >>> from torchrl_goalplan.modules import ResidualStatePredictor
        >>> step = as_step_model(ResidualStatePredictor(3, 2, num_cells=(8,)))
        >>> step(torch.zeros(4, 3), torch.zeros(4, 2)).shape
        torch.Size([4, 3])
    """
    reason = _planning_model_error(model)
    if reason is not None:
        raise TypeError(reason)
    if _is_ensemble(model):
        return _EnsembleStep(model)
    if _is_rollout_model(model):
        return model.step_fn if isinstance(model, RolloutModel) else _BoundStep(model)
    return as_tensor_callable(model)


def as_rollout_model(model: Any) -> Callable[[Tensor, Tensor], Tensor]:
    """The multi-step form of any model adapter (:class:`~.common.PredictiveModel`).

    A model with a ``step`` method is taken as it is (it is multi-step already); an ensemble is
    rolled out with :class:`RolloutModel`; other callables and TensorDict modules are taken as
    multi-step models (wrap a one-step function in :class:`RolloutModel` yourself: a plain
    function does not say how many actions it takes).

    Args:
        model: the model.

    Returns:
        ``model(observation (M, D), actions (M, h, A)) -> (M, h, D)``.

    Raises:
        TypeError: for a model that does not map actions to states (TAP's VQ-VAE).

    Examples:
        >>> from torchrl_goalplan.modules import DynamicsEnsemble
        >>> model = as_rollout_model(DynamicsEnsemble(3, 2, num_members=2, num_cells=(8,)))
        >>> model(torch.zeros(4, 3), torch.zeros(4, 5, 2)).shape
        torch.Size([4, 5, 3])
    """
    reason = _planning_model_error(model)
    if reason is not None:
        raise TypeError(reason)
    if _is_ensemble(model):
        return RolloutModel(model)
    if _is_rollout_model(model):
        return model
    return as_tensor_callable(model)


# ============================================================================ oracle
class SimulatorModel(nn.Module):
    """The true simulator as a planning model: set the MuJoCo state of each row, step it.

    An oracle for ablations ("how good is the planner with a perfect model?"). Each row's
    simulator state is rebuilt from its observation where the observation holds the whole state
    (point and ant mazes: ``qpos`` and ``qvel`` are in it); for other tasks (Fetch,
    Meta-World), call :meth:`set_reference_state` with the controlled env's state before planning
    and every row then starts from that state (one env at a time). The rollout is a Python loop
    over rows and steps on the CPU: exact, and slow (about 10-50 us per simulated step).

    Args:
        task: the task name of :func:`~torchrl_goalplan.envs.make_env`.
        **task_kwargs: reset parameters of the task (as for the evaluated env).

    Examples:
        >>> model = SimulatorModel("PointMaze_UMaze-v3")
        >>> obs = torch.tensor([[0.0, 0.0, 0.0, 0.0]])
        >>> model(obs, torch.ones(1, 3, 2)).shape
        torch.Size([1, 3, 4])
    """

    _FULL_STATE_FAMILIES = ("pointmaze", "antmaze")

    def __init__(self, task: str, **task_kwargs: Any) -> None:
        super().__init__()
        from torchrl_goalplan.envs import get_task, make_goal_env

        self.spec = get_task(task)
        self.env = make_goal_env(self.spec, seed=0, **task_kwargs)
        self.env.reset()
        self._reference: np.ndarray | None = None
        self._reference_obs: np.ndarray | None = None

    def set_reference_state(self, sim_state: np.ndarray, observation: Tensor | None = None) -> None:
        """Plan from this simulator state (``GoalEnvAdapter.get_sim_state`` of the real env).

        Args:
            sim_state: the integration state to start every row from.
            observation: optional; if given, every planned row's observation must equal it
                (a guard against planning from a stale state).
        """
        self._reference = np.asarray(sim_state, dtype=np.float64).copy()
        self._reference_obs = None if observation is None else observation.detach().cpu().numpy()

    def _set_row_state(self, obs: np.ndarray) -> None:
        env = self.env
        if self.spec.family in self._FULL_STATE_FAMILIES:
            # PointMaze: obs = (x, y, vx, vy) = (qpos, qvel); AntMaze: obs = (x, y) + the ant's
            # qpos[2:] + qvel, i.e. (qpos, qvel) again
            data = env.data
            nq = data.qpos.shape[0]
            data.qpos[:], data.qvel[:] = obs[:nq], obs[nq:]
            import mujoco

            mujoco.mj_forward(env.model, data)
            return
        if self._reference is None:
            raise RuntimeError(
                f"{self.spec.name}: the observation does not hold the whole simulator state; "
                "call set_reference_state(env.get_sim_state()) before planning"
            )
        if self._reference_obs is not None and not np.allclose(
            obs, self._reference_obs.reshape(-1)[: obs.shape[0]], atol=1e-5
        ):
            raise RuntimeError(
                f"{self.spec.name}: a planned row's observation differs from the reference "
                "state's; the oracle plans for one env at a time from set_reference_state"
            )
        env.set_sim_state(self._reference)

    def step(self, observation: Tensor, action: Tensor) -> Tensor:
        """One true step per row: ``(M, D), (M, A) -> (M, D)``."""
        return self(observation, action.unsqueeze(-2)).squeeze(-2)

    @torch.no_grad()
    def forward(self, observation: Tensor, actions: Tensor) -> Tensor:
        """True rollouts: ``(M, D), (M, h, A) -> (M, h, D)``."""
        obs = observation.detach().cpu().double().numpy()
        acts = actions.detach().cpu().float().clamp(-1, 1).numpy()
        m, h = acts.shape[0], acts.shape[1]
        out = np.empty((m, h, self.spec.obs_dim), dtype=np.float64)
        env = self.env
        for i in range(m):
            self._set_row_state(obs[i])
            for k in range(h):
                env._inner_step(acts[i, k])
                out[i, k] = env._raw_obs()
        return torch.as_tensor(out, dtype=observation.dtype, device=observation.device)


# ============================================================================ costs
class LearnedDistanceCost(nn.Module):
    """MBOLD's learned dynamical distance ``d(s_h, g)`` of the last predicted state, as a cost.

    ``loss.distance(td)`` of a :class:`~torchrl_goalplan.objectives.GCDistanceLoss` (the TD3 +
    CQL critic's Q turned into steps-to-goal, MBOLD Eq. 3) or of a
    :class:`~torchrl_goalplan.objectives.TemporalDistanceLoss`, called on a TensorDict of the
    last predicted states and the goals.

    Args:
        loss: any object with ``distance(tensordict) -> (M,)``.
        observation_key: key of the state in the loss's networks.
        goal_key: key of the goal in the loss's networks.

    Examples:
        >>> class Toy:
        ...     def distance(self, td):
        ...         return (td["observation"] - td["desired_goal"]).norm(dim=-1)
        >>> LearnedDistanceCost(Toy())(torch.zeros(2, 5, 3), torch.ones(2, 3))
        tensor([1.7321, 1.7321])
    """

    #: reads only ``predicted[:, -1]``: a model may decode only the last state for it.
    reads_last_only: bool = True

    def __init__(
        self,
        loss: Any,
        *,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "desired_goal",
    ) -> None:
        super().__init__()
        if not callable(getattr(loss, "distance", None)):
            raise TypeError(f"{type(loss).__name__} has no distance(tensordict) method")
        self.loss = loss
        self.observation_key = observation_key
        self.goal_key = goal_key

    def forward(self, predicted: Tensor, goal: Tensor) -> Tensor:
        """``(M, h, D), (M, G) -> (M,)`` distances in steps."""
        last = predicted[:, -1]
        td = TensorDict({self.observation_key: last, self.goal_key: goal}, batch_size=[len(last)])
        out = self.loss.distance(td)
        return out.squeeze(-1) if out.dim() == 2 and out.shape[-1] == 1 else out


class GoalValueCost(nn.Module):
    """GOPlan's goal-conditioned value as a cost: ``-V(s_h, g)`` on the last predicted state.

    Args:
        value: ``value(observation (M, D), goal (M, G)) -> (M,) or (M, 1)``, e.g. the
            :class:`~torchrl_goalplan.modules.GoalValueNet` of the GOPlan / WGCSL recipes.

    Examples:
        >>> GoalValueCost(lambda s, g: -(s - g).norm(dim=-1, keepdim=True))(
        ...     torch.zeros(2, 4, 2), torch.ones(2, 2))
        tensor([1.4142, 1.4142])
    """

    #: reads only ``predicted[:, -1]``: a model may decode only the last state for it.
    reads_last_only: bool = True

    def __init__(self, value: Callable[[Tensor, Tensor], Tensor]) -> None:
        super().__init__()
        self.value = as_tensor_callable(value)

    def forward(self, predicted: Tensor, goal: Tensor) -> Tensor:
        """``(M, h, D), (M, G) -> (M,)``."""
        v = self.value(predicted[:, -1], goal)
        return -(v.squeeze(-1) if v.dim() == 2 and v.shape[-1] == 1 else v)


class RewardSumCost(nn.Module):
    """A goal reward summed over the predicted states, as a cost: ``-sum_k gamma^k r(s_k, g)``.

    With the 0/1 :class:`~.goplan.AchievedGoalThresholdReward` and ``discount=1`` this is
    GOPlan's return of a rollout (section 4.2), negated; ``GOPlanPlanner(cost=RewardSumCost(r))``
    plans exactly as ``GOPlanPlanner(reward=r)`` (tested).

    Args:
        reward: ``reward(next_observation (M, D), goal (M, G)) -> (M,)``.
        discount: ``gamma`` (1: undiscounted).

    Examples:
        >>> from torchrl_goalplan.planners import AchievedGoalThresholdReward
        >>> cost = RewardSumCost(AchievedGoalThresholdReward(threshold=0.5))
        >>> cost(torch.tensor([[[0.0], [1.0], [1.0]]]), torch.ones(1, 1))
        tensor([-2.])
    """

    def __init__(self, reward: Callable[[Tensor, Tensor], Tensor], discount: float = 1.0) -> None:
        super().__init__()
        if not 0 < discount <= 1:
            raise ValueError(f"discount must be in (0, 1], got {discount}")
        self.reward = as_tensor_callable(reward)
        self.discount = float(discount)

    def forward(self, predicted: Tensor, goal: Tensor) -> Tensor:
        """``(M, h, D), (M, G) -> (M,)``."""
        m, h = predicted.shape[:2]
        flat = predicted.reshape(m * h, *predicted.shape[2:])
        r = self.reward(flat, goal.repeat_interleave(h, 0)).reshape(m, h).to(predicted.dtype)
        if self.discount != 1.0:
            k = torch.arange(h, device=r.device, dtype=r.dtype)
            r = r * self.discount**k
        return -r.sum(-1)


class TrajectoryCostScore(nn.Module):
    """Any :class:`~.common.PlanningCost` as a TAP score on decoded trajectories: ``-cost``.

    TAP's :class:`~.latent_beam.LatentBeamPlanner` scores decoded trajectories (TensorDicts of
    batch ``[M, T]``); this reads their ``"observation"`` ``(M, T, D)`` and the goal the planner
    attaches under ``"goal"`` and returns ``-cost(observation, goal)``: TAP scored by MBOLD's
    learned distance, a goal value, the MSE, ... instead of the decoded return. Optionally
    ``state_indices`` picks the states' entries the cost reads (e.g. to drop a goal part).

    Args:
        cost: the planning cost.
        observation_key: key of the decoded states.
        goal_key: key of the goal in the decoded trajectory.

    Examples:
        >>> from torchrl_goalplan.planners import LastStateMSECost
        >>> traj = TensorDict({"observation": torch.zeros(2, 6, 3),
        ...                    "goal": torch.ones(2, 6, 3)}, batch_size=[2, 6])
        >>> TrajectoryCostScore(LastStateMSECost())(traj)
        tensor([-1., -1.])
    """

    def __init__(
        self,
        cost: Callable[[Tensor, Tensor], Tensor],
        *,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "goal",
    ) -> None:
        super().__init__()
        self.cost = as_tensor_callable(cost)
        self.observation_key = observation_key
        self.goal_key = goal_key

    def forward(self, trajectory: TensorDictBase) -> Tensor:
        """``[M, T]`` decoded trajectories -> ``(M,)`` scores (higher is better)."""
        if self.goal_key not in trajectory.keys(True):
            raise KeyError(
                f"the decoded trajectory has no {self.goal_key!r}: a cost needs the goal, so "
                "build the LatentBeamPlanner with goal_key="
            )
        goal = trajectory.get(self.goal_key)[:, 0]
        return -self.cost(trajectory.get(self.observation_key), goal)


# ============================================================================ TorchRL planners
class _GoalWorldStep(nn.Module):
    def __init__(self, model, reward, cost, horizon: int) -> None:
        super().__init__()
        self.model = model
        self.reward = reward
        self.cost = cost
        self.horizon = horizon

    def forward(self, obs: Tensor, goal: Tensor, count: Tensor, action: Tensor):
        batch = obs.shape[:-1]
        flat_obs, flat_act = obs.reshape(-1, obs.shape[-1]), action.reshape(-1, action.shape[-1])
        nxt = self.model(flat_obs, flat_act)
        flat_goal = goal.reshape(-1, goal.shape[-1])
        count = count + 1
        if self.reward is not None:
            r = self.reward(nxt, flat_goal).reshape(*batch, 1)
        else:  # the cost of the state reached at the horizon, 0 before
            c = self.cost(nxt.unsqueeze(1), flat_goal).reshape(*batch, 1)
            r = torch.where(count == self.horizon, -c, torch.zeros_like(c))
        return nxt.reshape(*batch, -1), goal, count, r.to(obs.dtype)


class GoalModelEnv(ModelBasedEnvBase):
    """A learned model and a goal reward (or cost) as TorchRL's ``ModelBasedEnvBase``.

    The route to TorchRL's own planners, :class:`~torchrl.modules.CEMPlanner` and
    :class:`~torchrl.modules.MPPIPlanner`, with the package's parts: the state is the
    observation, the goal (carried unchanged) and a step counter; a step applies
    ``as_step_model(model)`` and pays ``reward(s', g)`` at every step, or ``-cost(s', g)`` at step
    ``horizon`` only (0 before) when a ``cost`` is given, so that the summed reward TorchRL
    maximises equals the package's planning cost.

    Args:
        model: any model adapter (see :func:`as_step_model`).
        observation_dim: ``D``.
        goal_dim: ``G``.
        action_spec: the env's action spec (a bounded box).

    Keyword Args:
        reward: per-step goal reward ``(next_observation, goal) -> (M,)``.
        cost: alternatively, a planning cost paid at step ``horizon``.
        horizon: the planning horizon of the TorchRL planner (needed with ``cost``).
        observation_key: key of the observation.
        goal_key: key of the goal.
        batch_size: batch size of the env (TorchRL's planners expand it over candidates).

    Examples:
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import CEMPlanner
        >>> from torchrl_goalplan.planners import LastStateMSECost
        >>> env = GoalModelEnv(lambda s, a: s + a, 2, 2, Bounded(-1.0, 1.0, shape=(2,)),
        ...                    cost=LastStateMSECost(), horizon=3)
        >>> planner = CEMPlanner(env, planning_horizon=3, optim_steps=2, num_candidates=16,
        ...                      top_k=4)
        >>> td = TensorDict({"observation": torch.zeros(2), "desired_goal": torch.ones(2),
        ...                  "step_count": torch.zeros(1, dtype=torch.int64)}, [])
        >>> planner(td)["action"].shape
        torch.Size([2])
    """

    def __init__(
        self,
        model: Any,
        observation_dim: int,
        goal_dim: int,
        action_spec: Bounded,
        *,
        reward: Callable[[Tensor, Tensor], Tensor] | None = None,
        cost: Callable[[Tensor, Tensor], Tensor] | None = None,
        horizon: int | None = None,
        observation_key: str = "observation",
        goal_key: str = "desired_goal",
        batch_size: Sequence[int] | torch.Size | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        if (reward is None) == (cost is None):
            raise ValueError("GoalModelEnv needs exactly one of reward= and cost=")
        if cost is not None and (horizon is None or horizon < 1):
            raise ValueError("cost= is paid at the planning horizon: pass horizon= (>= 1)")
        from tensordict.nn import TensorDictModule

        step = _GoalWorldStep(
            as_step_model(model),
            None if reward is None else as_tensor_callable(reward),
            None if cost is None else as_tensor_callable(cost),
            int(horizon or 0),
        )
        world = TensorDictModule(
            step,
            in_keys=[observation_key, goal_key, "step_count", "action"],
            out_keys=[observation_key, goal_key, "step_count", "reward"],
        )
        super().__init__(world, device=device, batch_size=batch_size)
        self.observation_key, self.goal_key = observation_key, goal_key
        self.observation_spec = Composite(
            {
                observation_key: Unbounded((observation_dim,)),
                goal_key: Unbounded((goal_dim,)),
                "step_count": Unbounded((1,), dtype=torch.int64),
            }
        )
        self.state_spec = self.observation_spec.clone()
        self.action_spec = action_spec
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        if tensordict is None:
            raise ValueError(
                "GoalModelEnv plans from given states: reset it with a TensorDict holding the "
                "observation and the goal"
            )
        out = tensordict.select(self.observation_key, self.goal_key).clone()
        out.set("step_count", torch.zeros(*out.batch_size, 1, dtype=torch.int64))
        return out

    def _set_seed(self, seed: int | None) -> None:
        torch.manual_seed(seed)
