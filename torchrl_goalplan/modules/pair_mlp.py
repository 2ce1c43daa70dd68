"""A pairwise MLP distance ``d(s, g)``: the network of MBOLD's temporal-distance baseline."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["PairMLP"]


class PairMLP(nn.Module):
    """``d(s, g) = MLP([s, g])``, batch norm and ReLU after each hidden layer (MBOLD C.2).

    The network of MBOLD's temporal-distance regression baseline.

    Args:
        obs_dim: size of the state input.
        goal_dim: size of the goal input.
        cells: hidden widths (MBOLD: 5 x 256).

    Examples:
        >>> PairMLP(6, 3, (16, 16))(torch.randn(5, 6), torch.randn(5, 3)).shape
        torch.Size([5, 1])
    """

    default_in_keys = ("observation", "desired_goal")

    def __init__(self, obs_dim: int, goal_dim: int, cells: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim + goal_dim
        for c in cells:
            layers += [nn.Linear(width, c), nn.BatchNorm1d(c), nn.ReLU()]
            width = c
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """``(*B, 1)`` distances."""
        x = torch.cat([observation, goal], -1)
        return self.net(x.reshape(-1, x.shape[-1])).reshape(*x.shape[:-1], 1)
