"""MBOLD's planner factory: CEM through a prediction model, scored by a cost."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from torch import nn

from torchrl_goalplan.planners import MBOLD_INIT_STD, GoalConditionedCEMPlanner
from torchrl_goalplan.recipes.mbold.config import CEMConfig

__all__ = ["make_cem_planner"]


def make_cem_planner(
    predictor: nn.Module,
    cost: Any,
    env: Any,
    cfg: CEMConfig,
    *,
    init_std: Sequence[float] | None = None,
    **kwargs: Any,
) -> GoalConditionedCEMPlanner:
    """MBOLD's CEM planner through ``predictor``, scored by ``cost``, sized by ``cfg``.

    Args:
        predictor: the action-conditioned prediction model.
        cost: the planner's cost (learned distance, state MSE, ...).
        env: the batched env (its specs).
        cfg: the config's CEM section (candidates, iterations, elites, horizon, replanning,
            the correlated-noise ``beta``).
        init_std: CEM's initial std, 1 or ``action_dim`` values (``None``: MBOLD's
            :data:`~torchrl_goalplan.planners.MBOLD_INIT_STD` for 4-d actions, else 0.6).
        **kwargs: more :class:`~torchrl_goalplan.planners.GoalConditionedCEMPlanner`
            arguments (keys of image observations, ``autocast_dtype``, ...).

    Returns:
        The planner, a TorchRL policy.
    """
    kwargs.setdefault("beta", cfg.cem_beta)
    if init_std is None:  # MBOLD's std is for the Sawyer's 4-d actions; 0.6 is its xy value
        init_std = MBOLD_INIT_STD if env.action_spec.shape[-1] == len(MBOLD_INIT_STD) else (0.6,)
    kwargs.setdefault("init_std", list(init_std) if len(init_std) > 1 else float(init_std[0]))
    return GoalConditionedCEMPlanner(
        predictor,
        cost,
        env=env,
        num_candidates=cfg.cem_candidates,
        num_iterations=cfg.cem_iterations,
        num_elites=cfg.cem_elites,
        horizon=cfg.cem_horizon,
        replan_every=cfg.cem_replan_every,
        **kwargs,
    )
