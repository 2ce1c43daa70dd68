"""MBOLD's reference update steps through the loss modules (the fused ones: ``recipes.fused``)."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_goalplan.recipes.fused import distance_step

__all__ = ["distance_update", "prediction_update"]


def distance_update(
    loss: nn.Module,
    updater: Any,
    optimizers: dict[str, torch.optim.Optimizer],
    batch: TensorDictBase,
    *,
    update_actor: bool,
) -> dict[str, torch.Tensor]:
    """One reference CQL-TD3 step of MBOLD's distance through the loss module, then the targets.

    Args:
        loss: the :class:`~torchrl_goalplan.objectives.GCDistanceLoss`.
        updater: its :class:`~torchrl.objectives.SoftUpdate`.
        optimizers: ``{"critic", "actor", "alpha"}`` (more are ignored).
        batch: a relabelled batch.
        update_actor: include the actor (TD3's delayed policy update).

    Returns:
        The four losses, the CQL penalty, alpha and the mean Q of the data actions (detached).
    """
    out = loss(batch)
    distance_step(optimizers, out, update_actor=update_actor)
    updater.step()
    keys = ("loss_actor", "loss_qvalue", "loss_cql", "loss_alpha", "cql_penalty", "alpha")
    metrics = {k: out[k].detach() for k in keys}
    metrics["q_data"] = out["pred_value"].detach().mean()
    return metrics


def prediction_update(
    loss: nn.Module, optimizer: torch.optim.Optimizer, windows: TensorDictBase
) -> dict[str, torch.Tensor]:
    """One step of the multi-step prediction loss (MBOLD Eq. 1) on ``[B, h + 1]`` windows.

    Args:
        loss: the :class:`~torchrl_goalplan.objectives.prediction.MultiStepPredictionLoss`.
        optimizer: the predictor's optimiser.
        windows: the windows.

    Returns:
        ``loss_prediction`` and ``prediction_error_last`` (the error of step ``h``), detached.
    """
    out = loss(windows)
    optimizer.zero_grad(set_to_none=True)
    out["loss_prediction"].backward()
    optimizer.step()
    return {
        "loss_prediction": out["loss_prediction"].detach(),
        "prediction_error_last": out["error_last"].detach(),
    }
