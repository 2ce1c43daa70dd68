r"""Goal-conditioned trajectory chunks with hindsight goals, for TAP's goal-reaching mode.

TAP (Jiang et al. 2022, "Efficient Planning in a Compact Latent Action Space",
https://arxiv.org/abs/2208.10291) plans on goal-reaching tasks (AntMaze) by appending the goal to
the state and scoring plans by the return of the task's sparse reward. Offline data have no goal
of their own here, so every chunk gets a *hindsight* goal: an achieved goal of the same episode,
drawn by one of our goal strategies (:mod:`~torchrl_goalplan.data.relabel.strategies`) from the
chunk's first step, and the rewards and returns-to-go of the chunk are recomputed for that goal:

.. math::

    r_t = \mathbb{1}\big[\lVert g^{a}_{t+1} - g \rVert \le \epsilon\big], \qquad
    R_t = \gamma^{h(t) - t} \ \text{(first hit, default)} \quad \text{or} \quad
    R_t = \sum_{k=t}^{T_e} \gamma^{k-t} r_k \ \text{(cumulative)},

where ``g^a_{t+1}`` is the achieved goal after transition ``t`` (``("next", "achieved_goal")``),
``epsilon`` the task's success threshold (:func:`~torchrl_goalplan.envs.success_fn`'s),
``h(t)`` the first success at or after ``t`` (reaching the goal ends the episode, as in GCSL /
WGCSL), and the cumulative return runs to the end ``T_e`` of the episode (the data's episodes
run on after the goal is reached, as the simulator's do). The state token of every step is
``observation`` concatenated with ``g``.

:class:`GoalChunkSampler` does this for batches, vectorised (one gather of the episode's
remaining achieved goals per chunk, a reversed cumulative sum for the returns); it also samples
single relabelled transitions with the same goal distribution for a GCBC baseline on the same
data.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from torchrl_goalplan._sampling import draw
from torchrl_goalplan.data.relabel.strategies import EpisodeBounds, GoalStrategy

__all__ = ["GoalChunkSampler", "first_hit_returns_to_go", "relabelled_returns_to_go"]


def _next(key: NestedKey) -> tuple:
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


def first_hit_returns_to_go(
    reward: torch.Tensor, valid: torch.Tensor, discount: float
) -> torch.Tensor:
    """Returns-to-go of episodes that end at the first success: ``R_u = gamma^(h(u) - u)``.

    ``h(u)`` is the first step ``k >= u`` with ``r_k = 1`` (``R_u = 0`` when there is none), i.e.
    the return of the 0/1 reward when reaching the goal ends the episode,
    ``R_u = r_u + gamma (1 - r_u) R_{u+1}``, the goal-reaching convention of GCSL / WGCSL
    (``stop_bootstrap_on_success``).

    Args:
        reward: ``(B, W)`` 0/1 rewards of the remaining steps of each row's episode.
        valid: ``(B, W)`` bool, ``False`` past the episode's end.
        discount: ``gamma`` in ``[0, 1]``.

    Returns:
        ``(B, W)`` float64 returns-to-go (0 on invalid steps).

    Examples:
        >>> r = torch.tensor([[0.0, 0.0, 1.0, 0.0, 1.0]])
        >>> first_hit_returns_to_go(r, torch.ones(1, 5, dtype=torch.bool), 0.5)
        tensor([[0.2500, 0.5000, 1.0000, 0.5000, 1.0000]], dtype=torch.float64)
    """
    if not 0.0 <= discount <= 1.0:
        raise ValueError(f"discount must be in [0, 1], got {discount}")
    w = reward.shape[-1]
    steps = torch.arange(w, device=reward.device).expand_as(reward)
    hit = (reward > 0) & valid
    big = torch.full_like(steps, w + 1)
    nxt = torch.where(hit, steps, big).flip(-1).cummin(-1).values.flip(-1)  # h(u)
    ret = (
        torch.tensor(discount, dtype=torch.float64, device=reward.device) ** (nxt - steps).double()
    )
    return torch.where((nxt <= w) & valid, ret, torch.zeros_like(ret))


def relabelled_returns_to_go(
    reward: torch.Tensor, valid: torch.Tensor, discount: float
) -> torch.Tensor:
    """Discounted returns-to-go ``R_u = sum_{k >= u} gamma^(k - u) r_k`` along the last dim.

    Args:
        reward: ``(B, W)`` rewards of the remaining steps of each row's episode.
        valid: ``(B, W)`` bool, ``False`` past the episode's end (those rewards are ignored).
        discount: ``gamma`` in ``[0, 1]``.

    Returns:
        ``(B, W)`` float64 returns-to-go (0 on invalid steps).

    Examples:
        >>> r = torch.tensor([[0.0, 1.0, 1.0, 5.0]])
        >>> relabelled_returns_to_go(r, torch.tensor([[True, True, True, False]]), 0.5)
        tensor([[0.7500, 1.5000, 1.0000, 0.0000]], dtype=torch.float64)
    """
    if not 0.0 <= discount <= 1.0:
        raise ValueError(f"discount must be in [0, 1], got {discount}")
    r = torch.where(valid, reward, torch.zeros_like(reward)).double()
    w = r.shape[-1]
    if discount == 0.0:
        return r
    # R_u = (sum_{k>=u} gamma^k r_k) / gamma^u, in float64 (gamma^W stays representable)
    powers = torch.tensor(discount, dtype=torch.float64, device=r.device) ** torch.arange(
        w, dtype=torch.float64, device=r.device
    )
    tail = (r * powers).flip(-1).cumsum(-1).flip(-1)
    return torch.where(valid, tail / powers, torch.zeros_like(tail))


class GoalChunkSampler:
    """Samples ``[B, T]`` chunks with one hindsight goal each, rewards and returns relabelled.

    A chunk starts at any transition ``s`` whose episode has at least ``horizon - 1`` more
    transitions; its goal is drawn by ``strategy`` for transition ``s`` (e.g.
    :class:`~torchrl_goalplan.data.FutureUniformGoals`: a uniformly drawn achieved goal of
    ``s_{s+1} .. s_{T_e}``), so it always lies in the chunk's own episode, at or after the chunk's
    first step. Rewards are the task's 0/1 success of the next achieved goal; returns-to-go are
    discounted to the episode's end (see the module docstring).

    Args:
        data: flat transitions, batch size ``[N]``, stored episode by episode, with
            ``observation_key``, ``achieved_goal_key``, ``("next", achieved_goal_key)``,
            ``action_key`` and an episode index (or done flags) for
            :meth:`~torchrl_goalplan.data.EpisodeBounds.from_data`.
        horizon: chunk length ``T`` (TAP AntMaze: 16).
        strategy: goal strategy with ``same_episode = True`` (hindsight).

    Keyword Args:
        success_threshold: ``epsilon``, the distance at which the goal counts as reached
            (:class:`~torchrl_goalplan.envs.TaskSpec`'s ``success_threshold``; PointMaze 0.45).
        discount: ``gamma`` of the returns-to-go (TAP AntMaze: 0.998).
        return_mode: ``"first_hit"`` (default): reaching the goal ends the episode, so
            ``R_t = gamma^(h - t)`` with ``h`` the first success at or after ``t``
            (:func:`first_hit_returns_to_go`); ``"cumulative"``: every visit of the goal counts,
            ``R_t = sum_k gamma^(k - t) r_k`` to the episode's end
            (:func:`relabelled_returns_to_go`). Rewards are the same 0/1 successes in both.
        max_return_steps: cap on the steps summed into a return (``None``: to the episode's
            end); bounds the memory of one batch at ``B x max_return_steps``.
        observation_key: the observation.
        achieved_goal_key: the achieved goal.
        action_key: the action.
        episode_key: the episode index (``None``: use done flags).
        concat_goal: write ``observation`` as ``observation ++ goal`` (TAP's state token);
            otherwise the goal is only under ``"goal"``.
        generator: torch generator for the chunk starts and the goals.

    Raises:
        ValueError: ``horizon < 1``, no episode with ``horizon`` transitions, a non-hindsight
            strategy, a bad threshold or discount, or a missing key.

    Examples:
        >>> from torchrl_goalplan.data import FutureUniformGoals
        >>> ag = torch.arange(10.0)[:, None].expand(10, 2)
        >>> data = TensorDict({"observation": ag.clone(), "achieved_goal": ag.clone(),
        ...     "action": torch.zeros(10, 2), "episode": torch.zeros(10, dtype=torch.long),
        ...     "next": {"achieved_goal": ag + 1}}, [10])
        >>> sampler = GoalChunkSampler(data, 4, FutureUniformGoals(), success_threshold=0.1,
        ...                            discount=0.9, return_mode="cumulative")
        >>> chunk = sampler.sample(3)
        >>> chunk.batch_size, chunk["observation"].shape
        (torch.Size([3, 4]), torch.Size([3, 4, 4]))
        >>> # goal = achieved goal after transition j: reward 1 there, R_t = 0.9 ** (j - t) before
        >>> j, t = chunk["goal_step"][:, 0], chunk["step"]
        >>> expected = torch.where(t <= j[:, None], 0.9 ** (j[:, None] - t).float(), 0.0)
        >>> torch.allclose(chunk["return_to_go"][..., 0], expected)
        True
    """

    def __init__(
        self,
        data: TensorDictBase,
        horizon: int,
        strategy: GoalStrategy,
        *,
        success_threshold: float,
        discount: float = 0.998,
        return_mode: str = "first_hit",
        max_return_steps: int | None = None,
        observation_key: NestedKey = "observation",
        achieved_goal_key: NestedKey = "achieved_goal",
        action_key: NestedKey = "action",
        episode_key: NestedKey | None = "episode",
        concat_goal: bool = True,
        generator: torch.Generator | None = None,
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if not getattr(strategy, "same_episode", False):
            raise ValueError(
                f"{type(strategy).__name__} draws goals outside the episode; chunk returns need a "
                "hindsight (same-episode) strategy"
            )
        if not success_threshold > 0:
            raise ValueError(f"success_threshold must be > 0, got {success_threshold}")
        if not 0.0 <= discount <= 1.0:
            raise ValueError(f"discount must be in [0, 1], got {discount}")
        if return_mode not in ("first_hit", "cumulative"):
            raise ValueError(
                f"return_mode must be 'first_hit' or 'cumulative', got {return_mode!r}"
            )
        if max_return_steps is not None and max_return_steps < horizon:
            raise ValueError(f"max_return_steps={max_return_steps} < horizon={horizon}")
        if data.ndim != 1:
            raise ValueError(f"data must be flat (batch size [N]), got {data.batch_size}")
        for key in (observation_key, achieved_goal_key, _next(achieved_goal_key), action_key):
            if data.get(key, None) is None:
                raise ValueError(
                    f"data has no {key!r}; keys are {sorted(map(str, data.keys(True, True)))}"
                )
        self.bounds = EpisodeBounds.from_data(data, episode_key=episode_key)
        n = data.shape[0]
        idx = torch.arange(n, device=self.bounds.end.device)
        self.starts = idx[idx + horizon - 1 <= self.bounds.end]
        if self.starts.numel() == 0:
            longest = int((self.bounds.end - self.bounds.start).max()) + 1
            raise ValueError(
                f"no episode has {horizon} transitions (the longest has {longest}); use a "
                "shorter horizon or longer episodes"
            )
        self.strategy = strategy
        strategy.prepare(data, self.bounds)
        self.horizon = int(horizon)
        self.success_threshold = float(success_threshold)
        self.discount = float(discount)
        self.return_mode = return_mode
        longest = int((self.bounds.end - self.bounds.start).max()) + 1
        self.window = longest if max_return_steps is None else min(longest, max_return_steps)
        self.observation = data.get(observation_key).float()
        self.achieved_goal = data.get(achieved_goal_key).float()
        self.next_achieved_goal = data.get(_next(achieved_goal_key)).float()
        self.action = data.get(action_key).float()
        self.concat_goal = concat_goal
        self.generator = generator

    @property
    def goal_dim(self) -> int:
        """Size of the goal."""
        return self.achieved_goal.shape[-1]

    def _goals(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Goal ``(B, G)`` and the index of the transition after which it is achieved."""
        j, from_next = self.strategy.sample(idx, self.bounds, self.generator)
        goal = torch.where(from_next[:, None], self.next_achieved_goal[j], self.achieved_goal[j])
        # s_j is reached after transition j - 1; ("next", ag)[j] after transition j
        return goal, torch.where(from_next, j, j - 1)

    def sample(self, batch_size: int) -> TensorDict:
        """Samples ``batch_size`` relabelled chunks.

        Args:
            batch_size: ``B``.

        Returns:
            TensorDict ``[B, T]``: ``"observation"`` (``obs ++ goal`` with ``concat_goal``),
            ``"goal"``, ``"action"``, ``("next", "reward")`` (0/1), ``"return_to_go"``
            (float32), ``"step"`` (flat transition index, int64) and ``"goal_step"`` (the
            transition after which the goal was achieved in the data, repeated along ``T``).
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        starts = self.starts
        pick = draw(
            torch.randint,
            0,
            starts.numel(),
            (batch_size,),
            generator=self.generator,
            device=starts.device,
        )
        s = starts[pick]
        goal, goal_step = self._goals(s)
        w = self.window
        k = s[:, None] + torch.arange(w, device=s.device)  # (B, W) transitions s .. s + W - 1
        end = self.bounds.end[s][:, None]
        valid = k <= end
        k = torch.minimum(k, end)
        dist = (self.next_achieved_goal[k] - goal[:, None]).norm(dim=-1)  # (B, W)
        reward = (dist <= self.success_threshold).float()
        returns = (
            first_hit_returns_to_go if self.return_mode == "first_hit" else relabelled_returns_to_go
        )
        rtg = returns(reward, valid, self.discount)
        t = self.horizon
        idx = k[:, :t]
        goal_t = goal[:, None].expand(-1, t, -1)
        obs = self.observation[idx]
        if self.concat_goal:
            obs = torch.cat([obs, goal_t], dim=-1)
        return TensorDict(
            {
                "observation": obs,
                "goal": goal_t,
                "action": self.action[idx],
                ("next", "reward"): reward[:, :t, None],
                "return_to_go": rtg[:, :t, None].float(),
                "step": idx,
                "goal_step": goal_step[:, None].expand(-1, t),
            },
            batch_size=[batch_size, t],
        )

    def sample_transitions(
        self, batch_size: int, goal_key: NestedKey = "desired_goal"
    ) -> TensorDict:
        """Single relabelled transitions with the same goal strategy (a GCBC batch).

        Any transition can be drawn (not only chunk starts); its goal is drawn by the strategy
        for that transition.

        Args:
            batch_size: ``B``.
            goal_key: where the goal is written (GCSLLoss reads ``"desired_goal"``).

        Returns:
            TensorDict ``[B]``: ``"observation"`` (without the goal), ``goal_key``,
            ``"action"``, ``("next", "reward")`` (0/1 success of the next achieved goal) and
            ``("goal_info", "offset")`` (steps to the goal, ``>= 0``).
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        n = self.observation.shape[0]
        idx = draw(
            torch.randint,
            0,
            n,
            (batch_size,),
            generator=self.generator,
            device=self.observation.device,
        )
        goal, goal_step = self._goals(idx)
        dist = (self.next_achieved_goal[idx] - goal).norm(dim=-1, keepdim=True)
        return TensorDict(
            {
                "observation": self.observation[idx],
                goal_key: goal,
                "action": self.action[idx],
                ("next", "reward"): (dist <= self.success_threshold).float(),
                ("goal_info", "offset"): (goal_step - idx + 1).clamp_min(0)[:, None],
            },
            batch_size=[batch_size],
        )
