"""GOPlan's conditional GAN prior: generator ``pi(a | s, g, z)``, discriminator ``D(s, a, g)``.

GOPlan (Wang et al., "GOPlan: Goal-conditioned Offline Reinforcement Learning by Planning with
Learned Models", TMLR 2024, https://arxiv.org/abs/2310.20025, Sec. 4.1 and 4.3) models the
multi-modal behaviour of a relabelled offline dataset with an advantage-weighted conditional GAN.
The generator maps a state, a goal and Gaussian noise ``z ~ N(0, I)`` (64-d) to an action in
``[-1, 1]`` (tanh); the discriminator scores ``(s, a, g)`` with a sigmoid clipped to
``[1e-4, 0.9999]`` (as the original code, so that ``log D`` and ``log(1 - D)`` stay finite).
The losses are in :mod:`torchrl_goalplan.objectives.awcgan`.

Architecture of the original code (``networks/networks.py``): generator ``Linear(512) -> BN ->
ReLU -> Linear(512) -> BN -> ReLU -> Linear(A) -> tanh``; discriminator ``Linear(512) ->
LeakyReLU -> Linear(512) -> LeakyReLU -> Linear(1) -> sigmoid -> clip``. Both read standardised
states and goals (see :class:`~torchrl_goalplan.modules.input_norm.Standardize`).

.. note:: With ``batch_norm=True`` (the original code's choice) the generator must be put in
   ``eval()`` mode for acting and planning (the original code does so after every update), and a
   batch of one row cannot be used in ``train()`` mode.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.modules import MLP

from torchrl_goalplan._sampling import draw
from torchrl_goalplan.modules.goal_value import (
    DeterministicModeMixin,
    GoalNormalizationMixin,
    Standardize,
)

__all__ = [
    "CGANGeneratorNet",
    "CGANDiscriminatorNet",
    "CGANGenerator",
    "CGANDiscriminator",
]


class CGANGeneratorNet(nn.Module):
    """Generator MLP ``a = tanh(f(s, g, z))``, ``z ~ N(0, I)`` sampled inside.

    The first layer acting on ``[s, g, z]`` is split into a context part ``W_sg [s, g] + b`` and
    a noise part ``W_z z`` (the same function as one linear layer on the concatenation), so that
    :meth:`sample` computes the context part once per state for ``n`` noise draws.

    Args:
        observation_dim: size of the observation.
        goal_dim: size of the goal.
        action_dim: size of the action.
        noise_dim: size of ``z`` (original code: 64).
        num_cells: hidden layer sizes (original code: 512 x 512).
        batch_norm: batch normalisation after each hidden linear layer (original code: yes).
        activation_class: hidden activation (original code: ReLU).

    Attributes:
        deterministic: if ``True``, ``z = 0`` is used instead of a sample (the original code's
            ``get_action`` for evaluation without planning). Default ``False``.

    Examples:
        >>> import torch
        >>> net = CGANGeneratorNet(4, 2, 3, noise_dim=5, num_cells=(8, 8)).eval()
        >>> s, g = torch.randn(7, 4), torch.randn(7, 2)
        >>> net(s, g).shape
        torch.Size([7, 3])
        >>> net.sample(s, g, num_samples=10).shape
        torch.Size([7, 10, 3])
        >>> bool(net(s, g).abs().max() <= 1)
        True
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        noise_dim: int = 64,
        num_cells: Sequence[int] = (512, 512),
        batch_norm: bool = True,
        activation_class: type[nn.Module] = nn.ReLU,
    ) -> None:
        super().__init__()
        if len(num_cells) < 1:
            raise ValueError(f"num_cells must hold at least one layer size, got {num_cells}.")
        self.noise_dim = noise_dim
        self.action_dim = action_dim
        self.deterministic = False
        self.observation_norm = Standardize(observation_dim)
        self.goal_norm = Standardize(goal_dim)
        cells = list(num_cells)
        self.context_layer = nn.Linear(observation_dim + goal_dim, cells[0])
        self.noise_layer = nn.Linear(noise_dim, cells[0], bias=False)
        self.norms = nn.ModuleList(
            [nn.BatchNorm1d(c) if batch_norm else nn.Identity() for c in cells]
        )
        self.hidden = nn.ModuleList(
            [nn.Linear(i, o) for i, o in zip(cells[:-1], cells[1:], strict=True)]
        )
        self.head = nn.Linear(cells[-1], action_dim)
        self.activation = activation_class()

    def _norm(self, i: int, x: Tensor) -> Tensor:
        # BatchNorm1d reads (M, C): flatten every leading dimension.
        return self.norms[i](x.reshape(-1, x.shape[-1])).reshape(x.shape)

    def _decode(self, context: Tensor, noise: Tensor) -> Tensor:
        # context (*B, H) or (*B, 1, H); noise (*B, [n,] noise_dim)
        x = context + self.noise_layer(noise)
        x = self.activation(self._norm(0, x))
        for i, layer in enumerate(self.hidden):
            x = self.activation(self._norm(i + 1, layer(x)))
        return torch.tanh(self.head(x))

    def _context(self, observation: Tensor, goal: Tensor) -> Tensor:
        x = torch.cat([self.observation_norm(observation), self.goal_norm(goal)], dim=-1)
        return self.context_layer(x)

    def _noise(
        self, shape: torch.Size | tuple[int, ...], like: Tensor, generator: torch.Generator | None
    ) -> Tensor:
        shape = (*shape, self.noise_dim)
        if self.deterministic:
            return like.new_zeros(shape)
        # drawn in at least float32 (bfloat16 normal sampling is ~10x slower on CPU, and
        # under autocast ``like`` is bfloat16)
        dtype = torch.promote_types(like.dtype, torch.float32)
        return draw(torch.randn, shape, generator=generator, device=like.device, dtype=dtype)

    def forward(
        self,
        observation: Tensor,
        goal: Tensor,
        noise: Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """One action per row.

        Args:
            observation: ``(*B, obs_dim)``.
            goal: ``(*B, goal_dim)``.
            noise: ``z`` of shape ``(*B, noise_dim)``; sampled from ``N(0, I)`` (or zero when
                :attr:`deterministic`) if ``None``.
            generator: RNG for the noise (default: torch's global RNG).

        Returns:
            Actions ``(*B, action_dim)`` in ``[-1, 1]``.
        """
        context = self._context(observation, goal)
        if noise is None:
            noise = self._noise(context.shape[:-1], context, generator)
        return self._decode(context, noise)

    def sample(
        self,
        observation: Tensor,
        goal: Tensor,
        num_samples: int,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """``num_samples`` actions per row, sharing the state/goal part of the first layer.

        Args:
            observation: ``(*B, obs_dim)``.
            goal: ``(*B, goal_dim)``.
            num_samples: number ``n`` of actions per row.
            generator: RNG for the noise (default: torch's global RNG).
            noise: optional ``z`` of shape ``(*B, n, noise_dim)``.

        Returns:
            Actions ``(*B, n, action_dim)`` in ``[-1, 1]``.
        """
        context = self._context(observation, goal).unsqueeze(-2)  # (*B, 1, H)
        if noise is None:
            noise = self._noise((*context.shape[:-2], num_samples), context, generator)
        return self._decode(context, noise)


class CGANDiscriminatorNet(nn.Module):
    """Discriminator MLP ``D(s, a, g) = clip(sigmoid(f(s, a, g)), clip_min, clip_max)``.

    Args:
        observation_dim: size of the observation.
        goal_dim: size of the goal.
        action_dim: size of the action.
        num_cells: hidden layer sizes (original code: 512 x 512).
        activation_class: hidden activation (original code: LeakyReLU).
        clip: ``(min, max)`` of the output probability (original code: ``(1e-4, 0.9999)``).

    Examples:
        >>> import torch
        >>> net = CGANDiscriminatorNet(4, 2, 3, num_cells=(8,))
        >>> p = net(torch.randn(5, 4), torch.rand(5, 3), torch.randn(5, 2))
        >>> p.shape, bool(((p >= 1e-4) & (p <= 0.9999)).all())
        (torch.Size([5, 1]), True)
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        num_cells: Sequence[int] = (512, 512),
        activation_class: type[nn.Module] = nn.LeakyReLU,
        clip: tuple[float, float] = (1e-4, 0.9999),
    ) -> None:
        super().__init__()
        if not 0.0 <= clip[0] < clip[1] <= 1.0:
            raise ValueError(f"clip must satisfy 0 <= min < max <= 1, got {clip}.")
        self.clip = clip
        self.observation_norm = Standardize(observation_dim)
        self.goal_norm = Standardize(goal_dim)
        self.mlp = MLP(
            in_features=observation_dim + action_dim + goal_dim,
            out_features=1,
            num_cells=list(num_cells),
            activation_class=activation_class,
        )

    def forward(self, observation: Tensor, action: Tensor, goal: Tensor) -> Tensor:
        """Returns the clipped probability that ``(s, a, g)`` is real, shape ``(*B, 1)``."""
        x = torch.cat([self.observation_norm(observation), action, self.goal_norm(goal)], dim=-1)
        return torch.sigmoid(self.mlp(x)).clamp(self.clip[0], self.clip[1])


class CGANGenerator(DeterministicModeMixin, GoalNormalizationMixin, TensorDictModule):
    """GOPlan's generator ``pi(a | s, g, z)`` as a TensorDictModule.

    Reads ``observation_key`` and ``goal_key``, samples ``z`` inside and writes ``action_key``.
    For planners, :meth:`sample` returns ``n`` actions per state from tensors. Setting
    :attr:`deterministic` to ``True`` acts with ``z = 0`` (the original code's evaluation
    policy).

    Args:
        observation_dim: size of the observation.
        goal_dim: size of the goal.
        action_dim: size of the action.

    Keyword Args:
        noise_dim: size of ``z`` (default 64).
        num_cells: hidden layer sizes (default 512 x 512).
        batch_norm: batch normalisation in the hidden layers (default ``True`` as the original
            code; call ``.eval()`` before acting).
        activation_class: hidden activation (default ReLU).
        observation_key: default ``"observation"``.
        goal_key: default ``"desired_goal"``.
        action_key: default ``"action"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> gen = CGANGenerator(4, 2, 3, noise_dim=5, num_cells=(8,)).eval()
        >>> td = TensorDict(
        ...     {"observation": torch.randn(6, 4), "desired_goal": torch.randn(6, 2)}, [6])
        >>> gen(td)["action"].shape
        torch.Size([6, 3])
        >>> g = torch.Generator().manual_seed(0)
        >>> gen.sample(td["observation"], td["desired_goal"], 20, generator=g).shape
        torch.Size([6, 20, 3])
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        *,
        noise_dim: int = 64,
        num_cells: Sequence[int] = (512, 512),
        batch_norm: bool = True,
        activation_class: type[nn.Module] = nn.ReLU,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "desired_goal",
        action_key: NestedKey = "action",
    ) -> None:
        net = CGANGeneratorNet(
            observation_dim,
            goal_dim,
            action_dim,
            noise_dim,
            num_cells,
            batch_norm,
            activation_class,
        )
        super().__init__(net, in_keys=[observation_key, goal_key], out_keys=[action_key])

    def sample(
        self,
        observation: Tensor,
        goal: Tensor,
        num_samples: int,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """``num_samples`` actions per state: ``(*B, obs_dim), (*B, goal_dim) -> (*B, n, A)``.

        See :meth:`CGANGeneratorNet.sample`.
        """
        return self.module.sample(observation, goal, num_samples, generator=generator, noise=noise)

    def sample_tensordict(
        self,
        tensordict: TensorDictBase,
        num_samples: int,
        *,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """:meth:`sample` reading the inputs from ``tensordict``; returns ``(*B, n, A)``."""
        obs, goal = (tensordict[k] for k in self.in_keys)
        return self.sample(obs, goal, num_samples, generator=generator)


class CGANDiscriminator(GoalNormalizationMixin, TensorDictModule):
    """GOPlan's discriminator ``D(s, a, g)`` as a TensorDictModule.

    Reads ``observation_key``, ``action_key``, ``goal_key``; writes ``out_key`` (probability of
    "real", ``(*B, 1)``, clipped to ``clip``).

    Args:
        observation_dim: size of the observation.
        goal_dim: size of the goal.
        action_dim: size of the action.

    Keyword Args:
        num_cells: hidden layer sizes (default 512 x 512).
        activation_class: hidden activation (default LeakyReLU).
        clip: output clipping (default ``(1e-4, 0.9999)``, as the original code).
        observation_key: default ``"observation"``.
        action_key: default ``"action"``.
        goal_key: default ``"desired_goal"``.
        out_key: default ``"discriminator_prob"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> disc = CGANDiscriminator(4, 2, 3, num_cells=(8,))
        >>> td = TensorDict(
        ...     {"observation": torch.randn(6, 4), "action": torch.rand(6, 3),
        ...      "desired_goal": torch.randn(6, 2)}, [6])
        >>> disc(td)["discriminator_prob"].shape
        torch.Size([6, 1])
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        *,
        num_cells: Sequence[int] = (512, 512),
        activation_class: type[nn.Module] = nn.LeakyReLU,
        clip: tuple[float, float] = (1e-4, 0.9999),
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        goal_key: NestedKey = "desired_goal",
        out_key: NestedKey = "discriminator_prob",
    ) -> None:
        net = CGANDiscriminatorNet(
            observation_dim, goal_dim, action_dim, num_cells, activation_class, clip
        )
        super().__init__(net, in_keys=[observation_key, action_key, goal_key], out_keys=[out_key])
