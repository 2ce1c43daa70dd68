"""Model-free goal-conditioned policies: Q-shooting, a loss module's actor, uniform actions.

They act in a batched env from a trained loss module alone (no model, no planning horizon)
and serve as the planners' reference points in an evaluation:

* :class:`QShootingPolicy`: ``argmax_a min_i Q_i(s, a, g)`` over uniform candidate actions
  (MBOLD's "Q-function only" baseline);
* :func:`actor_policy`: the actor of a trained loss module (TD3's, GCSL's);
* :func:`random_policy`: uniform actions from the action spec (chance level).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

__all__ = ["QShootingPolicy", "actor_policy", "random_policy"]


class QShootingPolicy:
    """MBOLD's "Q-function only" random shooting (appendix C.3).

    At every step: ``argmax_a min_i Q_i(s, a, g)`` over ``num_actions`` uniform actions. A
    critic that scores several actions per input (``scores_action_candidates``, the image
    critic) gets the ``(B, N, A)`` actions in one call on the ``B`` inputs, each encoded once.

    Args:
        loss: the trained :class:`~torchrl_goalplan.objectives.GCDistanceLoss`.
        action_spec: the env's action spec (bounds of the uniform actions).
        num_actions: candidates per step.
    """

    #: The observation keys the critics read (the image recipe's subclass: the frames).
    keys: tuple[str, ...] = ("observation", "desired_goal")

    def __init__(self, loss: nn.Module, action_spec: Any, num_actions: int = 100) -> None:
        self.loss = loss
        self.num_actions = num_actions
        a = action_spec.shape[-1]
        self.low = action_spec.space.low.reshape(-1, a)[0]
        self.high = action_spec.space.high.reshape(-1, a)[0]

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        """Writes ``"action"`` for every env of ``td`` (batch ``[B]``)."""
        b, n = td.shape[0], self.num_actions
        u = torch.rand(b, n, self.low.numel(), device=self.low.device)
        actions = self.low + (self.high - self.low) * u  # (B, N, A)
        if getattr(self.loss, "_scores_action_candidates", False):  # each pair encoded once
            cand = td.select(*self.keys).clone(False)
        else:
            cand = td.select(*self.keys).unsqueeze(1).expand(b, n).clone(False)
        cand["action"] = actions
        best = self.loss.action_value(cand).argmax(1)  # (B, N) values either way
        td["action"] = actions[torch.arange(b, device=best.device), best]
        return td


def actor_policy(loss: nn.Module) -> Any:
    """The actor of a trained loss module as a TensorDict policy.

    Args:
        loss: a :class:`~torchrl_goalplan.objectives.GCDistanceLoss` (its TD3 actor), or any
            loss with ``actor_network`` and ``actor_network_params`` (e.g. GCSL's).

    Returns:
        ``policy(td) -> td`` with ``"action"`` written.
    """
    actor, params = loss.actor_network, loss.actor_network_params

    def policy(td: TensorDictBase) -> TensorDictBase:
        with params.to_module(actor):
            return actor(td)

    return policy


def random_policy(action_spec: Any) -> Any:
    """Uniform random actions from ``action_spec``: the chance level of the test goals.

    Args:
        action_spec: the (batched) env's action spec.

    Returns:
        ``policy(td) -> td`` with ``"action"`` written.
    """

    def policy(td: TensorDictBase) -> TensorDictBase:
        td["action"] = action_spec.rand()
        return td

    return policy
