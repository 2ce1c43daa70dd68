"""TAP's models and their optimiser: the trajectory VQ-VAE and the latent prior."""

from __future__ import annotations

from typing import Any

import torch

from torchrl_goalplan.distributed import clip_grad_norm_
from torchrl_goalplan.modules.latent_prior import LatentPrior
from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE

__all__ = ["build_tap_models", "transformer_adamw"]


def transformer_adamw(model: torch.nn.Module, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW with weight decay on weight matrices only (not biases, norms, embeddings).

    The original code's per-parameter groups, betas ``(0.9, 0.95)``.

    Args:
        model: the transformer.
        lr: learning rate.
        weight_decay: decay of the weight matrices.

    Returns:
        The optimiser (fused where torch has it for the parameters' device).

    Examples:
        >>> opt = transformer_adamw(torch.nn.Linear(3, 2), 1e-3, 0.1)
        >>> [g["weight_decay"] for g in opt.param_groups]
        [0.1, 0.0]
    """
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        is_matrix = p.dim() >= 2 and "pos_emb" not in name and "tok_emb" not in name
        (decay if is_matrix else no_decay).append(p)
    groups = [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    fused = all(p.device.type in ("cpu", "cuda") for p in decay + no_decay)
    return torch.optim.AdamW(groups, lr=lr, betas=(0.9, 0.95), fused=fused or None)


def build_tap_models(state_dim: int, action_dim: int, cfg: Any) -> tuple[Any, Any]:
    """TAP's trajectory VQ-VAE and its latent prior, sized by ``cfg``.

    Args:
        state_dim: size of the conditioning state (goal-conditioned TAP: state and goal).
        action_dim: size of the action.
        cfg: any object with ``horizon``, ``latent_step``, ``num_codes``, ``code_dim``,
            ``embed_dim``, ``num_layers``, ``num_heads`` and ``dropout`` (a :class:`TAPConfig`).

    Returns:
        ``(vqvae, prior)``: :class:`~torchrl_goalplan.modules.trajectory_vqvae.TrajectoryVQVAE`
        and :class:`~torchrl_goalplan.modules.latent_prior.LatentPrior` over its codes.

    Examples:
        >>> from torchrl_goalplan.recipes.tap import TAPConfig
        >>> cfg = TAPConfig.from_sources(preset="quick")
        >>> vqvae, prior = build_tap_models(11, 3, cfg)
        >>> vqvae.num_latents
        8
    """
    size = dict(embed_dim=cfg.embed_dim, num_layers=cfg.num_layers, num_heads=cfg.num_heads)
    vqvae = TrajectoryVQVAE(
        state_dim,
        action_dim,
        horizon=cfg.horizon,
        latent_step=cfg.latent_step,
        num_codes=cfg.num_codes,
        code_dim=cfg.code_dim,
        dropout=cfg.dropout,
        **size,
    )
    prior = LatentPrior(
        state_dim, cfg.num_codes, max_codes=vqvae.num_latents, dropout=cfg.dropout, **size
    )
    return vqvae, prior


def _clipped_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, model: torch.nn.Module):
    """One step with gradient-norm clipping at 1 (the original code), of the ranks' mean."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    clip_grad_norm_(model.parameters(), 1.0)
    optimizer.step()
