"""ELBO loss of the VAEs behind MBOLD's latent-distance baseline.

Tian et al., ICLR 2021 (https://arxiv.org/abs/2012.15373), Sec. 5.3: the latent l2 distance of a
VAE (as in RIG, Nair et al. 2018, https://arxiv.org/abs/1807.04742) is one of the planning costs
MBOLD's learned distance is compared with. The VAE is
:class:`~torchrl_goalplan.modules.vae.ConvVAE` (frames) or
:class:`~torchrl_goalplan.modules.vae.StateVAE` (states); the cost is
:class:`~torchrl_goalplan.modules.vae.VAELatentDistance`.
"""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictParams
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

__all__ = ["VAELoss"]


class VAELoss(LossModule):
    r"""Negative ELBO: squared reconstruction error plus ``beta`` times the KL to ``N(0, I)``.

    .. math::

        \mathcal L = \frac{1}{B}\sum_b \Big[\big\|(\hat x_b - x_b) / c\big\|_2^2
            + \beta\,\mathrm{KL}\big(N(\mu_b, \sigma_b^2) \,\|\, N(0, I)\big)\Big],

    a Gaussian decoder with unit variance in units of ``c`` (``scale``: 255 for uint8 frames,
    so that errors are in ``[0, 1]`` pixel units; 1 for states).

    Args:
        vae: a :class:`~torchrl_goalplan.modules.vae.ConvVAE` /
            :class:`~torchrl_goalplan.modules.vae.StateVAE` (``forward(x) -> (recon, mu,
            logvar)``).

    Keyword Args:
        beta: weight of the KL term. Default 1.
        scale: divisor of the reconstruction error. Default 1.

    Keys (``set_keys``): ``observation`` (default ``"observation"``; ``"pixels"`` for frames).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.modules.vae import StateVAE
        >>> loss = VAELoss(StateVAE(5, 2, num_cells=(16,)), beta=0.5)
        >>> out = loss(TensorDict(observation=torch.randn(8, 5), batch_size=[8]))
        >>> (out["loss_reconstruction"] + out["loss_kl"]).backward()
        >>> sorted(out.keys())
        ['kl', 'loss_kl', 'loss_reconstruction']
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the loss.

        Attributes:
            observation: what the VAE encodes and reconstructs.
        """

        observation: NestedKey = "observation"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    vae_network: nn.Module
    vae_network_params: TensorDictParams
    target_vae_network_params: TensorDictParams

    def __init__(self, vae: nn.Module, *, beta: float = 1.0, scale: float = 1.0) -> None:
        if beta < 0 or scale <= 0:
            raise ValueError(f"need beta >= 0 and scale > 0, got {beta}, {scale}")
        super().__init__()
        self.convert_to_functional(vae, "vae_network")
        self.beta = float(beta)
        self.scale = float(scale)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read by :meth:`forward`."""
        return [self.tensor_keys.observation]

    @in_keys.setter
    def in_keys(self, values) -> None:  # set by the base class
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Computes the loss terms.

        Args:
            tensordict: a batch holding the observation key.

        Returns:
            TensorDict with ``loss_reconstruction``, ``loss_kl`` (``beta``-weighted) and the
            detached unweighted ``kl``.
        """
        x = tensordict.get(self.tensor_keys.observation, None)
        if x is None:
            raise KeyError(f"missing the observation key {self.tensor_keys.observation!r}")
        with self.vae_network_params.to_module(self.vae_network, preserve_module_state=False):
            recon, mu, logvar = self.vae_network(x)
        n = mu.shape[:-1].numel()
        err = ((recon - x.to(recon.dtype)) / self.scale).pow(2)
        rec = err.sum() / n
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum() / n
        return TensorDict(
            {"loss_reconstruction": rec, "loss_kl": self.beta * kl, "kl": kl.detach()},
            batch_size=[],
        )
