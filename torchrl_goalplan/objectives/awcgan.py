"""Advantage-weighted conditional GAN loss of GOPlan's prior policy (Eqs. 5, 7, 8).

GOPlan (Wang et al., "GOPlan: Goal-conditioned Offline Reinforcement Learning by Planning with
Learned Models", TMLR 2024, https://arxiv.org/abs/2310.20025, Sec. 4.3) trains a generator
``pi(a | s, g, z)`` and a discriminator ``D(s, a, g)`` on relabelled offline data, weighting the
real (dataset) term by an exponential advantage weight:

* discriminator (Eq. 7): ``L_D = -E[w log D(s, a, g)] - E[log(1 - D(s, a', g))]``,
  ``a' ~ pi(s, g, z)``;
* generator (Eq. 8): ``L_pi = E[log(1 - D(s, a', g))]`` (the saturating minimax form, as the
  paper and the original code);
* weight: ``w = clamp(exp(beta * A + c), 0, M)`` with ``A = r + (1 - r) gamma V(s', g) -
  V(s, g)`` (detached), ``beta = 60``, ``c = 0``, ``M = 10`` (original code). The paper writes
  ``w = exp(A + N(s, g))`` with a normaliser ``N`` making ``w`` a density ratio; the code
  replaces it by the temperature ``beta``, the constant offset ``c`` and the clip ``M``.

The original code weights the fake term of ``L_D`` by the batch-mean weight,
``-mean(w log D_real) - mean(w) * mean(log(1 - D_fake))``; ``fake_weighting="mean"`` selects
that form, the default ``"none"`` is Eq. 7. The original code also adds ``1e-4 * N(0, I)`` to the
standardised states and goals before a GAN update; this loss does not.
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
from torchrl_goalplan.objectives.goal_value import one_step_goal_advantage

__all__ = ["AdvantageWeightedCGANLoss", "exponential_advantage_weight"]


def exponential_advantage_weight(
    advantage: Tensor, beta: float = 60.0, max_weight: float = 10.0, offset: float = 0.0
) -> Tensor:
    """``w = clamp(exp(beta * A + offset), 0, max_weight)`` (GOPlan's weight, original code).

    Args:
        advantage: ``A``, any shape.
        beta: inverse temperature (original code: 60).
        max_weight: clip ``M`` (original code: 10).
        offset: constant ``c`` added in the exponent (original code: 0), a stand-in for the
            paper's normaliser ``N(s, g)``.

    Returns:
        Weights of the shape of ``advantage``.

    Examples:
        >>> import torch
        >>> exponential_advantage_weight(torch.tensor([-1.0, 0.0, 0.01, 1.0]))
        tensor([8.7565e-27, 1.0000e+00, 1.8221e+00, 1.0000e+01])
    """
    return torch.exp(beta * advantage + offset).clamp(0.0, max_weight)


class AdvantageWeightedCGANLoss(FunctionalModeMixin, LossModule):
    """GOPlan's advantage-weighted CGAN loss: ``loss_generator`` and ``loss_discriminator``.

    Each term sends gradients only to its own network: the fake actions of
    ``loss_discriminator`` are generated without gradient, and ``loss_generator`` evaluates
    ``D`` with detached parameters. The value network (if any) only provides the detached
    advantage. Its parameters are registered (they follow ``.to()`` and ``state_dict``) but get no
    gradient; build the optimisers from ``loss.generator_network_params`` and
    ``loss.discriminator_network_params`` (original code: Adam, lr 1e-4 each). Summing the two
    terms and stepping both optimisers is the usual TorchRL usage; the original code's exact
    alternation is ``discriminator_loss`` -> step -> ``generator_loss`` -> step.

    Args:
        generator_network: reads ``(observation, goal)`` and writes an action to its first
            out-key (e.g. :class:`~torchrl_goalplan.modules.cgan.CGANGenerator`).
        discriminator_network: reads ``(observation, tensor_keys.action, goal)`` and writes
            ``tensor_keys.discriminator_prob`` in ``(0, 1)`` (e.g.
            :class:`~torchrl_goalplan.modules.cgan.CGANDiscriminator`).
        value_network: ``V(s, g)`` writing ``tensor_keys.value`` (e.g.
            :class:`~torchrl_goalplan.modules.goal_value.GoalValue`, shared with
            :class:`~torchrl_goalplan.objectives.goal_value.GoalValueLoss`); may be ``None`` if
            every batch carries ``tensor_keys.advantage``. A batch that holds
            ``tensor_keys.advantage`` uses it instead of the value network.

    Keyword Args:
        beta: inverse temperature of the weight (default 60).
        max_weight: clip ``M`` of the weight (default 10).
        weight_offset: constant ``c`` in ``exp(beta A + c)`` (default 0).
        gamma: discount of the advantage (default 0.98).
        stop_bootstrap_on_success: ``A = r + (1 - r) gamma V' - V`` (default, original code) or
            ``r + gamma V' - V`` (paper).
        fake_weighting: ``"none"`` (Eq. 7, default) or ``"mean"`` (original code: fake term
            times the batch-mean weight).

    The keys (set with :meth:`set_keys`) are ``action`` (dataset action, also the key where the
    discriminator reads actions, default ``"action"``), ``desired_goal`` (default
    ``"desired_goal"``, copied into ``"next"`` for ``V(s', g)``), ``reward`` (default ``("next",
    "reward")``), ``value`` (default ``"state_value"``), ``advantage`` (optional precomputed
    advantage, default ``"advantage"``) and ``discriminator_prob`` (default
    ``"discriminator_prob"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.modules.cgan import CGANDiscriminator, CGANGenerator
        >>> from torchrl_goalplan.modules.goal_value import GoalValue
        >>> loss = AdvantageWeightedCGANLoss(
        ...     CGANGenerator(4, 2, 3, noise_dim=5, num_cells=(8,)),
        ...     CGANDiscriminator(4, 2, 3, num_cells=(8,)),
        ...     GoalValue(4, 2, num_cells=(8,)))
        >>> td = TensorDict({
        ...     "observation": torch.randn(6, 4), "desired_goal": torch.randn(6, 2),
        ...     "action": torch.rand(6, 3) * 2 - 1,
        ...     "next": {"observation": torch.randn(6, 4), "reward": torch.zeros(6, 1)}}, [6])
        >>> out = loss(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_discriminator', 'loss_generator']
        >>> (out["loss_generator"] + out["loss_discriminator"]).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action: dataset action; the discriminator reads actions there. Defaults to
                ``"action"``.
            desired_goal: goal of the transition. Defaults to ``"desired_goal"``.
            reward: 0/1 reward. Defaults to ``("next", "reward")``.
            value: output key of the value network. Defaults to ``"state_value"``.
            advantage: optional precomputed advantage ``(*B, 1)``. Defaults to ``"advantage"``.
            discriminator_prob: output key of the discriminator. Defaults to
                ``"discriminator_prob"``.
        """

        action: NestedKey = "action"
        desired_goal: NestedKey = "desired_goal"
        reward: NestedKey = ("next", "reward")
        value: NestedKey = "state_value"
        advantage: NestedKey = "advantage"
        discriminator_prob: NestedKey = "discriminator_prob"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    generator_network: TensorDictModule
    generator_network_params: TensorDictParams
    target_generator_network_params: TensorDictParams
    discriminator_network: TensorDictModule
    discriminator_network_params: TensorDictParams
    target_discriminator_network_params: TensorDictParams
    value_network: TensorDictModule | None
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self,
        generator_network: TensorDictModule,
        discriminator_network: TensorDictModule,
        value_network: TensorDictModule | None = None,
        *,
        beta: float = 60.0,
        max_weight: float = 10.0,
        weight_offset: float = 0.0,
        gamma: float = 0.98,
        stop_bootstrap_on_success: bool = True,
        fake_weighting: Literal["none", "mean"] = "none",
    ) -> None:
        super().__init__()
        if fake_weighting not in ("none", "mean"):
            raise ValueError(f"fake_weighting must be 'none' or 'mean', got {fake_weighting!r}.")
        if max_weight <= 0:
            raise ValueError(f"max_weight must be positive, got {max_weight}.")
        self.convert_to_functional(generator_network, "generator_network")
        self.convert_to_functional(discriminator_network, "discriminator_network")
        if value_network is not None:
            self.convert_to_functional(value_network, "value_network")
        else:
            self.__dict__["value_network"] = None
        self.beta = beta
        self.max_weight = max_weight
        self.weight_offset = weight_offset
        self.gamma = gamma
        self.stop_bootstrap_on_success = stop_bootstrap_on_success
        self.fake_weighting = fake_weighting

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read from the input tensordict (without the optional advantage)."""
        keys = list(self.generator_network.in_keys) + list(self.discriminator_network.in_keys)
        if self.value_network is not None:
            v_keys = list(self.value_network.in_keys)
            keys += v_keys
            keys += [("next", k) if isinstance(k, str) else ("next", *k) for k in v_keys]
            keys += [self.tensor_keys.reward]
        keys += [self.tensor_keys.action, self.tensor_keys.desired_goal]
        return list(dict.fromkeys(keys))

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:  # set by the base class
        pass

    @property
    def out_keys(self) -> list[str]:
        """Keys of the output tensordict."""
        return [
            "loss_generator",
            "loss_discriminator",
            "weight",
            "weight_clipped_fraction",
            "advantage",
            "d_real",
            "d_fake",
        ]

    @out_keys.setter
    def out_keys(self, values: list[str]) -> None:
        pass

    # ------------------------------------------------------------------ pieces
    def advantage(self, tensordict: TensorDictBase) -> Tensor:
        """Detached advantage ``A = r + (1 - r) gamma V(s', g) - V(s, g)``, ``(*B, 1)``.

        Read from ``tensor_keys.advantage`` when the batch holds it, otherwise computed with
        the value network's current parameters (the original code uses the online ``V``, not
        the target).
        """
        adv = tensordict.get(self.tensor_keys.advantage, None)
        if adv is not None:
            adv = adv.detach()
            return adv.unsqueeze(-1) if adv.shape == tensordict.shape else adv
        if self.value_network is None:
            raise KeyError(
                f"no value network and no {self.tensor_keys.advantage!r} key in the batch."
            )
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            return one_step_goal_advantage(
                self.value_network,
                tensordict,
                goal_key=self.tensor_keys.desired_goal,
                value_key=self.tensor_keys.value,
                reward_key=self.tensor_keys.reward,
                gamma=self.gamma,
                stop_bootstrap_on_success=self.stop_bootstrap_on_success,
            )

    def weight(self, advantage: Tensor) -> Tensor:
        """``clamp(exp(beta * A + c), 0, M)`` with this loss's coefficients."""
        return exponential_advantage_weight(
            advantage, self.beta, self.max_weight, self.weight_offset
        )

    def _generate(self, tensordict: TensorDictBase) -> Tensor:
        td_in = tensordict.select(*self.generator_network.in_keys, strict=False).copy()
        with self.generator_network_params.to_module(
            self.generator_network, preserve_module_state=False
        ):
            return self.generator_network(td_in).get(self.generator_network.out_keys[0])

    def _discriminate(
        self, tensordict: TensorDictBase, action: Tensor | None, detach_params: bool
    ) -> Tensor:
        if self.tensor_keys.action not in self.discriminator_network.in_keys:
            raise KeyError(
                f"the discriminator does not read the action key {self.tensor_keys.action!r} "
                f"(its in_keys are {self.discriminator_network.in_keys})."
            )
        td_in = tensordict.select(*self.discriminator_network.in_keys, strict=False).copy()
        if action is not None:
            td_in.set(self.tensor_keys.action, action)
        params = self.discriminator_network_params
        if detach_params:
            params = params.detach()
        with params.to_module(self.discriminator_network, preserve_module_state=False):
            return self.discriminator_network(td_in).get(self.tensor_keys.discriminator_prob)

    # ------------------------------------------------------------------ losses
    def discriminator_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """Weighted BCE of the discriminator (Eq. 7); gradients reach ``D`` only.

        Args:
            tensordict: batch of relabelled transitions.

        Returns:
            The loss and detached diagnostics: mean ``weight``, fraction of weights at the clip
            ``weight_clipped_fraction``, mean ``advantage``, mean ``d_real`` and ``d_fake``.
        """
        adv = self.advantage(tensordict)
        w = self.weight(adv)
        with torch.no_grad():
            fake_action = self._generate(tensordict)
        d_real = self._discriminate(tensordict, None, detach_params=False)
        d_fake = self._discriminate(tensordict, fake_action, detach_params=False)
        real_term = (w * torch.log(d_real)).mean()
        fake_term = torch.log1p(-d_fake).mean()
        if self.fake_weighting == "mean":
            fake_term = w.mean() * fake_term
        loss = -real_term - fake_term
        metadata = {
            "weight": w.mean(),
            "weight_clipped_fraction": (w >= self.max_weight).float().mean(),
            "advantage": adv.mean(),
            "d_real": d_real.detach().mean(),
            "d_fake": d_fake.detach().mean(),
        }
        return loss, metadata

    def generator_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """``E[log(1 - D(s, pi(s, g, z), g))]`` (Eq. 8); gradients reach the generator only.

        Args:
            tensordict: batch of relabelled transitions (observations and goals are read).

        Returns:
            The loss and detached diagnostics (``d_fake``: mean ``D`` of the fresh fake actions).
        """
        fake_action = self._generate(tensordict)
        d_fake = self._discriminate(tensordict, fake_action, detach_params=True)
        loss = torch.log1p(-d_fake).mean()
        return loss, {"d_fake": d_fake.detach().mean()}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Returns ``loss_generator``, ``loss_discriminator`` and diagnostics (input untouched)."""
        loss_d, meta_d = self.discriminator_loss(tensordict)
        loss_g, _ = self.generator_loss(tensordict)
        return TensorDict(
            {"loss_generator": loss_g, "loss_discriminator": loss_d, **meta_d}, batch_size=[]
        )
