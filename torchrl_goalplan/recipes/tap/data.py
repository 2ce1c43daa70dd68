"""TAP's training data: chunks of trajectories and their return tokens."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_goalplan.modules.input_norm import Standardize
from torchrl_goalplan.objectives.vqvae import compute_returns_to_go

__all__ = ["ChunkSampler", "add_return_tokens", "fit_statistics", "standardizer"]

TAP_EPS = 1e-6
"""The smallest standard deviation TAP's statistics keep."""


def fit_statistics(values: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """TAP's standardisation statistics, ``{key_mean, key_std}`` for each ``(key, value)``.

    Each value's statistics are those of a
    :class:`~torchrl_goalplan.modules.input_norm.Standardize` fitted on it (over its leading
    dimensions: unbiased std, at least ``1e-6``). This plain dictionary is what TAP's
    checkpoints keep (``"stats"``), and :func:`standardizer` turns an entry back into a module.

    Args:
        values: ``{key: (..., D) tensor}``.

    Returns:
        ``{key + "_mean": (D,), key + "_std": (D,)}``.

    Examples:
        >>> st = fit_statistics({"obs": torch.tensor([[0.0, 1.0], [2.0, 1.0]])})
        >>> st["obs_mean"], st["obs_std"]
        (tensor([1., 1.]), tensor([1.4142e+00, 1.0000e-06]))
    """
    stats = {}
    for key, value in values.items():
        norm = Standardize(value.shape[-1], TAP_EPS)
        norm.fit(value, unbiased=True)
        stats[key + "_mean"], stats[key + "_std"] = norm.loc, norm.scale
    return stats


def standardizer(stats: Mapping[str, torch.Tensor], key: str) -> Standardize:
    """The :class:`~torchrl_goalplan.modules.input_norm.Standardize` of one key of ``stats``.

    Args:
        stats: statistics as :func:`fit_statistics` returns them.
        key: ``"obs"``, ``"act"``, ``"goal"``, ...

    Returns:
        A module computing ``(x - stats[key_mean]) / stats[key_std]`` (and its ``inverse``).

    Raises:
        KeyError: if ``stats`` lacks the key's mean or std.

    Examples:
        >>> st = {"obs_mean": torch.ones(2), "obs_std": torch.full((2,), 2.0)}
        >>> standardizer(st, "obs").inverse(torch.zeros(1, 2))
        tensor([[1., 1.]])
    """
    missing = [k for k in (key + "_mean", key + "_std") if k not in stats]
    if missing:
        raise KeyError(f"the statistics have no {missing} (keys: {sorted(stats)})")
    loc, scale = stats[key + "_mean"], stats[key + "_std"]
    norm = Standardize(loc.reshape(-1).shape[0], TAP_EPS).to(loc.device)
    norm.set_stats(loc.reshape(-1), scale.reshape(-1))
    return norm


class ChunkSampler:
    """Samples standardised ``[B, T]`` trajectory chunks from a flat transition dataset.

    A chunk starts at any step whose next ``T - 1`` steps are in the same episode; in an episode
    that ended by termination it may also run past the last step, into an absorbing padding
    (terminal next state repeated, zero action, reward and return-to-go), which shows the model
    what termination looks like, as the original code's padded sequences do. Episodes cut by
    the time limit are never padded (their future is unknown). One gather per batch.

    Args:
        data: flat transitions with ``observation``, ``action``, ``reward_tok``,
            ``return_to_go``, ``episode`` and ``("next", "observation" / "terminated")``.
        horizon: chunk length ``T``.
        stats: ``{obs, act, rew, rtg}_{mean, std}`` of the standardisation.

    Raises:
        ValueError: if no chunk of ``horizon`` steps fits in the data.

    Examples:
        >>> n = 10
        >>> data = TensorDict({"observation": torch.randn(n, 3), "action": torch.randn(n, 2),
        ...     "reward_tok": torch.randn(n, 1), "return_to_go": torch.randn(n, 1),
        ...     "episode": torch.zeros(n, dtype=torch.long),
        ...     "next": {"observation": torch.randn(n, 3),
        ...              "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, [n])
        >>> stats = {f"{k}_{s}": torch.zeros(1) if s == "mean" else torch.ones(1)
        ...          for k in ("obs", "act", "rew", "rtg") for s in ("mean", "std")}
        >>> ChunkSampler(data, 4, stats).sample(5).shape
        torch.Size([5, 4])
    """

    def __init__(self, data: TensorDictBase, horizon: int, stats: dict[str, torch.Tensor]):
        n = data.shape[0]
        episode = data["episode"]
        idx = torch.arange(n)
        new = torch.ones(n, dtype=torch.bool)
        new[1:] = episode[1:] != episode[:-1]
        seg = new.long().cumsum(0) - 1
        ends = torch.zeros(int(seg[-1]) + 1, dtype=torch.long).scatter_reduce_(
            0, seg, idx, reduce="amax", include_self=False
        )
        self.end = ends[seg]  # (N,) last index of each step's episode
        terminal = data["next", "terminated"].reshape(-1)[self.end]  # episode ended terminally
        self.starts = idx[(idx + horizon - 1 <= self.end) | terminal]
        if self.starts.numel() == 0:
            raise ValueError(f"no chunk of {horizon} steps fits in the dataset")
        self.horizon = horizon

        def norm(x: torch.Tensor, key: str) -> torch.Tensor:
            return standardizer(stats, key)(x)

        self.obs = norm(data["observation"], "obs")
        self.act = norm(data["action"], "act")
        self.rew = norm(data["reward_tok"], "rew")
        self.rtg = norm(data["return_to_go"], "rtg")
        self.pad_obs = norm(data["next", "observation"], "obs")[self.end]  # (N, S)
        self.pad_act = norm(torch.zeros_like(data["action"][:1]), "act")
        self.pad_rew = norm(torch.zeros(1, 1), "rew")
        self.pad_rtg = norm(torch.zeros(1, 1), "rtg")

    def sample(self, batch_size: int) -> TensorDict:
        """Standardised ``[B, T]`` chunks: ``observation``, ``action``, reward, return-to-go."""
        s = self.starts[torch.randint(0, self.starts.numel(), (batch_size,))]
        idx = s[:, None] + torch.arange(self.horizon)  # (B, T)
        end = self.end[s][:, None]
        pad = (idx > end)[..., None]  # (B, T, 1)
        idx = torch.minimum(idx, end)
        return TensorDict(
            {
                "observation": torch.where(pad, self.pad_obs[idx], self.obs[idx]),
                "action": torch.where(pad, self.pad_act, self.act[idx]),
                ("next", "reward"): torch.where(pad, self.pad_rew, self.rew[idx]),
                "return_to_go": torch.where(pad, self.pad_rtg, self.rtg[idx]),
            },
            batch_size=[batch_size, self.horizon],
        )


def add_return_tokens(data: TensorDictBase, discount: float, termination_penalty: float) -> None:
    """Write TAP's reward and return tokens into ``data`` (in place).

    ``return_to_go``: the discounted return of every step, with ``termination_penalty`` added
    to terminal rewards (TAP's locomotion configs: -100); ``reward_tok``: the reward with that
    penalty.

    Args:
        data: flat transitions (``episode``, ``("next", "reward" / "terminated")``).
        discount: the discount of the returns.
        termination_penalty: added to the reward of terminal transitions.
    """
    terminated, reward = data["next", "terminated"], data["next", "reward"]
    data["return_to_go"] = compute_returns_to_go(
        reward,
        data["episode"],
        discount,
        terminated=terminated,
        termination_penalty=termination_penalty,
    )
    data["reward_tok"] = reward + termination_penalty * terminated.to(reward.dtype)
