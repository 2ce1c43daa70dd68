"""Loss of GOPlan's residual dynamics ensemble (Eq. 3).

GOPlan (Wang et al., "GOPlan: Goal-conditioned Offline Reinforcement Learning by Planning with
Learned Models", TMLR 2024, https://arxiv.org/abs/2310.20025, Sec. 4.1) trains each member
``M_i`` with ``E[||M_i(s, a) - (s' - s)||^2]``. The original code (``DynamicsModel.train_models``)
gives every member the *same* batch and relies on the independent initialisations for
diversity; that is the default here (``bootstrap=False``). ``bootstrap=True`` gives each member
its own resample (with replacement) of the batch, the classic bootstrap ensemble.

The residual is compared in the model's normalised units (see
:class:`~torchrl_goalplan.modules.dynamics_ensemble.DynamicsEnsemble`); the original code's
``MSELoss`` averages over the batch and the state dimensions, per member. ``loss_dynamics`` is
the *sum* over members of these per-member means, so that each member receives exactly the
gradient it would get alone (original defaults: Adam, lr 1e-3, batch 512).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictParams
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives.common import LossModule

from torchrl_goalplan._sampling import draw
from torchrl_goalplan.modules.dynamics_ensemble import DynamicsEnsemble
from torchrl_goalplan.objectives._functional import FunctionalModeMixin

__all__ = ["DynamicsEnsembleLoss"]


class DynamicsEnsembleLoss(FunctionalModeMixin, LossModule):
    """MSE on the normalised residual ``s' - s`` for every member of a dynamics ensemble.

    Args:
        dynamics_ensemble: the ensemble to train.

    Keyword Args:
        bootstrap: if ``True``, member ``i`` is trained on its own bootstrap resample of the
            batch (indices drawn with replacement); default ``False``: the same batch for every
            member, as the original code.
        generator: RNG for the bootstrap indices.

    The keys (set with :meth:`set_keys`) are ``observation`` (default ``"observation"``),
    ``action`` (default ``"action"``) and ``next_observation`` (default ``("next",
    "observation")``). Batches must be flat or have any batch shape; the loss reads tensors
    ``(*B, D)`` and ``(*B, A)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.modules.dynamics_ensemble import DynamicsEnsemble
        >>> loss = DynamicsEnsembleLoss(DynamicsEnsemble(3, 2, num_members=4, num_cells=(8,)))
        >>> td = TensorDict({"observation": torch.randn(16, 3), "action": torch.rand(16, 2),
        ...                  "next": {"observation": torch.randn(16, 3)}}, [16])
        >>> out = loss(td)
        >>> out["loss_dynamics"].shape, out["mse_per_member"].shape
        (torch.Size([]), torch.Size([4]))
        >>> out["loss_dynamics"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            observation: state ``s``. Defaults to ``"observation"``.
            action: action ``a``. Defaults to ``"action"``.
            next_observation: next state ``s'``. Defaults to ``("next", "observation")``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        next_observation: NestedKey = ("next", "observation")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    dynamics_network: DynamicsEnsemble
    dynamics_network_params: TensorDictParams
    target_dynamics_network_params: TensorDictParams

    def __init__(
        self,
        dynamics_ensemble: DynamicsEnsemble,
        *,
        bootstrap: bool = False,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.convert_to_functional(dynamics_ensemble, "dynamics_network")
        self.bootstrap = bootstrap
        self._generator = generator

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read from the input tensordict."""
        k = self.tensor_keys
        return [k.observation, k.action, k.next_observation]

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:  # set by the base class
        pass

    @property
    def out_keys(self) -> list[str]:
        """Keys of the output tensordict."""
        return ["loss_dynamics", "mse", "mse_per_member"]

    @out_keys.setter
    def out_keys(self, values: list[str]) -> None:
        pass

    def member_errors(self, tensordict: TensorDictBase) -> Tensor:
        """Per-member mean squared error on the normalised residual, ``(N,)``.

        Args:
            tensordict: transitions with ``observation``, ``action``, ``next_observation``.
        """
        k = self.tensor_keys
        obs = tensordict[k.observation]
        action = tensordict[k.action]
        next_obs = tensordict[k.next_observation]
        model = self.dynamics_network
        n = model.num_members
        with self.dynamics_network_params.to_module(model, preserve_module_state=False):
            target = model.residual_target(obs, next_obs)  # (*B, D)
            if self.bootstrap:
                flat = obs.shape[:-1].numel()
                idx = draw(
                    torch.randint, flat, (n, flat), generator=self._generator, device=obs.device
                )  # (N, M)
                obs_b = obs.reshape(flat, -1)[idx]
                act_b = action.reshape(flat, -1)[idx]
                target = target.reshape(flat, -1)[idx]  # (N, M, D)
                pred = model.normalized_residual_per_member(obs_b, act_b)
            else:
                pred = model.normalized_residual(obs, action)  # (N, *B, D)
        return (pred - target).pow(2).reshape(n, -1).mean(-1)

    def dynamics_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """Sum over members of their residual MSE (Eq. 3).

        Args:
            tensordict: transitions with ``observation``, ``action``, ``next_observation``.

        Returns:
            The loss and detached diagnostics (``mse``: mean over members,
            ``mse_per_member``: ``(N,)``).
        """
        errors = self.member_errors(tensordict)
        detached = errors.detach()
        return errors.sum(), {"mse": detached.mean(), "mse_per_member": detached}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Returns ``loss_dynamics`` and detached diagnostics (input untouched)."""
        loss, metadata = self.dynamics_loss(tensordict)
        return TensorDict({"loss_dynamics": loss, **metadata}, batch_size=[])
