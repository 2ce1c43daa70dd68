"""MBOLD's planner factory: CEM through a prediction model, scored by a cost."""

from __future__ import annotations

from typing import Any

from torch import nn

from torchrl_goalplan.planners import MBOLD_INIT_STD, GoalConditionedCEMPlanner

__all__ = ["make_cem_planner"]


def make_cem_planner(predictor: nn.Module, cost: Any, env: Any, cfg: Any, **kwargs: Any) -> Any:
    """MBOLD's CEM planner through ``predictor``, scored by ``cost``, sized by ``cfg``.

    Args:
        predictor: the action-conditioned prediction model.
        cost: the planner's cost (learned distance, state MSE, ...).
        env: the batched env (its specs).
        cfg: any object with ``cem_candidates``, ``cem_iterations``, ``cem_elites``,
            ``cem_horizon``, ``cem_replan_every`` (and optionally ``cem_beta``,
            ``cem_warm_start``), as :class:`MBOLDConfig`.
        **kwargs: more :class:`~torchrl_goalplan.planners.GoalConditionedCEMPlanner`
            arguments (keys of image observations, ``autocast_dtype``, ...).

    Returns:
        The planner, a TorchRL policy.
    """
    for name, key in (("cem_beta", "beta"), ("cem_warm_start", "warm_start")):
        if hasattr(cfg, name):
            kwargs.setdefault(key, getattr(cfg, name))
    init_std = getattr(cfg, "cem_init_std", None)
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
