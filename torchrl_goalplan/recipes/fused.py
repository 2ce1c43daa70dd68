"""Fused update steps: a recipe's losses as plain tensor code on its loss modules' parameters.

The loss modules of :mod:`torchrl_goalplan.objectives` (TorchRL ``LossModule`` subclasses) are
the reference implementation: readable, composable, and what the planners score with. On the
small networks of these recipes (batch 64, 256 x 256 MLPs) their per-step cost is mostly
framework overhead, not arithmetic: ``vmap`` over the twin critics, TensorDict construction per
sub-loss, parameter swaps (``benchmarks/bench_training.py`` measures it). A fused update computes
the same losses, with the same random draws in the same order, directly on the same
``nn.Parameter`` objects as the loss module (nothing is copied: the loss module, the planners,
the checkpoints and the optimisers see one set of weights), and it also drops work whose
result the reference computes twice:

* the critics' value on the dataset action is computed once, for the Bellman loss and for the
  CQL term (the reference evaluates it in both);
* the critics' first layer is split into its state-goal and its action columns: the
  state-goal part is computed once per critic and broadcast over the dataset action and the
  ``N`` random CQL actions (``W [x, a] = W_x x + W_a a``), instead of ``N + 1`` times;
* the actor loss evaluates only the first critic (TD3's ``-Q_1(s, pi(s, g))``; the reference
  evaluates both and keeps the first);
* the target update is one ``torch._foreach_lerp_`` over all target tensors.

Every fused step is checked against its loss module (equal losses and parameters to float
rounding, ``tests/recipes/test_mbold.py``). The step's loss computation can be wrapped in
``torch.compile`` (``compile=True``); the eager fused path is the fallback.

Examples:
    >>> import torch
    >>> from torchrl_goalplan.recipes.fused import mlp_forward
    >>> w0, b0 = torch.randn(2, 8, 3), torch.zeros(2, 8)  # two stacked MLPs 3 -> 8 -> 1
    >>> w1, b1 = torch.randn(2, 1, 8), torch.zeros(2, 1)
    >>> mlp_forward(torch.randn(2, 5, 3), [(w0, b0), (w1, b1)]).shape
    torch.Size([2, 5, 1])
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from torchrl_goalplan.modules.input_norm import StandardizedInputs
from torchrl_goalplan.objectives.awcgan import exponential_advantage_weight

__all__ = [
    "FusedDistanceUpdate",
    "distance_step",
    "FusedGOPlanPretrain",
    "FusedPredictionUpdate",
    "UnsupportedModuleError",
    "linear_layers",
    "mlp_forward",
]


class UnsupportedModuleError(TypeError):
    """The network is not one the fused path knows; use the loss modules (``impl: modules``)."""


Layers = list[tuple[Tensor, Tensor]]


def linear_layers(mlp: nn.Sequential, params: TensorDictBase, prefix: tuple[str, ...]) -> Layers:
    """The ``(weight, bias)`` of each ``Linear`` of ``mlp``, read from functional parameters.

    Args:
        mlp: an ``nn.Sequential`` of ``Linear`` layers with a ``ReLU`` between consecutive ones
            (the MLPs of :mod:`torchrl_goalplan.modules.gc_networks`).
        params: the loss module's parameters of the network holding ``mlp`` (stacked with a
            leading ensemble dimension for twin critics).
        prefix: the key path of ``mlp`` inside ``params``.

    Returns:
        The layers in order; the tensors are the loss module's own (no copies).

    Raises:
        UnsupportedModuleError: for any other layer (batch norm, dropout, other activations).
    """
    layers: Layers = []
    kinds = [type(m) for m in mlp]
    expected = [nn.Linear if i % 2 == 0 else nn.ReLU for i in range(len(mlp))]
    if kinds != expected or len(mlp) % 2 == 0:
        raise UnsupportedModuleError(
            f"the fused path needs Linear / ReLU / ... / Linear, got {[k.__name__ for k in kinds]}"
        )
    for i in range(0, len(mlp), 2):
        layers.append(
            (params.get((*prefix, str(i), "weight")), params.get((*prefix, str(i), "bias")))
        )
    return layers


def _linear(x: Tensor, w: Tensor, b: Tensor) -> Tensor:
    """``x @ w^T + b``; stacked ``w (E, out, in)`` with ``x (E, N, in)`` as one ``baddbmm``."""
    if w.dim() == 3:
        return torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
    return torch.addmm(b, x, w.t()) if x.dim() == 2 else torch.nn.functional.linear(x, w, b)


def mlp_forward(
    x: Tensor, layers: Sequence[tuple[Tensor, Tensor]], first: Tensor | None = None
) -> Tensor:
    """An MLP with ReLU between layers (no output activation).

    Args:
        x: ``(N, in)``, or ``(E, N, in)`` for stacked layers ``w (E, out, in)``.
        layers: from :func:`linear_layers`.
        first: the first layer's pre-activation, when the caller computed it (then ``x`` is
            ignored).

    Returns:
        ``(N, out)`` or ``(E, N, out)``.
    """
    h = _linear(x, *layers[0]) if first is None else first
    for w, b in layers[1:]:
        h = _linear(torch.relu(h), w, b)
    return h


class _GoalInputs:
    """The inputs :class:`~torchrl_goalplan.modules.StandardizedInputs` feeds its net.

    ``[(s - mu_s) / sd_s, (g - s[slice]) / 1 cm (relative only), (g - mu_g) / sd_g]``.
    """

    def __init__(self, module: nn.Module) -> None:
        if not isinstance(module, StandardizedInputs):
            raise UnsupportedModuleError(
                f"the fused path needs StandardizedInputs networks, got {type(module).__name__}"
            )
        self.module = module

    def __call__(self, s: Tensor, g: Tensor) -> Tensor:
        m = self.module
        parts = [m.observation_norm(s)]
        if m.relative:
            parts.append((g - s[..., m.goal_slice]) / 0.01)
        parts.append(m.goal_norm(g))
        return torch.cat(parts, -1)


class FusedDistanceUpdate:
    """MBOLD's distance update (TD3 + Lagrangian CQL) in plain tensors on a GCDistanceLoss.

    Computes :class:`~torchrl_goalplan.objectives.GCDistanceLoss`'s ``loss_actor``,
    ``loss_qvalue``, ``loss_cql`` and ``loss_alpha`` (Tian et al., ICLR 2021, appendix A.1; the
    module's docstring has the equations) for the networks the MBOLD recipe builds
    (:class:`~torchrl_goalplan.modules.StandardizedInputs` around
    :class:`~torchrl_goalplan.modules.GCStateActor` / ``GCStateQValue``), then steps the
    optimisers and moves the targets like ``SoftUpdate``.

    Args:
        loss: the loss module whose parameters, targets and hyper-parameters are used.
        optimizers: ``{"critic", "actor", "alpha"}`` optimisers over the loss's parameters.
        polyak: ``SoftUpdate``'s ``eps`` (target ``<- eps * target + (1 - eps) * source``).
        policy_delay: the actor is updated every ``policy_delay`` calls.
        compile: wrap the loss computation in ``torch.compile``.

    Raises:
        UnsupportedModuleError: for networks or options the fused path does not cover (the
            message names which); the loss module itself handles every case.

    Examples:
        ``tests/recipes/test_mbold.py`` checks it against the loss module;
        :class:`~torchrl_goalplan.recipes.mbold.MBOLDRecipe` uses it.
    """

    def __init__(
        self,
        loss: nn.Module,
        optimizers: Mapping[str, torch.optim.Optimizer],
        *,
        polyak: float,
        policy_delay: int = 1,
        compile: bool = False,
    ) -> None:
        if loss.loss_function != "l2":
            raise UnsupportedModuleError(f"loss_function {loss.loss_function!r} (fused: 'l2')")
        if loss.reward_scheme is None or not loss.terminate_on_success:
            raise UnsupportedModuleError(
                "the fused path needs reward_scheme and terminate_on_success"
            )
        if loss.cql_weight == 0.0 or loss.cql_tau is None:
            raise UnsupportedModuleError("the fused path covers Lagrangian CQL (cql_tau set)")
        if getattr(loss, "_priority", None) is not None or loss.reduction != "mean":
            raise UnsupportedModuleError("the fused path covers reduction='mean' only")
        self.loss = loss
        self.optimizers = optimizers
        self.polyak = float(polyak)
        self.policy_delay = int(policy_delay)
        actor_mod = loss.actor_network.module
        q_mod = loss.qvalue_network.module
        self.actor_inputs, self.q_inputs = _GoalInputs(actor_mod), _GoalInputs(q_mod)
        prefix = ("module", "net", "mlp")
        self.actor = linear_layers(actor_mod.net.mlp, loss.actor_network_params, prefix)
        self.critic = linear_layers(q_mod.net.mlp, loss.qvalue_network_params, prefix)
        self.target_actor = linear_layers(
            actor_mod.net.mlp, loss.target_actor_network_params, prefix
        )
        self.target_critic = linear_layers(q_mod.net.mlp, loss.target_qvalue_network_params, prefix)
        self.gamma = float(loss.value_estimator.gamma)
        self.r_step, self.r_goal = (float(r) for r in loss.reward_scheme)
        self.noise, self.noise_clip = float(loss.policy_noise), float(loss.noise_clip)
        self.cql_tau, self.cql_weight = float(loss.cql_tau), float(loss.cql_weight)
        self.num_random = int(loss.num_random_actions)
        self._sources = [t for layer in self.actor + self.critic for t in layer]
        self._targets = [t for layer in self.target_actor + self.target_critic for t in layer]
        self._losses = torch.compile(self.losses, dynamic=False) if compile else self.losses

    def losses(
        self,
        s: Tensor,
        g: Tensor,
        a: Tensor,
        s2: Tensor,
        g2: Tensor,
        success: Tensor,
        terminated: Tensor,
        normal: Tensor,
        uniform: Tensor,
    ) -> dict[str, Tensor]:
        """The four losses and diagnostics of one batch; no random draws inside (compilable).

        Args:
            s: observation ``(B, D)``.
            g: desired goal ``(B, G)``.
            a: dataset action ``(B, A)``.
            s2: next observation.
            g2: next desired goal.
            success: ``(B, 1)`` bool goal indicator of the next state.
            terminated: ``(B, 1)`` bool.
            normal: ``(B, A)`` standard normal draws of the target policy noise.
            uniform: ``(N, B, A)`` uniform ``[0, 1)`` draws of CQL's random actions.

        Returns:
            ``loss_actor``, ``loss_qvalue``, ``loss_cql``, ``loss_alpha``, ``cql_penalty``,
            ``alpha`` and ``q_data`` (mean data-action value).
        """
        low, high = self.loss.min_action.to(a.dtype), self.loss.max_action.to(a.dtype)
        x = self.q_inputs(s, g)  # (B, F)
        w0, b0 = self.critic[0]
        f = x.shape[-1]
        # actor: -Q_1(s, pi(s, g), g), critic detached
        pi = torch.tanh(mlp_forward(self.actor_inputs(s, g), self.actor))
        c1 = [(w[0].detach(), b[0].detach()) for w, b in self.critic]
        q_pi = mlp_forward(torch.cat([x, pi], -1), c1)
        loss_actor = -q_pi.mean()
        # Bellman target: target policy smoothing, min over target critics
        noise = (normal * self.noise).clamp(-self.noise_clip, self.noise_clip)
        with torch.no_grad():
            a2 = torch.tanh(mlp_forward(self.actor_inputs(s2, g2), self.target_actor))
            a2 = (a2 + noise).clamp(low, high)
            x2 = torch.cat([self.q_inputs(s2, g2), a2], -1)
            q2 = mlp_forward(x2.expand(w0.shape[0], *x2.shape), self.target_critic)
            q2 = q2.min(0)[0]  # (B, 1)
            reward = torch.where(success, self.r_goal, self.r_step).to(s.dtype)
            done = terminated | success
            target = (reward + self.gamma * (~done).to(s.dtype) * q2).squeeze(-1)  # (B,)
        # critics on the dataset action and N uniform actions; first layer split x | a
        n = self.num_random
        actions = torch.cat([a.unsqueeze(0), low + (high - low) * uniform], 0)  # (1 + N, B, A)
        hx = torch.baddbmm(
            b0.unsqueeze(1), x.expand(w0.shape[0], *x.shape), w0[:, :, :f].transpose(1, 2)
        )
        ha = torch.bmm(
            actions.reshape(1, -1, a.shape[-1]).expand(w0.shape[0], -1, -1),
            w0[:, :, f:].transpose(1, 2),
        )  # (E, (1 + N) B, H)
        first = (ha.view(w0.shape[0], n + 1, *x.shape[:-1], -1) + hx.unsqueeze(1)).flatten(1, 2)
        qs = mlp_forward(x, self.critic, first=first).view(w0.shape[0], n + 1, -1)  # (E, 1+N, B)
        q = qs[:, 0]  # (E, B)
        loss_q = (q - target).pow(2).sum(0).mean()
        log_density = -torch.log(high - low).expand(a.shape[-1:]).sum()
        random_value = torch.logsumexp(qs[:, 1:] - log_density, dim=1) - math.log(n)
        penalty = (random_value - q).mean(0).mean()
        log_alpha = self.loss.log_alpha
        loss_cql = self.cql_weight * log_alpha.detach().exp() * (penalty - self.cql_tau)
        loss_alpha = -log_alpha.exp() * (penalty.detach() - self.cql_tau)
        return {
            "loss_actor": loss_actor,
            "loss_qvalue": loss_q,
            "loss_cql": loss_cql,
            "loss_alpha": loss_alpha,
            "cql_penalty": penalty.detach(),
            "alpha": log_alpha.detach().exp(),
            "q_data": q.detach().mean(),
        }

    def __call__(self, batch: TensorDictBase, step: int = 0) -> dict[str, Tensor]:
        """One update on a sampled batch (GoalRelabelReplayBuffer's keys); detached metrics.

        Args:
            batch: the relabelled transitions.
            step: the training step (the actor is updated when ``step % policy_delay == 0``).
        """
        nxt = batch.get("next")
        a = batch.get("action")
        # the reference's draws, in its order: target noise (value loss), then CQL's actions
        normal = torch.randn_like(a)
        uniform = torch.rand((self.num_random, *a.shape), device=a.device, dtype=a.dtype)
        out = self._losses(
            batch.get("observation"),
            batch.get("desired_goal"),
            a,
            nxt.get("observation"),
            nxt.get("desired_goal"),
            nxt.get("success").bool(),
            nxt.get("terminated").bool(),
            normal,
            uniform,
        )
        distance_step(self.optimizers, out, update_actor=step % self.policy_delay == 0)
        with torch.no_grad():
            torch._foreach_lerp_(self._targets, self._sources, 1.0 - self.polyak)
        return {k: v.detach() for k, v in out.items()}


def distance_step(
    optimizers: Mapping[str, torch.optim.Optimizer],
    losses: Mapping[str, Tensor],
    *,
    update_actor: bool,
) -> None:
    """One optimiser step of MBOLD's distance from its four losses (MBOLD appendix A.1).

    The critic, CQL and alpha losses (plus the actor's when ``update_actor``, TD3's delayed
    policy update) are summed and differentiated once; their parameters are disjoint. The
    optimisers ``critic``, ``alpha`` and, when updating it, ``actor`` then step.

    Args:
        optimizers: ``{"critic", "actor", "alpha"}``.
        losses: ``loss_qvalue``, ``loss_cql``, ``loss_alpha`` and ``loss_actor``.
        update_actor: include and step the actor.
    """
    total = losses["loss_qvalue"] + losses["loss_cql"] + losses["loss_alpha"]
    if update_actor:
        total = total + losses["loss_actor"]
    for name in ("critic", "actor", "alpha"):
        optimizers[name].zero_grad(set_to_none=True)
    total.backward()
    optimizers["critic"].step()
    optimizers["alpha"].step()
    if update_actor:
        optimizers["actor"].step()


class FusedPredictionUpdate:
    """One multi-step prediction update (MBOLD Eq. 1) without TensorDict plumbing.

    Calls the predictor (a plain ``nn.Module``, ``model(s_0, a_{0:h}) -> (B, h, D)``) on the
    windows and computes :class:`~torchrl_goalplan.objectives.MultiStepPredictionLoss`'s loss:
    the squared error summed over state dimensions (divided by ``error_scale`` first), averaged
    over the steps that stay in the window's episode.

    Args:
        loss: the prediction loss module (its model and ``error_scale`` are used).
        optimizer: the predictor's optimiser.

    Examples:
        See :class:`~torchrl_goalplan.recipes.mbold.MBOLDRecipe`.
    """

    def __init__(self, loss: nn.Module, optimizer: torch.optim.Optimizer) -> None:
        self.model = loss.predictor_network
        self.error_scale = loss.error_scale
        self.optimizer = optimizer

    def __call__(self, windows: TensorDictBase) -> dict[str, Tensor]:
        """One update on ``[B, h + 1]`` windows (``observation``, ``action``, ``episode``)."""
        obs, act, ep = windows.get("observation"), windows.get("action"), windows.get("episode")
        err = self.model(obs[:, 0], act[:, :-1]) - obs[:, 1:]
        if self.error_scale is not None:
            err = err / self.error_scale
        sq = err.pow(2).sum(-1)  # (B, h)
        w = (ep[:, 1:] == ep[:, :1]).to(sq.dtype)
        loss = (sq * w).sum() / w.sum().clamp_min(1.0)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        with torch.no_grad():
            last = (sq[:, -1] * w[:, -1]).sum() / w[:, -1].sum().clamp_min(1.0)
        return {"loss_prediction": loss.detach(), "prediction_error_last": last}


class FusedGOPlanPretrain:
    """GOPlan's pretraining step (dynamics, discriminator, generator, value) in plain tensors.

    Computes the losses of :class:`~torchrl_goalplan.objectives.dynamics.DynamicsEnsembleLoss`
    (Eq. 3), :class:`~torchrl_goalplan.objectives.awcgan.AdvantageWeightedCGANLoss` (Eq. 7 and 8)
    and :class:`~torchrl_goalplan.objectives.goal_value.GoalValueLoss` (Eq. 6) by calling the
    networks' plain ``nn.Module`` cores on tensors (Wang et al., TMLR 2024, arXiv 2310.20025,
    section 4 and the original code's update order), with two backward passes instead of four:

    * the dynamics, discriminator and value losses depend on disjoint parameters, and none of
      them reads what another one's step changes (the discriminator's advantage uses ``V``
      before its step, as the reference does; ``V``'s loss does not read ``D`` or ``G``), so
      their sum is differentiated once and the three optimisers step;
    * the generator's loss then reads the updated discriminator, whose parameters are frozen
      for that backward pass (the reference detaches them).

    The random draws (the generator's noise for the fake actions, then for the generator's
    loss) and the generator's batch-norm updates happen in the reference's order.

    Args:
        recipe: a :class:`~torchrl_goalplan.recipes.goplan.GOPlanRecipe` after ``setup``.

    Raises:
        UnsupportedModuleError: for a bootstrap ensemble (its resampling is the loss's own).

    Examples:
        ``tests/recipes/test_goplan.py`` checks it against the loss modules.
    """

    def __init__(self, recipe: Any) -> None:
        if recipe.dynamics_loss.bootstrap:
            raise UnsupportedModuleError("the fused GOPlan step covers bootstrap=False")
        self.r = recipe
        pl = recipe.prior_loss
        self.beta, self.max_weight, self.offset = pl.beta, pl.max_weight, pl.weight_offset
        self.gamma = float(pl.gamma)
        self.stop_adv = bool(pl.stop_bootstrap_on_success)
        self.stop_value = bool(recipe.value_loss.stop_bootstrap_on_success)
        self.fake_mean = pl.fake_weighting == "mean"
        if recipe.value_loss.loss_function != "l2" or recipe.value_loss.reduction != "mean":
            raise UnsupportedModuleError("the fused GOPlan step covers an l2 / mean value loss")
        self.disc_params = list(recipe.discriminator.parameters())
        vl = recipe.value_loss
        self._targets = list(vl.target_value_network_params.values(True, True))
        self._sources = list(vl.value_network_params.values(True, True))

    def __call__(self, step: int, batch: TensorDictBase) -> dict[str, Tensor]:
        """One pretraining step on a relabelled batch; returns detached metrics."""
        r = self.r
        opts = r.optimizers
        nxt = batch.get("next")
        s, g, a = batch.get("observation"), batch.get("desired_goal"), batch.get("action")
        s2 = nxt.get("observation")
        rew = nxt.get("reward").to(s.dtype).reshape(*s.shape[:-1], 1)
        gen, disc, value = r.generator.module, r.discriminator.module, r.value.module
        dyn = r.dynamics
        # dynamics: summed member MSE on the normalised residual
        target = dyn.residual_target(s, s2)
        pred = dyn.normalized_residual(s, a)
        errors = (pred - target).pow(2).reshape(pred.shape[0], -1).mean(-1)
        loss_dyn = errors.sum()
        # discriminator: advantage-weighted real term, fake actions of the current generator
        with torch.no_grad():
            v = value(s, g)
            bootstrap = (1.0 - rew) if self.stop_adv else 1.0
            adv = rew + bootstrap * self.gamma * value(s2, g) - v
            w = exponential_advantage_weight(adv, self.beta, self.max_weight, self.offset)
            fake = gen(s, g)
        d_real, d_fake = disc(s, a, g), disc(s, fake, g)
        fake_term = torch.log1p(-d_fake).mean()
        if self.fake_mean:
            fake_term = w.mean() * fake_term
        loss_d = -(w * torch.log(d_real)).mean() - fake_term
        # value: TD target from the target network
        vl = r.value_loss
        with torch.no_grad():
            with vl.target_value_network_params.to_module(vl.value_network):
                next_v = vl.value_network.module(s2, g)
            keep = (1.0 - rew) if self.stop_value else 1.0
            y = rew + keep * self.gamma * next_v
        value_now = value(s, g)
        loss_v = (value_now - y).pow(2).mean()
        for name in ("dynamics", "discriminator", "value"):
            opts[name].zero_grad(set_to_none=True)
        (loss_dyn + loss_d + loss_v).backward()
        for name in ("dynamics", "discriminator", "value"):
            opts[name].step()
        # generator against the updated, frozen discriminator
        for p in self.disc_params:
            p.requires_grad_(False)
        try:
            loss_g = torch.log1p(-disc(s, gen(s, g), g)).mean()
            opts["generator"].zero_grad(set_to_none=True)
            loss_g.backward()
        finally:
            for p in self.disc_params:
                p.requires_grad_(True)
        opts["generator"].step()
        if step % r.cfg.target_update_every == 0:
            with torch.no_grad():
                torch._foreach_lerp_(self._targets, self._sources, 1 - r.target_updater.eps)
        return {
            "pretrain/loss_dynamics": loss_dyn.detach(),
            "pretrain/loss_discriminator": loss_d.detach(),
            "pretrain/loss_generator": loss_g.detach(),
            "pretrain/loss_value": loss_v.detach(),
            "pretrain/value": value_now.detach().mean(),
            "pretrain/weight": w.mean(),
            "pretrain/relabelled_reward": rew.mean(),
        }
