r"""TAP's planner: beam search over the latent codes of a trajectory VQ-VAE.

Jiang et al. 2022, "Efficient Planning in a Compact Latent Action Space",
https://arxiv.org/abs/2208.10291 (section 3.4 of the reproduction, paper 003).

Given the current state ``s_1``, a code sequence ``z_1..z_m`` is decoded by the state-conditioned
VQ-VAE into a trajectory of ``m * L`` steps and scored by

.. math::

    g(s_1, z) = \mathrm{score}(\hat\tau) + \alpha \min\big(\log p(z | s_1), M \log \beta\big),

where the default ``score`` is the predicted discounted return
``sum_{t < T-1} gamma^t r_t + gamma^(T-1) R_{T-1}`` (the decoded return-to-go ``R`` includes its
step's reward), ``p`` is the autoregressive prior, ``M`` the number of codes of a full plan,
``alpha`` the probability weight (500) and ``beta`` the probability threshold (0.05): plans less
likely than ``beta^M`` under the prior are penalised (the out-of-distribution penalty).

Beam search (``mode="beam"``, the default): at the first step ``B * E`` codes are drawn from the
prior; afterwards each of the ``B`` kept beams draws ``E`` continuations; after each step every
candidate prefix is decoded (the decoder is causal, so a prefix decodes to the beginning of the
full trajectory), scored, and the ``B`` best are kept (only the best one at the last step). The
first action of the best decoded trajectory is returned, and the planner replans at every call.
``mode="prior_shooting"`` draws ``num_samples`` full sequences from the prior and keeps the best
(the paper's "prior" ablation); ``mode="uniform"`` draws codes uniformly and scores them without
the likelihood term (the "uniform sampling" ablation). All environments, beams and candidates go
through the prior and the decoder in one batch; the only Python loop is over the ``M`` codes.

Incremental decoding (``use_cache``, on by default for models that support it): the decoder is
causal and conditioned on ``s_1`` only, and the prior is causal, so a beam's keys and values do
not change when a code is appended. The planner keeps both models' key/value caches per beam
(:meth:`~torchrl_goalplan.modules.trajectory_vqvae.TrajectoryVQVAE.decode_step`,
:meth:`~torchrl_goalplan.modules.latent_prior.LatentPrior.next_log_prob_step`) and the decoded
tokens of each beam, so step ``m`` runs the decoder on the ``L`` new steps of each candidate
and the prior on one token per beam, instead of re-decoding the ``m L``-step prefixes. The
result equals the uncached search up to floating-point rounding (tested). The original code
re-decodes whole prefixes.

Goal-conditioned planning: pass ``goal_key``; the goal is concatenated to the observation to form
the state the models are conditioned on (TAP's AntMaze setting), and the decoded trajectory
handed to the score function carries the goal under ``"goal"``, so a learned goal distance can
score plans (``score_fn``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import TensorSpec

from torchrl_goalplan.planners.common import check_finite, planner_autocast, project_action
from torchrl_goalplan.planners.compose import TrajectoryCostScore

__all__ = ["DiscountedReturnScore", "LatentBeamPlanner"]

ScoreFn = Callable[[TensorDictBase], Tensor]


class DiscountedReturnScore(nn.Module):
    """Predicted return of a decoded trajectory: ``sum_{t<T-1} g^t r_t + g^(T-1) R_{T-1}``.

    TAP's return estimate (the paper writes ``sum_t g^t r_t + g^T R_T``; with a return-to-go
    that includes its own step's reward, the last reward is counted once, through ``R``).

    Args:
        discount: ``gamma``.
        reward_key: key of the ``(M, T, 1)`` predicted rewards.
        return_key: key of the ``(M, T, 1)`` predicted returns-to-go.
        reward_loc: the models predict normalised rewards ``(r - loc) / scale``: this undoes
            it (``r = loc + scale * r_pred``) before scoring, as the original code denormalises
            rewards and values before adding the likelihood term.
        reward_scale: see ``reward_loc``.
        return_loc: the same for the returns-to-go.
        return_scale: see ``return_loc``.

    Examples:
        >>> traj = TensorDict({"reward": torch.ones(2, 3, 1),
        ...                    "return_to_go": torch.full((2, 3, 1), 10.0)}, batch_size=[2, 3])
        >>> DiscountedReturnScore(0.5)(traj)   # 1 + 0.5 + 0.25 * 10
        tensor([4., 4.])
        >>> DiscountedReturnScore(0.5, reward_scale=2.0, return_loc=-10.0)(traj)  # 2 + 1 + 0
        tensor([3., 3.])
    """

    def __init__(
        self,
        discount: float = 0.99,
        *,
        reward_key: NestedKey = "reward",
        return_key: NestedKey = "return_to_go",
        reward_loc: float = 0.0,
        reward_scale: float = 1.0,
        return_loc: float = 0.0,
        return_scale: float = 1.0,
    ):
        super().__init__()
        self.discount = float(discount)
        self.reward_key = reward_key
        self.return_key = return_key
        self.reward_loc, self.reward_scale = float(reward_loc), float(reward_scale)
        self.return_loc, self.return_scale = float(return_loc), float(return_scale)

    def forward(self, trajectory: TensorDictBase) -> Tensor:
        """Scores trajectories.

        Args:
            trajectory: decoded trajectories, batch size ``[M, T]``.

        Returns:
            ``(M,)`` predicted returns.
        """
        reward = self.reward_loc + self.reward_scale * trajectory.get(self.reward_key)[..., 0]
        last_return = (
            self.return_loc + self.return_scale * trajectory.get(self.return_key)[:, -1, 0]
        )
        t = reward.shape[-1]
        disc = self.discount ** torch.arange(t, device=reward.device, dtype=reward.dtype)
        return (reward[:, :-1] * disc[:-1]).sum(-1) + disc[-1] * last_return


class LatentBeamPlanner(TensorDictModuleBase):
    """Model-predictive control in TAP's latent space, as a TorchRL policy.

    Reads ``observation_key`` (and ``goal_key``) of a TensorDict with any batch size (one entry
    per environment), plans for every entry at once, and writes the first action of the best
    plan to ``action_key``, projected onto ``action_spec`` if given. Usable as the policy of
    ``env.rollout``. Put the VQ-VAE and the prior in eval mode before planning (dropout).

    The models are duck-typed: ``vqvae`` needs ``latent_step``, ``num_codes`` and
    ``decode_indices(indices (M, m), state (M, S)) -> TensorDict [M, m * L]`` with ``"action"``
    (and whatever the score function reads: ``"reward"``, ``"return_to_go"`` for the default);
    ``prior`` needs ``next_log_prob(codes (M, t), state (M, S)) -> (M, K)`` log-probabilities.
    :class:`~torchrl_goalplan.modules.trajectory_vqvae.TrajectoryVQVAE` and
    :class:`~torchrl_goalplan.modules.latent_prior.LatentPrior` provide them.

    Args:
        vqvae: the trained VQ-VAE (decoder).
        prior: the trained prior; optional only for ``mode="uniform"``.

    Keyword Args:
        horizon: planning horizon in environment steps, a multiple of ``latent_step``
            (TAP: 15, i.e. ``M = 5`` codes at ``L = 3``).
        beam_width: ``B`` (TAP: 64).
        expansion: ``E``, continuations drawn per beam (TAP: 4).
        discount: ``gamma`` of the default score (TAP: 0.99; 0.998 on AntMaze).
        prob_threshold: ``beta`` (TAP: 0.05).
        prob_weight: ``alpha`` (TAP: 500); ``0`` disables the likelihood term.
        mode: ``"beam"``, ``"prior_shooting"`` or ``"uniform"`` (see the module docstring).
        num_samples: sequences drawn per environment by the shooting modes; default
            ``B * E * M``, the number of decoded candidates of the beam search.
        replacement: draw proposals with replacement (TAP). ``False`` draws distinct codes
            (Gumbel top-k); with ``E >= K`` and ``B >= K^(M-1)`` the beam search is then an
            exhaustive search.
        score_fn: ``score_fn(trajectory) -> (M,)``, higher is better, on decoded trajectories of
            batch size ``[M, T]`` (keys of ``vqvae.decode_indices``, plus ``"goal"`` in
            goal-conditioned mode); default :class:`DiscountedReturnScore` with ``discount``.
        cost: instead of ``score_fn``, any planning cost ``cost(states (M, T, D), goal (M, G))
            -> (M,)`` of :mod:`~torchrl_goalplan.planners.compose` (e.g. MBOLD's learned
            distance of the last decoded state), scored as ``-cost``
            (:class:`~torchrl_goalplan.planners.compose.TrajectoryCostScore`); needs
            ``goal_key``.
        action_spec: optional spec to project the action onto (``spec.project``; a clamp for a
            :class:`~torchrl.data.Bounded` box, without ``project``'s host synchronisation).
        observation_key: the observation key.
        goal_key: the goal key; ``None`` (default) for a non-goal-conditioned planner.
        action_key: where the action is written.
        use_cache: incremental decoding with key/value caches (see the module docstring);
            ``None`` (default) uses it when the models provide ``decode_step``,
            ``split_tokens`` and ``next_log_prob_step``.
        autocast_dtype: run the transformers under :func:`torch.autocast` with this dtype
            (e.g. ``torch.bfloat16``, fast on CPUs with AMX/AVX512-BF16); scores, likelihoods
            and decoded tokens stay in full precision. ``None`` (default): no autocast. A
            speed option not in the original code: low-precision decoding perturbs scores.
            Faster still on CPUs with AMX: give the planner bfloat16 copies of the models
            (``copy.deepcopy(vqvae).to(torch.bfloat16)``, the same for the prior), which skips
            the casts of every weight at every call; tokens, scores and log-probabilities are
            returned in float32 all the same (``benchmarks/bench_tap_planner.py``).

    Examples:
        >>> from torchrl_goalplan.modules.latent_prior import LatentPrior
        >>> from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE
        >>> vqvae = TrajectoryVQVAE(3, 2, horizon=6, num_codes=8, code_dim=4, embed_dim=8,
        ...                         num_layers=1, num_heads=2).eval()
        >>> prior = LatentPrior(3, 8, max_codes=2, embed_dim=8, num_layers=1, num_heads=2).eval()
        >>> planner = LatentBeamPlanner(vqvae, prior, horizon=6, beam_width=4, expansion=2)
        >>> td = planner(TensorDict({"observation": torch.randn(5, 3)}, batch_size=[5]))
        >>> td["action"].shape
        torch.Size([5, 2])
        >>> planner.plan(torch.randn(5, 3))["codes"].shape       # M = 6 / 3 codes per env
        torch.Size([5, 2])
    """

    def __init__(
        self,
        vqvae: nn.Module,
        prior: nn.Module | None = None,
        *,
        horizon: int = 15,
        beam_width: int = 64,
        expansion: int = 4,
        discount: float = 0.99,
        prob_threshold: float = 0.05,
        prob_weight: float = 500.0,
        mode: Literal["beam", "prior_shooting", "uniform"] = "beam",
        num_samples: int | None = None,
        replacement: bool = True,
        score_fn: ScoreFn | None = None,
        cost: Callable[[Tensor, Tensor], Tensor] | None = None,
        action_spec: TensorSpec | None = None,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey | None = None,
        action_key: NestedKey = "action",
        use_cache: bool | None = None,
        autocast_dtype: torch.dtype | None = None,
    ):
        super().__init__()
        if mode not in ("beam", "prior_shooting", "uniform"):
            raise ValueError(f"mode must be 'beam', 'prior_shooting' or 'uniform', got {mode!r}")
        if prior is None and mode != "uniform":
            raise ValueError(f"mode={mode!r} needs a prior")
        latent_step = int(vqvae.latent_step)
        if horizon < latent_step or horizon % latent_step != 0:
            raise ValueError(f"horizon={horizon} must be a multiple of latent_step={latent_step}")
        max_steps = getattr(vqvae, "horizon", None)
        if max_steps is not None and horizon > max_steps:
            raise ValueError(f"horizon={horizon} exceeds the VQ-VAE's horizon {max_steps}")
        if beam_width < 1 or expansion < 1:
            raise ValueError(f"beam_width and expansion must be >= 1, got {beam_width, expansion}")
        if not 0.0 < prob_threshold <= 1.0:
            raise ValueError(f"prob_threshold must be in (0, 1], got {prob_threshold}")
        self.vqvae = vqvae
        self.prior = prior
        self.horizon = horizon
        self.latent_step = latent_step
        self.num_plan_codes = horizon // latent_step
        self.num_codes = int(vqvae.num_codes)
        self.beam_width = beam_width
        self.expansion = expansion
        self.prob_threshold = float(prob_threshold)
        self.prob_weight = float(prob_weight)
        self.mode = mode
        self.num_samples = (
            beam_width * expansion * self.num_plan_codes if num_samples is None else num_samples
        )
        self.replacement = replacement
        if cost is not None:
            if score_fn is not None:
                raise ValueError("pass score_fn= or cost=, not both")
            if goal_key is None:
                raise ValueError("cost= scores plans against a goal: pass goal_key= too")
            score_fn = TrajectoryCostScore(cost)
        self.score_fn = DiscountedReturnScore(discount) if score_fn is None else score_fn
        self.action_spec = action_spec
        self._spec_cache: dict = {}  # the spec's bounds on the actions' device
        self.observation_key = observation_key
        self.goal_key = goal_key
        self.action_key = action_key
        can_cache = all(hasattr(vqvae, a) for a in ("decode_step", "split_tokens")) and (
            prior is None or hasattr(prior, "next_log_prob_step")
        )
        if use_cache and not can_cache:
            raise ValueError(
                "use_cache=True needs vqvae.decode_step, vqvae.split_tokens and "
                "prior.next_log_prob_step"
            )
        self.use_cache = can_cache if use_cache is None else bool(use_cache)
        self.autocast_dtype = autocast_dtype
        self.in_keys = [observation_key] + ([goal_key] if goal_key is not None else [])
        self.out_keys = [action_key]

    # ------------------------------------------------------------------ helpers
    @property
    def uses_likelihood(self) -> bool:
        """Whether the objective includes the prior's (clipped) log-likelihood."""
        return self.mode != "uniform" and self.prob_weight != 0.0

    def _draw(self, log_prob: Tensor, n: int) -> Tensor:
        """Draws ``n`` codes per row of ``(..., K)`` log-probabilities -> ``(..., n)``."""
        k = log_prob.shape[-1]
        if self.replacement:
            flat = log_prob.reshape(-1, k).exp()
            return torch.multinomial(flat, n, replacement=True).reshape(*log_prob.shape[:-1], n)
        # Gumbel top-k: n distinct codes, sampled without replacement.
        u = torch.rand_like(log_prob).clamp_(1e-20, 1.0 - 1e-7)
        return (log_prob - torch.log(-torch.log(u))).topk(n, dim=-1).indices

    def _autocast(self, device: torch.device) -> torch.autocast:
        return planner_autocast(device, self.autocast_dtype)

    def _evaluate(
        self, codes: Tensor, state: Tensor, goal: Tensor | None, log_prob: Tensor
    ) -> tuple[Tensor, TensorDictBase]:
        """Decodes ``(N, C, m)`` codes and returns ``(objective (N, C), trajectory [N, C, T])``."""
        n, c, m = codes.shape
        with self._autocast(state.device):
            traj = self.vqvae.decode_indices(codes.reshape(n * c, m), state.repeat_interleave(c, 0))
        traj = traj.to(state.dtype)
        return self._objective(traj, n, c, goal, log_prob)

    def _objective(
        self, traj: TensorDictBase, n: int, c: int, goal: Tensor | None, log_prob: Tensor
    ) -> tuple[Tensor, TensorDictBase]:
        """Scores ``[N * C, T]`` decoded trajectories -> ``(objective (N, C), traj [N, C, T])``."""
        if goal is not None:
            obs_dim = traj.get("observation").shape[-1] - goal.shape[-1]
            traj.set("observation", traj.get("observation")[..., :obs_dim])
            t = traj.batch_size[1]
            traj.set("goal", goal.repeat_interleave(c, 0)[:, None].expand(-1, t, -1))
        objective = self.score_fn(traj).reshape(n, c)
        if self.uses_likelihood:
            bound = self.num_plan_codes * math.log(self.prob_threshold)
            objective = objective + self.prob_weight * log_prob.clamp(-1e5, bound)
        return objective, traj.reshape(n, c, -1)

    def _beam_cached(
        self, state: Tensor, goal: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor, TensorDictBase]:
        """Beam search with key/value caches: per step, L new decoder steps per candidate."""
        n, k, dev = state.shape[0], self.num_codes, state.device
        big_m = self.num_plan_codes
        prefix = torch.zeros(n, 1, 0, dtype=torch.long, device=dev)  # (N, beams, m)
        acc = torch.zeros(n, 1, device=dev, dtype=state.dtype)  # (N, beams)
        dec_cache: Tensor | None = None  # (layers, 2, N * beams, H, m L, E / H)
        prior_cache: Tensor | None = None  # (layers, 2, N * beams, H, m, E / H)
        last: Tensor | None = None  # (N * beams,) last code of every beam
        tokens = torch.zeros(n, 0, 0, device=dev, dtype=state.dtype)  # (N * beams, m L, dim)
        rows = torch.arange(n, device=dev)
        for m in range(big_m):
            nb = prefix.shape[1]
            n_new = self.beam_width * self.expansion if m == 0 else self.expansion
            if not self.replacement:
                n_new = min(n_new, k)
            c = nb * n_new
            with self._autocast(dev):
                logp, prior_cache = self.prior.next_log_prob_step(
                    last, state.repeat_interleave(nb, 0), prior_cache
                )
            logp = logp.to(acc.dtype).reshape(n, nb, k)
            new = self._draw(logp, n_new)  # (N, nb, n_new)
            cand_logp = (acc[..., None] + logp.gather(-1, new)).reshape(n, c)
            cand = torch.cat(
                [prefix[:, :, None].expand(n, nb, n_new, m), new[..., None]], dim=-1
            ).reshape(n, c, m + 1)
            # parent beam of every candidate, as a row of the (N * nb) beam caches
            parent = (rows[:, None] * nb + torch.arange(c, device=dev)[None] // n_new).reshape(-1)
            with self._autocast(dev):
                new_tokens, new_kv = self.vqvae.decode_step(
                    new.reshape(-1), state.repeat_interleave(c, 0), dec_cache, n_new
                )
            new_tokens = new_tokens.to(state.dtype)
            if m == 0:
                cand_tokens = new_tokens
            else:
                cand_tokens = torch.cat([tokens.index_select(0, parent), new_tokens], dim=1)
            traj = self.vqvae.split_tokens(cand_tokens)  # [N * C, (m + 1) L]
            objective, traj = self._objective(traj, n, c, goal, cand_logp)
            keep = min(self.beam_width if m < big_m - 1 else 1, c)
            top = objective.topk(keep, dim=1)  # (N, keep)
            prefix = cand.gather(1, top.indices[..., None].expand(-1, -1, m + 1))
            acc = cand_logp.gather(1, top.indices)
            if m < big_m - 1:
                sel = (rows[:, None] * c + top.indices).reshape(-1)  # rows of the candidates
                kept_kv = new_kv.index_select(2, sel)
                if dec_cache is None:
                    dec_cache = kept_kv
                else:
                    past = dec_cache.index_select(2, parent.index_select(0, sel))
                    dec_cache = torch.cat([past, kept_kv.to(past.dtype)], dim=4)
                prior_cache = prior_cache.index_select(2, parent.index_select(0, sel))
                tokens = cand_tokens.index_select(0, sel)
                last = new.reshape(-1).index_select(0, sel)
        return prefix[:, 0], acc[:, 0], top.values[:, 0], traj[rows, top.indices[:, 0]]

    def _beam(
        self, state: Tensor, goal: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor, TensorDictBase]:
        if self.use_cache:
            return self._beam_cached(state, goal)
        n, k = state.shape[0], self.num_codes
        big_m = self.num_plan_codes
        prefix = torch.zeros(n, 1, 0, dtype=torch.long, device=state.device)  # (N, beams, m)
        acc = torch.zeros(n, 1, device=state.device, dtype=state.dtype)  # (N, beams)
        for m in range(big_m):
            nb = prefix.shape[1]
            n_new = self.beam_width * self.expansion if m == 0 else self.expansion
            if not self.replacement:
                n_new = min(n_new, k)
            with self._autocast(state.device):
                logp = self.prior.next_log_prob(
                    prefix.reshape(n * nb, m), state.repeat_interleave(nb, 0)
                )
            logp = logp.to(acc.dtype).reshape(n, nb, k)
            new = self._draw(logp, n_new)  # (N, nb, n_new)
            cand_logp = (acc[..., None] + logp.gather(-1, new).to(acc.dtype)).reshape(n, -1)
            cand = torch.cat(
                [prefix[:, :, None].expand(n, nb, n_new, m), new[..., None]], dim=-1
            ).reshape(n, nb * n_new, m + 1)
            objective, traj = self._evaluate(cand, state, goal, cand_logp)
            keep = min(self.beam_width if m < big_m - 1 else 1, nb * n_new)
            top = objective.topk(keep, dim=1)
            prefix = cand.gather(1, top.indices[..., None].expand(-1, -1, m + 1))
            acc = cand_logp.gather(1, top.indices)
        rows = torch.arange(n, device=state.device)
        return prefix[:, 0], acc[:, 0], top.values[:, 0], traj[rows, top.indices[:, 0]]

    def _shooting(
        self, state: Tensor, goal: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor, TensorDictBase]:
        n, k, s, big_m = state.shape[0], self.num_codes, self.num_samples, self.num_plan_codes
        if self.mode == "uniform":
            codes = torch.randint(0, k, (n, s, big_m), device=state.device)
            logp = torch.zeros(n, s, device=state.device, dtype=state.dtype)
        else:
            rep = state.repeat_interleave(s, 0)  # (N * S, state_dim)
            codes = torch.zeros(n * s, 0, dtype=torch.long, device=state.device)
            logp = torch.zeros(n * s, device=state.device, dtype=state.dtype)
            cache, z = None, None
            for _ in range(big_m):
                with self._autocast(state.device):
                    if self.use_cache:
                        lp, cache = self.prior.next_log_prob_step(
                            None if z is None else z[:, 0], rep, cache
                        )
                    else:
                        lp = self.prior.next_log_prob(codes, rep)  # (N * S, K)
                lp = lp.to(logp.dtype)
                z = torch.multinomial(lp.exp(), 1)  # (N * S, 1)
                logp = logp + lp.gather(-1, z)[:, 0].to(logp.dtype)
                codes = torch.cat([codes, z], dim=1)
            codes, logp = codes.reshape(n, s, big_m), logp.reshape(n, s)
        objective, traj = self._evaluate(codes, state, goal, logp)
        best = objective.argmax(1)
        rows = torch.arange(n, device=state.device)
        return codes[rows, best], logp[rows, best], objective[rows, best], traj[rows, best]

    # ------------------------------------------------------------------ API
    @torch.no_grad()
    def plan(self, observation: Tensor, goal: Tensor | None = None) -> TensorDict:
        """Plans from a batch of observations.

        Args:
            observation: ``(*batch, obs_dim)`` current observations.
            goal: ``(*batch, goal_dim)`` goals (goal-conditioned mode), else ``None``.

        Returns:
            TensorDict of batch size ``batch`` with ``"action"`` (first planned action,
            projected onto the spec), ``"codes"`` ``(M,)`` (best code sequence), ``"objective"``
            (its objective ``g``), ``"log_prob"`` (its prior log-likelihood; 0 in uniform mode)
            and ``"trajectory"`` (its decoded trajectory, batch size ``[*batch, horizon]``).

        Raises:
            ValueError: if the observation or the goal holds NaN or inf values (CPU; a
                device-side assertion elsewhere, see :func:`~.common.check_finite`).
        """
        check_finite("observation", observation)
        if goal is not None:
            check_finite("goal", goal)
        batch_shape = observation.shape[:-1]
        obs = observation.reshape(-1, observation.shape[-1])
        state = obs.to(torch.get_default_dtype()) if not obs.is_floating_point() else obs
        goal_flat = None
        if goal is not None:
            goal_flat = goal.reshape(obs.shape[0], -1).to(state.dtype)
            state = torch.cat([state, goal_flat], dim=-1)
        if self.mode == "beam":
            codes, logp, objective, traj = self._beam(state, goal_flat)
        else:
            codes, logp, objective, traj = self._shooting(state, goal_flat)
        action = project_action(self.action_spec, traj.get("action")[:, 0], self._spec_cache)
        out = TensorDict(
            {
                "action": action,
                "codes": codes,
                "objective": objective,
                "log_prob": logp,
                "trajectory": traj,
            },
            batch_size=[obs.shape[0]],
        )
        return out.reshape(batch_shape)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Plans for every entry of ``tensordict`` and writes the actions.

        Args:
            tensordict: holds ``observation_key`` (and ``goal_key``), any batch size.

        Returns:
            ``tensordict`` with ``action_key`` set.
        """
        goal = tensordict.get(self.goal_key) if self.goal_key is not None else None
        out = self.plan(tensordict.get(self.observation_key), goal)
        tensordict.set(self.action_key, out.get("action"))
        return tensordict
