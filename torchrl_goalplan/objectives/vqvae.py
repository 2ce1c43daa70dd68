"""Training loss of TAP's trajectory VQ-VAE, and the returns-to-go its tokens need.

Jiang et al. 2022, "Efficient Planning in a Compact Latent Action Space",
https://arxiv.org/abs/2208.10291. The loss reads ``[B, T]`` sequence TensorDicts (e.g. sampled
by TorchRL's :class:`~torchrl.data.replay_buffers.SliceSampler` with ``slice_len=T`` and
``strict_length=True``) and returns separate reconstruction terms for states, actions, rewards
and returns-to-go plus the VQ commitment term; the codebook itself is learnt by EMA inside the
model's quantiser (no codebook loss).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE

__all__ = ["TrajectoryVQVAELoss", "compute_returns_to_go", "codebook_statistics"]


def compute_returns_to_go(
    reward: Tensor,
    episode: Tensor,
    discount: float = 0.99,
    *,
    terminated: Tensor | None = None,
    termination_penalty: float = 0.0,
) -> Tensor:
    r"""Discounted Monte-Carlo returns-to-go ``R_t = sum_{k >= t} gamma^(k - t) r_k`` per episode.

    Works on a flat dataset whose episodes are stored contiguously (the layout of
    :mod:`torchrl_goalplan.data`), without a Python loop: within each episode
    ``R_t = gamma^{-t'} sum_{k >= t} gamma^{k'} r_k`` with ``t'`` the step inside the episode,
    computed in float64 by one reversed cumulative sum (episodes must be shorter than
    ``700 / -log(gamma)`` steps, e.g. 69,000 for 0.99, or ``gamma^t`` underflows). ``R_t``
    includes ``r_t``, the reward received after the action at ``t`` (TorchRL's
    ``("next", "reward")``). TAP's locomotion
    setting adds ``termination_penalty = -100`` to the reward of terminal transitions.

    Args:
        reward: ``(N,)`` or ``(N, 1)`` rewards.
        episode: ``(N,)`` episode ids; a new episode starts wherever the id changes.
        discount: ``gamma`` in ``[0, 1]``.
        terminated: optional ``(N,)`` or ``(N, 1)`` bool flags of terminal transitions.
        termination_penalty: added to the reward where ``terminated``.

    Returns:
        Returns-to-go with the shape and dtype of ``reward``.

    Examples:
        >>> r = torch.tensor([1.0, 1.0, 1.0, 2.0, 0.0])
        >>> ep = torch.tensor([0, 0, 0, 1, 1])
        >>> compute_returns_to_go(r, ep, discount=0.5)
        tensor([1.7500, 1.5000, 1.0000, 2.0000, 0.0000])
    """
    if not 0.0 <= discount <= 1.0:
        raise ValueError(f"discount must be in [0, 1], got {discount}")
    shape, dtype = reward.shape, reward.dtype
    r = reward.reshape(-1).to(torch.float64)
    episode = episode.reshape(-1)
    n = r.shape[0]
    if episode.shape[0] != n:
        raise ValueError(f"reward has {n} entries but episode has {episode.shape[0]}")
    if terminated is not None:
        r = r + termination_penalty * terminated.reshape(-1).to(torch.float64)
    if n == 0:
        return reward.clone()
    new_episode = torch.ones(n, dtype=torch.bool, device=r.device)
    new_episode[1:] = episode[1:] != episode[:-1]
    segment = new_episode.long().cumsum(0) - 1  # (N,) segment index
    idx = torch.arange(n, device=r.device)
    starts = torch.zeros(int(segment[-1]) + 1, dtype=torch.long, device=r.device)
    starts.scatter_reduce_(0, segment, idx, reduce="amin", include_self=False)
    step = (idx - starts[segment]).to(torch.float64)  # step inside the episode
    if discount == 0.0:
        return r.to(dtype).reshape(shape)
    if discount < 1.0 and float(step.max()) * -math.log(discount) > 700.0:
        raise ValueError(
            f"an episode of {int(step.max()) + 1} steps is too long for discount={discount}: "
            "gamma^t underflows in float64"
        )
    weight = torch.full_like(r, discount).pow(step)
    suffix = (r * weight).flip(0).cumsum(0).flip(0)  # sum over k >= t, all episodes
    # subtract what belongs to the later episodes: the suffix sum at the next episode's start
    next_start_suffix = torch.cat([suffix[starts[1:]], suffix.new_zeros(1)])
    rtg = (suffix - next_start_suffix[segment]) / weight
    return rtg.to(dtype).reshape(shape)


def codebook_statistics(indices: Tensor, num_codes: int) -> tuple[Tensor, Tensor]:
    """Fraction of codes used and perplexity of the code distribution in a batch (detached).

    Args:
        indices: int64 code indices of any shape.
        num_codes: codebook size ``K``.

    Returns:
        ``(usage, perplexity)``: scalars; ``usage`` in ``[0, 1]``, ``perplexity`` in ``[1, K]``
        (``exp`` of the entropy of the empirical code frequencies).

    Examples:
        >>> codebook_statistics(torch.tensor([0, 1, 0, 1]), num_codes=4)
        (tensor(0.5000), tensor(2.))
    """
    counts = torch.bincount(indices.reshape(-1), minlength=num_codes).to(torch.float32)
    p = counts / counts.sum().clamp_min(1.0)
    entropy = -(p * torch.log(p.clamp_min(1e-12))).sum()
    return (counts > 0).float().mean(), entropy.exp()


def read_trajectory(
    tensordict: TensorDictBase, keys, goal_conditioned: bool
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Reads ``(state, action, reward, return_to_go)`` of a ``[B, T]`` sequence TensorDict.

    Args:
        tensordict: the batch.
        keys: an ``_AcceptedKeys`` instance with ``observation``, ``goal``, ``action``, ``reward``
            and ``return_to_go`` fields.
        goal_conditioned: append the goal to the observation.

    Returns:
        ``(B, T, S)``, ``(B, T, A)``, ``(B, T, 1)``, ``(B, T, 1)`` tensors.
    """
    state = tensordict.get(keys.observation)
    if goal_conditioned:
        state = torch.cat([state, tensordict.get(keys.goal).to(state.dtype)], dim=-1)
    action = tensordict.get(keys.action)
    reward = tensordict.get(keys.reward)
    rtg = tensordict.get(keys.return_to_go)
    if reward.dim() == 2:
        reward = reward.unsqueeze(-1)
    if rtg.dim() == 2:
        rtg = rtg.unsqueeze(-1)
    if state.dim() != 3:
        raise ValueError(
            f"expected [B, T] sequences with a (B, T, S) state, got shape {tuple(state.shape)}"
        )
    return state, action, reward, rtg


class TrajectoryVQVAELoss(LossModule):
    r"""Reconstruction and commitment losses of TAP's trajectory VQ-VAE.

    With the model's reconstruction :math:`\hat x` of the tokens ``x = (s, a, r, R)`` (dimension
    ``d = S + A + 2``), the encoder output :math:`z_e` and its code :math:`z_q`:

    * ``loss_reconstruction_observation = w_s * mean_{b,t} sum_{i in s} (x - \hat x)_i^2 / d``,
      likewise ``loss_reconstruction_action`` (``w_a = 5`` by default), ``_reward`` and
      ``_return``: their sum is exactly the original code's weighted MSE over the whole token;
    * ``loss_commitment = beta * mean (z_e - sg(z_q))^2`` (``beta = 1`` in the original code).

    The codebook is updated by EMA when the model is in training mode (inside the forward pass).
    The model is a plain sub-module (no functional parameters): there is no target network.
    Diagnostics (detached): ``codebook_usage`` (fraction of codes used in the batch) and
    ``codebook_perplexity``.

    Args:
        vqvae: the :class:`~torchrl_goalplan.modules.trajectory_vqvae.TrajectoryVQVAE`.

    Keyword Args:
        observation_weight: ``w_s``.
        action_weight: ``w_a`` (TAP: 5).
        reward_weight: ``w_r``.
        return_weight: ``w_R``.
        commitment_weight: ``beta``.
        goal_conditioned: append ``tensor_keys.goal`` to the observation (the model's
            ``observation_dim`` must then be ``obs_dim + goal_dim``).

    Examples:
        >>> from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE
        >>> model = TrajectoryVQVAE(3, 2, horizon=6, num_codes=8, code_dim=4, embed_dim=8,
        ...                         num_layers=1, num_heads=2)
        >>> loss = TrajectoryVQVAELoss(model)
        >>> td = TensorDict({"observation": torch.randn(4, 6, 3), "action": torch.randn(4, 6, 2),
        ...                  "return_to_go": torch.randn(4, 6, 1),
        ...                  ("next", "reward"): torch.randn(4, 6, 1)}, batch_size=[4, 6])
        >>> out = loss(td)
        >>> [k for k in out.keys() if k.startswith("loss_")][-1]
        'loss_commitment'
        >>> total = sum(v for k, v in out.items() if k.startswith("loss_"))
        >>> total.backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``set_keys(name=key)``), with their defaults.

        Attributes:
            observation: ``(B, T, obs_dim)`` states. ``"observation"``.
            goal: ``(B, T, goal_dim)`` goals (read only when ``goal_conditioned``).
                ``"desired_goal"``.
            action: ``(B, T, A)`` actions. ``"action"``.
            reward: ``(B, T, 1)`` rewards received after the action. ``("next", "reward")``.
            return_to_go: ``(B, T, 1)`` returns-to-go including ``r_t`` (see
                :func:`compute_returns_to_go`). ``"return_to_go"``.
        """

        observation: NestedKey = "observation"
        goal: NestedKey = "desired_goal"
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        return_to_go: NestedKey = "return_to_go"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys: ClassVar[list[str]] = [
        "loss_reconstruction_observation",
        "loss_reconstruction_action",
        "loss_reconstruction_reward",
        "loss_reconstruction_return",
        "loss_commitment",
        "codebook_usage",
        "codebook_perplexity",
    ]

    def __init__(
        self,
        vqvae: TrajectoryVQVAE,
        *,
        observation_weight: float = 1.0,
        action_weight: float = 5.0,
        reward_weight: float = 1.0,
        return_weight: float = 1.0,
        commitment_weight: float = 1.0,
        goal_conditioned: bool = False,
    ):
        super().__init__()
        self.vqvae = vqvae
        self.observation_weight = float(observation_weight)
        self.action_weight = float(action_weight)
        self.reward_weight = float(reward_weight)
        self.return_weight = float(return_weight)
        self.commitment_weight = float(commitment_weight)
        self.goal_conditioned = goal_conditioned

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read by :meth:`forward`."""
        keys = self.tensor_keys
        out = [keys.observation, keys.action, keys.reward, keys.return_to_go]
        return out + [keys.goal] if self.goal_conditioned else out

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes the loss terms on a ``[B, T]`` batch of trajectory chunks.

        Args:
            tensordict: batch with the keys of :attr:`tensor_keys`; ``T`` a multiple of the
                model's ``latent_step`` and at most its ``horizon``. Not modified.

        Returns:
            A TensorDict (batch size ``[]``) with the ``loss_*`` terms and the detached
            ``codebook_usage`` and ``codebook_perplexity``.
        """
        state, action, reward, rtg = read_trajectory(
            tensordict, self.tensor_keys, self.goal_conditioned
        )
        out = self.vqvae(state, action, reward, rtg)
        d = float(self.vqvae.transition_dim)

        def term(pred: Tensor, target: Tensor, weight: float) -> Tensor:
            se = (pred - target.to(pred.dtype)).pow(2).sum(-1)  # (B, T)
            return weight * se.mean() / d

        usage, perplexity = codebook_statistics(out["indices"], self.vqvae.num_codes)
        return TensorDict(
            {
                "loss_reconstruction_observation": term(
                    out["observation"], state, self.observation_weight
                ),
                "loss_reconstruction_action": term(out["action"], action, self.action_weight),
                "loss_reconstruction_reward": term(out["reward"], reward, self.reward_weight),
                "loss_reconstruction_return": term(out["return_to_go"], rtg, self.return_weight),
                "loss_commitment": self.commitment_weight
                * F.mse_loss(out["features"], out["quantized"].detach()),
                "codebook_usage": usage.detach(),
                "codebook_perplexity": perplexity.detach(),
            },
            batch_size=[],
        )
