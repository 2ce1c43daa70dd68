"""MBOLD's dynamical-distance loss: goal-conditioned TD3 with a Lagrangian CQL penalty.

Tian et al., "Model-Based Visual Planning with Self-Supervised Functional Distances", ICLR 2021,
arXiv 2012.15373 (section 4 "Distance learning", appendix A.1, table 2).

A goal-conditioned critic ``Q(s, a, g)`` is trained on the goal-reaching MDP (reward on reaching
the goal, episode terminated there, discount ``gamma``), so that its optimal value is a known
function of the shortest-path number of steps to the goal; :func:`qvalue_to_distance` inverts it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.tensor_specs import TensorSpec
from torchrl.objectives import TD3Loss
from torchrl.objectives.utils import ValueEstimators

from torchrl_goalplan.objectives._functional import FunctionalModeMixin

__all__ = ["GCDistanceLoss", "qvalue_to_distance"]


def _check_reward_scheme(gamma: float, reward_scheme: tuple[float, float]) -> None:
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma must be in (0, 1) for Q-values to encode distances, got {gamma}")
    r_step, r_goal = reward_scheme
    if not r_goal - r_step / (1.0 - gamma) > 0:
        raise ValueError(
            f"reward_scheme={reward_scheme} with gamma={gamma} does not make reaching the goal "
            f"sooner better: it needs r_goal > r_step / (1 - gamma) = {r_step / (1.0 - gamma)} "
            "(with (1, 10) rewards this means gamma < 0.9)"
        )


def qvalue_to_distance(
    qvalue: torch.Tensor,
    gamma: float | torch.Tensor,
    reward_scheme: tuple[float, float] = (0.0, 1.0),
) -> torch.Tensor:
    r"""Converts goal-reaching Q-values into distances in environment steps.

    With reward ``r_step`` on every transition that does not reach the goal, ``r_goal`` on the
    transition that reaches it, termination there and discount :math:`\gamma`, an optimal critic
    whose action reaches the goal after ``d >= 1`` transitions has

    .. math::

        Q = \sum_{k=0}^{d-2} \gamma^k r_{step} + \gamma^{d-1} r_{goal}
          = \frac{r_{step}}{1-\gamma} + \gamma^{d-1}\Big(r_{goal} - \frac{r_{step}}{1-\gamma}\Big),

    hence :math:`d = 1 + \log_\gamma\big((Q - \frac{r_{step}}{1-\gamma}) /
    (r_{goal} - \frac{r_{step}}{1-\gamma})\big)`. For the paper's ``(0, 1)`` rewards this is
    ``log(q) / log(gamma) + 1``; for the original code's ``(1, 10)`` rewards and ``gamma = 0.8``
    it is ``log((q - 5) / 5) / log(0.8) + 1``. ``d`` counts the transition taken with ``a``.

    Ratios below ``1e-12`` (Q-values at or below the "never reached" value
    :math:`r_{step}/(1-\gamma)`, which CQL's downward push produces: with gamma 0.99 it moved
    99% of a maze's Q-values below 0) continue linearly past the distance ``D`` of ratio
    ``1e-12``: ``D * (1 + 1e-12 - ratio)``. The map stays finite and strictly decreasing in Q,
    so a planner ranking by this distance ranks as by ``-Q``, the original code's CEM cost; a
    clamp there would tie every such state (and did: CEM then planned on a flat cost). Values
    above the one-step value map to distances below 1 (no clamping there).

    Args:
        qvalue: Q-values, any shape.
        gamma: discount in ``(0, 1)``.
        reward_scheme: ``(r_step, r_goal)``. Default ``(0.0, 1.0)`` (the paper's).

    Returns:
        Distances in steps, same shape and dtype as ``qvalue``.

    Raises:
        ValueError: if ``gamma`` (a float) and ``reward_scheme`` do not define a shortest-path
            MDP (``r_goal <= r_step / (1 - gamma)``).

    Examples:
        >>> import torch
        >>> qvalue_to_distance(torch.tensor([1.0, 0.8, 0.64]), 0.8).round(decimals=4)
        tensor([1., 2., 3.])
        >>> q = torch.tensor([10.0, 9.0, 8.2])
        >>> qvalue_to_distance(q, 0.8, reward_scheme=(1.0, 10.0)).round(decimals=4)
        tensor([1., 2., 3.])
    """
    if not isinstance(gamma, torch.Tensor):
        _check_reward_scheme(float(gamma), reward_scheme)
    gamma = torch.as_tensor(gamma, dtype=qvalue.dtype, device=qvalue.device)
    r_step, r_goal = reward_scheme
    floor = r_step / (1.0 - gamma)
    ratio = (qvalue - floor) / (r_goal - floor)
    eps = 1e-12
    log_gamma = torch.log(gamma)
    near = torch.log(ratio.clamp_min(eps)) / log_gamma + 1.0
    far_start = math.log(eps) / log_gamma + 1.0  # D, the distance of ratio eps
    return torch.where(ratio >= eps, near, far_start * (1.0 + eps - ratio))


class GCDistanceLoss(FunctionalModeMixin, TD3Loss):
    r"""MBOLD's distance loss: goal-conditioned TD3 plus a Lagrangian CQL penalty.

    Tian et al., ICLR 2021 (arXiv 2012.15373), section 4 and appendix A.1. A subclass of TorchRL's
    :class:`~torchrl.objectives.TD3Loss`, whose machinery it reuses unchanged: twin critics (one
    module, ``num_qvalue_nets`` stacked parameter sets evaluated in a single ``vmap`` call), the
    min of the two target critics in the backup, target policy smoothing, target networks
    created by ``convert_to_functional(..., create_target_params=True)`` and moved by
    :class:`~torchrl.objectives.SoftUpdate` (``eps=0.995``), and the actor loss
    ``-Q_1(s, pi(s, g), g)``. On top of it:

    * **the goal-reaching MDP.** The backup reward is rebuilt from the goal indicator
      ``("next", "success")`` (written by the goal-relabelling buffer and the envs) as
      ``r_step + (r_goal - r_step) * success`` and, with ``terminate_on_success``, reaching the
      goal terminates (``terminated |= success``). The target is
      :math:`y = r + \gamma (1 - \text{term}) \min_i Q'_i(s', \tilde a', g)` with
      :math:`\tilde a' = \text{clip}(\pi'(s', g) + \text{clip}(\epsilon, -c, c))`,
      :math:`\epsilon \sim N(0, \sigma^2)`.
      ``reward_scheme=None`` reads ``("next", "reward")`` as given instead.
    * **CQL** (Kumar et al. 2020, Lagrangian form). With ``N`` actions :math:`a_j \sim U(A)`,
      density :math:`\mu = 1/|A|`, the penalty averaged over the critics is

      .. math::

          P = \frac{1}{n_Q}\sum_i \Big[\log \frac{1}{N}\sum_j \exp\big(Q_i(s, a_j, g) - \log\mu\big)
              - Q_i(s, a_{data}, g)\Big],

      ``loss_cql = cql_weight * alpha * (P - tau)`` (alpha detached: critic gradient only) and
      ``loss_alpha = -alpha * (P.detach() - tau)`` (log-alpha gradient only), so that
      :math:`\alpha = e^{\log\alpha} \ge 0` grows while the penalty exceeds the slack ``tau``
      and decays to 0 below it. This is the original code's form (``min_q_lagrange``), with
      random actions only (no policy actions); ``cql_tau=None`` gives the fixed-weight form
      ``loss_cql = cql_weight * P``; ``cql_weight=0`` turns CQL off (nothing computed,
      ``loss_cql = loss_alpha = 0``), and the loss is then exactly ``TD3Loss``. ``tau`` is
      compared with the penalty after ``reduction`` (the batch mean by default, as the code).

    The trainer sums the ``loss_*`` terms it wants (or steps one optimizer per term: critic
    params on ``loss_qvalue + loss_cql``, actor params on ``loss_actor``, ``log_alpha`` on
    ``loss_alpha``, lr 1e-3 in MBOLD) and calls ``SoftUpdate.step()`` after each update. TD3's
    delayed actor is the trainer's choice: include ``loss_actor`` every ``policy_delay`` steps
    (TD3: 2; the original MBOLD code updates the actor every step), or call :meth:`actor_loss`
    alone. The input tensordict is not modified (unlike ``TD3Loss``, no priority is written
    into it: ``td_error``, the max over critics, is in the output for a prioritized buffer).

    Args:
        actor_network: deterministic goal-conditioned actor writing the action key (see
            :func:`~torchrl_goalplan.modules.make_gc_actor`).
        qvalue_network: a single-headed critic writing ``"state_action_value"`` ``(*B, 1)`` (see
            :func:`~torchrl_goalplan.modules.make_gc_qvalue`), duplicated ``num_qvalue_nets``
            times with resampled parameters, or a list of critics whose parameters are stacked.

    Keyword Args:
        action_spec: bounded action spec; exclusive with ``bounds``.
        bounds: ``(low, high)`` action bounds. Default ``(-1.0, 1.0)`` when neither is given.
        num_qvalue_nets: number of critics. Default ``2``.
        gamma: discount. Default ``0.8`` (MBOLD table 2).
        policy_noise: std of the target policy noise. Default ``0.1``.
        noise_clip: clip of the target policy noise. Default ``0.2``.
        loss_function: ``"l2"`` (default, the original code's MSE), ``"smooth_l1"`` or ``"l1"``.
            The Bellman losses of the critics are summed, as in ``TD3Loss`` and the original code.
        reward_scheme: ``(r_step, r_goal)`` rewards of the goal-reaching MDP, rebuilt from the
            success key; ``(1.0, 10.0)`` (default, ``CODE_REWARDS``) is the original code's,
            ``(0.0, 1.0)`` (``PAPER_REWARDS``) the paper's section 4; ``None`` reads the reward
            key as given (then :meth:`qvalue_to_distance` needs an explicit scheme).
        terminate_on_success: make reaching the goal terminal (``terminated |= success`` and
            ``done |= success``). Default ``True``.
        cql_weight: scale of the CQL term; ``0`` disables CQL. Default ``1.0``.
        cql_tau: Lagrangian slack :math:`\tau`; ``None`` for fixed-weight CQL. Default ``3.0``
            (MBOLD: 3.0 for pushing and reaching, 10.0 for door sliding; tuned with the
            ``(1, 10)`` rewards).
        num_random_actions: uniform actions per state in the penalty. Default ``10``.
        alpha_init: initial Lagrange multiplier. Default ``1.0`` (``log_alpha = 0``, as the code).
        delay_actor: keep a target actor. Default ``True``.
        delay_qvalue: keep target critics. Default ``True``.
        separate_losses: see ``TD3Loss``. Default ``False``.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.
        deactivate_vmap: replace ``vmap`` over critics by a loop. Default ``False``.
        use_prioritized_weights: see ``TD3Loss``. Default ``"auto"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_goalplan.modules import (GCStateActor, GCStateQValue, make_gc_actor,
        ...     make_gc_qvalue)
        >>> actor = make_gc_actor(GCStateActor(3, 2, 4, num_cells=(16,)))
        >>> qvalue = make_gc_qvalue(GCStateQValue(3, 2, 4, num_cells=(16,)))
        >>> loss = GCDistanceLoss(actor, qvalue)
        >>> updater = SoftUpdate(loss, eps=0.995)
        >>> n = 8
        >>> success = torch.rand(n, 1) < 0.3
        >>> data = TensorDict({
        ...     "observation": torch.randn(n, 3), "desired_goal": torch.randn(n, 2),
        ...     "action": torch.rand(n, 4) * 2 - 1,
        ...     ("next", "observation"): torch.randn(n, 3),
        ...     ("next", "desired_goal"): torch.randn(n, 2),
        ...     ("next", "reward"): success.float(), ("next", "success"): success,
        ...     ("next", "terminated"): success, ("next", "done"): success,
        ... }, [n])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_cql', 'loss_qvalue']
        >>> sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
        >>> updater.step()
        >>> loss.distance(data).shape
        torch.Size([8])
    """

    PAPER_REWARDS: ClassVar[tuple[float, float]] = (0.0, 1.0)
    CODE_REWARDS: ClassVar[tuple[float, float]] = (1.0, 10.0)

    @dataclass
    class _AcceptedKeys(TD3Loss._AcceptedKeys):
        """Configurable tensordict keys (``set_keys(name=key)``), with their defaults.

        Attributes:
            action: the action (dataset action; the actor writes the same key). ``"action"``.
            state_action_value: where the critic writes Q. ``"state_action_value"``.
            priority: name of the TD-error output, for prioritized buffers. ``"td_error"``.
            reward: reward, read under ``"next"``. ``"reward"``.
            done: done flag, read under ``"next"``. ``"done"``.
            terminated: termination flag, read under ``"next"``. ``"terminated"``.
            priority_weight: importance weights of a prioritized buffer. ``"priority_weight"``.
            success: goal-reached indicator, read under ``"next"``. ``"success"``.
        """

        success: NestedKey = "success"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys: ClassVar[list[str]] = [
        "loss_actor",
        "loss_qvalue",
        "loss_cql",
        "loss_alpha",
        "alpha",
        "cql_penalty",
        "cql_random_value",
        "cql_data_value",
        "pred_value",
        "target_value",
        "next_state_value",
        "state_action_value_actor",
        "td_error",
    ]

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule | list[TensorDictModule],
        *,
        action_spec: TensorSpec | None = None,
        bounds: tuple[float, float] | None = None,
        num_qvalue_nets: int = 2,
        gamma: float = 0.8,
        policy_noise: float = 0.1,
        noise_clip: float = 0.2,
        loss_function: str = "l2",
        reward_scheme: tuple[float, float] | None = CODE_REWARDS,
        terminate_on_success: bool = True,
        cql_weight: float = 1.0,
        cql_tau: float | None = 3.0,
        num_random_actions: int = 10,
        alpha_init: float = 1.0,
        delay_actor: bool = True,
        delay_qvalue: bool = True,
        separate_losses: bool = False,
        reduction: str | None = None,
        deactivate_vmap: bool = False,
        use_prioritized_weights: str | bool = "auto",
    ) -> None:
        if reward_scheme is not None:
            reward_scheme = (float(reward_scheme[0]), float(reward_scheme[1]))
            _check_reward_scheme(gamma, reward_scheme)
        elif not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {gamma}")
        if cql_weight < 0:
            raise ValueError(f"cql_weight must be >= 0, got {cql_weight}")
        if num_random_actions < 1:
            raise ValueError(f"num_random_actions must be >= 1, got {num_random_actions}")
        if alpha_init <= 0:
            raise ValueError(f"alpha_init must be > 0, got {alpha_init}")
        if action_spec is None and bounds is None:
            bounds = (-1.0, 1.0)
        self.reward_scheme = reward_scheme
        self.terminate_on_success = terminate_on_success
        super().__init__(
            actor_network,
            qvalue_network,
            action_spec=action_spec,
            bounds=bounds,
            num_qvalue_nets=num_qvalue_nets,
            policy_noise=policy_noise,
            noise_clip=noise_clip,
            loss_function=loss_function,
            delay_actor=delay_actor,
            delay_qvalue=delay_qvalue,
            separate_losses=separate_losses,
            reduction=reduction,
            deactivate_vmap=deactivate_vmap,
            use_prioritized_weights=use_prioritized_weights,
        )
        self.cql_weight = float(cql_weight)
        self.cql_tau = None if cql_tau is None else float(cql_tau)
        self.num_random_actions = int(num_random_actions)
        self.log_alpha = nn.Parameter(
            torch.tensor(math.log(alpha_init), device=self.min_action.device)
        )
        self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)

    @property
    def _scores_action_candidates(self) -> bool:
        """Whether the critic's network scores ``(*B, K, A)`` actions in one call."""
        net = getattr(self.qvalue_network, "module", None)
        return bool(getattr(net, "scores_action_candidates", False))

    # ------------------------------------------------------------------ keys
    def _set_in_keys(self) -> None:
        super()._set_in_keys()
        if self.reward_scheme is not None or self.terminate_on_success:
            self._in_keys = list({*self._in_keys, ("next", self.tensor_keys.success)})

    # ------------------------------------------------------------------ MDP
    def _goal_reaching_transitions(self, tensordict: TensorDictBase) -> TensorDictBase:
        """A shallow copy with the reward / termination of the goal-reaching MDP written in."""
        if self.reward_scheme is None and not self.terminate_on_success:
            return tensordict
        keys = self.tensor_keys
        success = tensordict.get(("next", keys.success), None)
        if success is None:
            raise KeyError(
                f"GCDistanceLoss needs the goal indicator ('next', {keys.success!r}) with "
                "reward_scheme or terminate_on_success set (set_keys(success=...) to rename it, "
                "or reward_scheme=None, terminate_on_success=False to use the data as given)"
            )
        success = success.bool()
        tensordict = tensordict.copy()
        if self.reward_scheme is not None:
            r_step, r_goal = self.reward_scheme
            reward = tensordict.get(("next", keys.reward), None)
            dtype = reward.dtype if reward is not None else torch.get_default_dtype()
            new_reward = torch.where(success, r_goal, r_step).to(dtype)
            if reward is not None:
                new_reward = new_reward.reshape(reward.shape)
            tensordict.set(("next", keys.reward), new_reward)
        if self.terminate_on_success:
            for key in (keys.terminated, keys.done):
                flag = tensordict.get(("next", key), None)
                flag = success if flag is None else flag.bool() | success.reshape(flag.shape)
                tensordict.set(("next", key), flag)
        return tensordict

    # ------------------------------------------------------------------ sub-losses
    def value_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """TD3's Bellman loss on the goal-reaching MDP.

        Args:
            tensordict: a batch of transitions, batch shape ``B``.

        Returns:
            ``(loss_qvalue, metadata)`` with ``td_error (n_Q, *B)``, ``pred_value (n_Q, *B)``,
            ``target_value (*B)``, ``next_state_value (*B)``.
        """
        return super().value_loss(self._goal_reaching_transitions(tensordict))

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """TD3's actor loss ``-Q_1(s, pi(s, g), g)`` (critic parameters detached).

        Args:
            tensordict: a batch with the actor's and critic's input keys.

        Returns:
            ``(loss_actor, metadata)`` with ``state_action_value_actor (n_Q, *B)``.
        """
        return super().actor_loss(tensordict)

    def cql_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The CQL term: critics' Q on uniform random actions against the dataset action.

        Evaluates every critic once on the dataset action and ``num_random_actions`` uniform
        actions (one batched call of shape ``(n_Q, 1 + N, *B)``). Independent of the other
        sub-losses. When the critic's network declares ``scores_action_candidates`` (as
        :class:`~torchrl_goalplan.modules.GCImageQValue` does), the ``1 + N`` actions are passed
        together as one ``(*B, 1 + N, A)`` entry, so that each (image, goal) pair is encoded
        once per critic instead of ``1 + N`` times; the values are the same (the action enters
        after the encoder), and so are the random actions drawn.

        Args:
            tensordict: a batch with the critic's input keys (dataset action included).

        Returns:
            ``(loss_cql, metadata)``; ``metadata["cql_penalty"]`` is the reduced penalty ``P``
            (detached; feed it to :meth:`alpha_loss`), plus ``cql_random_value`` and
            ``cql_data_value`` (means of the two terms).
        """
        weights = self._maybe_get_priority_weight(tensordict)
        keys = self.tensor_keys
        td_q = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        batch = td_q.batch_size
        data_action = td_q.get(keys.action)  # (*B, *A)
        event_shape = data_action.shape[len(batch) :]
        n = self.num_random_actions
        low, high = self.min_action.to(data_action.dtype), self.max_action.to(data_action.dtype)
        uniform = torch.rand(
            (n, *data_action.shape), device=data_action.device, dtype=data_action.dtype
        )
        random_actions = low + (high - low) * uniform  # (N, *B, *A)
        actions = torch.cat([data_action.unsqueeze(0), random_actions], 0)  # (1 + N, *B, *A)
        if self._scores_action_candidates and len(event_shape) == 1:
            td_q = td_q.clone(False)
            td_q.set(keys.action, actions.movedim(0, len(batch)))  # (*B, 1 + N, A)
            qvalues = self._vmap_qvalue_network00(
                td_q.expand(self.num_qvalue_nets, *batch), self.qvalue_network_params
            ).get(keys.state_action_value)  # (n_Q, *B, 1 + N, 1)
            qvalues = qvalues.squeeze(-1).movedim(-1, 1)  # (n_Q, 1 + N, *B)
        else:
            td_q = td_q.expand(n + 1, *batch).clone(False)
            td_q.set(keys.action, actions)
            qvalues = (
                self._vmap_qvalue_network00(
                    td_q.expand(self.num_qvalue_nets, *td_q.batch_size),
                    self.qvalue_network_params,
                )
                .get(keys.state_action_value)
                .squeeze(-1)
            )  # (n_Q, 1 + N, *B)
        data_value = qvalues[:, 0]  # (n_Q, *B)
        log_density = -torch.log(high - low).expand(event_shape).sum()
        random_value = torch.logsumexp(qvalues[:, 1:] - log_density, dim=1) - math.log(n)
        penalty = (random_value - data_value).mean(0)  # (*B)
        penalty = self._reduce_loss(penalty, tensordict=tensordict, weights=weights)
        if self.cql_tau is None:
            loss = self.cql_weight * penalty
        else:
            loss = self.cql_weight * self.log_alpha.detach().exp() * (penalty - self.cql_tau)
        metadata = {
            "cql_penalty": penalty.detach(),
            "cql_random_value": random_value.detach().mean(),
            "cql_data_value": data_value.detach().mean(),
        }
        return loss, metadata

    def alpha_loss(self, cql_penalty: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """The Lagrange multiplier's loss ``-alpha * (P - tau)`` (gradient to ``log_alpha`` only).

        Args:
            cql_penalty: the penalty ``P`` from :meth:`cql_loss` (detached here).

        Returns:
            ``(loss_alpha, metadata)`` with ``alpha``; the loss is a zero constant for the
            fixed-weight form (``cql_tau=None``).
        """
        alpha = self.log_alpha.exp()
        if self.cql_tau is None:
            loss = torch.zeros_like(cql_penalty)
        else:
            loss = -alpha * (cql_penalty.detach() - self.cql_tau)
        return loss, {"alpha": alpha.detach()}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes all terms.

        Args:
            tensordict: a batch of transitions with the actor's and critic's input keys at the
                root and under ``"next"``, the action, and ``("next", reward / success /
                terminated / done)``.

        Returns:
            A TensorDict with ``loss_actor``, ``loss_qvalue``, ``loss_cql``, ``loss_alpha`` and
            detached diagnostics: ``alpha``, ``cql_penalty``, ``cql_random_value``,
            ``cql_data_value`` (CQL on), ``pred_value (n_Q, *B)``, ``target_value (*B)``,
            ``next_state_value (*B)``, ``state_action_value_actor (n_Q, *B)`` and the priority
            key (``td_error``, max over critics, ``(*B)``).
        """
        loss_actor, metadata_actor = self.actor_loss(tensordict)
        loss_qvalue, metadata_value = self.value_loss(tensordict)
        td_error = metadata_value.pop("td_error").detach().max(0)[0]
        if self.cql_weight != 0.0:
            loss_cql, metadata_cql = self.cql_loss(tensordict)
            loss_alpha, metadata_alpha = self.alpha_loss(metadata_cql["cql_penalty"])
        else:
            loss_cql = torch.zeros_like(loss_qvalue)
            loss_alpha = torch.zeros_like(loss_qvalue)
            metadata_cql, metadata_alpha = {}, {"alpha": self.log_alpha.detach().exp()}
        return TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_qvalue": loss_qvalue,
                "loss_cql": loss_cql,
                "loss_alpha": loss_alpha,
                **metadata_alpha,
                **metadata_cql,
                **metadata_actor,
                **metadata_value,
                self.tensor_keys.priority: td_error,
            },
            batch_size=[],
        )

    # ------------------------------------------------------------------ distances
    def state_value(self, tensordict: TensorDictBase, *, target: bool = False) -> torch.Tensor:
        """``V(s, g) = min_i Q_i(s, pi(s, g), g)``, the planning score of MBOLD.

        Runs under the module's mode: call ``loss.eval()`` first when the networks have
        batch-norm. Gradients flow unless called under ``torch.no_grad()``.

        Args:
            tensordict: states and goals, batch shape ``B``.

        Keyword Args:
            target: use the target actor and critics. Default ``False``.

        Returns:
            ``(*B)`` values.
        """
        actor_params = self.target_actor_network_params if target else self.actor_network_params
        qvalue_params = self.target_qvalue_network_params if target else self.qvalue_network_params
        td = tensordict.select(
            *self.actor_network.in_keys, *self.qvalue_network.in_keys, strict=False
        )
        with actor_params.to_module(self.actor_network, preserve_module_state=False):
            td = self.actor_network(td)
        td = td.select(*self.qvalue_network.in_keys, strict=False)
        qvalues = self._vmap_qvalue_network00(
            td.expand(self.num_qvalue_nets, *td.batch_size), qvalue_params
        ).get(self.tensor_keys.state_action_value)
        return qvalues.squeeze(-1).min(0)[0]

    def action_value(self, tensordict: TensorDictBase, *, target: bool = False) -> torch.Tensor:
        """``min_i Q_i(s, a, g)`` for the action stored in ``tensordict`` (no actor call).

        The score of MBOLD's "Q-function only" random-shooting controller (appendix C.3: the
        argmax over 100 random actions). Runs under the module's mode; gradients flow unless
        called under ``torch.no_grad()``.

        Args:
            tensordict: states, goals and actions, batch shape ``B``.

        Keyword Args:
            target: use the target critics. Default ``False``.

        Returns:
            ``(*B)`` values.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl_goalplan.modules import (
            ...     GCStateActor, GCStateQValue, make_gc_actor, make_gc_qvalue)
            >>> loss = GCDistanceLoss(make_gc_actor(GCStateActor(4, 2, 2, num_cells=(8,))),
            ...                       make_gc_qvalue(GCStateQValue(4, 2, 2, num_cells=(8,))))
            >>> td = TensorDict(observation=torch.zeros(5, 4), desired_goal=torch.zeros(5, 2),
            ...                 action=torch.zeros(5, 2), batch_size=[5])
            >>> loss.action_value(td).shape
            torch.Size([5])
        """
        qvalue_params = self.target_qvalue_network_params if target else self.qvalue_network_params
        keys = self.qvalue_network.in_keys
        missing = [k for k in keys if k not in tensordict.keys(include_nested=True)]
        if missing:
            raise KeyError(f"action_value needs the critic's in_keys {keys}; missing {missing}")
        td = tensordict.select(*keys)
        qvalues = self._vmap_qvalue_network00(
            td.expand(self.num_qvalue_nets, *td.batch_size), qvalue_params
        ).get(self.tensor_keys.state_action_value)
        return qvalues.squeeze(-1).min(0)[0]

    def distance(self, tensordict: TensorDictBase, *, target: bool = False) -> torch.Tensor:
        """Distance in steps from ``s`` to ``g``: :meth:`qvalue_to_distance` of :meth:`state_value`.

        Args:
            tensordict: states and goals, batch shape ``B``.

        Keyword Args:
            target: use the target networks. Default ``False``.

        Returns:
            ``(*B)`` distances (``>= 1`` for an optimal critic).
        """
        return self.qvalue_to_distance(self.state_value(tensordict, target=target))

    def qvalue_to_distance(
        self, qvalue: torch.Tensor, reward_scheme: tuple[float, float] | None = None
    ) -> torch.Tensor:
        """:func:`qvalue_to_distance` with this loss's discount and reward scheme.

        Args:
            qvalue: Q-values, any shape.
            reward_scheme: overrides the loss's scheme (needed when it is ``None``).

        Returns:
            Distances in steps, same shape as ``qvalue``.
        """
        scheme = self.reward_scheme if reward_scheme is None else reward_scheme
        if scheme is None:
            raise ValueError(
                "this loss reads rewards as given (reward_scheme=None): pass the (r_step, r_goal) "
                "pair the data uses"
            )
        return qvalue_to_distance(qvalue, self.value_estimator.gamma, scheme)
