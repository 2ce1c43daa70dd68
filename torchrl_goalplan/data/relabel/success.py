"""Success tests for relabelled goals (what "the goal is reached" means)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_goalplan.envs.tasks import get_task

__all__ = ["ThresholdSuccess", "ExactMatchSuccess"]


class ThresholdSuccess:
    """Goal reached when ``||achieved - goal|| <= threshold`` (the default success test).

    Args:
        threshold: distance below which the goal counts as reached (e.g. 0.05 m).

    Keyword Args:
        achieved_key: key of the achieved goal after the step.
        goal_key: key of the (relabelled) desired goal.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.data import ThresholdSuccess
        >>> td = TensorDict({"desired_goal": torch.zeros(2, 3),
        ...     "next": {"achieved_goal": torch.tensor([[0.0, 0.0, 0.04], [0.1, 0.0, 0.0]])}}, [2])
        >>> ThresholdSuccess(0.05)(td).squeeze(-1).tolist()
        [True, False]
    """

    def __init__(
        self,
        threshold: float = 0.05,
        *,
        achieved_key: NestedKey = ("next", "achieved_goal"),
        goal_key: NestedKey = "desired_goal",
    ) -> None:
        if not threshold >= 0:
            raise ValueError(f"threshold must be >= 0, got {threshold}.")
        self.threshold = threshold
        self.achieved_key = achieved_key
        self.goal_key = goal_key

    @classmethod
    def for_task(cls, name: str, **kwargs) -> ThresholdSuccess:
        """The success test of a task of :mod:`torchrl_goalplan.envs`, at its threshold.

        Example:
            >>> from torchrl_goalplan.data import ThresholdSuccess
            >>> ThresholdSuccess.for_task("drawer-open-v3").threshold
            0.075
        """
        return cls(get_task(name).success_threshold, **kwargs)

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        """Returns a bool tensor of shape ``(*batch, 1)``."""
        diff = td.get(self.achieved_key) - td.get(self.goal_key)
        norm = torch.linalg.vector_norm(diff.flatten(td.ndim), dim=-1, keepdim=True)
        return norm <= self.threshold


class ExactMatchSuccess:
    """Goal reached when the next state equals the goal exactly (for image goals, say).

    Keyword Args:
        achieved_key: key compared, e.g. ``("next", "pixels")``.
        goal_key: key of the goal, e.g. ``"goal_pixels"``.
    """

    def __init__(
        self,
        *,
        achieved_key: NestedKey = ("next", "achieved_goal"),
        goal_key: NestedKey = "desired_goal",
    ) -> None:
        self.achieved_key = achieved_key
        self.goal_key = goal_key

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        """Returns a bool tensor of shape ``(*batch, 1)``."""
        eq = td.get(self.achieved_key) == td.get(self.goal_key)
        return eq.flatten(td.ndim).all(-1, keepdim=True)
