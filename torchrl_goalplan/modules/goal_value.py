"""Goal-conditioned state value V(s, g) of GOPlan, and the input standardisation its nets share.

GOPlan (Wang et al., "GOPlan: Goal-conditioned Offline Reinforcement Learning by Planning with
Learned Models", TMLR 2024, https://arxiv.org/abs/2310.20025) learns a value function
``V(s, g)`` by TD learning (Eq. 6) and uses it only to compute the advantage
``A = r + (1 - r) * gamma * V(s', g) - V(s, g)`` that weights the conditional GAN (Eqs. 5, 7).

The original code feeds every network standardised states and goals (``StandardScaler`` fitted on
the dataset): :class:`~torchrl_goalplan.modules.input_norm.Standardize` keeps those statistics
as buffers inside the network (re-exported here for the imports that found it here).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.modules import MLP

from torchrl_goalplan.modules.input_norm import Standardize

__all__ = ["Standardize", "GoalValueNet", "GoalValue"]


class GoalValueNet(nn.Module):
    """MLP ``V(s, g)`` on standardised, concatenated observation and goal.

    Args:
        observation_dim: size of the observation.
        goal_dim: size of the goal.
        num_cells: hidden layer sizes (original code: 512 x 512).
        activation_class: hidden activation (original code: ReLU).

    Examples:
        >>> import torch
        >>> net = GoalValueNet(4, 2, num_cells=(8,))
        >>> net(torch.randn(5, 4), torch.randn(5, 2)).shape
        torch.Size([5, 1])
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        num_cells: Sequence[int] = (512, 512),
        activation_class: type[nn.Module] = nn.ReLU,
    ) -> None:
        super().__init__()
        self.observation_norm = Standardize(observation_dim)
        self.goal_norm = Standardize(goal_dim)
        self.mlp = MLP(
            in_features=observation_dim + goal_dim,
            out_features=1,
            num_cells=list(num_cells),
            activation_class=activation_class,
        )

    def forward(self, observation: Tensor, goal: Tensor) -> Tensor:
        """``V(s, g)``: ``(*B, obs_dim), (*B, goal_dim) -> (*B, 1)``."""
        x = torch.cat([self.observation_norm(observation), self.goal_norm(goal)], dim=-1)
        return self.mlp(x)


class DeterministicModeMixin:
    """``deterministic`` flag of a stochastic TensorDict policy, kept on its wrapped network.

    The CGAN generator (``z = 0``), the Gaussian actor (its mean) and the CVAE actor (``z = 0``)
    act deterministically while it is ``True``; the network reads ``self.deterministic``.
    """

    @property
    def deterministic(self) -> bool:
        """Act deterministically (noise / latent ``0``, or the mean) instead of sampling."""
        return self.module.deterministic

    @deterministic.setter
    def deterministic(self, value: bool) -> None:
        self.module.deterministic = bool(value)


class GoalNormalizationMixin:
    """``fit_normalization`` for TensorDict modules whose network standardises ``(s, g)``.

    The wrapped ``module`` must hold ``observation_norm`` and ``goal_norm``
    (:class:`Standardize`), as :class:`GoalValueNet`, the CGAN networks and the
    :mod:`~torchrl_goalplan.modules.gc_actor` actors do. A network with ``goal_dim == 0`` (a
    goal-free behaviour-cloning actor) fits the observation statistics only.
    """

    def fit_normalization(
        self,
        observation: Tensor,
        goal: Tensor | None = None,
        *,
        observation_noise: float = 0.05,
        goal_noise: float = 0.05,
    ) -> None:
        """Fits the input standardisation on dataset observations and goals.

        Args:
            observation: dataset observations ``(..., obs_dim)``.
            goal: dataset goals ``(..., goal_dim)``; may be omitted only by goal-free networks.
            observation_noise: scale floor, see :meth:`Standardize.fit` (original code: 0.05).
            goal_noise: scale floor for the goals (original code: 0.05).
        """
        goal_free = getattr(self.module, "goal_dim", None) == 0
        if goal is None and not goal_free:
            raise ValueError("this network is goal-conditioned: pass the dataset goals too.")
        self.module.observation_norm.fit(observation, observation_noise)
        if not goal_free:
            self.module.goal_norm.fit(goal, goal_noise)


class GoalValue(GoalNormalizationMixin, TensorDictModule):
    """Goal-conditioned state value ``V(s, g)`` of GOPlan as a TensorDictModule.

    Reads ``observation_key`` and ``goal_key``, writes ``out_key`` (``(*B, 1)``).

    Args:
        observation_dim: size of the observation.
        goal_dim: size of the goal.

    Keyword Args:
        num_cells: hidden layer sizes (default 512 x 512, as the original code).
        activation_class: hidden activation (default ReLU).
        observation_key: input key of the observation (default ``"observation"``).
        goal_key: input key of the goal (default ``"desired_goal"``).
        out_key: output key (default ``"state_value"``, TorchRL's key for ``V``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> value = GoalValue(4, 2, num_cells=(8,))
        >>> td = TensorDict(
        ...     {"observation": torch.randn(3, 4), "desired_goal": torch.randn(3, 2)}, [3])
        >>> value(td)["state_value"].shape
        torch.Size([3, 1])
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        *,
        num_cells: Sequence[int] = (512, 512),
        activation_class: type[nn.Module] = nn.ReLU,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "desired_goal",
        out_key: NestedKey = "state_value",
    ) -> None:
        net = GoalValueNet(observation_dim, goal_dim, num_cells, activation_class)
        super().__init__(net, in_keys=[observation_key, goal_key], out_keys=[out_key])
