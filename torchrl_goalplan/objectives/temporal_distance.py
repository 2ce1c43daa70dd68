"""Temporal-distance regression: MBOLD's supervised distance baseline (appendix C.2).

Tian et al., "Model-Based Visual Planning with Self-Supervised Functional Distances", ICLR 2021
(https://arxiv.org/abs/2012.15373), appendix C.2 and figure 5: an offline variant of DDL
(Hartikainen et al. 2019) that regresses ``min(t_g - t_i, maxdist)`` (``maxdist = 10``) for
state-goal pairs of the same trajectory, ``t_g`` uniform over the steps after ``t_i``, with an
l2 loss. It estimates random-walk rather than shortest-path distances, which is why MBOLD's
Q-learning distance beats it as a planning cost.

Pairs come from :class:`~torchrl_goalplan.data.GoalRelabelReplayBuffer` with
:class:`~torchrl_goalplan.data.FutureUniformGoals`: its ``("goal_info", "offset")`` is
``t_g - t_i`` (``-1`` for goals from other episodes, which this loss ignores).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

__all__ = ["TemporalDistanceLoss"]


class TemporalDistanceLoss(LossModule):
    r"""l2 regression of the clipped temporal offset between a state and a later goal.

    .. math::

        \mathcal L = \frac{1}{|V|} \sum_{i \in V} \big(d_\theta(s_i, g_i)
            - \min(\Delta_i, \text{maxdist})\big)^2,

    over the pairs ``V`` whose offset ``Delta >= 0`` (same-episode goals; negatives from other
    episodes carry ``-1`` and are masked out).

    Args:
        distance_network: module reading the observation and goal keys and writing the
            ``distance`` key (``(*B, 1)`` or ``(*B,)``); e.g. a
            :class:`~tensordict.nn.TensorDictModule` over an MLP of ``[s, g]``.

    Keyword Args:
        maxdist: clip of the regression target (MBOLD: 10).

    Keys (``set_keys``): ``observation``, ``desired_goal`` (inputs of the network, for the
    error message only: the network declares its own in-keys), ``offset`` (default
    ``("goal_info", "offset")``), ``distance`` (the network's out-key, default ``"distance"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> class PairMLP(torch.nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.net = torch.nn.Linear(5, 1)
        ...     def forward(self, s, g):
        ...         return self.net(torch.cat([s, g], -1))
        >>> net = TensorDictModule(PairMLP(), ["observation", "desired_goal"], ["distance"])
        >>> loss = TemporalDistanceLoss(net, maxdist=10)
        >>> td = TensorDict(observation=torch.randn(6, 3), desired_goal=torch.randn(6, 2),
        ...                 goal_info=TensorDict(offset=torch.tensor([1, 4, 12, -1, 2, 30]),
        ...                                      batch_size=[6]), batch_size=[6])
        >>> out = loss(td)
        >>> out["loss_distance"].backward()
        >>> out["valid_fraction"]
        tensor(0.8333)
        >>> loss.distance(td).shape
        torch.Size([6])
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the loss.

        Attributes:
            observation: the state ``s``.
            desired_goal: the goal ``g``.
            offset: steps from ``s`` to ``g`` (``-1`` for goals from other episodes).
            distance: the network's output.
        """

        observation: NestedKey = "observation"
        desired_goal: NestedKey = "desired_goal"
        offset: NestedKey = ("goal_info", "offset")
        distance: NestedKey = "distance"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    distance_network: TensorDictModule
    distance_network_params: TensorDictParams
    target_distance_network_params: TensorDictParams

    def __init__(self, distance_network: TensorDictModule, *, maxdist: float = 10.0) -> None:
        if maxdist <= 0:
            raise ValueError(f"maxdist must be > 0, got {maxdist}")
        super().__init__()
        self._set_deprecated_ctor_keys()
        self.convert_to_functional(distance_network, "distance_network")
        self.maxdist = float(maxdist)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read by :meth:`forward`."""
        return [*self.distance_network.in_keys, self.tensor_keys.offset]

    def distance(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Predicted distance ``d(s, g)`` (steps), shape ``(*B)``.

        Args:
            tensordict: states and goals, batch shape ``B``.

        Returns:
            ``(*B)`` distances.
        """
        missing = [
            k
            for k in self.distance_network.in_keys
            if k not in tensordict.keys(include_nested=True)
        ]
        if missing:
            raise KeyError(f"the distance network needs {missing}, absent from the tensordict")
        td = tensordict.select(*self.distance_network.in_keys)
        with self.distance_network_params.to_module(self.distance_network):
            out = self.distance_network(td).get(self.tensor_keys.distance)
        if out.dim() == td.batch_dims + 1 and out.shape[-1] == 1:
            out = out.squeeze(-1)
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Computes the loss.

        Args:
            tensordict: pairs with the network's in-keys and the ``offset`` key.

        Returns:
            TensorDict with ``loss_distance`` and detached ``valid_fraction``, ``target_mean``,
            ``pred_mean``.
        """
        offset = tensordict.get(self.tensor_keys.offset, None)
        if offset is None:
            raise KeyError(
                f"missing the offset key {self.tensor_keys.offset!r} (sample with "
                "GoalRelabelReplayBuffer and FutureUniformGoals, or set_keys(offset=...))"
            )
        pred = self.distance(tensordict)
        offset = offset.reshape(pred.shape).to(pred.dtype)
        valid = offset >= 0
        target = offset.clamp(0.0, self.maxdist)
        weight = valid.to(pred.dtype)
        count = weight.sum().clamp_min(1.0)
        loss = ((pred - target).pow(2) * weight).sum() / count
        return TensorDict(
            {
                "loss_distance": loss,
                "valid_fraction": weight.mean().detach(),
                "target_mean": ((target * weight).sum() / count).detach(),
                "pred_mean": ((pred.detach() * weight).sum() / count),
            },
            batch_size=[],
        )
