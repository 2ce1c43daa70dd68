"""GOPlan's intra- and inter-trajectory reanalysis with ensemble-disagreement truncation.

Wang et al., "GOPlan: Goal-conditioned Offline Reinforcement Learning by Planning with Learned
Models", TMLR 2024, https://arxiv.org/abs/2310.20025, section 4.2 ("Intra-trajectory and
Inter-trajectory Reanalysis"), Eq. 4, Algorithm 1 (``Intra_traj`` / ``Inter_traj``) and
figure 3.

From a state of the offline data, an *actor* (GOPlan's planner,
:class:`~torchrl_goalplan.planners.goplan.GOPlanPlanner`, or any ``(observation, goal) ->
action`` policy) imagines a trajectory through the dynamics ensemble toward a goal. At every
imagined step ``k`` the actor picks ``a_k``, the next state is the ensemble's *mean*
prediction (the paper's text and the authors' code; ``transition="random"`` uses a random
member as Algorithm 1 writes), and the step's uncertainty is Eq. 4's disagreement

``U(s_k, a_k) = 1/N sum_i ||M_i(s_k, a_k) - mean_j M_j(s_k, a_k)||_2^2``,

the uncertainty of a trajectory being the maximum over its steps. As in Algorithm 1 the
uncertainty of step ``k`` is tested *before* its success: the imagination stops (truncated) at
the first step whose disagreement exceeds the threshold ``u`` (default 0.1), otherwise at the
first step whose next state achieves the goal, otherwise at the horizon. The six cases of
figure 3:

=====  ==============================================  =========================================
case   imagined trajectory                             stored in the reanalysis buffer
=====  ==============================================  =========================================
a-1    intra: reaches ``phi(s_{t+k})`` in fewer than   the imagined ``s_t, a, ..., s_hat_{j}``
       ``k`` steps, every step's ``U <= u``            (``j < k`` transitions), goal
                                                       ``phi(s_{t+k})``
a-2    intra: does not reach it within ``k - 1``       the original segment ``tau_{t:t+k}`` (``k``
       steps (never uncertain)                         transitions), goal ``phi(s_{t+k})``
a-3    intra: some step has ``U > u`` before reaching  the original segment ``tau_{t:t+k}``, goal
       the goal (truncated there)                      ``phi(s_{t+k})``
b-1    inter: reaches ``phi(s_g)`` (``s_g`` from       the imagined trajectory up to the success,
       another trajectory), every step's ``U <= u``    goal ``phi(s_g)``
b-2    inter: does not reach it within the horizon     the whole imagined trajectory, relabelled
       ``T``, every step's ``U <= u``                  with its final achieved goal
                                                       ``phi(s_hat_T)``
b-3    inter: some step has ``U > u`` before reaching  nothing
       the goal (truncated there)
=====  ==============================================  =========================================

``phi`` is the state-to-goal mapping (``achieved_goal_fn``, by default the reward's
``achieved_goal``). Intra-trajectory goals are hindsight goals: ``phi(s_{t+k})`` with
``s_{t+k}`` from the same trajectory's future, ``k >= 1``; "better than the original" means
reaching the goal in strictly fewer than the ``k`` steps the data took (the authors' code
imagines at most ``k - 1`` steps). Samples whose start already achieves the goal are redrawn
(as in the authors' code).

Everything is vectorised over the ``M`` reanalysed samples: the actor and the ensemble see
``(M, .)`` batches (the planner expands them to ``M * C * H`` rows), with a Python loop over
time steps only. Each step gathers the samples still running (one host sync per step), so
finished samples cost nothing and the loop ends once every sample has finished.

Stored transitions follow this package's layout (see ``docs/conventions.md``):
``observation``, ``achieved_goal``, ``action``, ``desired_goal``, ``("next", observation /
achieved_goal / reward / success / done / terminated / truncated)``, plus ``episode`` (a fresh
id per stored segment), ``step`` and ``("reanalysis", "case")`` (index into :data:`CASES`) and
``("reanalysis", "imagined")``. Rewards are recomputed with the goal reward on the next
observation; ``("next", "truncated")`` marks the end of each stored segment and, with
``terminate_on_success``, ``("next", "terminated")`` the transitions that reach the goal.

Protocols (same as the planner's, see :mod:`torchrl_goalplan.planners.goplan`):

* actor ``(observation (M, D), goal (M, G)) -> action (M, A)``;
* dynamics ensemble with ``predict_all(observation (M, D), action (M, A)) -> (N, M, D)`` (and
  ``dynamics(observation, action) -> (M, D)`` with a random member, for
  ``transition="random"``);
* goal reward ``(next_observation (M, D), goal (M, G)) -> (M,)`` in ``{0, 1}``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_goalplan._sampling import draw
from torchrl_goalplan.planners.common import as_tensor_callable
from torchrl_goalplan.planners.goplan import GOPlanPlanner, as_policy_fn

__all__ = [
    "CASES",
    "SUCCESS",
    "FAILURE",
    "UNCERTAIN",
    "ensemble_disagreement",
    "make_reanalysis_buffer",
    "GOPlanReanalysis",
]

#: Figure 3's cases, in the order of the ``("reanalysis", "case")`` index.
CASES: tuple[str, ...] = ("a-1", "a-2", "a-3", "b-1", "b-2", "b-3")
#: Outcome of an imagined trajectory: reached the goal.
SUCCESS = 0
#: Outcome of an imagined trajectory: horizon exhausted, never uncertain.
FAILURE = 1
#: Outcome of an imagined trajectory: truncated at a step with disagreement above the threshold.
UNCERTAIN = 2


def ensemble_disagreement(predictions: Tensor) -> Tensor:
    """GOPlan's Eq. 4 for one step: mean over members of the squared distance to the mean.

    Args:
        predictions: ``(N, M, D)`` every member's next-state prediction.

    Returns:
        ``(M,)`` disagreement ``1/N sum_i ||p_i - mean_j p_j||^2``.

    Examples:
        >>> p = torch.tensor([[[0.0, 0.0]], [[2.0, 0.0]]])   # N=2 members, M=1, D=2
        >>> ensemble_disagreement(p)
        tensor([1.])
    """
    return (predictions - predictions.mean(0, keepdim=True)).pow(2).sum(-1).mean(0)


def make_reanalysis_buffer(
    capacity: int = 2_000_000, batch_size: int = 512, **kwargs: Any
) -> TensorDictReplayBuffer:
    """A :class:`~torchrl.data.TensorDictReplayBuffer` over a :class:`LazyTensorStorage`.

    GOPlan's reanalysis buffer holds 2M transitions and finetuning samples batches of 512.

    Args:
        capacity: number of transitions stored (FIFO beyond that).
        batch_size: default sampling batch size.
        **kwargs: forwarded to :class:`~torchrl.data.TensorDictReplayBuffer`.

    Returns:
        The empty buffer.

    Examples:
        >>> rb = make_reanalysis_buffer(100, batch_size=4)
        >>> len(rb)
        0
    """
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity), batch_size=batch_size, **kwargs
    )


class GOPlanReanalysis:
    """Intra- and inter-trajectory reanalysis into a reanalysis replay buffer (figure 3).

    Trajectories are a TensorDict of batch size ``[num_traj, T]`` (or a sequence of ``[T]``
    TensorDicts of equal length) with ``observation_key`` ``(D,)``, ``achieved_goal_key``
    ``(G,)`` and ``action_key`` ``(A,)`` per step, and optionally ``("next", observation_key)``
    / ``("next", achieved_goal_key)``: the states are then ``s_0 .. s_T`` (``T + 1`` of them),
    else ``s_0 .. s_{T-1}``. ``desired_goal`` is not read: reanalysis chooses its own goals.

    Args:
        actor: picks the imagined actions, ``(observation (M, D), goal (M, G)) -> (M, A)``:
            the paper's :class:`~torchrl_goalplan.planners.goplan.GOPlanPlanner` (its
            :meth:`~GOPlanPlanner.plan` is used) or a plain policy (cheaper; a TensorDict
            module on ``observation_key``/``goal_key`` -> ``action_key`` works too).
        dynamics: the ensemble; must implement ``predict_all(observation, action) -> (N, M,
            D)``. ``None``: the planner's.
        reward: the 0/1 goal reward ``(next_observation, goal) -> (M,)``. ``None``: the
            planner's.

    Keyword Args:
        achieved_goal_fn: ``phi``, ``(..., D) -> (..., G)``; default ``reward.achieved_goal``
            (as :class:`~torchrl_goalplan.planners.goplan.AchievedGoalThresholdReward` has).
        uncertainty_fn: per-step uncertainty ``(observation (M, D), action (M, A)) -> (M,)``;
            default :func:`ensemble_disagreement` of ``predict_all`` (Eq. 4 in raw units).
            The original code's threshold refers to standardised states: pass e.g. the
            ensemble's own normalised disagreement here.
        uncertainty_threshold: ``u`` (paper and code: 0.1).
        transition: ``"mean"`` (default; the paper's text and code) or ``"random"`` (a random
            member, Algorithm 1).
        inter_horizon: imagined steps of inter-trajectory reanalysis; default ``T`` (the
            trajectories' number of transitions; the code: episode length - 1).
        intra_max_offset: largest hindsight offset ``k`` of intra-trajectory reanalysis (so at
            most ``k - 1`` imagined steps); default ``T`` (uniform over the rest of the
            trajectory, the paper's). Long trajectories (OGBench's 1000 steps) need a cap:
            imagination runs one planner call per step.
        buffer: the reanalysis buffer; default :func:`make_reanalysis_buffer`.
        terminate_on_success: write ``("next", "terminated") = success``.
        max_resample: rounds of redrawing samples whose start already achieves the goal; the
            ones left after that are dropped.
        observation_key, achieved_goal_key, action_key, goal_key: keys read and written.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.planners.goplan import (
        ...     AchievedGoalThresholdReward, FunctionEnsemble)
        >>> ens = FunctionEnsemble([lambda s, a: s + a, lambda s, a: s + a])
        >>> policy = lambda s, g: (g - s).clamp(-1, 1)            # one unit per step
        >>> rea = GOPlanReanalysis(policy, ens, AchievedGoalThresholdReward(threshold=0.1),
        ...                        buffer=make_reanalysis_buffer(100))
        >>> x = torch.arange(5.0).view(1, 5, 1) * 0.5              # data: half a unit per step
        >>> traj = TensorDict({"observation": x, "achieved_goal": x,
        ...     "action": torch.full((1, 5, 1), 0.5),
        ...     "next": {"observation": x + 0.5, "achieved_goal": x + 0.5}}, [1, 5])
        >>> out, stats = rea.intra(traj, torch.tensor([0]), torch.tensor([0]), torch.tensor([4]))
        >>> stats["a-1"], out["next", "observation"].squeeze(-1).tolist()
        (1, [1.0, 2.0])
        >>> len(rea.buffer)
        2
    """

    def __init__(
        self,
        actor: Callable | TensorDictModuleBase,
        dynamics: Any | None = None,
        reward: Callable | None = None,
        *,
        achieved_goal_fn: Callable[[Tensor], Tensor] | None = None,
        uncertainty_fn: Callable[[Tensor, Tensor], Tensor] | None = None,
        uncertainty_threshold: float = 0.1,
        transition: str = "mean",
        inter_horizon: int | None = None,
        intra_max_offset: int | None = None,
        buffer: TensorDictReplayBuffer | None = None,
        terminate_on_success: bool = False,
        max_resample: int = 10,
        observation_key: NestedKey = "observation",
        achieved_goal_key: NestedKey = "achieved_goal",
        action_key: NestedKey = "action",
        goal_key: NestedKey = "desired_goal",
    ) -> None:
        if isinstance(actor, GOPlanPlanner):
            dynamics = actor.dynamics if dynamics is None else dynamics
            reward = actor.reward if reward is None else reward
            self.actor = actor.plan
        else:
            self.actor = as_policy_fn(actor, observation_key, goal_key, action_key)
        if dynamics is None or reward is None:
            raise ValueError("dynamics and reward are required unless actor is a GOPlanPlanner.")
        self.dynamics = as_tensor_callable(dynamics)
        if not hasattr(self.dynamics, "predict_all"):
            raise TypeError(
                "dynamics must implement predict_all(observation, action) -> (N, M, D)."
            )
        self.reward = as_tensor_callable(reward)
        if achieved_goal_fn is None:
            achieved_goal_fn = getattr(self.reward, "achieved_goal", None)
            if achieved_goal_fn is None:
                raise ValueError("achieved_goal_fn is required (the reward has no achieved_goal).")
        self.achieved_goal_fn = achieved_goal_fn
        self.uncertainty_fn = uncertainty_fn
        if transition not in ("mean", "random"):
            raise ValueError(f"transition must be 'mean' or 'random', got {transition!r}.")
        if not uncertainty_threshold >= 0:
            raise ValueError(f"uncertainty_threshold must be >= 0, got {uncertainty_threshold}.")
        self.uncertainty_threshold = float(uncertainty_threshold)
        self.transition = transition
        self.inter_horizon = inter_horizon
        if intra_max_offset is not None and intra_max_offset < 1:
            raise ValueError(f"intra_max_offset must be >= 1, got {intra_max_offset}.")
        self.intra_max_offset = intra_max_offset
        self.buffer = buffer if buffer is not None else make_reanalysis_buffer()
        self.terminate_on_success = terminate_on_success
        self.max_resample = int(max_resample)
        self.observation_key = observation_key
        self.achieved_goal_key = achieved_goal_key
        self.action_key = action_key
        self.goal_key = goal_key
        self._num_segments = 0

    # ------------------------------------------------------------------ data access
    def _arrays(self, trajectories: TensorDictBase | Sequence[TensorDictBase]):
        """``(states (N, S, D), achieved (N, S, G), actions (N, T, A))``."""
        if not isinstance(trajectories, TensorDictBase):
            trajectories = torch.stack(list(trajectories))
        if trajectories.ndim != 2:
            raise ValueError(f"trajectories must have batch size [N, T], got {trajectories.shape}.")
        obs = trajectories.get(self.observation_key)
        ag = trajectories.get(self.achieved_goal_key)
        act = trajectories.get(self.action_key)
        nxt = _next(self.observation_key)
        if nxt in trajectories.keys(True, True):
            obs = torch.cat([obs, trajectories.get(nxt)[:, -1:]], 1)
            ag = torch.cat([ag, trajectories.get(_next(self.achieved_goal_key))[:, -1:]], 1)
        return obs, ag, act

    # ------------------------------------------------------------------ imagination
    def uncertainty(self, observation: Tensor, action: Tensor) -> Tensor:
        """Eq. 4 for one step (or ``uncertainty_fn``): ``(M, D), (M, A) -> (M,)``."""
        if self.uncertainty_fn is not None:
            return self.uncertainty_fn(observation, action)
        return ensemble_disagreement(self.dynamics.predict_all(observation, action))

    def imagine(self, observation: Tensor, goal: Tensor, horizon: Tensor | int) -> TensorDict:
        """Imagines trajectories toward ``goal`` with the actor and the ensemble.

        Row ``m`` runs at most ``horizon[m]`` steps and stops at the first step whose
        disagreement exceeds the threshold (outcome :data:`UNCERTAIN`) or, failing that, whose
        next state achieves the goal (:data:`SUCCESS`); otherwise it ends at the horizon
        (:data:`FAILURE`).

        Args:
            observation: ``(M, D)`` start states.
            goal: ``(M, G)`` goals.
            horizon: ``(M,)`` or scalar maximal number of steps.

        Returns:
            A TensorDict of batch size ``[M]`` with ``"observation"`` ``(M, L + 1, D)``
            (``L <= max(horizon)`` the steps run before every sample finished; the start
            first; a finished sample repeats its last state), ``"action"`` ``(M, L, A)``,
            ``"uncertainty"`` ``(M, L)``, ``"outcome"`` ``(M,)`` and ``"length"`` ``(M,)``: the
            number of valid transitions (up to the success, up to the horizon for a failure,
            before the uncertain step for a truncation).
        """
        m = observation.shape[0]
        device = observation.device
        horizon = torch.as_tensor(horizon, device=device).expand(m).long()
        steps = int(horizon.max()) if m > 0 else 0
        outcome = torch.full((m,), -1, dtype=torch.long, device=device)
        length = horizon.clone()
        s = observation
        states, actions, uncs = [s], [], []
        u = self.uncertainty_threshold
        for k in range(steps):
            running = (outcome < 0) & (k < horizon)
            idx = running.nonzero().squeeze(-1)  # one host sync per step
            if idx.numel() == 0:
                break
            # only the samples still running go through the actor and the ensemble
            s_r, g_r = s[idx], goal[idx]
            a_r = self.actor(s_r, g_r)
            preds = self.dynamics.predict_all(s_r, a_r)  # (N, M_running, D)
            if self.uncertainty_fn is None:
                unc_r = ensemble_disagreement(preds)
            else:
                unc_r = self.uncertainty_fn(s_r, a_r).reshape(-1)
            next_r = preds.mean(0) if self.transition == "mean" else self.dynamics(s_r, a_r)
            bad_r = unc_r > u
            reached_r = ~bad_r & (self.reward(next_r, g_r).reshape(-1) > 0)
            uncertain = torch.zeros_like(running).index_copy(0, idx, bad_r)
            reached = torch.zeros_like(running).index_copy(0, idx, reached_r)
            outcome = torch.where(uncertain, UNCERTAIN, outcome)
            outcome = torch.where(reached, SUCCESS, outcome)
            length = torch.where(uncertain, k, length)
            length = torch.where(reached, k + 1, length)
            s = s.index_copy(0, idx, next_r.to(s.dtype))
            a = a_r.new_zeros(m, a_r.shape[-1]).index_copy(0, idx, a_r)
            unc = unc_r.new_zeros(m).index_copy(0, idx, unc_r)
            states.append(s)
            actions.append(a)
            uncs.append(unc)
        outcome = torch.where(outcome < 0, FAILURE, outcome)
        n_done = len(actions)
        d = observation.shape[-1]
        act = torch.stack(actions, 1) if actions else observation.new_zeros(m, 0, 0)
        return TensorDict(
            {
                "observation": torch.stack(states, 1) if n_done else observation.view(m, 1, d),
                "action": act,
                "uncertainty": torch.stack(uncs, 1) if uncs else observation.new_zeros(m, 0),
                "outcome": outcome,
                "length": torch.minimum(length, torch.full_like(length, n_done)),
            },
            batch_size=[m],
        )

    # ------------------------------------------------------------------ output
    def _transitions(
        self,
        obs: Tensor,
        ag: Tensor,
        act: Tensor,
        goal: Tensor,
        length: Tensor,
        keep: Tensor,
        case: Tensor,
        imagined: Tensor,
    ) -> TensorDict:
        """Flat transitions of the kept rows.

        ``obs`` / ``ag`` are ``(M, L + 1, .)`` padded state sequences, ``act`` ``(M, L, A)``.
        """
        m, steps = act.shape[:2]
        t = torch.arange(steps, device=act.device)
        valid = keep.view(m, 1) & (t.view(1, steps) < length.view(m, 1))
        goal_t = goal.unsqueeze(1).expand(m, steps, goal.shape[-1])
        next_obs = obs[:, 1:]
        reward = self.reward(next_obs.reshape(m * steps, -1), goal_t.reshape(m * steps, -1))
        reward = reward.reshape(m, steps, 1).to(obs.dtype)
        success = reward > 0
        truncated = (t.view(1, steps) == (length.view(m, 1) - 1)).unsqueeze(-1)
        terminated = success if self.terminate_on_success else torch.zeros_like(success)
        episode = self._num_segments + torch.cumsum(keep.long(), 0) - 1
        td = TensorDict(
            {
                self.observation_key: obs[:, :-1],
                self.achieved_goal_key: ag[:, :-1],
                self.action_key: act,
                self.goal_key: goal_t,
                "episode": episode.view(m, 1).expand(m, steps),
                "step": t.view(1, steps).expand(m, steps),
                ("reanalysis", "case"): case.view(m, 1).expand(m, steps),
                ("reanalysis", "imagined"): imagined.view(m, 1).expand(m, steps),
                "next": {
                    self.observation_key: next_obs,
                    self.achieved_goal_key: ag[:, 1:],
                    "reward": reward,
                    "success": success,
                    "terminated": terminated,
                    "truncated": truncated,
                    "done": terminated | truncated,
                },
            },
            batch_size=[m, steps],
        )
        self._num_segments += int(keep.sum())
        return td[valid]

    def _store(self, td: TensorDict) -> None:
        if td.shape[0] > 0:
            self.buffer.extend(td)

    @staticmethod
    def _counts(case: Tensor, keep_cases: Sequence[int]) -> dict[str, int]:
        counts = torch.bincount(case, minlength=len(CASES)).tolist()
        return {CASES[i]: int(counts[i]) for i in keep_cases}

    # ------------------------------------------------------------------ intra-trajectory
    def intra(
        self,
        trajectories: TensorDictBase | Sequence[TensorDictBase],
        traj_index: Tensor,
        start: Tensor,
        offset: Tensor,
        *,
        store: bool = True,
    ) -> tuple[TensorDict, dict[str, int]]:
        """Intra-trajectory reanalysis of given samples (cases a-1, a-2, a-3).

        Sample ``m`` starts at ``s_t`` (``t = start[m]``) of trajectory ``traj_index[m]`` with
        the hindsight goal ``phi(s_{t+k})``, ``k = offset[m] >= 1``.

        Args:
            trajectories: ``[N, T]`` trajectories.
            traj_index: ``(M,)`` trajectory of each sample.
            start: ``(M,)`` start step ``t``.
            offset: ``(M,)`` steps ``k`` to the goal state (``t + k`` must be a state).
            store: extend the buffer with the result.

        Returns:
            ``(transitions, counts)``: the stored transitions (flat, segments contiguous) and
            the number of samples per case.
        """
        states, ags, actions = self._arrays(trajectories)
        traj_index, start, offset = (
            x.to(states.device).long() for x in (traj_index, start, offset)
        )
        if bool((offset < 1).any()) or bool((start + offset >= states.shape[1]).any()):
            raise ValueError("intra needs offset >= 1 and start + offset < number of states.")
        m = traj_index.shape[0]
        goal = ags[traj_index, start + offset]
        img = self.imagine(states[traj_index, start], goal, offset - 1)
        better = img["outcome"] == SUCCESS  # reached within k - 1 < k steps, never uncertain
        case = torch.where(better, 0, torch.where(img["outcome"] == UNCERTAIN, 2, 1))
        # padded original segments s_t .. s_{t+k}
        kmax = int(offset.max())
        steps = torch.arange(kmax + 1, device=states.device)
        idx = (start.view(m, 1) + steps.view(1, -1)).clamp(max=states.shape[1] - 1)
        o_obs, o_ag = states[traj_index.view(m, 1), idx], ags[traj_index.view(m, 1), idx]
        o_act = actions[traj_index.view(m, 1), idx[:, :-1].clamp(max=actions.shape[1] - 1)]
        # imagined, padded to the same length (its length is at most k - 1)
        i_obs = _pad(img["observation"], kmax + 1)
        i_act = _pad(img["action"], kmax, fill=0.0, like=o_act)
        i_ag = self.achieved_goal_fn(i_obs)
        sel = better.view(m, 1, 1)
        td = self._transitions(
            obs=torch.where(sel, i_obs, o_obs),
            ag=torch.where(sel, i_ag.to(o_ag), o_ag),
            act=torch.where(sel, i_act.to(o_act), o_act),
            goal=goal,
            length=torch.where(better, img["length"], offset),
            keep=torch.ones(m, dtype=torch.bool, device=states.device),
            case=case,
            imagined=better,
        )
        if store:
            self._store(td)
        return td, self._counts(case, (0, 1, 2))

    def sample_intra(
        self,
        trajectories: TensorDictBase | Sequence[TensorDictBase],
        num_samples: int,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Draws ``(traj_index, start, offset)``: uniform trajectory, ``t``, then ``k >= 1``.

        Samples whose start already achieves the goal are redrawn (``max_resample`` rounds)
        and dropped if they still do, so fewer than ``num_samples`` may come back.
        """
        states, ags, _ = self._arrays(trajectories)
        n, s = states.shape[:2]
        if s < 2:
            raise ValueError("intra-trajectory reanalysis needs at least two states.")

        def draw_samples(size):  # on the host, whatever the generator's device
            tr = draw(torch.randint, n, (size,), generator=generator, device="cpu")
            t = (draw(torch.rand, size, generator=generator, device="cpu") * (s - 1)).long()
            room = (s - 1 - t).clamp(max=self.intra_max_offset or s)
            k = 1 + (draw(torch.rand, size, generator=generator, device="cpu") * room).long()
            return tr, t, k

        def bad(tr, t, k):
            dev = states.device
            tr, t, k = tr.to(dev), t.to(dev), k.to(dev)
            return (self.reward(states[tr, t], ags[tr, t + k]) > 0).cpu()

        return _rejection(draw_samples, bad, num_samples, self.max_resample)

    # ------------------------------------------------------------------ inter-trajectory
    def inter(
        self,
        trajectories: TensorDictBase | Sequence[TensorDictBase],
        traj_index: Tensor,
        start: Tensor,
        goal: Tensor,
        *,
        store: bool = True,
    ) -> tuple[TensorDict, dict[str, int]]:
        """Inter-trajectory reanalysis of given samples (cases b-1, b-2, b-3).

        Args:
            trajectories: ``[N, T]`` trajectories.
            traj_index: ``(M,)`` trajectory ``tau_1`` of each start state.
            start: ``(M,)`` start step.
            goal: ``(M, G)`` goals, ``phi(s_g)`` of states of other trajectories (see
                :meth:`sample_inter`).
            store: extend the buffer with the result.

        Returns:
            ``(transitions, counts)`` as :meth:`intra`.
        """
        states, _, actions = self._arrays(trajectories)
        traj_index, start = traj_index.to(states.device).long(), start.to(states.device).long()
        goal = goal.to(states)
        m = traj_index.shape[0]
        horizon = self.inter_horizon if self.inter_horizon is not None else actions.shape[1]
        img = self.imagine(states[traj_index, start], goal, horizon)
        outcome, length = img["outcome"], img["length"]
        case = torch.where(outcome == SUCCESS, 3, torch.where(outcome == FAILURE, 4, 5))
        obs = img["observation"]
        # b-2: relabel with the final achieved goal phi(s_hat_T)
        last = obs.gather(1, length.view(m, 1, 1).expand(m, 1, obs.shape[-1])).squeeze(1)
        new_goal = torch.where((outcome == FAILURE).view(m, 1), self.achieved_goal_fn(last), goal)
        td = self._transitions(
            obs=obs,
            ag=self.achieved_goal_fn(obs),
            act=img["action"],
            goal=new_goal,
            length=length,
            keep=outcome != UNCERTAIN,
            case=case,
            imagined=torch.ones(m, dtype=torch.bool, device=states.device),
        )
        if store:
            self._store(td)
        return td, self._counts(case, (3, 4, 5))

    def sample_inter(
        self,
        trajectories: TensorDictBase | Sequence[TensorDictBase],
        num_samples: int,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Draws ``(traj_index, start, goal)`` for inter-trajectory reanalysis.

        The start is a uniform state of a uniform ``tau_1``, the goal ``phi(s_g)`` of a uniform
        state ``s_g`` of another trajectory ``tau_2 != tau_1``. Pairs whose start already
        achieves the goal are redrawn as in :meth:`sample_intra`.
        """
        states, ags, _ = self._arrays(trajectories)
        n, s = states.shape[:2]
        if n < 2:
            raise ValueError("inter-trajectory reanalysis needs at least two trajectories.")

        def draw_samples(size):  # on the host, whatever the generator's device
            tr = draw(torch.randint, n, (size,), generator=generator, device="cpu")
            t = draw(torch.randint, s, (size,), generator=generator, device="cpu")
            tr2 = (tr + draw(torch.randint, 1, n, (size,), generator=generator, device="cpu")) % n
            tg = draw(torch.randint, s, (size,), generator=generator, device="cpu")
            return tr, t, tr2 * s + tg

        def bad(tr, t, flat):
            dev = states.device
            goal = ags.reshape(n * s, -1)[flat.to(dev)]
            return (self.reward(states[tr.to(dev), t.to(dev)], goal) > 0).cpu()

        tr, t, flat = _rejection(draw_samples, bad, num_samples, self.max_resample)
        return tr, t, ags.reshape(n * s, -1)[flat.to(states.device)]

    # ------------------------------------------------------------------ both
    def reanalyse(
        self,
        trajectories: TensorDictBase | Sequence[TensorDictBase],
        num_intra: int,
        num_inter: int,
        generator: torch.Generator | None = None,
    ) -> dict[str, int]:
        """Samples and runs ``num_intra`` intra- and ``num_inter`` inter-trajectory reanalyses.

        One round of GOPlan's finetuning (Algorithm 1, lines 11-18; the paper uses 1000 of
        each per round), results stored in :attr:`buffer`.

        Returns:
            Samples per case (``"a-1"`` ... ``"b-3"``) and ``"stored"``, the transitions added.
        """
        before = len(self.buffer)
        counts: dict[str, int] = {c: 0 for c in CASES}
        if num_intra > 0:
            counts.update(
                self.intra(trajectories, *self.sample_intra(trajectories, num_intra, generator))[1]
            )
        if num_inter > 0:
            counts.update(
                self.inter(trajectories, *self.sample_inter(trajectories, num_inter, generator))[1]
            )
        counts["stored"] = len(self.buffer) - before
        return counts


def _next(key: NestedKey) -> tuple:
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


def _pad(x: Tensor, size: int, fill: float | None = None, like: Tensor | None = None) -> Tensor:
    """Pads dim 1 of ``x`` to ``size`` with its last entry (or ``fill``)."""
    if like is not None and x.numel() == 0:
        return like.new_full((like.shape[0], size, *like.shape[2:]), fill or 0.0)
    n = x.shape[1]
    if n >= size:
        return x[:, :size]
    tail = x[:, -1:] if fill is None else torch.full_like(x[:, -1:], fill)
    return torch.cat([x, tail.expand(x.shape[0], size - n, *x.shape[2:])], 1)


def _rejection(sample, bad, num: int, rounds: int):
    out = list(sample(num))
    rejected = bad(*out)
    for _ in range(rounds):
        if not bool(rejected.any()):
            break
        idx = rejected.nonzero().squeeze(-1)
        new = sample(idx.numel())
        for o, v in zip(out, new, strict=True):
            o[idx] = v
        rejected[idx] = bad(*new)
    keep = ~rejected
    return tuple(o[keep] for o in out)
