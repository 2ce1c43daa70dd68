"""VAEs whose latent l2 distance is one of MBOLD's baseline planning costs.

MBOLD (Tian et al., ICLR 2021, https://arxiv.org/abs/2012.15373, Sec. 5.3 and figure 5)
compares its learned distance with ``d(s, g) = ||e(s) - e(g)||_2``, ``e`` the encoder of a VAE
trained on the dataset's observations, the reward of RIG (Nair et al. 2018,
https://arxiv.org/abs/1807.04742). This module holds the VAEs (:class:`ConvVAE` for 64x64
frames, :class:`StateVAE` for flat states) and the planning cost
(:class:`VAELatentDistance`); the loss is
:class:`~torchrl_goalplan.objectives.vae.VAELoss`.

The distance uses the posterior means ``mu(s)``, as RIG does.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["ConvVAE", "StateVAE", "VAELatentDistance"]


class _VAEBase(nn.Module):
    latent_dim: int

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    def decode(self, z: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, x: Tensor, *, sample: bool = True) -> tuple[Tensor, Tensor, Tensor]:
        """Returns ``(reconstruction, mu, logvar)``; ``sample=False`` decodes ``mu``."""
        mu, logvar = self.encode(x)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if sample else mu
        return self.decode(z), mu, logvar


class ConvVAE(_VAEBase):
    """Convolutional VAE on square frames (TorchRL's uint8 ``(H, W, C)`` layout).

    Encoder: ``len(filters)`` stride-2 convs (kernel 4, ReLU), then linear layers to ``mu`` and
    ``logvar``; decoder: the mirror image with transposed convs and a sigmoid.

    Args:
        latent_dim: size of the latent.

    Keyword Args:
        image_size: side of the frames (divisible by ``2 ** len(filters)``). Default 64.
        channels: image channels. Default 3.
        filters: encoder widths. Default ``(32, 64, 128, 256)``.

    Shapes:
        ``encode``: ``(*B, H, W, C)`` uint8 or float in ``[0, 255]`` ``-> mu, logvar (*B, L)``;
        ``decode``: ``(*B, L) -> (*B, H, W, C)`` float in ``[0, 255]``.

    Examples:
        >>> import torch
        >>> vae = ConvVAE(8, image_size=16, filters=(4, 8))
        >>> frames = torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8)
        >>> recon, mu, logvar = vae(frames)
        >>> recon.shape, mu.shape
        (torch.Size([2, 16, 16, 3]), torch.Size([2, 8]))
    """

    def __init__(
        self,
        latent_dim: int,
        *,
        image_size: int = 64,
        channels: int = 3,
        filters: Sequence[int] = (32, 64, 128, 256),
    ) -> None:
        super().__init__()
        filters = tuple(int(f) for f in filters)
        if latent_dim < 1 or not filters:
            raise ValueError(f"need latent_dim >= 1 and filters, got {latent_dim}, {filters}")
        if image_size % (2 ** len(filters)):
            raise ValueError(
                f"image_size={image_size} is not divisible by 2**len(filters)={2 ** len(filters)}"
            )
        self.latent_dim = int(latent_dim)
        self.image_size = int(image_size)
        self.channels = int(channels)
        self.bottom = image_size // 2 ** len(filters)
        enc: list[nn.Module] = []
        c = channels
        for f in filters:
            enc += [nn.Conv2d(c, f, 4, stride=2, padding=1), nn.ReLU()]
            c = f
        self.encoder = nn.Sequential(*enc, nn.Flatten())
        flat = c * self.bottom * self.bottom
        self.to_stats = nn.Linear(flat, 2 * latent_dim)
        self.from_latent = nn.Linear(latent_dim, flat)
        dec: list[nn.Module] = []
        widths = (*reversed(filters[:-1]), channels)
        for i, f in enumerate(widths):
            dec.append(nn.ConvTranspose2d(c, f, 4, stride=2, padding=1))
            dec.append(nn.ReLU() if i < len(widths) - 1 else nn.Sigmoid())
            c = f
        self.decoder = nn.Sequential(*dec)
        self._last_width = filters[-1]

    def _check(self, x: Tensor) -> None:
        if x.ndim < 3 or x.shape[-3:] != (self.image_size, self.image_size, self.channels):
            raise ValueError(
                f"frames must be (*B, {self.image_size}, {self.image_size}, {self.channels}), "
                f"got {tuple(x.shape)}"
            )

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Posterior ``(mu, logvar)``, each ``(*B, latent_dim)``."""
        self._check(x)
        batch = x.shape[:-3]
        img = x.reshape(-1, *x.shape[-3:]).permute(0, 3, 1, 2).float() / 255.0
        stats = self.to_stats(self.encoder(img))
        mu, logvar = stats.chunk(2, -1)
        return mu.reshape(*batch, -1), logvar.reshape(*batch, -1)

    def decode(self, z: Tensor) -> Tensor:
        """Frames ``(*B, H, W, C)`` in ``[0, 255]`` from latents ``(*B, latent_dim)``."""
        batch = z.shape[:-1]
        h = self.from_latent(z.reshape(-1, self.latent_dim))
        h = h.reshape(-1, self._last_width, self.bottom, self.bottom)
        out = self.decoder(h).permute(0, 2, 3, 1) * 255.0
        return out.reshape(*batch, *out.shape[1:])


class StateVAE(_VAEBase):
    """MLP VAE on flat states (inputs standardised with :meth:`fit_normalization`).

    Args:
        observation_dim: size of the state.
        latent_dim: size of the latent.

    Keyword Args:
        num_cells: hidden widths of the encoder (the decoder mirrors them). Default (256, 256).

    Examples:
        >>> import torch
        >>> vae = StateVAE(5, 2, num_cells=(16,))
        >>> recon, mu, logvar = vae(torch.randn(4, 5))
        >>> recon.shape, mu.shape
        (torch.Size([4, 5]), torch.Size([4, 2]))
    """

    def __init__(
        self, observation_dim: int, latent_dim: int, *, num_cells: Sequence[int] = (256, 256)
    ) -> None:
        super().__init__()
        if observation_dim < 1 or latent_dim < 1:
            raise ValueError(
                f"need observation_dim, latent_dim >= 1, got {observation_dim}, {latent_dim}"
            )
        self.observation_dim = int(observation_dim)
        self.latent_dim = int(latent_dim)

        def mlp(i: int, cells: Sequence[int], o: int) -> nn.Sequential:
            layers: list[nn.Module] = []
            for c in cells:
                layers += [nn.Linear(i, c), nn.ReLU()]
                i = c
            return nn.Sequential(*layers, nn.Linear(i, o))

        self.encoder = mlp(observation_dim, num_cells, 2 * latent_dim)
        self.decoder = mlp(latent_dim, tuple(reversed(num_cells)), observation_dim)
        self.register_buffer("loc", torch.zeros(observation_dim))
        self.register_buffer("scale", torch.ones(observation_dim))

    @torch.no_grad()
    def fit_normalization(self, observation: Tensor, eps: float = 1e-6) -> None:
        """Sets the input standardisation from ``(N, D)`` dataset states."""
        obs = observation.reshape(-1, self.observation_dim).to(self.loc)
        std = obs.std(0)
        self.loc.copy_(obs.mean(0))
        self.scale.copy_(torch.where(std > eps, std, torch.ones_like(std)))

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Posterior ``(mu, logvar)``, each ``(*B, latent_dim)``."""
        if x.shape[-1] != self.observation_dim:
            raise ValueError(f"states must be (*B, {self.observation_dim}), got {tuple(x.shape)}")
        mu, logvar = self.encoder((x - self.loc) / self.scale).chunk(2, -1)
        return mu, logvar

    def decode(self, z: Tensor) -> Tensor:
        """States ``(*B, D)`` from latents ``(*B, latent_dim)``."""
        return self.decoder(z) * self.scale + self.loc


class VAELatentDistance(nn.Module):
    """Planning cost ``||mu(s_h) - mu(g)||_2`` on the last prediction (MBOLD's VAE baseline).

    A :class:`~torchrl_goalplan.planners.PlanningCost`: ``cost(predicted (M, h, *obs_shape),
    goal (M, *obs_shape)) -> (M,)``; the goal must be a full observation (a goal image).

    Args:
        vae: a :class:`ConvVAE` or :class:`StateVAE` (or any module with ``encode``).

    Examples:
        >>> import torch
        >>> cost = VAELatentDistance(StateVAE(5, 2, num_cells=(16,)))
        >>> cost(torch.randn(3, 4, 5), torch.randn(3, 5)).shape
        torch.Size([3])
    """

    def __init__(self, vae: _VAEBase) -> None:
        super().__init__()
        self.vae = vae

    def forward(self, predicted: Tensor, goal: Tensor) -> Tensor:
        """Latent l2 distance of the last predicted observation to the goal, ``(M,)``.

        Raises:
            ValueError: if the goal is not an observation of the predicted kind (e.g. an
                achieved-goal vector given for a state observation).
        """
        if goal.shape[1:] != predicted.shape[2:]:
            raise ValueError(
                f"VAELatentDistance encodes the goal like an observation: it needs a goal "
                f"observation of shape {tuple(predicted.shape[2:])} (e.g. a goal image), got a "
                f"goal of shape {tuple(goal.shape[1:])}"
            )
        mu_s, _ = self.vae.encode(predicted[:, -1])
        mu_g, _ = self.vae.encode(goal)
        return (mu_s - mu_g.to(mu_s.dtype)).norm(dim=-1)
