"""Autoregressive prior over TAP's latent codes, ``p(z_t | z_<t, s_1)``.

Jiang et al. 2022, "Efficient Planning in a Compact Latent Action Space",
https://arxiv.org/abs/2208.10291. The prior is a causal (GPT-style) transformer over the code
sequence of the frozen :class:`~torchrl_goalplan.modules.trajectory_vqvae.TrajectoryVQVAE`,
conditioned on the first state (with the goal appended in goal-conditioned mode). The state goes
through an MLP; its embedding is the first token (so the first code is predicted from the state
alone) and, as in the original code, is also added to every token.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchrl_goalplan.modules.trajectory_vqvae import GPTBlock, init_gpt_weights

__all__ = ["LatentPrior"]


class LatentPrior(nn.Module):
    """Causal transformer prior ``p(z_t | z_<t, s_1)`` over ``K`` discrete codes.

    The input sequence is ``[e(s_1), emb(z_1), ..., emb(z_t)]`` plus positional embeddings plus
    ``e(s_1)`` at every position, where ``e`` is a two-layer ReLU MLP; output ``i`` gives the logits
    of ``z_{i+1}``. Defaults follow the TAP code (4 layers, 4 heads, embedding 128, dropout 0.1,
    ``K = 512``; 8 codes per 24-step chunk).

    Args:
        state_dim: dimension of the conditioning state ``S`` (observation, plus goal in
            goal-conditioned mode).
        num_codes: ``K``, the VQ-VAE's codebook size.

    Keyword Args:
        max_codes: longest code sequence modelled (``horizon / latent_step`` of the VQ-VAE).
        embed_dim: embedding size ``E``.
        num_layers: transformer blocks.
        num_heads: attention heads.
        dropout: dropout probability.
        state_hidden_dim: hidden size of the state MLP (default ``embed_dim``).

    Examples:
        >>> prior = LatentPrior(state_dim=3, num_codes=8, max_codes=4, embed_dim=16,
        ...                     num_layers=1, num_heads=2)
        >>> codes = torch.randint(0, 8, (5, 2))
        >>> prior(codes, torch.randn(5, 3)).shape      # logits of z_1, z_2, z_3
        torch.Size([5, 3, 8])
        >>> prior.log_prob(codes, torch.randn(5, 3)).shape
        torch.Size([5])
    """

    def __init__(
        self,
        state_dim: int,
        num_codes: int = 512,
        *,
        max_codes: int = 8,
        embed_dim: int = 128,
        num_layers: int = 4,
        num_heads: int = 4,
        dropout: float = 0.1,
        state_hidden_dim: int | None = None,
    ):
        super().__init__()
        hidden = embed_dim if state_hidden_dim is None else state_hidden_dim
        self.state_dim = state_dim
        self.num_codes = num_codes
        self.max_codes = max_codes
        self.embed_dim = embed_dim
        self.tok_emb = nn.Embedding(num_codes, embed_dim)
        self.pos_emb = nn.Parameter(torch.zeros(1, max_codes, embed_dim))
        self.state_mlp = nn.Sequential(
            nn.Linear(state_dim, hidden), nn.ReLU(), nn.Linear(hidden, embed_dim)
        )
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.Sequential(
            *[GPTBlock(embed_dim, num_heads, dropout) for _ in range(num_layers)]
        )
        self.ln_f = nn.LayerNorm(embed_dim)
        self.head = nn.Linear(embed_dim, num_codes, bias=False)
        self.apply(init_gpt_weights)

    def forward(self, codes: Tensor, state: Tensor) -> Tensor:
        """Logits of every next code.

        Args:
            codes: ``(M, t)`` int64 codes ``z_1..z_t`` with ``0 <= t < max_codes`` (``t = 0``:
                an empty ``(M, 0)`` tensor).
            state: ``(M, S)`` conditioning states.

        Returns:
            ``(M, t + 1, K)`` logits; row ``i`` is ``log p(z_{i+1} | z_<=i, s_1)`` up to a
            constant and depends on ``codes[:, :i]`` only.
        """
        t = codes.shape[1]
        if t >= self.max_codes:
            raise ValueError(f"got {t} codes, the prior models at most {self.max_codes}")
        s = self.state_mlp(state.to(self.pos_emb.dtype))[:, None]  # (M, 1, E)
        tokens = torch.cat([torch.zeros_like(s), self.tok_emb(codes)], dim=1)  # (M, t + 1, E)
        x = self.drop(tokens + self.pos_emb[:, : t + 1] + s)
        return self.head(self.ln_f(self.blocks(x)))

    def next_log_prob(self, codes: Tensor, state: Tensor) -> Tensor:
        """Log-probabilities of the next code only.

        Args:
            codes: ``(M, t)`` int64 prefix.
            state: ``(M, S)`` states.

        Returns:
            ``(M, K)`` normalised log-probabilities of ``z_{t+1}``.
        """
        logits = self(codes, state)[:, -1]
        return F.log_softmax(logits.to(torch.promote_types(logits.dtype, torch.float32)), dim=-1)

    def next_log_prob_step(
        self, last_code: Tensor | None, state: Tensor, cache: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Incremental :meth:`next_log_prob`: feeds one more token, reusing cached keys/values.

        With ``cache`` holding the transformer's keys and values for the tokens
        ``[e(s_1), z_1, ..., z_{t-1}]`` of each row, this runs the transformer on the token of
        ``z_t`` only and returns ``log p(z_{t+1} | z_<=t, s_1)``, equal to
        ``next_log_prob(z_1..z_t, s_1)`` up to floating-point rounding. The first call
        (``cache=None``, ``last_code=None``) feeds the state token and gives ``log p(z_1 | s_1)``.
        Rows of the returned cache can be reordered with ``cache.index_select(2, rows)``.

        Args:
            last_code: ``(M,)`` int64 code ``z_t`` of every row, ``None`` on the first call.
            state: ``(M, S)`` conditioning states.
            cache: ``(num_layers, 2, M, H, t, E / H)`` cache from the previous call, or ``None``.

        Returns:
            A tuple ``(log_prob, cache)``: ``(M, K)`` normalised log-probabilities of the next code
            and the ``(num_layers, 2, M, H, t + 1, E / H)`` cache.

        Examples:
            >>> prior = LatentPrior(state_dim=3, num_codes=8, max_codes=4, embed_dim=16,
            ...                     num_layers=1, num_heads=2).eval()
            >>> codes, state = torch.randint(0, 8, (5, 2)), torch.randn(5, 3)
            >>> lp, cache = prior.next_log_prob_step(None, state)
            >>> lp, cache = prior.next_log_prob_step(codes[:, 0], state, cache)
            >>> lp, cache = prior.next_log_prob_step(codes[:, 1], state, cache)
            >>> torch.allclose(lp, prior.next_log_prob(codes, state), atol=1e-5)
            True
        """
        t = 0 if cache is None else cache.shape[4]
        if (last_code is None) != (t == 0):
            raise ValueError("last_code must be None exactly on the first call (cache=None)")
        if t >= self.max_codes:
            raise ValueError(f"got {t} codes, the prior models at most {self.max_codes}")
        s = self.state_mlp(state.to(self.pos_emb.dtype))  # (M, E)
        token = torch.zeros_like(s) if last_code is None else self.tok_emb(last_code)
        x = (token + s)[:, None] + self.pos_emb[:, t : t + 1]  # (M, 1, E)
        new_kv = []
        for i, block in enumerate(self.blocks):
            x, kv = block.forward_cached(x, None if cache is None else cache[i])
            new_kv.append(kv)
        logits = self.head(self.ln_f(x[:, 0]))
        # normalise in at least float32 (also for bfloat16 weights): the planner weighs these
        # log-probabilities by 500, far above bfloat16's resolution
        logits = logits.to(torch.promote_types(self.pos_emb.dtype, torch.float32))
        new_cache = torch.stack(new_kv)  # (layers, 2, M, H, 1, E / H)
        if cache is not None:
            new_cache = torch.cat([cache.to(new_cache.dtype), new_cache], dim=4)
        return F.log_softmax(logits, dim=-1), new_cache

    def log_prob(self, codes: Tensor, state: Tensor) -> Tensor:
        """Log-likelihood ``sum_t log p(z_t | z_<t, s_1)`` of whole code sequences.

        Args:
            codes: ``(M, m)`` int64 codes, ``1 <= m <= max_codes``.
            state: ``(M, S)`` states.

        Returns:
            ``(M,)`` log-likelihoods.
        """
        logp = F.log_softmax(self(codes[:, :-1], state), dim=-1)  # (M, m, K)
        return logp.gather(-1, codes[..., None]).squeeze(-1).sum(-1)
