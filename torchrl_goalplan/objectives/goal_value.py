"""TD loss of GOPlan's goal-conditioned value function ``V(s, g)`` (Eq. 6).

GOPlan (Wang et al., "GOPlan: Goal-conditioned Offline Reinforcement Learning by Planning with
Learned Models", TMLR 2024, https://arxiv.org/abs/2310.20025, Sec. 4.3) fits ``V(s, g)`` on
relabelled transitions with sparse 0/1 rewards against a slowly updated target network:

    L(theta_v) = E[(V(s, g) - y)^2],   y = r + (1 - r) * gamma * V^-(s', g)

The paper writes ``y = r + gamma * V^-(s', g)``; the original code (``train_value_function``)
stops bootstrapping when the goal is reached, ``y = r + (1 - r) * gamma * V^-(s', g)``, which
is the default here (``stop_bootstrap_on_success=True``). ``done`` flags are not read (as in the
original code: a 50-step episode is truncated, not terminated, and a reached goal ends the
bootstrap through ``r``). Original defaults: ``gamma = 0.98``, Adam lr ``1e-3``, target update
``SoftUpdate(loss, tau=0.005)`` applied every 2 gradient steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictParams
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import _reduce, distance_loss

from torchrl_goalplan.objectives._functional import FunctionalModeMixin

__all__ = ["GoalValueLoss", "one_step_goal_advantage"]


def one_step_goal_advantage(
    value_network: TensorDictModule,
    tensordict: TensorDictBase,
    *,
    goal_key: NestedKey,
    value_key: NestedKey,
    reward_key: NestedKey,
    gamma: float,
    stop_bootstrap_on_success: bool = True,
) -> Tensor:
    """One-step advantage ``A = r + (1 - r) gamma V(s', g) - V(s, g)`` without gradients.

    ``V`` is read at the root of ``tensordict`` and at its ``"next"`` sub-tensordict, with the
    transition's goal copied from the root into the next state's input (the goal does not change
    along a transition). The caller puts the parameters it wants into ``value_network`` (for a
    :class:`~torchrl.objectives.LossModule`, inside ``params.to_module(network)``). Used by the
    advantage weights of the AW-CGAN loss (GOPlan Eq. 7) and of WGCSL.

    Args:
        value_network: ``V(s, g)``, a TensorDictModule writing ``value_key``.
        tensordict: a batch with the value's inputs, ``("next", ...)`` inputs and ``reward_key``.

    Keyword Args:
        goal_key: the goal's key.
        value_key: the value network's output key.
        reward_key: the 0/1 reward key (usually ``("next", "reward")``).
        gamma: discount.
        stop_bootstrap_on_success: ``(1 - r)`` in front of the bootstrap (the original GOPlan
            code); ``False`` gives ``r + gamma V(s', g) - V(s, g)``.

    Returns:
        ``A`` with the value's shape (usually ``(*B, 1)``), detached.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.modules.goal_value import GoalValue
        >>> v = GoalValue(3, 2, num_cells=(8,))
        >>> nxt = {"observation": torch.randn(4, 3), "reward": torch.ones(4, 1)}
        >>> td = TensorDict({"observation": torch.randn(4, 3), "desired_goal": torch.randn(4, 2),
        ...                  "next": nxt}, [4])
        >>> a = one_step_goal_advantage(v, td, goal_key="desired_goal", value_key="state_value",
        ...                             reward_key=("next", "reward"), gamma=0.98)
        >>> torch.allclose(a, 1 - v(td.clone())["state_value"].detach())  # r = 1: no bootstrap
        True
    """
    with torch.no_grad():
        v_keys = value_network.in_keys
        value = value_network(tensordict.select(*v_keys, strict=False).copy()).get(value_key)
        next_td = tensordict["next"].select(*v_keys, strict=False).copy()
        next_td.set(goal_key, tensordict[goal_key])
        next_value = value_network(next_td).get(value_key)
        reward = tensordict[reward_key].to(value.dtype).reshape(value.shape)
        not_done = 1.0 - reward if stop_bootstrap_on_success else 1.0
        return reward + not_done * gamma * next_value - value


class GoalValueLoss(FunctionalModeMixin, LossModule):
    """TD(0) loss of a goal-conditioned state value with a target network (GOPlan Eq. 6).

    The value network (e.g. :class:`~torchrl_goalplan.modules.goal_value.GoalValue`) is called on
    the root of the tensordict for ``V(s, g)`` and on its ``"next"`` sub-tensordict, with the
    transition's goal copied from the root, for ``V^-(s', g)`` (target parameters, no gradient).
    Create the target updater with ``SoftUpdate(loss, tau=0.005)``.

    Args:
        value_network: TensorDictModule writing ``tensor_keys.value`` (``(*B, 1)``).

    Keyword Args:
        gamma: discount (default 0.98, as the original code).
        loss_function: ``"l2"`` (default, as the original code), ``"l1"`` or ``"smooth_l1"``.
        stop_bootstrap_on_success: ``y = r + (1 - r) gamma V'`` (default, original code) if
            ``True``, ``y = r + gamma V'`` (the paper's Eq. 6) if ``False``.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.

    The keys (set with :meth:`set_keys`) are

    * ``value``: output key of the value network, default ``"state_value"``;
    * ``desired_goal``: the transition's goal at the root, copied into ``"next"`` before
      ``V^-(s', g)`` is evaluated (so relabelled goals need only be written at the root),
      default ``"desired_goal"``;
    * ``reward``: default ``("next", "reward")``, 0/1.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_goalplan.modules.goal_value import GoalValue
        >>> loss = GoalValueLoss(GoalValue(4, 2, num_cells=(8,)))
        >>> updater = SoftUpdate(loss, tau=0.005)
        >>> td = TensorDict({
        ...     "observation": torch.randn(5, 4), "desired_goal": torch.randn(5, 2),
        ...     "next": {"observation": torch.randn(5, 4), "reward": torch.ones(5, 1)}}, [5])
        >>> out = loss(td)
        >>> out["loss_value"].shape
        torch.Size([])
        >>> bool((loss.value_target(td) == 1).all())  # r = 1: y = 1 whatever V'
        True
        >>> out["loss_value"].backward(); updater.step()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            value: output key of the value network. Defaults to ``"state_value"``.
            desired_goal: goal of the transition, at the root. Defaults to ``"desired_goal"``.
            reward: sparse 0/1 reward. Defaults to ``("next", "reward")``.
        """

        value: NestedKey = "state_value"
        desired_goal: NestedKey = "desired_goal"
        reward: NestedKey = ("next", "reward")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self,
        value_network: TensorDictModule,
        *,
        gamma: float = 0.98,
        loss_function: str = "l2",
        stop_bootstrap_on_success: bool = True,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}.")
        if loss_function not in ("l2", "l1", "smooth_l1"):
            raise ValueError(f"unknown loss_function {loss_function!r}.")
        self.convert_to_functional(value_network, "value_network", create_target_params=True)
        self.gamma = gamma
        self.loss_function = loss_function
        self.stop_bootstrap_on_success = stop_bootstrap_on_success
        self.reduction = reduction

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read from the input tensordict."""
        keys = list(self.value_network.in_keys)
        keys += [("next", k) if isinstance(k, str) else ("next", *k) for k in keys]
        keys += [self.tensor_keys.desired_goal, self.tensor_keys.reward]
        return list(dict.fromkeys(keys))

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:  # set by the base class
        pass

    @property
    def out_keys(self) -> list[str]:
        """Keys of the output tensordict."""
        return ["loss_value", "value", "target_value", "td_error"]

    @out_keys.setter
    def out_keys(self, values: list[str]) -> None:
        pass

    def _next_tensordict(self, tensordict: TensorDictBase) -> TensorDictBase:
        next_td = tensordict["next"].select(*self.value_network.in_keys, strict=False)
        next_td = next_td.copy()
        next_td.set(self.tensor_keys.desired_goal, tensordict[self.tensor_keys.desired_goal])
        return next_td

    def _reward(self, tensordict: TensorDictBase, like: Tensor) -> Tensor:
        reward = tensordict[self.tensor_keys.reward].to(like.dtype)
        return reward.reshape(like.shape)

    def value_target(self, tensordict: TensorDictBase) -> Tensor:
        """TD target ``y = r + (1 - r) * gamma * V^-(s', g)`` (no gradient), ``(*B, 1)``.

        Args:
            tensordict: transitions with the value network's in-keys at the root and under
                ``"next"``, the goal and the reward.
        """
        with torch.no_grad():
            next_td = self._next_tensordict(tensordict)
            with self.target_value_network_params.to_module(
                self.value_network, preserve_module_state=False
            ):
                next_value = self.value_network(next_td).get(self.tensor_keys.value)
            reward = self._reward(tensordict, next_value)
            not_done = 1.0 - reward if self.stop_bootstrap_on_success else 1.0
            return reward + not_done * self.gamma * next_value

    def value_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """Squared TD error of ``V(s, g)`` against :meth:`value_target` (Eq. 6).

        Args:
            tensordict: see :meth:`value_target`.

        Returns:
            The reduced loss and a dict of detached diagnostics (``value``, ``target_value``,
            ``td_error``: means over the batch).
        """
        target = self.value_target(tensordict)
        td_in = tensordict.select(*self.value_network.in_keys, strict=False).copy()
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            value = self.value_network(td_in).get(self.tensor_keys.value)
        loss = distance_loss(value, target, self.loss_function)
        loss = _reduce(loss, self.reduction)
        metadata = {
            "value": value.detach().mean(),
            "target_value": target.mean(),
            "td_error": (value.detach() - target).abs().mean(),
        }
        return loss, metadata

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Returns ``loss_value`` and detached diagnostics; the input is not modified."""
        loss, metadata = self.value_loss(tensordict)
        return TensorDict({"loss_value": loss, **metadata}, batch_size=[])
