"""Small goal-conditioned actors for the behaviour-cloning baselines (BC, GCBC, GCSL, WGCSL).

The baselines of GOPlan's comparison (Wang et al., TMLR 2024, https://arxiv.org/abs/2310.20025,
table 1) follow WGCSL's code (Yang et al., "Rethinking Goal-conditioned Supervised Learning and
Its Connection to Offline RL", ICLR 2022, https://arxiv.org/abs/2202.04478): a deterministic
MLP policy ``a = tanh(MLP([norm(s), norm(g)]))`` regressed onto the dataset action. With
``goal_dim=0`` the actor ignores goals: plain behaviour cloning. :class:`GCGaussianActor` is
the Gaussian policy ``N(mu(s, g), sigma(s, g))`` of GOPlan's table 2 prior variants ("Gaussian"
and "weighted Gaussian", trained by :class:`~torchrl_goalplan.objectives.gcsl.GCSLLoss` with
``likelihood="log_prob"``), usable as a planner proposal.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torch.distributions import Independent, Normal
from torchrl.modules import MLP

from torchrl_goalplan.modules.goal_value import GoalNormalizationMixin, Standardize

__all__ = ["GCActorNet", "GCActor", "GCGaussianActor"]


class GCActorNet(nn.Module):
    """Deterministic ``a = tanh(MLP([norm(s), norm(g)]))`` in ``[-1, 1]^A``.

    Args:
        observation_dim: size of the observation.
        goal_dim: size of the goal; ``0`` for a goal-free (behaviour-cloning) actor.
        action_dim: size of the action.
        num_cells: hidden layer sizes (WGCSL's code: 256 x 256 x 256; GOPlan's nets: 512 x 512).
        activation_class: hidden activation (default ReLU).

    Examples:
        >>> import torch
        >>> net = GCActorNet(4, 2, 3, num_cells=(8,))
        >>> net(torch.randn(5, 4), torch.randn(5, 2)).shape
        torch.Size([5, 3])
        >>> GCActorNet(4, 0, 3, num_cells=(8,))(torch.randn(5, 4)).shape
        torch.Size([5, 3])
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        num_cells: Sequence[int] = (256, 256),
        activation_class: type[nn.Module] = nn.ReLU,
    ) -> None:
        super().__init__()
        if observation_dim < 1 or action_dim < 1 or goal_dim < 0:
            raise ValueError(
                f"need observation_dim >= 1, action_dim >= 1 and goal_dim >= 0, got "
                f"{observation_dim}, {action_dim}, {goal_dim}."
            )
        self.goal_dim = goal_dim
        self.observation_norm = Standardize(observation_dim)
        self.goal_norm = Standardize(max(goal_dim, 1))
        self.mlp = MLP(
            in_features=observation_dim + goal_dim,
            out_features=action_dim,
            num_cells=list(num_cells),
            activation_class=activation_class,
        )

    def forward(self, observation: Tensor, goal: Tensor | None = None) -> Tensor:
        """``(*B, obs_dim)[, (*B, goal_dim)] -> (*B, action_dim)``."""
        x = self.observation_norm(observation)
        if self.goal_dim:
            if goal is None:
                raise ValueError("this actor is goal-conditioned (goal_dim > 0): pass a goal.")
            x = torch.cat([x, self.goal_norm(goal)], dim=-1)
        return torch.tanh(self.mlp(x))


class GCActor(GoalNormalizationMixin, TensorDictModule):
    """:class:`GCActorNet` as a TensorDictModule (reads ``s`` and ``g``, writes the action).

    Args:
        observation_dim: size of the observation.
        goal_dim: size of the goal (``0``: a behaviour-cloning actor that reads no goal).
        action_dim: size of the action.

    Keyword Args:
        num_cells: hidden layer sizes (default 256 x 256).
        activation_class: hidden activation (default ReLU).
        observation_key: input key of the observation (default ``"observation"``).
        goal_key: input key of the goal (default ``"desired_goal"``; ignored for
            ``goal_dim=0``).
        out_key: output key (default ``"action"``, so that it acts in ``env.rollout``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = GCActor(4, 2, 3, num_cells=(8,))
        >>> td = TensorDict(
        ...     {"observation": torch.randn(5, 4), "desired_goal": torch.randn(5, 2)}, [5])
        >>> actor.fit_normalization(td["observation"], td["desired_goal"])
        >>> actor(td)["action"].abs().max() <= 1
        tensor(True)
        >>> GCActor(4, 0, 3, num_cells=(8,)).in_keys
        ['observation']
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        *,
        num_cells: Sequence[int] = (256, 256),
        activation_class: type[nn.Module] = nn.ReLU,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "desired_goal",
        out_key: NestedKey = "action",
    ) -> None:
        net = GCActorNet(observation_dim, goal_dim, action_dim, num_cells, activation_class)
        in_keys = [observation_key, goal_key] if goal_dim else [observation_key]
        super().__init__(net, in_keys=in_keys, out_keys=[out_key])


class GCGaussianActor(GoalNormalizationMixin, TensorDictModule):
    """Goal-conditioned Gaussian policy ``a ~ N(mu(s, g), diag(sigma(s, g)^2))``.

    The network (:class:`GCActorNet` without its tanh, ``2 A`` outputs) gives ``mu =
    tanh(.)`` and ``sigma = softplus(.) + min_scale``. :meth:`get_dist` returns the
    ``Independent(Normal)`` distribution (``log_prob`` summed over action dimensions) for
    :class:`~torchrl_goalplan.objectives.gcsl.GCSLLoss` with ``likelihood="log_prob"``; the
    forward pass writes a sample clipped to ``[-1, 1]`` (or ``mu`` when :attr:`deterministic`),
    so the actor works as a stochastic planner proposal and in ``env.rollout``.

    Args:
        observation_dim: size of the observation.
        goal_dim: size of the goal (``0``: no goal).
        action_dim: size of the action.

    Keyword Args:
        num_cells: hidden layer sizes (default 256 x 256).
        min_scale: lower bound of ``sigma`` (default 1e-3).
        observation_key: default ``"observation"``.
        goal_key: default ``"desired_goal"``.
        out_key: default ``"action"``.

    Attributes:
        deterministic: act with ``mu`` instead of a sample. Default ``False``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = GCGaussianActor(4, 2, 3, num_cells=(8,))
        >>> td = TensorDict(
        ...     {"observation": torch.randn(5, 4), "desired_goal": torch.randn(5, 2)}, [5])
        >>> actor(td)["action"].shape
        torch.Size([5, 3])
        >>> actor.get_dist(td).log_prob(torch.zeros(5, 3)).shape
        torch.Size([5])
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        *,
        num_cells: Sequence[int] = (256, 256),
        min_scale: float = 1e-3,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "desired_goal",
        out_key: NestedKey = "action",
    ) -> None:
        net = _GaussianNet(observation_dim, goal_dim, action_dim, num_cells, min_scale)
        in_keys = [observation_key, goal_key] if goal_dim else [observation_key]
        super().__init__(net, in_keys=in_keys, out_keys=[out_key])

    @property
    def deterministic(self) -> bool:
        """Act with the mean instead of a sample."""
        return self.module.deterministic

    @deterministic.setter
    def deterministic(self, value: bool) -> None:
        self.module.deterministic = bool(value)

    def get_dist(self, tensordict) -> Independent:
        """``Independent(Normal(mu, sigma), 1)`` at the tensordict's observation (and goal)."""
        loc, scale = self.module.loc_scale(*(tensordict.get(k) for k in self.in_keys))
        return Independent(Normal(loc, scale), 1)


class _GaussianNet(nn.Module):
    def __init__(self, observation_dim, goal_dim, action_dim, num_cells, min_scale) -> None:
        super().__init__()
        self.base = GCActorNet(observation_dim, goal_dim, 2 * action_dim, num_cells)
        self.goal_dim = goal_dim
        self.observation_norm = self.base.observation_norm
        self.goal_norm = self.base.goal_norm
        self.min_scale = min_scale
        self.deterministic = False

    def loc_scale(self, observation: Tensor, goal: Tensor | None = None) -> tuple[Tensor, Tensor]:
        x = self.base.observation_norm(observation)
        if self.goal_dim:
            x = torch.cat([x, self.base.goal_norm(goal)], dim=-1)
        mu, raw = self.base.mlp(x).chunk(2, dim=-1)
        return torch.tanh(mu), nn.functional.softplus(raw) + self.min_scale

    def forward(self, observation: Tensor, goal: Tensor | None = None) -> Tensor:
        loc, scale = self.loc_scale(observation, goal)
        if self.deterministic:
            return loc
        return (loc + scale * torch.randn_like(loc)).clamp(-1.0, 1.0)
