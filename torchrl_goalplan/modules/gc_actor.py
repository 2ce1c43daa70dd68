"""Small goal-conditioned actors for the behaviour-cloning baselines (BC, GCBC, GCSL, WGCSL).

The baselines of GOPlan's comparison (Wang et al., TMLR 2024, https://arxiv.org/abs/2310.20025,
table 1) follow WGCSL's code (Yang et al., "Rethinking Goal-conditioned Supervised Learning and
Its Connection to Offline RL", ICLR 2022, https://arxiv.org/abs/2202.04478): a deterministic
MLP policy ``a = tanh(MLP([norm(s), norm(g)]))`` regressed onto the dataset action. With
``goal_dim=0`` the actor ignores goals: plain behaviour cloning. :class:`GCGaussianActor` is
the Gaussian policy ``N(mu(s, g), sigma(s, g))`` of GOPlan's table 2 prior variants ("Gaussian"
and "weighted Gaussian", trained by :class:`~torchrl_goalplan.objectives.gcsl.GCSLLoss` with
``likelihood="log_prob"``), usable as a planner proposal; :class:`GCCVAEActor` is the
conditional VAE of the same table ("CVAE" and "weighted CVAE", ``likelihood="elbo"``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torch.distributions import Independent, Normal
from torchrl.modules import MLP

from torchrl_goalplan.modules.goal_value import DeterministicModeMixin, GoalNormalizationMixin
from torchrl_goalplan.modules.input_norm import Standardize

__all__ = ["INITS", "GCActorNet", "GCActor", "GCGaussianActor", "GCCVAEActor"]

#: Weight inits of :class:`GCActorNet`: PyTorch's default, or OGBench's Xavier-uniform.
INITS = ("torch", "xavier")


def _check_dims(observation_dim: int, goal_dim: int, action_dim: int) -> None:
    if observation_dim < 1 or action_dim < 1 or goal_dim < 0:
        raise ValueError(
            f"need observation_dim >= 1, action_dim >= 1 and goal_dim >= 0, got "
            f"{observation_dim}, {action_dim}, {goal_dim}."
        )


def _standardised_context(net: nn.Module, observation: Tensor, goal: Tensor | None) -> Tensor:
    """``[norm(s), norm(g)]`` of a net with ``observation_norm``, ``goal_norm`` and ``goal_dim``."""
    x = net.observation_norm(observation)
    if net.goal_dim:
        if goal is None:
            raise ValueError("this actor is goal-conditioned (goal_dim > 0): pass a goal.")
        x = torch.cat([x, net.goal_norm(goal)], dim=-1)
    return x


class GCActorNet(nn.Module):
    """Deterministic ``a = tanh(MLP([norm(s), norm(g)]))`` in ``[-1, 1]^A``.

    With ``squash=False`` the output is the MLP's raw mean, clamped to ``[-1, 1]`` in eval mode
    only: OGBench's GCBC actor (Park et al., 2024, https://arxiv.org/abs/2410.20092,
    ``impls/utils/networks.py``: ``tanh_squash=False``, the sampled action clipped at
    evaluation), whose regression reaches the clipped targets without saturating a tanh.
    ``init="xavier"`` is OGBench's initialisation (Flax ``variance_scaling(1, "fan_avg",
    "uniform")`` = Xavier-uniform weights, zero biases) with the output layer's variance scaled
    by ``final_init_scale`` (OGBench's actors: ``1e-2``); ``"torch"`` keeps PyTorch's default.

    Args:
        observation_dim: size of the observation.
        goal_dim: size of the goal; ``0`` for a goal-free (behaviour-cloning) actor.
        action_dim: size of the action.
        num_cells: hidden layer sizes (WGCSL's code: 256 x 256 x 256; GOPlan's nets: 512 x 512).
        activation_class: hidden activation (default ReLU; OGBench: GELU).

    Keyword Args:
        squash: ``tanh`` on the output (default ``True``).
        init: ``"torch"`` (default) or ``"xavier"``.
        final_init_scale: variance scale of the output layer's Xavier init (``init="xavier"``).

    Examples:
        >>> import torch
        >>> net = GCActorNet(4, 2, 3, num_cells=(8,))
        >>> net(torch.randn(5, 4), torch.randn(5, 2)).shape
        torch.Size([5, 3])
        >>> GCActorNet(4, 0, 3, num_cells=(8,))(torch.randn(5, 4)).shape
        torch.Size([5, 3])
        >>> raw = GCActorNet(4, 2, 3, num_cells=(8,), squash=False, init="xavier").eval()
        >>> bool(raw(100 * torch.randn(5, 4), torch.randn(5, 2)).abs().max() <= 1)
        True
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        num_cells: Sequence[int] = (256, 256),
        activation_class: type[nn.Module] = nn.ReLU,
        *,
        squash: bool = True,
        init: str = "torch",
        final_init_scale: float = 1.0,
    ) -> None:
        super().__init__()
        _check_dims(observation_dim, goal_dim, action_dim)
        if init not in INITS:
            raise ValueError(f"init must be 'torch' or 'xavier', got {init!r}")
        if final_init_scale <= 0:
            raise ValueError(f"final_init_scale must be > 0, got {final_init_scale}")
        self.goal_dim = goal_dim
        self.squash = bool(squash)
        self.observation_norm = Standardize(observation_dim)
        self.goal_norm = Standardize(max(goal_dim, 1))
        self.mlp = MLP(
            in_features=observation_dim + goal_dim,
            out_features=action_dim,
            num_cells=list(num_cells),
            activation_class=activation_class,
        )
        if init == "xavier":
            linears = [m for m in self.mlp.modules() if isinstance(m, nn.Linear)]
            for i, layer in enumerate(linears):
                gain = final_init_scale**0.5 if i == len(linears) - 1 else 1.0
                nn.init.xavier_uniform_(layer.weight, gain=gain)
                nn.init.zeros_(layer.bias)

    def context(self, observation: Tensor, goal: Tensor | None = None) -> Tensor:
        """The standardised ``[s, g]`` (``[s]`` for ``goal_dim=0``) fed to the MLP."""
        return _standardised_context(self, observation, goal)

    def forward(self, observation: Tensor, goal: Tensor | None = None) -> Tensor:
        """``(*B, obs_dim)[, (*B, goal_dim)] -> (*B, action_dim)``."""
        out = self.mlp(self.context(observation, goal))
        if self.squash:
            return torch.tanh(out)
        return out if self.training else out.clamp(-1.0, 1.0)


class GCActor(GoalNormalizationMixin, TensorDictModule):
    """:class:`GCActorNet` as a TensorDictModule (reads ``s`` and ``g``, writes the action).

    Args:
        observation_dim: size of the observation.
        goal_dim: size of the goal (``0``: a behaviour-cloning actor that reads no goal).
        action_dim: size of the action.

    Keyword Args:
        num_cells: hidden layer sizes (default 256 x 256).
        activation_class: hidden activation (default ReLU).
        squash: ``tanh`` on the output (default ``True``); ``False``: the raw mean, clamped
            to ``[-1, 1]`` in eval mode (OGBench's GCBC, see :class:`GCActorNet`).
        init: ``"torch"`` (default) or ``"xavier"`` (OGBench's, see :class:`GCActorNet`).
        final_init_scale: variance scale of the output layer's Xavier init.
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
        squash: bool = True,
        init: str = "torch",
        final_init_scale: float = 1.0,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "desired_goal",
        out_key: NestedKey = "action",
    ) -> None:
        net = GCActorNet(
            observation_dim,
            goal_dim,
            action_dim,
            num_cells,
            activation_class,
            squash=squash,
            init=init,
            final_init_scale=final_init_scale,
        )
        in_keys = [observation_key, goal_key] if goal_dim else [observation_key]
        super().__init__(net, in_keys=in_keys, out_keys=[out_key])


class GCGaussianActor(DeterministicModeMixin, GoalNormalizationMixin, TensorDictModule):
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
        mu, raw = self.base.mlp(self.base.context(observation, goal)).chunk(2, dim=-1)
        return torch.tanh(mu), nn.functional.softplus(raw) + self.min_scale

    def forward(self, observation: Tensor, goal: Tensor | None = None) -> Tensor:
        loc, scale = self.loc_scale(observation, goal)
        if self.deterministic:
            return loc
        return (loc + scale * torch.randn_like(loc)).clamp(-1.0, 1.0)


class GCCVAEActor(DeterministicModeMixin, GoalNormalizationMixin, TensorDictModule):
    r"""Goal-conditioned conditional VAE policy ``a = dec(s, g, z)``, ``z ~ N(0, I)``.

    The "CVAE" and "weighted CVAE" prior variants of GOPlan's table 2 (Wang et al., TMLR 2024,
    https://arxiv.org/abs/2310.20025), i.e. the CVAE policy of BCQ (Fujimoto et al., ICML 2019,
    https://arxiv.org/abs/1812.02900) and PLAS (Zhou et al., CoRL 2020,
    https://arxiv.org/abs/2011.07213), conditioned on the goal as well. The encoder
    ``q(z | s, g, a) = N(mu, sigma^2)`` and the decoder ``a = tanh(MLP([norm(s), norm(g), z]))``
    are MLPs of the same widths; the decoder acts alone at test time. :meth:`negative_elbo` is
    the per-sample loss

    .. math::

        \ell(s, g, a) = \lVert \mathrm{dec}(s, g, z) - a \rVert_2^2
            + \lambda\, \mathrm{KL}\big(q(z \mid s, g, a) \,\|\, N(0, I)\big),
        \qquad z = \mu + \sigma \odot \epsilon,

    trained by :class:`~torchrl_goalplan.objectives.gcsl.GCSLLoss` with
    ``likelihood="elbo"`` (unweighted: CVAE; ``advantage_weighting=True``: weighted CVAE, with
    GOPlan's ``clamp(exp(beta A), 0, M)``).

    The paper gives no CVAE hyper-parameters; the defaults follow BCQ's VAE: latent size
    ``2 A``, ``lambda = 0.5`` and latent samples clipped to ``[-0.5, 0.5]`` when acting
    (``latent_clip``; ``None`` samples the full prior). :attr:`deterministic` decodes ``z = 0``.

    Args:
        observation_dim: size of the observation.
        goal_dim: size of the goal (``0``: no goal).
        action_dim: size of the action.

    Keyword Args:
        num_cells: hidden layer sizes of the encoder and of the decoder (default 256 x 256).
        latent_dim: size of ``z`` (default ``2 * action_dim``).
        kl_weight: ``lambda`` of the negative ELBO (default 0.5).
        latent_clip: clip of the sampled ``z`` when acting (default 0.5; ``None``: no clip).
        observation_key: default ``"observation"``.
        goal_key: default ``"desired_goal"``.
        out_key: default ``"action"``.

    Attributes:
        deterministic: act with ``z = 0`` instead of a sample. Default ``False``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = GCCVAEActor(4, 2, 3, num_cells=(8,))
        >>> td = TensorDict(
        ...     {"observation": torch.randn(5, 4), "desired_goal": torch.randn(5, 2)}, [5])
        >>> actor(td)["action"].shape
        torch.Size([5, 3])
        >>> actor.negative_elbo(td, torch.zeros(5, 3)).shape
        torch.Size([5])
        >>> actor.sample(td["observation"], td["desired_goal"], 7).shape
        torch.Size([5, 7, 3])
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        *,
        num_cells: Sequence[int] = (256, 256),
        latent_dim: int | None = None,
        kl_weight: float = 0.5,
        latent_clip: float | None = 0.5,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "desired_goal",
        out_key: NestedKey = "action",
    ) -> None:
        net = _CVAENet(
            observation_dim, goal_dim, action_dim, num_cells, latent_dim, kl_weight, latent_clip
        )
        in_keys = [observation_key, goal_key] if goal_dim else [observation_key]
        super().__init__(net, in_keys=in_keys, out_keys=[out_key])

    def negative_elbo(self, tensordict, action: Tensor) -> Tensor:
        """Per-sample negative ELBO ``(*B,)`` of ``action`` at the tensordict's ``s`` (and ``g``).

        Args:
            tensordict: holds the actor's ``in_keys``.
            action: dataset actions ``(*B, action_dim)``.

        Returns:
            Reconstruction error plus ``kl_weight`` times the KL, per sample.
        """
        return self.module.negative_elbo(*(tensordict.get(k) for k in self.in_keys), action=action)

    def sample(self, observation: Tensor, goal: Tensor | None, num_samples: int) -> Tensor:
        """``num_samples`` actions per row: ``(*B, obs_dim), (*B, goal_dim) -> (*B, n, A)``."""
        expand = (*observation.shape[:-1], num_samples)
        obs = observation.unsqueeze(-2).expand(*expand, observation.shape[-1])
        if goal is not None:
            goal = goal.unsqueeze(-2).expand(*expand, goal.shape[-1])
        return self.module(obs, goal)


class _CVAENet(nn.Module):
    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        action_dim: int,
        num_cells: Sequence[int],
        latent_dim: int | None,
        kl_weight: float,
        latent_clip: float | None,
    ) -> None:
        super().__init__()
        _check_dims(observation_dim, goal_dim, action_dim)
        latent_dim = 2 * action_dim if latent_dim is None else latent_dim
        if latent_dim < 1 or kl_weight < 0 or (latent_clip is not None and latent_clip <= 0):
            raise ValueError(
                f"need latent_dim >= 1, kl_weight >= 0 and latent_clip > 0 (or None), got "
                f"{latent_dim}, {kl_weight}, {latent_clip}."
            )
        self.goal_dim = goal_dim
        self.latent_dim = latent_dim
        self.kl_weight = kl_weight
        self.latent_clip = latent_clip
        self.deterministic = False
        self.observation_norm = Standardize(observation_dim)
        self.goal_norm = Standardize(max(goal_dim, 1))
        context = observation_dim + goal_dim
        cells = list(num_cells)
        self.encoder = MLP(
            in_features=context + action_dim, out_features=2 * latent_dim, num_cells=cells
        )
        self.decoder = MLP(
            in_features=context + latent_dim, out_features=action_dim, num_cells=cells
        )

    def decode(self, context: Tensor, z: Tensor) -> Tensor:
        return torch.tanh(self.decoder(torch.cat([context, z], dim=-1)))

    def negative_elbo(self, observation: Tensor, goal: Tensor | None = None, *, action: Tensor):
        context = _standardised_context(self, observation, goal)
        if action.shape[:-1] != context.shape[:-1]:
            raise ValueError(
                f"action batch shape {tuple(action.shape[:-1])} does not match the observation's "
                f"{tuple(context.shape[:-1])}."
            )
        mu, log_std = self.encoder(torch.cat([context, action], dim=-1)).chunk(2, dim=-1)
        log_std = log_std.clamp(-4.0, 15.0)  # BCQ's bounds: no overflow of exp
        z = mu + log_std.exp() * torch.randn_like(mu)
        recon = (self.decode(context, z) - action).pow(2).sum(-1)
        kl = 0.5 * (mu.pow(2) + (2 * log_std).exp() - 1.0 - 2 * log_std).sum(-1)
        return recon + self.kl_weight * kl

    def forward(self, observation: Tensor, goal: Tensor | None = None) -> Tensor:
        context = _standardised_context(self, observation, goal)
        shape = (*context.shape[:-1], self.latent_dim)
        if self.deterministic:
            z = context.new_zeros(shape)
        else:
            z = torch.randn(shape, dtype=context.dtype, device=context.device)
            if self.latent_clip is not None:
                z = z.clamp(-self.latent_clip, self.latent_clip)
        return self.decode(context, z)
