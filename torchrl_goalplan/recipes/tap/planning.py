"""TAP's planners: latent beam search on standardised states, scored by returns."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_goalplan.planners.latent_beam import DiscountedReturnScore, LatentBeamPlanner
from torchrl_goalplan.recipes.tap.data import standardizer

__all__ = ["NormalizedPlanner", "make_tap_planner", "return_score", "tap_beam_planner"]


class NormalizedPlanner(TensorDictModuleBase):
    """A latent planner as a TorchRL policy on raw observations (and goals).

    Standardises ``"observation"`` (and, with ``goal_key``, the goal) with the dataset
    statistics, plans (a goal-conditioned planner appends the goal to the observation), and
    writes the first planned action, de-standardised and clipped to ``[low, high]``.

    Args:
        planner: a :class:`~torchrl_goalplan.planners.latent_beam.LatentBeamPlanner` (built with
            a ``goal_key`` when this one has one).
        stats: the standardisation statistics (``obs_mean`` ... ``act_std``; ``goal_mean`` and
            ``goal_std`` with ``goal_key``).
        low: lower action bound.
        high: upper action bound.
        goal_key: the goal's key (``None``: a reward task, no goal).
        replan_every: actions executed per plan. ``1`` (default, TAP's) plans at every call;
            ``k > 1`` plans at every ``k``-th call and executes the plan's next actions in
            between (open loop, for long episodes where a beam search per step is too dear).
            The envs must then come in the same order at every call (one synchronous batch,
            as the ``tap-goal`` recipe's evaluation steps them); an
            ``"is_init"`` entry that is true anywhere (a reset) or :meth:`reset` starts new
            plans.
    """

    def __init__(
        self,
        planner: Any,
        stats: dict[str, torch.Tensor],
        low: torch.Tensor | float,
        high: torch.Tensor | float,
        goal_key: str | None = None,
        replan_every: int = 1,
    ) -> None:
        super().__init__()
        if replan_every < 1:
            raise ValueError(f"replan_every must be >= 1, got {replan_every}")
        self.planner = planner
        self.stats = stats
        self.observation_norm = standardizer(stats, "obs")
        self.action_norm = standardizer(stats, "act")
        self.goal_norm = standardizer(stats, "goal") if goal_key is not None else None
        self.low, self.high = low, high
        self.goal_key = goal_key
        self.replan_every = int(replan_every)
        self.in_keys = ["observation"] + ([goal_key] if goal_key is not None else [])
        self.out_keys = ["action"]
        self.reset()

    def reset(self) -> None:
        """Forget the current plans (the next call plans again)."""
        self._plan: torch.Tensor | None = None
        self._age = 0  # actions of the current plan executed
        self._calls = 0  # calls since the reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Plans for every env of ``tensordict`` (or executes the current plans' next actions).

        Raises:
            ValueError: with ``replan_every > 1``, if the batch changed size within a plan.
        """
        obs = tensordict["observation"]
        replan = self._plan is None or self._age >= self.replan_every
        if not replan:  # a reset env (TorchRL's InitTracker) replans at once
            fresh = tensordict.get("is_init", None)
            replan = fresh is not None and bool(fresh.any())
        if not replan and self._plan.shape[:-2] != obs.shape[:-1]:
            raise ValueError(
                f"replan_every={self.replan_every}: the batch changed from "
                f"{tuple(self._plan.shape[:-2])} to {tuple(obs.shape[:-1])} within a plan"
            )
        if replan:
            obs = self.observation_norm.to(obs.device)(obs)
            goal = None
            if self.goal_norm is not None:
                goal = self.goal_norm.to(obs.device)(tensordict[self.goal_key])
            out = self.planner.plan(obs, goal)
            actions = out["action"].unsqueeze(-2)  # the first action as the planner projects it
            if self.replan_every > 1:  # then the plan's next ones
                rest = out["trajectory", "action"][..., 1 : self.replan_every, :]
                actions = torch.cat([actions, rest], -2)
            actions = self.action_norm.to(actions.device).inverse(actions)
            self._plan = actions.clamp(self.low, self.high)
            self._age = 0
        step = min(self._age, self._plan.shape[-2] - 1)  # a plan shorter than replan_every
        self._age += 1
        self._calls += 1
        tensordict.set("action", self._plan[..., step, :])
        return tensordict


def return_score(discount: float, stats: dict[str, torch.Tensor]) -> Any:
    """TAP's plan score: the discounted predicted rewards plus the predicted return-to-go.

    Args:
        discount: the planning discount.
        stats: the standardisation statistics (``rew_*`` and ``rtg_*`` de-standardise).

    Returns:
        A :class:`~torchrl_goalplan.planners.latent_beam.DiscountedReturnScore`.
    """
    return DiscountedReturnScore(
        discount,
        reward_loc=float(stats["rew_mean"]),
        reward_scale=float(stats["rew_std"]),
        return_loc=float(stats["rtg_mean"]),
        return_scale=float(stats["rtg_std"]),
    )


def tap_beam_planner(
    method: str, vqvae: Any, prior: Any, cfg: Any, score_fn: Any, **kwargs: Any
) -> Any:
    """The latent beam-search planner of one TAP method (on standardised inputs).

    Args:
        method: ``TAP`` (or any other name: the default planner), ``TAP-prior-shooting``,
            ``TAP-uniform`` (no prior) or ``TAP-no-OOD`` (probability threshold
            ``cfg.no_ood_threshold``).
        vqvae: the trained trajectory VQ-VAE.
        prior: its latent prior.
        cfg: any object with the planner fields of :class:`TAPConfig` (``plan_horizon``,
            ``beam_width``, ``expansion``, ``discount``, ``prob_threshold``, ``prob_weight``
            and, for ``TAP-no-OOD``, ``no_ood_threshold``).
        score_fn: the plan score (:func:`return_score` for reward tasks).
        **kwargs: more :class:`~torchrl_goalplan.planners.latent_beam.LatentBeamPlanner`
            arguments (``goal_key``, ``autocast_dtype``, ...).

    Returns:
        The planner.
    """
    kw: dict[str, Any] = dict(
        horizon=cfg.plan_horizon,
        beam_width=cfg.beam_width,
        expansion=cfg.expansion,
        discount=cfg.discount,
        prob_threshold=cfg.prob_threshold,
        prob_weight=cfg.prob_weight,
        score_fn=score_fn,
        **kwargs,
    )
    if method == "TAP-prior-shooting":
        kw["mode"] = "prior_shooting"
    elif method == "TAP-uniform":
        kw["mode"] = "uniform"
    elif method == "TAP-no-OOD":
        kw["prob_threshold"] = cfg.no_ood_threshold
    return LatentBeamPlanner(vqvae, None if method == "TAP-uniform" else prior, **kw)


def make_tap_planner(
    method: str,
    vqvae: Any,
    prior: Any,
    stats: dict[str, torch.Tensor],
    cfg: Any,
    low: torch.Tensor,
    high: torch.Tensor,
    autocast_dtype: torch.dtype | None = None,
) -> NormalizedPlanner:
    """:func:`tap_beam_planner` with :func:`return_score`, as a policy on raw observations.

    Args:
        method: see :func:`tap_beam_planner`.
        vqvae: the trained trajectory VQ-VAE.
        prior: its latent prior.
        stats: the standardisation statistics of the tokens.
        cfg: see :func:`tap_beam_planner`.
        low: lower action bound.
        high: upper action bound.
        autocast_dtype: plan under autocast in this dtype (``None``: off).

    Returns:
        The planner policy.
    """
    score = return_score(cfg.discount, stats)
    planner = tap_beam_planner(method, vqvae, prior, cfg, score, autocast_dtype=autocast_dtype)
    return NormalizedPlanner(planner, stats, low, high)
