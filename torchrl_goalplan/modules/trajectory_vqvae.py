"""State-conditioned trajectory VQ-VAE of the Trajectory Autoencoding Planner (TAP).

Jiang et al. 2022, "Efficient Planning in a Compact Latent Action Space",
https://arxiv.org/abs/2208.10291 (reproduced by Erciyes, paper 003 of this package).

A trajectory chunk of ``T`` steps is a sequence of tokens ``x_t = (s_t, a_t, r_t, R_t)`` (state,
action, reward, return-to-go). The model

1. embeds each token, adds a learned positional embedding and runs a causal (GPT-style)
   transformer encoder;
2. max-pools the ``T`` features with kernel = stride = ``L`` (the latent step, 3 by default) to
   ``T / L`` features and projects them to the code dimension ``D``;
3. quantises each feature to its nearest code of a ``K x D`` codebook learnt by exponential moving
   averages (:class:`VectorQuantizerEMA`), with straight-through gradients;
4. decodes: each code is projected to the embedding size and the embedding of the first state
   ``s_1`` is added (state conditioning), the ``T / L`` latents are repeated ``L`` times to ``T``
   steps, positional embeddings are added, a causal transformer decoder and a linear head predict
   the ``T`` tokens. Predicted states are residuals on ``s_1`` as in the original code.

Because the decoder is causal and each code is repeated over its own ``L`` steps, decoding the
first ``m`` codes gives exactly the first ``m * L`` steps of the full decoding: the beam search of
:mod:`torchrl_goalplan.planners.latent_beam` decodes partial plans this way.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import Tensor, nn

from torchrl_goalplan.distributed import all_reduce_sum_, broadcast_

__all__ = [
    "CausalSelfAttention",
    "GPTBlock",
    "VectorQuantizerEMA",
    "TrajectoryVQVAE",
    "init_gpt_weights",
]


def init_gpt_weights(module: nn.Module) -> None:
    """GPT-2 initialisation used by the original TAP code.

    Linear and embedding weights ``N(0, 0.02)``, biases zero, layer norms identity. Apply with
    ``model.apply(init_gpt_weights)``.

    Args:
        module: a sub-module (called by :meth:`torch.nn.Module.apply`).
    """
    if isinstance(module, nn.Linear | nn.Embedding):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
        if isinstance(module, nn.Linear) and module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


def _softmax(x: Tensor) -> Tensor:
    """Softmax over the last dimension, in place on ``x`` (rows need one finite entry).

    Written out because ATen's CPU softmax is ~10x slower than these three element-wise ops
    on the short rows (a few to ~30 keys) of incremental decoding.
    """
    x = x.sub_(x.amax(-1, keepdim=True)).exp_()
    return x.div_(x.sum(-1, keepdim=True))


class CausalSelfAttention(nn.Module):
    """Multi-head self-attention with a causal mask (token ``t`` attends to ``<= t`` only).

    Args:
        embed_dim: token embedding size ``E`` (divisible by ``num_heads``).
        num_heads: number of heads.
        dropout: dropout on the attention weights and on the output projection.

    Examples:
        >>> attn = CausalSelfAttention(8, 2)
        >>> attn(torch.zeros(3, 5, 8)).shape
        torch.Size([3, 5, 8])
    """

    def __init__(self, embed_dim: int, num_heads: int, dropout: float = 0.1):
        super().__init__()
        if embed_dim % num_heads != 0:
            raise ValueError(f"embed_dim={embed_dim} is not divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.qkv = nn.Linear(embed_dim, 3 * embed_dim)
        self.proj = nn.Linear(embed_dim, embed_dim)
        self.attn_dropout = float(dropout)
        self.resid_dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        """Attends causally over the sequence.

        Args:
            x: ``(B, T, E)`` tokens.

        Returns:
            ``(B, T, E)`` outputs; output ``t`` depends on inputs ``<= t`` only.
        """
        b, t, e = x.shape
        q, k, v = self.qkv(x).split(e, dim=-1)
        # (B, H, T, E / H)
        q, k, v = (
            y.view(b, t, self.num_heads, e // self.num_heads).transpose(1, 2) for y in (q, k, v)
        )
        y = F.scaled_dot_product_attention(
            q, k, v, is_causal=True, dropout_p=self.attn_dropout if self.training else 0.0
        )
        y = y.transpose(1, 2).reshape(b, t, e)
        return self.resid_dropout(self.proj(y))

    def forward_cached(
        self, x: Tensor, past: Tensor | None = None, group: int = 1
    ) -> tuple[Tensor, Tensor]:
        """Attends from new tokens over cached keys/values of earlier tokens (incremental decoding).

        The ``t`` new tokens of a row come after the ``P`` cached tokens of its parent row: new
        token ``i`` attends to the ``P`` cached tokens and to the new tokens ``<= i``, so the
        outputs equal those of :meth:`forward` on the whole sequence, at the new positions. Rows
        ``g * group .. (g + 1) * group - 1`` of ``x`` share the cached row ``g`` (the
        continuations of one beam), which is read without being copied ``group`` times.

        Args:
            x: ``(B * group, t, E)`` new tokens.
            past: ``(2, B, H, P, E / H)`` cached keys and values of the earlier tokens, or
                ``None`` (``P = 0``).
            group: rows of ``x`` per cached row.

        Returns:
            A tuple ``(y, kv)``: ``(B * group, t, E)`` outputs and the ``(2, B * group, H, t,
            E / H)`` keys and values of the new tokens. The cache of the next call is
            ``torch.cat([past.index_select(1, rows // group), kv], dim=3)``.
        """
        b, t, e = x.shape
        h = self.num_heads
        dh = e // h
        if b % group:
            raise ValueError(f"{b} rows are not a multiple of group={group}")
        raw = self.qkv(x)  # (B G, t, 3E); the rows of a beam's continuations are adjacent
        # The attention itself runs in at least float32, also under autocast: its matrices are
        # tiny, and reduced-precision batched matmuls of such shapes are ~8x slower on CPU.
        raw = raw.to(torch.promote_types(raw.dtype, torch.float32))
        with torch.autocast(x.device.type, enabled=False):
            y = self._cached_attention(raw, past, group)
        kv = raw.view(b, t, 3, h, dh).permute(2, 0, 3, 1, 4)[1:]  # (2, B G, H, t, dh)
        return self.resid_dropout(self.proj(y.to(x.dtype))), kv

    def _cached_attention(self, raw: Tensor, past: Tensor | None, group: int) -> Tensor:
        """``(B G, t, 3E)`` new queries/keys/values -> ``(B G, t, E)`` attention output.

        With a cache, the ``G t`` new tokens of a beam's ``G`` continuations are treated as one
        sequence after the beam's ``P`` cached tokens, under a block mask (a new token sees the
        cache and the earlier new tokens of its own continuation only): two batched matmuls
        per beam and head instead of many small products.
        """
        b, t, e3 = raw.shape
        h = self.num_heads
        e = e3 // 3
        dh = e // h
        p_drop = self.attn_dropout if self.training else 0.0
        if past is None:
            q, k, v = raw.view(b, t, 3, h, dh).permute(2, 0, 3, 1, 4)  # (B G, H, t, dh) each
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=p_drop)
            return y.transpose(1, 2).reshape(b, t, e)
        nb, p = past.shape[1], past.shape[3]
        n = group * t
        q, k, v = raw.view(nb, n, 3, h, dh).permute(2, 0, 3, 1, 4)  # (B, H, G t, dh) each
        past = past.to(q.dtype)
        keys = torch.cat([past[0], k], dim=2).reshape(nb * h, p + n, dh)
        values = torch.cat([past[1], v], dim=2).reshape(nb * h, p + n, dh)
        idx = torch.arange(n, device=raw.device)
        own = (idx[:, None] // t == idx[None] // t) & (idx[None] <= idx[:, None])  # (G t, G t)
        bias = torch.zeros(n, p + n, dtype=q.dtype, device=raw.device)
        bias[:, p:].masked_fill_(~own, float("-inf"))
        att = torch.baddbmm(
            bias.expand(nb * h, n, p + n),
            q.reshape(nb * h, n, dh),
            keys.transpose(1, 2),
            alpha=dh**-0.5,
        )
        att = F.dropout(_softmax(att), p_drop, self.training)
        y = torch.bmm(att, values)  # (B H, G t, dh)
        return y.view(nb, h, group, t, dh).permute(0, 2, 3, 1, 4).reshape(b, t, e)


class GPTBlock(nn.Module):
    """Pre-norm GPT-2 block: ``x + attn(ln(x))``, then ``x + mlp(ln(x))`` (``E -> 4E -> E``, GELU).

    Args:
        embed_dim: token embedding size.
        num_heads: number of attention heads.
        dropout: dropout probability (attention, residual and MLP).

    Examples:
        >>> GPTBlock(8, 2)(torch.zeros(2, 4, 8)).shape
        torch.Size([2, 4, 8])
    """

    def __init__(self, embed_dim: int, num_heads: int, dropout: float = 0.1):
        super().__init__()
        self.ln1 = nn.LayerNorm(embed_dim)
        self.attn = CausalSelfAttention(embed_dim, num_heads, dropout)
        self.ln2 = nn.LayerNorm(embed_dim)
        self.mlp = nn.Sequential(
            nn.Linear(embed_dim, 4 * embed_dim),
            nn.GELU(),
            nn.Linear(4 * embed_dim, embed_dim),
            nn.Dropout(dropout),
        )

    def forward(self, x: Tensor) -> Tensor:
        """Applies the block.

        Args:
            x: ``(B, T, E)`` tokens.

        Returns:
            ``(B, T, E)`` tokens.
        """
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))

    def forward_cached(
        self, x: Tensor, past: Tensor | None = None, group: int = 1
    ) -> tuple[Tensor, Tensor]:
        """Applies the block to new tokens with cached keys/values of earlier ones.

        Args:
            x: ``(B * group, t, E)`` new tokens.
            past: ``(2, B, H, P, E / H)`` cache of this block, or ``None``.
            group: rows of ``x`` per cached row.

        Returns:
            ``(B * group, t, E)`` outputs and the ``(2, B * group, H, t, E / H)`` keys and values
            of the new tokens (see :meth:`CausalSelfAttention.forward_cached`).
        """
        y, kv = self.attn.forward_cached(self.ln1(x), past, group)
        x = x + y
        return x + self.mlp(self.ln2(x)), kv


class VectorQuantizerEMA(nn.Module):
    r"""Vector quantiser with a ``K x D`` codebook learnt by exponential moving averages.

    Each input vector is replaced by its nearest code (Euclidean distance). In training mode every
    call updates the codebook as in van den Oord et al. 2017 (appendix) and the TAP code, with the
    per-code counts ``N_k`` and sums ``m_k`` of the assigned vectors:

    .. math::

        N_k \leftarrow \lambda N_k + (1 - \lambda) n_k, \qquad
        m_k \leftarrow \lambda m_k + (1 - \lambda) \sum_{i: k_i = k} x_i, \qquad
        e_k = m_k / \tilde N_k,

    with decay :math:`\lambda` and the Laplace-smoothed count
    :math:`\tilde N_k = (N_k + \epsilon) / (\sum_j N_j + K \epsilon) \sum_j N_j`, so that a code
    whose count decays to zero does not divide by zero (the TAP code divides by the raw count; the
    Knet.jl reproduction adds an epsilon for that reason). Buffers start as in the TAP code:
    codes ``U(-1/K, 1/K)``, ``N_k = 1``, ``m_k = e_k``.

    **Dead codes.** With ``dead_code_patience=n`` a code that was assigned no vector during ``n``
    consecutive training updates is re-initialised to a random input vector of the current batch
    (``N_k = 1``, ``m_k = e_k``), a common fix for codebook collapse (e.g. Dhariwal et al. 2020,
    Jukebox). It is off by default (``None``), as in the original code. The replacement uses only
    tensor ops (no host synchronisation).

    Gradients are straight-through: :meth:`forward` returns ``x + (e - x).detach()``, whose value
    is the code and whose gradient w.r.t. ``x`` is the identity. The codebook is made of buffers
    and receives no gradient.

    Args:
        num_codes: codebook size ``K``.
        code_dim: code dimension ``D``.
        decay: EMA decay :math:`\lambda` in ``[0, 1)``.
        epsilon: Laplace smoothing :math:`\epsilon >= 0`.
        dead_code_patience: re-initialise codes unused for this many updates; ``None`` disables.

    Examples:
        >>> _ = torch.manual_seed(0)
        >>> vq = VectorQuantizerEMA(num_codes=4, code_dim=2)
        >>> x = torch.randn(5, 3, 2)
        >>> z_st, idx, z_q = vq(x)
        >>> z_st.shape, idx.shape, idx.dtype
        (torch.Size([5, 3, 2]), torch.Size([5, 3]), torch.int64)
        >>> torch.equal(z_q, vq.codebook[idx])  # z_st is the code, up to rounding
        True
        >>> bool((z_st - z_q).abs().max() < 1e-6)
        True
    """

    codebook: Tensor
    cluster_size: Tensor
    embed_sum: Tensor
    steps_unused: Tensor

    def __init__(
        self,
        num_codes: int = 512,
        code_dim: int = 512,
        *,
        decay: float = 0.99,
        epsilon: float = 1e-5,
        dead_code_patience: int | None = None,
    ):
        super().__init__()
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"decay must be in [0, 1), got {decay}")
        if epsilon < 0:
            raise ValueError(f"epsilon must be >= 0, got {epsilon}")
        if dead_code_patience is not None and dead_code_patience < 1:
            raise ValueError(f"dead_code_patience must be >= 1 or None, got {dead_code_patience}")
        self.num_codes = num_codes
        self.code_dim = code_dim
        self.decay = float(decay)
        self.epsilon = float(epsilon)
        self.dead_code_patience = dead_code_patience
        codebook = torch.empty(num_codes, code_dim).uniform_(-1.0 / num_codes, 1.0 / num_codes)
        self.register_buffer("codebook", codebook)
        self.register_buffer("cluster_size", torch.ones(num_codes))
        self.register_buffer("embed_sum", codebook.clone())
        self.register_buffer("steps_unused", torch.zeros(num_codes, dtype=torch.long))

    @torch.no_grad()
    def nearest(self, x: Tensor) -> Tensor:
        """Indices of the nearest codes (no update).

        Args:
            x: ``(..., D)`` vectors.

        Returns:
            ``(...)`` int64 code indices.
        """
        flat = x.reshape(-1, self.code_dim).to(self.codebook.dtype)
        dist = (
            flat.pow(2).sum(-1, keepdim=True)
            - 2.0 * flat @ self.codebook.t()
            + self.codebook.pow(2).sum(-1)[None]
        )
        return dist.argmin(-1).reshape(x.shape[:-1])

    def lookup(self, indices: Tensor) -> Tensor:
        """Codes of the given indices.

        Args:
            indices: ``(...)`` int64 indices in ``[0, K)``.

        Returns:
            ``(..., D)`` codes.
        """
        return self.codebook[indices]

    @torch.no_grad()
    def ema_update(self, x: Tensor, indices: Tensor) -> None:
        """One EMA update of the codebook from vectors and their assigned codes.

        Args:
            x: ``(N, D)`` vectors (detached).
            indices: ``(N,)`` their code indices.
        """
        x = x.reshape(-1, self.code_dim).to(self.codebook.dtype)
        indices = indices.reshape(-1)
        onehot = F.one_hot(indices, self.num_codes).to(x.dtype)  # (N, K)
        # counts and sums over the global batch under torchrun (one all-reduce), so that every
        # rank keeps the codebook a one-process run would have
        stats = all_reduce_sum_(torch.cat([onehot.sum(0)[:, None], onehot.t() @ x], 1))
        counts, sums = stats[:, 0], stats[:, 1:]  # (K,), (K, D)
        self.cluster_size.mul_(self.decay).add_(counts, alpha=1.0 - self.decay)
        self.embed_sum.mul_(self.decay).add_(sums, alpha=1.0 - self.decay)
        total = self.cluster_size.sum()
        smoothed = (
            (self.cluster_size + self.epsilon) / (total + self.num_codes * self.epsilon) * total
        )
        self.codebook.copy_(self.embed_sum / smoothed[:, None])
        self.steps_unused.copy_(
            torch.where(counts > 0, torch.zeros_like(self.steps_unused), self.steps_unused + 1)
        )
        if self.dead_code_patience is not None and x.shape[0] > 0:
            dead = self.steps_unused >= self.dead_code_patience  # (K,)
            picks = x[torch.randint(0, x.shape[0], (self.num_codes,), device=x.device)]
            broadcast_(picks)  # rank 0's restarts on every rank
            self.codebook.copy_(torch.where(dead[:, None], picks, self.codebook))
            self.embed_sum.copy_(torch.where(dead[:, None], picks, self.embed_sum))
            self.cluster_size.copy_(
                torch.where(dead, torch.ones_like(self.cluster_size), self.cluster_size)
            )
            self.steps_unused.copy_(
                torch.where(dead, torch.zeros_like(self.steps_unused), self.steps_unused)
            )

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Quantises ``x`` (and updates the codebook in training mode).

        Args:
            x: ``(..., D)`` encoder outputs.

        Returns:
            A tuple ``(quantized_st, indices, quantized)``: the straight-through codes
            ``(..., D)`` (value = code, gradient to ``x``), the ``(...)`` int64 indices and the
            detached codes ``(..., D)`` (for the commitment loss). Codes are read after the
            update.
        """
        indices = self.nearest(x.detach())
        if self.training:
            self.ema_update(x.detach(), indices)
        quantized = self.lookup(indices).to(x.dtype)
        quantized_st = x + (quantized - x).detach()
        return quantized_st, indices, quantized


class TrajectoryVQVAE(nn.Module):
    """TAP's state-conditioned VQ-VAE over trajectory chunks of ``horizon`` steps.

    See the module docstring for the architecture. Defaults are those of the original code
    (ZhengyaoJiang/latentplan, ``config/vqvae.py``): 4 layers, 4 heads, embedding 128, codes
    ``K = 512`` of dimension ``D = 512`` ("trajectory embedding"), latent step 3, EMA decay 0.99,
    dropout 0.1, chunks of 24 steps (its sequence length 25 yields 24-step trajectories, i.e. 8
    codes). For goal reaching, pass the goal concatenated to the observation as the state
    (``observation_dim = obs_dim + goal_dim``), as TAP does on AntMaze.

    Args:
        observation_dim: state dimension ``S`` (goal included in goal-conditioned mode).
        action_dim: action dimension ``A``.

    Keyword Args:
        horizon: trajectory length ``T`` (a multiple of ``latent_step``); the maximum length the
            decoder can produce.
        latent_step: ``L``, the number of steps per code (max-pooling kernel and stride).
        num_codes: codebook size ``K``.
        code_dim: code dimension ``D``.
        embed_dim: transformer embedding size ``E``.
        num_layers: transformer blocks in the encoder and in the decoder (each).
        num_heads: attention heads.
        dropout: dropout probability.
        ema_decay: codebook EMA decay.
        ema_epsilon: codebook Laplace smoothing.
        dead_code_patience: see :class:`VectorQuantizerEMA`.
        state_conditional: add the first-state embedding to the decoder tokens (TAP's default;
            ``False`` is the paper's "no state conditioning" ablation).

    Examples:
        >>> model = TrajectoryVQVAE(3, 2, horizon=6, latent_step=3, num_codes=8, code_dim=4,
        ...                         embed_dim=8, num_layers=1, num_heads=2)
        >>> obs, act = torch.randn(5, 6, 3), torch.randn(5, 6, 2)
        >>> rew, rtg = torch.randn(5, 6, 1), torch.randn(5, 6, 1)
        >>> out = model(obs, act, rew, rtg)
        >>> out["action"].shape, out["indices"].shape
        (torch.Size([5, 6, 2]), torch.Size([5, 2]))
        >>> model.decode_indices(out["indices"][:, :1], obs[:, 0]).batch_size   # 1 code = 3 steps
        torch.Size([5, 3])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        horizon: int = 24,
        latent_step: int = 3,
        num_codes: int = 512,
        code_dim: int = 512,
        embed_dim: int = 128,
        num_layers: int = 4,
        num_heads: int = 4,
        dropout: float = 0.1,
        ema_decay: float = 0.99,
        ema_epsilon: float = 1e-5,
        dead_code_patience: int | None = None,
        state_conditional: bool = True,
    ):
        super().__init__()
        if horizon % latent_step != 0:
            raise ValueError(f"horizon={horizon} must be a multiple of latent_step={latent_step}")
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.transition_dim = observation_dim + action_dim + 2
        self.horizon = horizon
        self.latent_step = latent_step
        self.num_latents = horizon // latent_step
        self.num_codes = num_codes
        self.code_dim = code_dim
        self.embed_dim = embed_dim
        self.state_conditional = state_conditional

        self.embed = nn.Linear(self.transition_dim, embed_dim)
        # One positional embedding shared by the encoder and the decoder, as in the TAP code.
        self.pos_emb = nn.Parameter(torch.zeros(1, horizon, embed_dim))
        self.drop = nn.Dropout(dropout)
        self.encoder = nn.Sequential(
            *[GPTBlock(embed_dim, num_heads, dropout) for _ in range(num_layers)]
        )
        self.to_code = nn.Linear(embed_dim, code_dim)
        self.quantizer = VectorQuantizerEMA(
            num_codes,
            code_dim,
            decay=ema_decay,
            epsilon=ema_epsilon,
            dead_code_patience=dead_code_patience,
        )
        # latent_proj(z) + state_emb(s_1) == the original Linear(cat(z, s_1)) "latent mixing".
        self.latent_proj = nn.Linear(code_dim, embed_dim)
        self.state_emb = nn.Linear(observation_dim, embed_dim, bias=False)
        self.decoder = nn.Sequential(
            *[GPTBlock(embed_dim, num_heads, dropout) for _ in range(num_layers)]
        )
        self.ln_f = nn.LayerNorm(embed_dim)
        self.head = nn.Linear(embed_dim, self.transition_dim)
        self.apply(init_gpt_weights)

    # ------------------------------------------------------------------ tokens
    def make_tokens(
        self, observation: Tensor, action: Tensor, reward: Tensor, return_to_go: Tensor
    ) -> Tensor:
        """Concatenates ``(s_t, a_t, r_t, R_t)`` into tokens.

        Args:
            observation: ``(B, T, S)``.
            action: ``(B, T, A)``.
            reward: ``(B, T, 1)`` or ``(B, T)``.
            return_to_go: ``(B, T, 1)`` or ``(B, T)``.

        Returns:
            ``(B, T, S + A + 2)`` float tokens.
        """
        if reward.dim() == 2:
            reward = reward.unsqueeze(-1)
        if return_to_go.dim() == 2:
            return_to_go = return_to_go.unsqueeze(-1)
        dtype = self.embed.weight.dtype
        return torch.cat(
            [observation.to(dtype), action.to(dtype), reward.to(dtype), return_to_go.to(dtype)],
            dim=-1,
        )

    def split_tokens(self, tokens: Tensor) -> TensorDict:
        """Splits ``(M, T, S + A + 2)`` tokens into a TensorDict of batch size ``[M, T]``.

        Args:
            tokens: ``(M, T, S + A + 2)`` tokens.

        Returns:
            TensorDict with ``"observation"`` ``(M, T, S)``, ``"action"`` ``(M, T, A)``,
            ``"reward"`` ``(M, T, 1)`` and ``"return_to_go"`` ``(M, T, 1)``.
        """
        s, a = self.observation_dim, self.action_dim
        return TensorDict(
            {
                "observation": tokens[..., :s],
                "action": tokens[..., s : s + a],
                "reward": tokens[..., s + a : s + a + 1],
                "return_to_go": tokens[..., s + a + 1 :],
            },
            batch_size=tokens.shape[:2],
        )

    # ------------------------------------------------------------------ encoder
    def encode_tokens(self, tokens: Tensor) -> Tensor:
        """Per-step causal encoder features before pooling.

        Args:
            tokens: ``(B, T, S + A + 2)`` with ``T <= horizon``.

        Returns:
            ``(B, T, E)`` features; feature ``t`` depends on tokens ``<= t`` only.
        """
        t = tokens.shape[1]
        if t > self.horizon:
            raise ValueError(f"sequence length {t} exceeds the horizon {self.horizon}")
        x = self.drop(self.embed(tokens) + self.pos_emb[:, :t])
        return self.encoder(x)

    def encode(self, tokens: Tensor) -> Tensor:
        """Continuous (pre-quantisation) latents.

        Args:
            tokens: ``(B, T, S + A + 2)``, ``T`` a multiple of ``latent_step``.

        Returns:
            ``(B, T / L, D)`` features: max over each window of ``L`` steps, then a linear map.
        """
        t = tokens.shape[1]
        if t % self.latent_step != 0:
            raise ValueError(f"sequence length {t} is not a multiple of {self.latent_step}")
        h = self.encode_tokens(tokens)  # (B, T, E)
        h = F.max_pool1d(h.transpose(1, 2), self.latent_step, self.latent_step).transpose(1, 2)
        return self.to_code(h)  # (B, T / L, D)

    @torch.no_grad()
    def encode_indices(self, tokens: Tensor) -> Tensor:
        """Code indices of trajectories (never updates the codebook).

        Args:
            tokens: ``(B, T, S + A + 2)``.

        Returns:
            ``(B, T / L)`` int64 indices.
        """
        return self.quantizer.nearest(self.encode(tokens))

    # ------------------------------------------------------------------ decoder
    def decode(self, latents: Tensor, state: Tensor) -> Tensor:
        """Decodes ``m`` latents into ``m * L`` predicted tokens.

        Args:
            latents: ``(M, m, D)`` codes (``m <= horizon / L``).
            state: ``(M, S)`` first state ``s_1``.

        Returns:
            ``(M, m * L, S + A + 2)`` predicted tokens; predicted states are ``s_1 + delta``.
        """
        m = latents.shape[1]
        state = state.to(latents.dtype)
        x = self.latent_proj(latents)  # (M, m, E)
        if self.state_conditional:
            x = x + self.state_emb(state)[:, None]
        x = torch.repeat_interleave(x, self.latent_step, dim=1)  # (M, m * L, E)
        t = m * self.latent_step
        if t > self.horizon:
            raise ValueError(f"{m} codes decode to {t} steps > horizon {self.horizon}")
        x = self.decoder(x + self.pos_emb[:, :t])
        pred = self.head(self.ln_f(x))
        s = self.observation_dim
        return torch.cat([pred[..., :s] + state[:, None], pred[..., s:]], dim=-1)

    def decode_step(
        self, indices: Tensor, state: Tensor, cache: Tensor | None = None, group: int = 1
    ) -> tuple[Tensor, Tensor]:
        """Decodes one more code per row, reusing the decoder's cache of the earlier codes.

        Incremental (key/value-cached) decoding: with ``cache`` holding the decoder's keys and
        values for the codes ``z_1..z_m`` of a row, this runs the decoder on the ``L`` new steps
        of ``z_{m+1}`` only. Because the decoder is causal and conditioned on ``s_1`` only, the
        result equals steps ``m L .. (m + 1) L - 1`` of :meth:`decode` on ``z_1..z_{m+1}`` (up to
        floating-point rounding). With ``group > 1``, rows ``g * group .. (g + 1) * group - 1``
        continue the cached row ``g`` (the ``E`` continuations of a beam).

        Args:
            indices: ``(M,)`` int64 index of the next code of every row, ``M = B * group``.
            state: ``(M, S)`` first states ``s_1``.
            cache: ``(num_layers, 2, B, H, m L, E / H)`` keys and values of the earlier steps,
                or ``None`` for the first code.
            group: rows per cached row.

        Returns:
            A tuple ``(tokens, kv)``: the ``(M, L, S + A + 2)`` predicted tokens of the new steps
            (states as ``s_1 + delta``, in the dtype of ``state``) and the
            ``(num_layers, 2, M, H, L, E / H)`` keys and values of the new steps. The cache of
            the next call for rows ``r`` is
            ``torch.cat([cache.index_select(2, r // group), kv.index_select(2, r)], dim=4)``.

        Examples:
            >>> model = TrajectoryVQVAE(3, 2, horizon=6, num_codes=8, code_dim=4, embed_dim=8,
            ...                         num_layers=1, num_heads=2).eval()
            >>> codes, state = torch.randint(0, 8, (5, 2)), torch.randn(5, 3)
            >>> first, cache = model.decode_step(codes[:, 0], state)
            >>> second, kv = model.decode_step(codes[:, 1], state, cache)
            >>> full = model.decode(model.quantizer.lookup(codes), state)
            >>> torch.allclose(torch.cat([first, second], 1), full, atol=1e-5), kv.shape
            (True, torch.Size([1, 2, 5, 2, 3, 4]))
        """
        past = 0 if cache is None else cache.shape[4]
        lstep = self.latent_step
        if past + lstep > self.horizon:
            raise ValueError(
                f"decoding a code after {past} cached steps exceeds the horizon {self.horizon}"
            )
        if cache is not None and cache.shape[2] * group != indices.shape[0]:
            raise ValueError(
                f"{indices.shape[0]} codes do not match {cache.shape[2]} cached rows x {group}"
            )
        x = self.latent_proj(self.quantizer.lookup(indices).to(self.latent_proj.weight.dtype))
        if self.state_conditional:
            x = x + self.state_emb(state.to(self.state_emb.weight.dtype))  # (M, E)
        x = x[:, None] + self.pos_emb[:, past : past + lstep]  # (M, L, E)
        new_kv = []
        for i, block in enumerate(self.decoder):
            x, kv = block.forward_cached(x, None if cache is None else cache[i], group)
            new_kv.append(kv)
        pred = self.head(self.ln_f(x)).to(state.dtype)  # full-precision tokens under autocast
        s = self.observation_dim
        tokens = torch.cat([pred[..., :s] + state[:, None], pred[..., s:]], dim=-1)
        return tokens, torch.stack(new_kv)

    def decode_indices(self, indices: Tensor, state: Tensor) -> TensorDict:
        """Decodes code indices into a trajectory TensorDict (the planners' entry point).

        Args:
            indices: ``(M, m)`` int64 code indices.
            state: ``(M, S)`` first states.

        Returns:
            TensorDict of batch size ``[M, m * L]`` with ``"observation"``, ``"action"``,
            ``"reward"`` and ``"return_to_go"`` (see :meth:`split_tokens`).
        """
        return self.split_tokens(self.decode(self.quantizer.lookup(indices), state))

    # ------------------------------------------------------------------ forward
    def forward(
        self, observation: Tensor, action: Tensor, reward: Tensor, return_to_go: Tensor
    ) -> TensorDict:
        """Auto-encodes a batch of trajectory chunks.

        In training mode the codebook is updated (EMA) on every call.

        Args:
            observation: ``(B, T, S)`` states (goal appended in goal-conditioned mode).
            action: ``(B, T, A)``.
            reward: ``(B, T, 1)`` or ``(B, T)``.
            return_to_go: ``(B, T, 1)`` or ``(B, T)``.

        Returns:
            TensorDict of batch size ``[B]``: reconstructions ``"observation"``, ``"action"``,
            ``"reward"``, ``"return_to_go"`` ``(B, T, .)``; ``"features"`` ``(B, T / L, D)``
            (encoder output, carries gradients); ``"quantized"`` ``(B, T / L, D)`` (detached
            codes); ``"indices"`` ``(B, T / L)``.
        """
        tokens = self.make_tokens(observation, action, reward, return_to_go)
        features = self.encode(tokens)
        quantized_st, indices, quantized = self.quantizer(features)
        recon = self.split_tokens(self.decode(quantized_st, tokens[:, 0, : self.observation_dim]))
        out = TensorDict(
            {"features": features, "quantized": quantized.detach(), "indices": indices},
            batch_size=tokens.shape[:1],
        )
        out.update(recon.to_dict())
        return out

    def extra_repr(self) -> str:  # noqa: D102
        return (
            f"horizon={self.horizon}, latent_step={self.latent_step}, K={self.num_codes}, "
            f"D={self.code_dim}, E={self.embed_dim}"
        )
