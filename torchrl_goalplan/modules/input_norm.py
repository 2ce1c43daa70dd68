"""Input standardisation of goal-conditioned networks on flat states.

:class:`StandardizedInputs` wraps a network ``net(s, g, *rest)`` and feeds it the state and
goal standardised with dataset statistics, optionally with the goal relative to its achieved
counterpart in the state (MBOLD's recipe on flat states uses it for its critics and actor).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["StandardizedInputs"]


class StandardizedInputs(nn.Module):
    """Calls ``net((s - mu_s) / sd_s [, (g - s[slice]) / 1 cm], (g - mu_g) / sd_g, *rest)``.

    The input normalisation of MBOLD's goal-conditioned networks on flat states: state and
    goal standardised with dataset statistics, and (``relative``) the goal minus its achieved
    counterpart in the state, in centimetres, appended to the state features.

    Args:
        net: a goal-conditioned network ``net(s, g, *rest)``.
        observation: ``(N, D)`` states whose statistics are used.
        goal: ``(N, G)`` goals whose statistics are used.
        relative: append the relative goal.
        goal_slice: where the achieved goal sits in the state.
        standardize: standardise with the statistics (``False``: raw state and goal, only the
            relative goal is added; an ablation).

    Examples:
        >>> from torchrl_goalplan.modules import GCStateActor
        >>> s, g = torch.randn(100, 6), torch.randn(100, 3)
        >>> net = StandardizedInputs(GCStateActor(9, 3, 2, num_cells=(8,)), s, g, relative=True)
        >>> net(s[:4], g[:4]).shape
        torch.Size([4, 2])
    """

    def __init__(
        self,
        net: nn.Module,
        observation: torch.Tensor,
        goal: torch.Tensor,
        relative: bool = False,
        goal_slice: slice = slice(0, 3),
        standardize: bool = True,
    ) -> None:
        super().__init__()
        self.net = net
        self.relative = relative
        self.goal_slice = goal_slice
        self.default_in_keys = net.default_in_keys
        for name, x in (("obs", observation), ("goal", goal)):
            std = x.std(0)
            loc, scale = x.mean(0), torch.where(std > 1e-6, std, torch.ones_like(std))
            if not standardize:
                loc, scale = torch.zeros_like(loc), torch.ones_like(scale)
            self.register_buffer(f"{name}_loc", loc)
            self.register_buffer(f"{name}_scale", scale)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor, *rest: torch.Tensor):
        """Standardises the state and goal, then calls the wrapped network."""
        s = (observation - self.obs_loc) / self.obs_scale
        g = (goal - self.goal_loc) / self.goal_scale
        if self.relative:
            s = torch.cat([s, (goal - observation[..., self.goal_slice]) / 0.01], -1)
        return self.net(s, g, *rest)
