"""Behaviour-cloning baselines of goal-conditioned offline RL: BC, GCBC/GCSL and WGCSL.

* **BC**: regress the dataset action, ``min E[l(pi(s), a)]`` (``goal_key=None``).
* **GCBC / GCSL** (Ghosh et al., "Learning to Reach Goals via Iterated Supervised Learning",
  ICLR 2021, https://arxiv.org/abs/1912.06088): the same on hindsight-relabelled goals,
  ``min E[l(pi(s, g), a)]`` with ``g`` a future achieved goal of the same trajectory. Offline,
  GCSL and GCBC are the same loss; they differ only in the relabelling the batches come from.
* **WGCSL** (Yang et al., "Rethinking Goal-conditioned Supervised Learning and Its Connection to
  Offline RL", ICLR 2022, https://arxiv.org/abs/2202.04478, Eq. 9): GCSL weighted by
  ``w = gamma^(i - t) * clip(exp(beta * A), 0, M) * eps(A)``:

  - discount-relabelling weight ``gamma^(i - t)``, ``i - t`` the number of steps from ``s_t`` to
    the relabelled goal (the relabeller's ``("goal_info", "offset")``);
  - goal-conditioned exponential advantage ``A = r + (1 - r) gamma V(s', g) - V(s, g)`` clipped
    at ``M = 10`` (WGCSL: ``beta = 1``; GOPlan's CGAN uses the same form with ``beta = 60``);
  - best-advantage filter ``eps(A) = 1`` if ``A >= c`` else ``eps_min = 0.05``, where ``c`` is
    the running ``p``-th percentile of recent advantages (a queue of the last 50,000) and ``p``
    rises by ``filter_percentile_delta`` per training call from 0 to ``filter_percentile_max``
    (80, as WGCSL).

WGCSL's code learns ``Q(s, a, g)`` and takes ``A = Q(s, a, g) - Q(s, pi(s, g), g)``; here the
advantage comes from a goal-conditioned state value (as GOPlan's, e.g.
:class:`~torchrl_goalplan.modules.goal_value.GoalValue` trained by
:class:`~torchrl_goalplan.objectives.goal_value.GoalValueLoss`) or from a precomputed
``"advantage"`` entry of the batch: a one-sample estimate of the same quantity. The deterministic
policy and the squared-error regression (summed over action dimensions) follow WGCSL's code;
``likelihood="log_prob"`` takes ``-log pi(a | s, g)`` of a probabilistic actor (GCSL's paper)
instead, and ``likelihood="elbo"`` the negative ELBO of a conditional-VAE actor
(:class:`~torchrl_goalplan.modules.gc_actor.GCCVAEActor`: GOPlan's "CVAE" / "weighted CVAE"
prior variants, table 2).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictParams
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives.common import LossModule

from torchrl_goalplan.objectives._functional import FunctionalModeMixin
from torchrl_goalplan.objectives.awcgan import exponential_advantage_weight
from torchrl_goalplan.objectives.goal_value import one_step_goal_advantage

__all__ = ["GCSLLoss", "WGCSLLoss"]


class GCSLLoss(FunctionalModeMixin, LossModule):
    """Weighted goal-conditioned behaviour cloning: BC, GCBC/GCSL and WGCSL in one loss.

    ``loss_actor = mean(w * l)`` with ``l = ||pi(s, g) - a||^2`` (``likelihood="mse"``, for a
    deterministic actor) or ``l = -log pi(a | s, g)`` (``likelihood="log_prob"``, for a
    probabilistic actor with ``get_dist``, e.g. TorchRL's ``ProbabilisticActor``) or ``l`` the
    negative ELBO (``likelihood="elbo"``, for a CVAE actor with ``negative_elbo``), and
    ``w`` the product of the enabled WGCSL weights (``w = 1`` for BC and GCSL). Gradients reach
    the actor only; the value network (if any) gives the detached advantage. Build the
    optimiser from ``loss.actor_network_params`` (WGCSL's code: Adam, lr 5e-4; GOPlan's
    baselines: batch 512).

    Args:
        actor_network: reads the observation (and the goal) and writes an action to its first
            out-key (e.g. :class:`~torchrl_goalplan.modules.gc_actor.GCActor`), or, for
            ``likelihood="log_prob"``, a probabilistic module with ``get_dist``, or, for
            ``likelihood="elbo"``, a :class:`~torchrl_goalplan.modules.gc_actor.GCCVAEActor`.
        value_network: ``V(s, g)`` writing ``tensor_keys.value`` (e.g.
            :class:`~torchrl_goalplan.modules.goal_value.GoalValue`), needed by
            ``advantage_weighting`` or ``best_advantage_filter`` unless every batch carries
            ``tensor_keys.advantage`` (which is then used instead).

    Keyword Args:
        goal_key: the goal's key (default ``"desired_goal"``, copied into ``"next"`` for
            ``V(s', g)``); ``None`` for plain behaviour cloning (no goal is read; the WGCSL
            weights are then refused).
        likelihood: ``"mse"`` (default, WGCSL's code), ``"log_prob"`` or ``"elbo"``.
        discount_weighting: multiply by ``gamma ** offset`` (WGCSL's discount relabelling
            weight; default ``False``). Goals from another episode (offset ``-1``) get 1.
        advantage_weighting: multiply by ``clip(exp(beta * A), 0, max_weight)`` (default
            ``False``).
        best_advantage_filter: multiply by ``eps(A)`` (default ``False``).
        gamma: discount of the weights and of the advantage (default 0.98).
        beta: inverse temperature of the exponential advantage (default 1, WGCSL).
        max_weight: clip ``M`` of the exponential advantage (default 10).
        filter_percentile_max: final percentile ``p`` of the filter (default 80).
        filter_percentile_delta: increase of ``p`` per training-mode call (default 0.01, so
            ``p`` reaches 80 after 8,000 gradient steps). The schedule lives in the loss's
            buffers (``state_dict``), so it survives checkpoints.
        filter_min_weight: ``eps_min`` (default 0.05).
        filter_queue_size: advantages kept for the percentile (default 50,000).
        stop_bootstrap_on_success: ``A = r + (1 - r) gamma V' - V`` (default) or
            ``r + gamma V' - V``.

    The keys (set with :meth:`set_keys`) are ``action`` (dataset action, default ``"action"``),
    ``goal_offset`` (default ``("goal_info", "offset")``), ``reward`` (default ``("next",
    "reward")``), ``value`` (default ``"state_value"``) and ``advantage`` (optional
    precomputed advantage, default ``"advantage"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.modules.gc_actor import GCActor
        >>> td = TensorDict({
        ...     "observation": torch.randn(6, 4), "desired_goal": torch.randn(6, 2),
        ...     "action": torch.rand(6, 3) * 2 - 1}, [6])
        >>> gcsl = GCSLLoss(GCActor(4, 2, 3, num_cells=(8,)))
        >>> out = gcsl(td)
        >>> out["loss_actor"].backward()
        >>> bc = GCSLLoss(GCActor(4, 0, 3, num_cells=(8,)), goal_key=None)  # plain BC
        >>> bc(td.exclude("desired_goal"))["loss_actor"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action: dataset action. Defaults to ``"action"``.
            goal_offset: steps from ``s_t`` to the relabelled goal (``-1``: another episode).
                Defaults to ``("goal_info", "offset")``.
            reward: 0/1 reward. Defaults to ``("next", "reward")``.
            value: output key of the value network. Defaults to ``"state_value"``.
            advantage: optional precomputed advantage ``(*B, 1)``. Defaults to ``"advantage"``.
        """

        action: NestedKey = "action"
        goal_offset: NestedKey = ("goal_info", "offset")
        reward: NestedKey = ("next", "reward")
        value: NestedKey = "state_value"
        advantage: NestedKey = "advantage"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    value_network: TensorDictModule | None
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams
    filter_percentile: Tensor
    advantage_queue: Tensor

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule | None = None,
        *,
        goal_key: NestedKey | None = "desired_goal",
        likelihood: Literal["mse", "log_prob", "elbo"] = "mse",
        discount_weighting: bool = False,
        advantage_weighting: bool = False,
        best_advantage_filter: bool = False,
        gamma: float = 0.98,
        beta: float = 1.0,
        max_weight: float = 10.0,
        filter_percentile_max: float = 80.0,
        filter_percentile_delta: float = 0.01,
        filter_min_weight: float = 0.05,
        filter_queue_size: int = 50_000,
        stop_bootstrap_on_success: bool = True,
    ) -> None:
        super().__init__()
        if likelihood not in ("mse", "log_prob", "elbo"):
            raise ValueError(f"likelihood must be 'mse', 'log_prob' or 'elbo', got {likelihood!r}.")
        if likelihood == "log_prob" and not hasattr(actor_network, "get_dist"):
            raise TypeError("likelihood='log_prob' needs an actor with get_dist().")
        if likelihood == "elbo" and not hasattr(actor_network, "negative_elbo"):
            raise TypeError("likelihood='elbo' needs an actor with negative_elbo() (a CVAE).")
        if goal_key is None and (
            discount_weighting or advantage_weighting or best_advantage_filter
        ):
            raise ValueError(
                "goal_key=None (plain BC) cannot use the WGCSL weights: they need relabelled goals."
            )
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}.")
        if max_weight <= 0:
            raise ValueError(f"max_weight must be positive, got {max_weight}.")
        if not 0.0 <= filter_percentile_max <= 100.0 or filter_percentile_delta < 0:
            raise ValueError(
                "need 0 <= filter_percentile_max <= 100 and filter_percentile_delta >= 0, got "
                f"{filter_percentile_max} and {filter_percentile_delta}."
            )
        if not 0.0 <= filter_min_weight <= 1.0:
            raise ValueError(f"filter_min_weight must be in [0, 1], got {filter_min_weight}.")
        if filter_queue_size < 1:
            raise ValueError(f"filter_queue_size must be >= 1, got {filter_queue_size}.")
        self.convert_to_functional(actor_network, "actor_network")
        if value_network is not None:
            self.convert_to_functional(value_network, "value_network")
        else:
            self.__dict__["value_network"] = None
        self.goal_key = goal_key
        self.likelihood = likelihood
        self.discount_weighting = discount_weighting
        self.advantage_weighting = advantage_weighting
        self.best_advantage_filter = best_advantage_filter
        self.gamma = gamma
        self.beta = beta
        self.max_weight = max_weight
        self.filter_percentile_max = filter_percentile_max
        self.filter_percentile_delta = filter_percentile_delta
        self.filter_min_weight = filter_min_weight
        self.stop_bootstrap_on_success = stop_bootstrap_on_success
        # The filter's schedule and queue are buffers: they follow .to() and state_dict.
        self.register_buffer("filter_percentile", torch.zeros(()))
        self.register_buffer("advantage_queue", torch.full((filter_queue_size,), float("nan")))
        self.register_buffer("queue_cursor", torch.zeros((), dtype=torch.long))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def needs_advantage(self) -> bool:
        """Whether the enabled weights read an advantage."""
        return self.advantage_weighting or self.best_advantage_filter

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read from the input tensordict (without the optional advantage)."""
        keys = list(self.actor_network.in_keys) + [self.tensor_keys.action]
        if self.discount_weighting:
            keys.append(self.tensor_keys.goal_offset)
        if self.needs_advantage and self.value_network is not None:
            v_keys = list(self.value_network.in_keys)
            keys += v_keys
            keys += [("next", k) if isinstance(k, str) else ("next", *k) for k in v_keys]
            keys += [self.tensor_keys.reward]
        if self.goal_key is not None and self.needs_advantage:
            keys.append(self.goal_key)
        return list(dict.fromkeys(keys))

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:  # set by the base class
        pass

    @property
    def out_keys(self) -> list[str]:
        """Keys of the output tensordict."""
        return ["loss_actor", "weight", "advantage", "filter_threshold", "filter_percentile"]

    @out_keys.setter
    def out_keys(self, values: list[str]) -> None:
        pass

    # ------------------------------------------------------------------ pieces
    def advantage(self, tensordict: TensorDictBase) -> Tensor:
        """Detached ``A = r + (1 - r) gamma V(s', g) - V(s, g)``, ``(*B, 1)``.

        Read from ``tensor_keys.advantage`` when the batch holds it, otherwise computed with the
        value network.
        """
        adv = tensordict.get(self.tensor_keys.advantage, None)
        if adv is not None:
            adv = adv.detach()
            return adv.unsqueeze(-1) if adv.shape == tensordict.shape else adv
        if self.value_network is None:
            raise KeyError(
                f"no value network and no {self.tensor_keys.advantage!r} key in the batch: the "
                "advantage weight and the best-advantage filter need one of them."
            )
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            return one_step_goal_advantage(
                self.value_network,
                tensordict,
                goal_key=self.goal_key,
                value_key=self.tensor_keys.value,
                reward_key=self.tensor_keys.reward,
                gamma=self.gamma,
                stop_bootstrap_on_success=self.stop_bootstrap_on_success,
            )

    def _filter_threshold(self, advantage: Tensor) -> Tensor:
        """Pushes the batch's advantages into the queue (training mode) and returns ``c``."""
        flat = advantage.detach().reshape(-1).to(self.advantage_queue.dtype)
        if self.training:
            size = self.advantage_queue.numel()
            flat_in = flat[-size:]
            idx = (self.queue_cursor + torch.arange(flat_in.numel(), device=flat.device)) % size
            self.advantage_queue[idx] = flat_in
            self.queue_cursor.copy_((self.queue_cursor + flat_in.numel()) % size)
        threshold = torch.nanquantile(self.advantage_queue, self.filter_percentile / 100.0)
        # An empty queue (evaluation mode before any training call) filters nothing.
        threshold = torch.where(torch.isnan(threshold), float("-inf"), threshold)
        if self.training:
            self.filter_percentile.copy_(
                (self.filter_percentile + self.filter_percentile_delta).clamp_max(
                    self.filter_percentile_max
                )
            )
        return threshold

    def weights(self, tensordict: TensorDictBase, like: Tensor) -> dict[str, Tensor]:
        """The WGCSL weight ``w`` (``(*B, 1)``, detached) and its diagnostics.

        In training mode the best-advantage filter also advances its percentile schedule and
        its advantage queue.
        """
        w = torch.ones_like(like)
        out: dict[str, Tensor] = {}
        if self.discount_weighting:
            offset = tensordict.get(self.tensor_keys.goal_offset, None)
            if offset is None:
                raise KeyError(
                    f"discount_weighting needs the goal offset {self.tensor_keys.goal_offset!r} "
                    "(written by GoalRelabelReplayBuffer)."
                )
            offset = offset.to(w.dtype).reshape(w.shape).clamp_min(0.0)
            w = w * torch.pow(torch.as_tensor(self.gamma, dtype=w.dtype), offset)
        if self.needs_advantage:
            adv = self.advantage(tensordict).to(w.dtype).reshape(w.shape)
            out["advantage"] = adv.mean()
            if self.advantage_weighting:
                w = w * exponential_advantage_weight(adv, self.beta, self.max_weight)
            if self.best_advantage_filter:
                threshold = self._filter_threshold(adv)
                keep = adv >= threshold
                w = w * torch.where(keep, 1.0, self.filter_min_weight).to(w.dtype)
                out["filter_threshold"] = threshold
                out["filter_percentile"] = self.filter_percentile.clone()
        out["weight"] = w
        return out

    def _per_sample_loss(self, tensordict: TensorDictBase) -> Tensor:
        """``l`` per transition, ``(*B, 1)``; gradients reach the actor."""
        action = tensordict.get(self.tensor_keys.action, None)
        if action is None:
            raise KeyError(f"the batch has no dataset action {self.tensor_keys.action!r}.")
        td_in = tensordict.select(*self.actor_network.in_keys, strict=False).copy()
        missing = [k for k in self.actor_network.in_keys if k not in td_in.keys(True)]
        if missing:
            raise KeyError(f"the batch lacks the actor's in_keys {missing}.")
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            if self.likelihood == "log_prob":
                dist = self.actor_network.get_dist(td_in)
                log_prob = dist.log_prob(action)
                if log_prob.shape == action.shape:  # per-dimension log-probabilities
                    log_prob = log_prob.sum(-1)
                return -log_prob.reshape(*tensordict.shape, 1)
            if self.likelihood == "elbo":
                return self.actor_network.negative_elbo(td_in, action).reshape(*tensordict.shape, 1)
            pred = self.actor_network(td_in).get(self.actor_network.out_keys[0])
        if pred.shape != action.shape:
            raise ValueError(
                f"the actor writes actions of shape {tuple(pred.shape)}, the batch holds "
                f"{tuple(action.shape)}."
            )
        return (pred - action).pow(2).sum(-1, keepdim=True)

    # ------------------------------------------------------------------ loss
    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """``mean(w * l)``; gradients reach the actor only.

        Args:
            tensordict: batch of (relabelled) transitions.

        Returns:
            The loss and detached diagnostics (mean ``weight``; with the advantage: mean
            ``advantage``; with the filter: ``filter_threshold`` and ``filter_percentile``).
        """
        per_sample = self._per_sample_loss(tensordict)
        info = self.weights(tensordict, per_sample.detach())
        w = info.pop("weight")
        loss = (w * per_sample).mean()
        return loss, {"weight": w.mean(), **info}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Returns ``loss_actor`` and diagnostics (the input tensordict is not modified)."""
        loss, metadata = self.actor_loss(tensordict)
        return TensorDict({"loss_actor": loss, **metadata}, batch_size=[])


class WGCSLLoss(GCSLLoss):
    """WGCSL (Yang et al. 2022): :class:`GCSLLoss` with all three weights on.

    ``w = gamma^(i - t) * clip(exp(beta * A), 0, M) * eps(A)``; see :class:`GCSLLoss` for the
    arguments (the same, with ``discount_weighting``, ``advantage_weighting`` and
    ``best_advantage_filter`` defaulting to ``True``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.modules.gc_actor import GCActor
        >>> from torchrl_goalplan.modules.goal_value import GoalValue
        >>> loss = WGCSLLoss(GCActor(4, 2, 3, num_cells=(8,)), GoalValue(4, 2, num_cells=(8,)))
        >>> td = TensorDict({
        ...     "observation": torch.randn(6, 4), "desired_goal": torch.randn(6, 2),
        ...     "action": torch.rand(6, 3) * 2 - 1,
        ...     "goal_info": {"offset": torch.arange(6)},
        ...     "next": {"observation": torch.randn(6, 4), "reward": torch.zeros(6, 1)}}, [6])
        >>> out = loss(td)
        >>> out["loss_actor"].backward()
        >>> float(out["filter_percentile"])  # rises by 0.01 per training call, up to 80
        0.009999999776482582
    """

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule | None = None,
        *,
        discount_weighting: bool = True,
        advantage_weighting: bool = True,
        best_advantage_filter: bool = True,
        **kwargs,
    ) -> None:
        super().__init__(
            actor_network,
            value_network,
            discount_weighting=discount_weighting,
            advantage_weighting=advantage_weighting,
            best_advantage_filter=best_advantage_filter,
            **kwargs,
        )
