"""Training loss of TAP's latent prior: cross-entropy on the codes of a frozen VQ-VAE.

Jiang et al. 2022, "Efficient Planning in a Compact Latent Action Space",
https://arxiv.org/abs/2208.10291. The VQ-VAE is trained first; its encoder then maps each
``[B, T]`` trajectory chunk to ``T / L`` codes, and the prior
:class:`~torchrl_goalplan.modules.latent_prior.LatentPrior` learns
``p(z_t | z_<t, s_1)`` by maximum likelihood.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_goalplan.modules.latent_prior import LatentPrior
from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE
from torchrl_goalplan.objectives.vqvae import read_trajectory

__all__ = ["LatentPriorLoss"]


class LatentPriorLoss(LossModule):
    """Cross-entropy of the prior on the codes of the frozen VQ-VAE.

    ``loss_prior = mean_{b,t} -log p(z_t | z_<t, s_1)`` where ``z = vqvae.encode_indices(x)`` is
    computed without gradient and without updating the codebook, and ``s_1`` is the first state
    of each chunk (goal appended in goal-conditioned mode). The VQ-VAE is kept in eval mode
    (no dropout) whatever ``train()`` is called with, so its codes are deterministic; only the
    prior receives gradients. Optimise ``loss.prior.parameters()``.

    Diagnostics (detached): ``prior_accuracy`` (argmax = code) and ``prior_perplexity``
    (``exp(loss_prior)``).

    Args:
        prior: the :class:`~torchrl_goalplan.modules.latent_prior.LatentPrior`.
        vqvae: the trained :class:`~torchrl_goalplan.modules.trajectory_vqvae.TrajectoryVQVAE`.

    Keyword Args:
        goal_conditioned: append ``tensor_keys.goal`` to the observation.

    Examples:
        >>> from torchrl_goalplan.modules.latent_prior import LatentPrior
        >>> from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE
        >>> vqvae = TrajectoryVQVAE(3, 2, horizon=6, num_codes=8, code_dim=4, embed_dim=8,
        ...                         num_layers=1, num_heads=2)
        >>> prior = LatentPrior(3, 8, max_codes=2, embed_dim=8, num_layers=1, num_heads=2)
        >>> loss = LatentPriorLoss(prior, vqvae)
        >>> td = TensorDict({"observation": torch.randn(4, 6, 3), "action": torch.randn(4, 6, 2),
        ...                  "return_to_go": torch.randn(4, 6, 1),
        ...                  ("next", "reward"): torch.randn(4, 6, 1)}, batch_size=[4, 6])
        >>> out = loss(td)
        >>> out["loss_prior"].backward()
        >>> vqvae.embed.weight.grad is None
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``set_keys(name=key)``), with their defaults.

        Attributes:
            observation: ``(B, T, obs_dim)`` states. ``"observation"``.
            goal: ``(B, T, goal_dim)`` goals (goal-conditioned mode only). ``"desired_goal"``.
            action: ``(B, T, A)`` actions. ``"action"``.
            reward: ``(B, T, 1)`` rewards. ``("next", "reward")``.
            return_to_go: ``(B, T, 1)`` returns-to-go. ``"return_to_go"``.
        """

        observation: NestedKey = "observation"
        goal: NestedKey = "desired_goal"
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        return_to_go: NestedKey = "return_to_go"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys: ClassVar[list[str]] = ["loss_prior", "prior_accuracy", "prior_perplexity"]

    def __init__(
        self, prior: LatentPrior, vqvae: TrajectoryVQVAE, *, goal_conditioned: bool = False
    ):
        super().__init__()
        if prior.num_codes != vqvae.num_codes:
            raise ValueError(
                f"prior has {prior.num_codes} codes but the VQ-VAE has {vqvae.num_codes}"
            )
        self.prior = prior
        self.vqvae = vqvae
        self.goal_conditioned = goal_conditioned
        self.vqvae.eval()

    def train(self, mode: bool = True) -> LatentPriorLoss:
        """Sets the prior's mode; the frozen VQ-VAE always stays in eval mode.

        Args:
            mode: training mode of the prior.

        Returns:
            ``self``.
        """
        super().train(mode)
        self.vqvae.eval()
        return self

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read by :meth:`forward`."""
        keys = self.tensor_keys
        out = [keys.observation, keys.action, keys.reward, keys.return_to_go]
        return out + [keys.goal] if self.goal_conditioned else out

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes the prior's cross-entropy on a ``[B, T]`` batch.

        Args:
            tensordict: batch with the keys of :attr:`tensor_keys`. Not modified.

        Returns:
            A TensorDict (batch size ``[]``) with ``loss_prior`` and the detached
            ``prior_accuracy`` and ``prior_perplexity``.
        """
        state, action, reward, rtg = read_trajectory(
            tensordict, self.tensor_keys, self.goal_conditioned
        )
        with torch.no_grad():
            codes = self.vqvae.encode_indices(self.vqvae.make_tokens(state, action, reward, rtg))
        logits = self.prior(codes[:, :-1], state[:, 0])  # (B, M, K)
        loss = F.cross_entropy(logits.flatten(0, 1), codes.flatten())
        accuracy = (logits.argmax(-1) == codes).float().mean()
        return TensorDict(
            {
                "loss_prior": loss,
                "prior_accuracy": accuracy.detach(),
                "prior_perplexity": loss.detach().exp(),
            },
            batch_size=[],
        )
