"""Model-free goal-conditioned policies: Q-shooting, a loss module's actor, uniform actions.

They act in a batched env from a trained loss module alone (no model, no planning horizon)
and serve as the planners' reference points in an evaluation. Each is a TensorDict module
(:class:`~tensordict.nn.TensorDictModuleBase`, with ``in_keys`` and ``out_keys``), so that it
composes as the package's other policies do, e.g. inside a
:class:`~torchrl_goalplan.planners.WaypointPlanner`:

* :class:`QShootingPolicy`: ``argmax_a min_i Q_i(s, a, g)`` over uniform candidate actions
  (MBOLD's "Q-function only" baseline);
* :func:`actor_policy`: the actor of a trained loss module (TD3's, GCSL's);
* :func:`random_policy`: uniform actions from the action spec (chance level).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = ["QShootingPolicy", "actor_policy", "random_policy"]


class QShootingPolicy(TensorDictModuleBase):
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
        super().__init__()
        self.in_keys, self.out_keys = list(self.keys), ["action"]
        self.loss = loss
        self.num_actions = num_actions
        a = action_spec.shape[-1]
        self.low = action_spec.space.low.reshape(-1, a)[0]
        self.high = action_spec.space.high.reshape(-1, a)[0]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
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


class _LossActor(TensorDictModuleBase):
    """A loss module's actor run with the loss's parameters (see :func:`actor_policy`)."""

    def __init__(self, loss: nn.Module) -> None:
        super().__init__()
        self.actor = loss.actor_network
        self.in_keys, self.out_keys = list(self.actor.in_keys), list(self.actor.out_keys)
        self._loss = [loss]  # not a submodule: the loss owns the parameters

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """The actor's outputs written into ``td``."""
        with self._loss[0].actor_network_params.to_module(self.actor):
            return self.actor(td)


class _RandomActions(TensorDictModuleBase):
    """Uniform actions from a spec (see :func:`random_policy`)."""

    def __init__(self, action_spec: Any) -> None:
        super().__init__()
        self.action_spec = action_spec
        self.in_keys, self.out_keys = [], ["action"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """``td`` with ``"action"`` drawn from the spec."""
        td["action"] = self.action_spec.rand()
        return td


def actor_policy(loss: nn.Module) -> TensorDictModuleBase:
    """The actor of a trained loss module as a TensorDict policy.

    TorchRL's losses hold the actor's parameters apart from the actor (``actor_network_params``,
    a functional copy); the policy runs the actor with them, so it acts with what the loss
    trained, and follows later updates.

    Args:
        loss: a :class:`~torchrl_goalplan.objectives.GCDistanceLoss` (its TD3 actor), or any
            loss with ``actor_network`` and ``actor_network_params`` (e.g. GCSL's).

    Returns:
        A TensorDict module (the actor's ``in_keys`` and ``out_keys``) writing ``"action"``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.modules import GCActor
        >>> from torchrl_goalplan.objectives import GCSLLoss
        >>> policy = actor_policy(GCSLLoss(GCActor(4, 2, 2, num_cells=(8,))))
        >>> td = TensorDict(observation=torch.zeros(3, 4), desired_goal=torch.zeros(3, 2),
        ...                 batch_size=[3])
        >>> policy(td)["action"].shape, policy.in_keys
        (torch.Size([3, 2]), ['observation', 'desired_goal'])
    """
    return _LossActor(loss)


def random_policy(action_spec: Any) -> TensorDictModuleBase:
    """Uniform random actions from ``action_spec``: the chance level of the test goals.

    Args:
        action_spec: the (batched) env's action spec.

    Returns:
        A TensorDict module (no in-keys) writing ``"action"``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> policy = random_policy(Bounded(-1, 1, shape=(3, 2)))
        >>> policy(TensorDict(batch_size=[3]))["action"].shape
        torch.Size([3, 2])
    """
    return _RandomActions(action_spec)
