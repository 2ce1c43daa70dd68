"""Residual dynamics ensemble of GOPlan: ``s' = s + f_i(s, a)``, ``i = 1..N``, vectorised.

GOPlan (Wang et al., "GOPlan: Goal-conditioned Offline Reinforcement Learning by Planning with
Learned Models", TMLR 2024, https://arxiv.org/abs/2310.20025) trains ``N`` dynamics models on the
residual ``s_{t+1} - s_t`` (Eq. 3), rolls out imagined trajectories with a randomly chosen member
per step (Sec. 4.2, Algorithm 1) and truncates imagined trajectories whose ensemble disagreement
(Eq. 4) exceeds a threshold (0.1 in the original code).

All members live in one set of stacked parameters (``(N, in, out)`` weights,
:class:`EnsembleLinear`), so a forward pass evaluates every member with batched matrix products
and one optimiser trains them all; since Adam is element-wise, one Adam over the stacked weights
is exactly ``N`` independent Adams (the original code keeps one optimiser per member).

Normalisation. The original code feeds standardised states and predicts the next standardised
state as ``s_n + f(s_n, a)``, i.e. the residual in units of the state's standard deviation. Here
the network reads ``(s - obs_loc) / obs_scale`` and predicts ``(delta - delta_loc) /
delta_scale``; by default ``delta_loc = 0`` and ``delta_scale = obs_scale`` (the original code's
choice), and :meth:`DynamicsEnsemble.fit_normalization` can fit dedicated residual statistics
instead. Predictions are returned in raw units.

Disagreement (Eq. 4) comes in two forms (:meth:`DynamicsEnsemble.disagreement`):

* ``"paper"``: ``(1/N) sum_i ||s'_i - mean_i s'_i||_2^2`` (sum over state dimensions,
  population average over members), Eq. 4;
* ``"code"``: ``var_i(s'_i).mean(-1)`` with the unbiased variance over members (``N - 1``
  denominator) averaged over state dimensions, as ``DynamicsModel.uncertainty`` of the original
  code, computed on standardised states.

For a trajectory both are reduced over time by a maximum (Eq. 4's ``max_k``; the original code
tests every step of a rollout against the threshold, which is the same as a running maximum);
:meth:`DynamicsEnsemble.trajectory_uncertainty` also offers the mean over time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from torchrl_goalplan._sampling import draw
from torchrl_goalplan.modules.input_norm import Standardize

__all__ = ["EnsembleLinear", "EnsembleMLP", "DynamicsEnsemble"]

DisagreementForm = Literal["paper", "code"]


class EnsembleLinear(nn.Module):
    """``N`` independent linear layers with stacked parameters.

    Each member is initialised like :class:`torch.nn.Linear` (uniform in
    ``+-1/sqrt(in_features)``), independently.

    Args:
        num_members: ``N``.
        in_features: input size.
        out_features: output size.

    Examples:
        >>> import torch
        >>> layer = EnsembleLinear(3, 4, 2)
        >>> layer(torch.randn(5, 4)).shape  # shared input
        torch.Size([3, 5, 2])
        >>> layer(torch.randn(3, 5, 4)).shape  # one input per member
        torch.Size([3, 5, 2])
    """

    def __init__(self, num_members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.num_members = num_members
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nn.Parameter(torch.empty(num_members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(num_members, out_features))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Re-initialises every member independently."""
        bound = 1.0 / math.sqrt(self.in_features)
        self.weight.uniform_(-bound, bound)
        self.bias.uniform_(-bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        """``(M, in)`` (shared by the members) or ``(N, M, in)`` -> ``(N, M, out)``."""
        if x.dim() == 2:
            x = x.expand(self.num_members, *x.shape)
        if x.dim() != 3:
            raise ValueError(f"expected (M, in) or (N, M, in) inputs, got shape {tuple(x.shape)}")
        # one fused op (under autocast the bias is cast with the product: no dtype ping-pong)
        return torch.baddbmm(self.bias.unsqueeze(-2), x, self.weight)


class EnsembleMLP(nn.Module):
    """``N`` independent MLPs with stacked parameters (:class:`EnsembleLinear` layers).

    Args:
        num_members: ``N``.
        in_features: input size.
        out_features: output size.
        num_cells: hidden layer sizes.
        activation_class: hidden activation.

    Examples:
        >>> import torch
        >>> mlp = EnsembleMLP(4, 3, 2, num_cells=(8, 8))
        >>> mlp(torch.randn(10, 3)).shape
        torch.Size([4, 10, 2])
    """

    def __init__(
        self,
        num_members: int,
        in_features: int,
        out_features: int,
        num_cells: Sequence[int] = (256, 256),
        activation_class: type[nn.Module] = nn.ReLU,
    ) -> None:
        super().__init__()
        sizes = [in_features, *num_cells, out_features]
        self.layers = nn.ModuleList(
            [EnsembleLinear(num_members, i, o) for i, o in zip(sizes[:-1], sizes[1:], strict=True)]
        )
        self.activation = activation_class()

    def forward(self, x: Tensor) -> Tensor:
        """``(M, in)`` or ``(N, M, in)`` -> ``(N, M, out)``."""
        for layer in self.layers[:-1]:
            x = self.activation(layer(x))
        return self.layers[-1](x)


class DynamicsEnsemble(TensorDictModuleBase):
    """Ensemble of residual dynamics models ``s' = s + f_i(s, a)`` (GOPlan Eq. 3).

    As a TensorDictModule it reads ``observation_key`` and ``action_key`` and writes the
    predicted next observation to ``next_observation_key``, with one randomly chosen member per
    row (``mode="sample"``, the planner's rollouts), a balanced random member per row
    (``mode="grouped"``, 1/N of the compute, see :meth:`predict_grouped`) or the member average
    (``mode="mean"``, the original code's reanalysis rollouts). The tensor methods expose every
    form: :meth:`predict_all` ``(N, *B, D)``, :meth:`predict_sampled`, :meth:`predict_grouped`,
    :meth:`predict_mean`, :meth:`disagreement` and :meth:`trajectory_uncertainty`.

    Args:
        observation_dim: size ``D`` of the observation.
        action_dim: size ``A`` of the action.

    Keyword Args:
        num_members: ``N`` (default 5; the original code's agent builds 3, the paper ablates
            1, 2, 5, 10).
        num_cells: hidden layer sizes of each member (default 256 x 256, as the original code).
        activation_class: hidden activation (default ReLU).
        observation_key: default ``"observation"``.
        action_key: default ``"action"``.
        next_observation_key: output key, default ``("next", "observation")``.
        mode: what :meth:`forward` writes, ``"sample"`` (default), ``"grouped"`` or ``"mean"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = DynamicsEnsemble(3, 2, num_members=4, num_cells=(16,))
        >>> s, a = torch.randn(8, 3), torch.rand(8, 2)
        >>> model.predict_all(s, a).shape
        torch.Size([4, 8, 3])
        >>> model.predict_sampled(s, a).shape, model.disagreement(s, a).shape
        (torch.Size([8, 3]), torch.Size([8]))
        >>> td = model(TensorDict({"observation": s, "action": a}, [8]))
        >>> td["next", "observation"].shape
        torch.Size([8, 3])
        >>> model.trajectory_uncertainty(torch.randn(2, 5, 3), torch.rand(2, 5, 2)).shape
        torch.Size([2])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        num_members: int = 5,
        num_cells: Sequence[int] = (256, 256),
        activation_class: type[nn.Module] = nn.ReLU,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        next_observation_key: NestedKey = ("next", "observation"),
        mode: Literal["sample", "grouped", "mean"] = "sample",
    ) -> None:
        super().__init__()
        if num_members < 1:
            raise ValueError(f"num_members must be >= 1, got {num_members}.")
        if mode not in ("sample", "grouped", "mean"):
            raise ValueError(f"mode must be 'sample', 'grouped' or 'mean', got {mode!r}.")
        self.in_keys = [observation_key, action_key]
        self.out_keys = [next_observation_key]
        self.mode = mode
        self.num_members = num_members
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.observation_norm = Standardize(observation_dim)
        self.delta_norm = Standardize(observation_dim)
        # False: the residual is expressed in units of the observation's scale (original code).
        self.register_buffer("_delta_fitted", torch.zeros((), dtype=torch.bool))
        self.net = EnsembleMLP(
            num_members, observation_dim + action_dim, observation_dim, num_cells, activation_class
        )

    # ------------------------------------------------------------------ normalisation
    @torch.no_grad()
    def fit_normalization(
        self,
        observation: Tensor,
        next_observation: Tensor | None = None,
        *,
        observation_noise: float = 0.05,
        residual_noise: float = 0.01,
    ) -> None:
        """Fits the input (and optionally residual) standardisation on dataset transitions.

        Args:
            observation: dataset observations ``(..., D)``.
            next_observation: matching next observations; if given, the residual
                ``next_observation - observation`` gets its own statistics, otherwise it is
                scaled by the observation's scale (the original code's choice).
            observation_noise: scale floor for the observations (original code: 0.05, see
                :meth:`Standardize.fit`).
            residual_noise: scale floor for the residuals (original code's ``diff_scaler``:
                0.01).
        """
        self.observation_norm.fit(observation, observation_noise)
        if next_observation is None:
            self.delta_norm.set_stats(0.0, 1.0)
            self._delta_fitted.fill_(False)
        else:
            self.delta_norm.fit(next_observation - observation, residual_noise)
            self._delta_fitted.fill_(True)

    @torch.no_grad()
    def set_normalization(
        self,
        observation_loc: Tensor | float,
        observation_scale: Tensor | float,
        residual_loc: Tensor | float | None = None,
        residual_scale: Tensor | float | None = None,
    ) -> None:
        """Sets the statistics directly (e.g. computed once for a whole dataset).

        Args:
            observation_loc: mean of the observations, ``(D,)`` or a scalar.
            observation_scale: their standard deviation.
            residual_loc: mean of ``s' - s``; with ``residual_scale`` ``None`` the residual is
                scaled by ``observation_scale`` (original code).
            residual_scale: standard deviation of ``s' - s``.
        """
        self.observation_norm.set_stats(observation_loc, observation_scale)
        if residual_scale is None:
            self.delta_norm.set_stats(0.0, 1.0)
            self._delta_fitted.fill_(False)
        else:
            self.delta_norm.set_stats(0.0 if residual_loc is None else residual_loc, residual_scale)
            self._delta_fitted.fill_(True)

    def _delta_loc_scale(self) -> tuple[Tensor, Tensor]:
        fitted = self._delta_fitted
        loc = torch.where(fitted, self.delta_norm.loc, torch.zeros_like(self.delta_norm.loc))
        scale = torch.where(fitted, self.delta_norm.scale, self.observation_norm.scale)
        return loc, scale

    def residual_target(self, observation: Tensor, next_observation: Tensor) -> Tensor:
        """Normalised residual target ``(s' - s - delta_loc) / delta_scale``, ``(*B, D)``."""
        loc, scale = self._delta_loc_scale()
        return (next_observation - observation - loc) / scale

    # ------------------------------------------------------------------ predictions
    def normalized_residual(self, observation: Tensor, action: Tensor) -> Tensor:
        """Raw network output of every member: the normalised residual, ``(N, *B, D)``.

        Args:
            observation: ``(*B, D)``, shared by the members.
            action: ``(*B, A)``.
        """
        x = torch.cat([self.observation_norm(observation), action], dim=-1)
        out = self.net(x.reshape(-1, x.shape[-1]))
        return out.reshape(self.num_members, *x.shape[:-1], self.observation_dim)

    def normalized_residual_per_member(self, observation: Tensor, action: Tensor) -> Tensor:
        """Like :meth:`normalized_residual` with one input per member.

        Args:
            observation: ``(N, *B, D)``, row ``i`` fed to member ``i`` only.
            action: ``(N, *B, A)``.

        Returns:
            ``(N, *B, D)``.
        """
        if observation.shape[0] != self.num_members:
            raise ValueError(
                f"expected a leading member dimension of {self.num_members}, "
                f"got shape {tuple(observation.shape)}."
            )
        x = torch.cat([self.observation_norm(observation), action], dim=-1)
        batch = x.shape[1:-1]
        out = self.net(x.reshape(self.num_members, -1, x.shape[-1]))
        return out.reshape(self.num_members, *batch, self.observation_dim)

    def predict_all(self, observation: Tensor, action: Tensor) -> Tensor:
        """Next observation predicted by every member: ``(*B, D), (*B, A) -> (N, *B, D)``."""
        loc, scale = self._delta_loc_scale()
        return observation + self.normalized_residual(observation, action) * scale + loc

    def sample_member_index(
        self,
        batch_shape: torch.Size | tuple[int, ...],
        *,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Uniform random member index per row, int64 of shape ``batch_shape``."""
        return draw(
            torch.randint, self.num_members, tuple(batch_shape), generator=generator, device=device
        )

    def predict_sampled(
        self,
        observation: Tensor,
        action: Tensor,
        *,
        member_index: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Next observation with one member per row (GOPlan's rollouts), ``(*B, D)``.

        Every member is evaluated (one batched pass) and the row's member is gathered, as the
        original code does; no host synchronisation.

        Args:
            observation: ``(*B, D)``.
            action: ``(*B, A)``.
            member_index: int64 ``(*B,)``; drawn uniformly (with ``generator``) if ``None``.
            generator: RNG for the member indices.
        """
        preds = self.predict_all(observation, action)  # (N, *B, D)
        if member_index is None:
            member_index = self.sample_member_index(
                preds.shape[1:-1], device=preds.device, generator=generator
            )
        index = member_index.unsqueeze(0).unsqueeze(-1).expand(1, *preds.shape[1:])
        return preds.gather(0, index).squeeze(0)

    def predict_grouped(
        self, observation: Tensor, action: Tensor, *, generator: torch.Generator | None = None
    ) -> Tensor:
        """Next observation with a balanced random member per row, ``(*B, D)``, at 1/N the cost.

        The rows are randomly permuted and dealt to the ``N`` members in turn (the first rows of
        the permutation are repeated to pad to a multiple of ``N``), each member predicts its
        rows only, and the rows are put back in order. Each row's member is uniform, as in
        :meth:`predict_sampled`, but the members' row counts are equal instead of multinomial;
        every row is computed by one member instead of all ``N`` (the planner's rollouts do not
        need the others). No host synchronisation.

        Args:
            observation: ``(*B, D)``.
            action: ``(*B, A)``.
            generator: RNG of the permutation.

        Examples:
            >>> import torch
            >>> model = DynamicsEnsemble(3, 2, num_members=4, num_cells=(16,))
            >>> s, a = torch.randn(10, 3), torch.rand(10, 2)
            >>> out = model.predict_grouped(s, a)
            >>> all_ = model.predict_all(s, a)  # (4, 10, 3): each row is one member's output
            >>> bool(((all_ - out).abs().amax(-1) < 1e-5).any(0).all())
            True
        """
        batch_shape = observation.shape[:-1]
        obs = observation.reshape(-1, observation.shape[-1])
        act = action.reshape(-1, action.shape[-1]).to(obs.dtype)
        m, n = obs.shape[0], self.num_members
        perm = draw(torch.randperm, m, generator=generator, device=obs.device)
        pad = (-m) % n
        idx = torch.cat([perm, perm[:pad]]) if pad else perm
        # slot k of the permutation goes to member k % N: the padding spreads over members
        obs_g = obs.index_select(0, idx).reshape(-1, n, obs.shape[-1]).transpose(0, 1)
        act_g = act.index_select(0, idx).reshape(-1, n, act.shape[-1]).transpose(0, 1)
        loc, scale = self._delta_loc_scale()
        pred = obs_g + self.normalized_residual_per_member(obs_g, act_g) * scale + loc
        pred = pred.transpose(0, 1).reshape(-1, obs.shape[-1])[:m]  # back in slot order
        out = torch.empty_like(obs).index_copy_(0, perm, pred)
        return out.reshape(*batch_shape, obs.shape[-1])

    def predict_mean(self, observation: Tensor, action: Tensor) -> Tensor:
        """Member-averaged next observation, ``(*B, D)``."""
        return self.predict_all(observation, action).mean(0)

    def predict(
        self,
        observation: Tensor,
        action: Tensor,
        mode: Literal["sample", "grouped", "mean", "all"] = "sample",
        *,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Dispatches to the ``predict_*`` method named by ``mode``."""
        if mode == "sample":
            return self.predict_sampled(observation, action, generator=generator)
        if mode == "grouped":
            return self.predict_grouped(observation, action, generator=generator)
        if mode == "mean":
            return self.predict_mean(observation, action)
        if mode == "all":
            return self.predict_all(observation, action)
        raise ValueError(f"mode must be 'sample', 'grouped', 'mean' or 'all', got {mode!r}.")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the predicted next observation (``self.mode``) to ``next_observation_key``."""
        obs, action = (tensordict[k] for k in self.in_keys)
        tensordict.set(self.out_keys[0], self.predict(obs, action, self.mode))
        return tensordict

    # ------------------------------------------------------------------ disagreement
    @staticmethod
    def disagreement_from_predictions(
        predictions: Tensor, form: DisagreementForm = "paper"
    ) -> Tensor:
        """Per-transition disagreement of member predictions ``(N, *B, D) -> (*B,)``.

        Args:
            predictions: next-state predictions of the ``N`` members.
            form: ``"paper"``: ``(1/N) sum_i ||p_i - mean(p)||^2`` (Eq. 4, summed over ``D``);
                ``"code"``: unbiased variance over members averaged over ``D`` (original code;
                ``0`` for ``N = 1``).

        Examples:
            >>> import torch
            >>> p = torch.tensor([[[0.0, 0.0]], [[2.0, 4.0]]])  # N=2, B=1, D=2
            >>> DynamicsEnsemble.disagreement_from_predictions(p, "paper")
            tensor([5.])
            >>> DynamicsEnsemble.disagreement_from_predictions(p, "code")
            tensor([5.])
        """
        if form == "paper":
            dev = predictions - predictions.mean(0, keepdim=True)
            return dev.pow(2).sum(-1).mean(0)
        if form == "code":
            if predictions.shape[0] < 2:
                return predictions.new_zeros(predictions.shape[1:-1])
            return predictions.var(0, unbiased=True).mean(-1)
        raise ValueError(f"form must be 'paper' or 'code', got {form!r}.")

    def disagreement(
        self,
        observation: Tensor,
        action: Tensor,
        form: DisagreementForm = "paper",
        *,
        normalized: bool = True,
    ) -> Tensor:
        """Ensemble disagreement of one transition per row, ``(*B,)``.

        Args:
            observation: ``(*B, D)``.
            action: ``(*B, A)``.
            form: ``"paper"`` (Eq. 4) or ``"code"``, see :meth:`disagreement_from_predictions`.
            normalized: measure it on standardised states (``s' / obs_scale``), as the original
                code whose threshold 0.1 refers to standardised states. Identity without fitted
                statistics.
        """
        preds = self.predict_all(observation, action)
        if normalized:
            preds = preds / self.observation_norm.scale
        return self.disagreement_from_predictions(preds, form)

    def trajectory_uncertainty(
        self,
        observations: Tensor,
        actions: Tensor,
        form: DisagreementForm = "paper",
        *,
        reduction: Literal["max", "mean", "none"] = "max",
        normalized: bool = True,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Uncertainty ``U(tau)`` of trajectories (Eq. 4).

        Args:
            observations: states ``s_0..s_{H-1}`` of shape ``(*B, H, D)``.
            actions: actions ``a_0..a_{H-1}`` of shape ``(*B, H, A)``.
            form: per-step disagreement, ``"paper"`` or ``"code"``.
            reduction: over time: ``"max"`` (Eq. 4), ``"mean"``, or ``"none"`` (``(*B, H)``).
            normalized: see :meth:`disagreement`.
            mask: optional bool ``(*B, H)``, ``False`` for padded steps (ignored by the
                reduction).

        Returns:
            ``(*B,)`` (or ``(*B, H)`` for ``reduction="none"``).
        """
        per_step = self.disagreement(observations, actions, form, normalized=normalized)
        if reduction == "none":
            return per_step if mask is None else torch.where(mask, per_step, 0.0)
        if reduction == "max":
            if mask is not None:
                per_step = torch.where(mask, per_step, float("-inf"))
            return per_step.amax(-1).clamp_min(0.0)
        if reduction == "mean":
            if mask is None:
                return per_step.mean(-1)
            m = mask.to(per_step.dtype)
            return (per_step * m).sum(-1) / m.sum(-1).clamp_min(1.0)
        raise ValueError(f"reduction must be 'max', 'mean' or 'none', got {reduction!r}.")
