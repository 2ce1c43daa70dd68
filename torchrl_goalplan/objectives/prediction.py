r"""Multi-step prediction loss of MBOLD's action-conditioned model (Eq. 1).

MBOLD (Tian et al., ICLR 2021, https://arxiv.org/abs/2012.15373, Sec. 4) trains its predictive
model ``f(s_t, a_{t:t+h-1}) = (s_{t+1}, ..., s_{t+h})`` with the l2 loss

.. math::

    \min_\theta\ \mathbb E_{\mathcal D}\Big[\frac{1}{h}\sum_{k=1}^{h}
        \big\|f_\theta(s_t, a_{t:t+h-1})[k] - s_{t+k}\big\|^2\Big] \qquad (1)

on length-``h + 1`` windows of the dataset's trajectories. Such windows are what TorchRL's
:class:`~torchrl.data.SliceSampler` samples (``slice_len=h + 1``, ``traj_key="episode"``,
``strict_length=True``): a flat batch of ``B * (h + 1)`` transitions, reshaped to ``[B, h + 1]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictParams
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives.common import LossModule

from torchrl_goalplan.objectives._functional import FunctionalModeMixin

__all__ = ["MultiStepPredictionLoss"]


class MultiStepPredictionLoss(FunctionalModeMixin, LossModule):
    """MBOLD's multi-step l2 prediction loss (Eq. 1) on ``[B, h + 1]`` trajectory windows.

    From a window ``(s_0, a_0), ..., (s_h, a_h)`` the model is called once as
    ``model(s_0, a_{0:h}) -> (B, h, D)`` and compared with ``s_{1:h}``; the last action of the
    window is not used. The squared error is summed over state dimensions (an l2 norm squared,
    as Eq. 1), averaged over the ``h`` steps and the batch. With ``error_scale`` each dimension is
    divided by its scale first (e.g. the dataset's per-dimension std, so that no dimension
    dominates); the default is Eq. 1 in raw units. If the window holds the episode key, steps
    whose episode differs from the window's first (a window crossing an episode end, impossible
    with ``strict_length=True``) are masked out of the mean.

    ``change_weight`` (default 0: Eq. 1) weights each squared error entry by
    ``1 + change_weight * 1[|s_{t+k} - s_t| > change_threshold]``: the entries where the target
    differs from the window's first state count ``1 + change_weight`` times. On images this is
    where the robot moved (where it was and where it is), a few pixels against a static scene
    whose copy already gets Eq. 1 almost right: unweighted, MBOLD's image predictor learned to
    copy the first frame and ignore the actions on our CPU budget (``docs/mbold.md``). A
    deviation from MBOLD's Eq. 1, off by default.

    Args:
        model: a multi-step predictor ``model(obs (*B, D), actions (*B, h, A)) -> (*B, h, D)``,
            e.g. :class:`~torchrl_goalplan.modules.state_predictor.ResidualStatePredictor`.

    Keyword Args:
        horizon: ``h``; used only to reshape a flat ``[B * (h + 1)]`` batch (as sampled by
            ``SliceSampler``) to ``[B, h + 1]``. A batch of shape ``[B, T]`` uses ``h = T - 1``.
        error_scale: per-dimension ``(D,)`` divisor of the errors; default ``None`` (raw units).
        change_weight: extra weight (``>= 0``) of the entries that changed since ``s_t``.
        change_threshold: change (raw units, ``>= 0``) above which an entry counts as changed.

    Keys (``set_keys(name=key)``; see :class:`_AcceptedKeys`): ``observation``, ``action``,
    ``episode``. Outputs: ``loss_prediction`` (``()``, gradient to the model only) and the
    detached diagnostics ``error_per_step`` (``(h,)``, mean squared l2 error at each step
    ``k = 1..h``), ``error_last`` (``()``, step ``h``) and ``valid_fraction`` (``()``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.modules.state_predictor import ResidualStatePredictor
        >>> loss = MultiStepPredictionLoss(ResidualStatePredictor(3, 2, num_cells=(16,)))
        >>> td = TensorDict({"observation": torch.randn(8, 5, 3),
        ...                  "action": torch.rand(8, 5, 2) * 2 - 1}, [8, 5])
        >>> out = loss(td)
        >>> out["loss_prediction"].shape, out["error_per_step"].shape
        (torch.Size([]), torch.Size([4]))
        >>> out["loss_prediction"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            observation: the state ``s_t`` of each window step. Defaults to ``"observation"``.
            action: the action ``a_t``. Defaults to ``"action"``.
            episode: episode id, used to mask steps past an episode end when present.
                Defaults to ``"episode"``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        episode: NestedKey = "episode"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    predictor_network: nn.Module
    predictor_network_params: TensorDictParams
    target_predictor_network_params: TensorDictParams

    def __init__(
        self,
        model: nn.Module,
        *,
        horizon: int | None = None,
        error_scale: Tensor | None = None,
        change_weight: float = 0.0,
        change_threshold: float = 0.0,
    ) -> None:
        super().__init__()
        if horizon is not None and horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if change_weight < 0 or change_threshold < 0:
            raise ValueError(
                f"change_weight and change_threshold must be >= 0, got {change_weight} and "
                f"{change_threshold}"
            )
        self.change_weight = float(change_weight)
        self.change_threshold = float(change_threshold)
        self.convert_to_functional(model, "predictor_network")
        self.horizon = horizon
        if error_scale is not None:
            error_scale = torch.as_tensor(error_scale, dtype=torch.get_default_dtype())
            if not bool((error_scale > 0).all()):
                raise ValueError("error_scale must be > 0 everywhere")
        self.register_buffer("error_scale", error_scale)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        """Keys read from the input tensordict (``episode`` only when present)."""
        k = self.tensor_keys
        return [k.observation, k.action, k.episode]

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:  # set by the base class
        pass

    @property
    def out_keys(self) -> list[str]:
        """Keys of the output tensordict."""
        return ["loss_prediction", "error_per_step", "error_last", "valid_fraction"]

    @out_keys.setter
    def out_keys(self, values: list[str]) -> None:
        pass

    def _windows(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.ndim == 1:
            if self.horizon is None:
                raise ValueError(
                    "a flat batch needs horizon=h to be reshaped to [B, h + 1]; pass horizon "
                    "or reshape the SliceSampler batch yourself"
                )
            window = self.horizon + 1
            if tensordict.shape[0] % window:
                raise ValueError(
                    f"flat batch of {tensordict.shape[0]} transitions is not a multiple of "
                    f"h + 1 = {window}"
                )
            tensordict = tensordict.reshape(-1, window)
        if tensordict.shape[-1] < 2:
            raise ValueError(f"windows need at least 2 steps, got shape {tensordict.shape}")
        if self.horizon is not None and tensordict.shape[-1] != self.horizon + 1:
            raise ValueError(
                f"window length {tensordict.shape[-1]} differs from horizon + 1 = "
                f"{self.horizon + 1}"
            )
        return tensordict

    def step_errors(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """Squared l2 errors of every prediction and their validity mask.

        Args:
            tensordict: windows ``[*B, h + 1]`` (or flat ``[B * (h + 1)]`` with ``horizon``).

        Returns:
            ``(*B, h)`` squared errors (with gradient) and a ``(*B, h)`` bool mask.
        """
        k = self.tensor_keys
        td = self._windows(tensordict)
        obs = td.get(k.observation)  # (*B, h + 1, *obs_shape): a state (D,) or an image
        action = td.get(k.action)  # (*B, h + 1, A)
        t = td.ndim - 1  # the time dimension
        with self.predictor_network_params.to_module(
            self.predictor_network, preserve_module_state=False
        ):
            pred = self.predictor_network(obs.select(t, 0), action[..., :-1, :])  # (*B, h, ...)
        target = obs.narrow(t, 1, obs.shape[t] - 1).to(pred.dtype)
        err = pred - target
        if self.error_scale is not None:
            err = err / self.error_scale
        sq = err.pow(2)
        if self.change_weight:
            first = obs.narrow(t, 0, 1).to(pred.dtype)
            changed = (target - first).abs() > self.change_threshold
            sq = sq * (1.0 + self.change_weight * changed.to(sq.dtype))
        sq = sq.flatten(td.ndim).sum(-1)  # (*B, h)
        episode = td.get(k.episode, None)
        if episode is None:
            mask = torch.ones_like(sq, dtype=torch.bool)
        else:
            mask = episode[..., 1:] == episode[..., :1]
        return sq, mask

    @torch.no_grad()
    def action_sensitivity(self, tensordict: TensorDictBase) -> dict[str, Tensor]:
        """How much the last prediction depends on the actions, against how much the data move.

        The windows' first states are predicted twice: with their own actions and with the
        actions of the next window in the batch (rolled by one). A model that ignores its
        actions gives ``action_effect_last == 0`` however far the data move
        (``true_change_last``).

        Args:
            tensordict: windows ``[B, h + 1]`` (or flat ``[B * (h + 1)]`` with ``horizon``),
                ``B >= 2``.

        Returns:
            Detached ``()`` means over entries, in raw units: ``action_effect_last``
            (``|f(s_0, a)[h] - f(s_0, a')[h]|``) and ``true_change_last`` (``|s_h - s_0|``).

        Raises:
            ValueError: for fewer than 2 windows.

        Examples:
            An untrained :class:`~torchrl_goalplan.modules.state_predictor.ResidualStatePredictor`
            starts as the identity (its last layer is zero): it ignores the actions.

            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl_goalplan.modules.state_predictor import ResidualStatePredictor
            >>> windows = TensorDict(observation=torch.randn(4, 6, 3),
            ...                      action=torch.rand(4, 6, 2) * 2 - 1, batch_size=[4, 6])
            >>> loss = MultiStepPredictionLoss(ResidualStatePredictor(3, 2, num_cells=(8,)))
            >>> float(loss.action_sensitivity(windows)["action_effect_last"])
            0.0
        """
        k = self.tensor_keys
        td = self._windows(tensordict)
        td = td.reshape(-1, td.shape[-1])
        if td.shape[0] < 2:
            raise ValueError(f"action_sensitivity needs at least 2 windows, got {td.shape[0]}")
        obs, action = td.get(k.observation), td.get(k.action)[:, :-1]
        first = obs[:, 0]
        with self.predictor_network_params.to_module(
            self.predictor_network, preserve_module_state=False
        ):
            own = self.predictor_network(first, action)[:, -1]
            other = self.predictor_network(first, action.roll(1, 0))[:, -1]
        return {
            "action_effect_last": (own - other).abs().float().mean(),
            "true_change_last": (obs[:, -1].float() - first.float()).abs().mean(),
        }

    def prediction_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """Eq. 1: mean over valid steps and windows of the squared l2 error.

        Args:
            tensordict: windows ``[*B, h + 1]`` (or flat ``[B * (h + 1)]`` with ``horizon``).

        Returns:
            The loss and detached diagnostics (``error_per_step``, ``error_last``,
            ``valid_fraction``).
        """
        sq, mask = self.step_errors(tensordict)
        weight = mask.to(sq.dtype)
        loss = (sq * weight).sum() / weight.sum().clamp_min(1.0)
        with torch.no_grad():
            flat_sq = sq.detach().reshape(-1, sq.shape[-1])
            flat_w = weight.reshape(-1, sq.shape[-1])
            per_step = (flat_sq * flat_w).sum(0) / flat_w.sum(0).clamp_min(1.0)
        return loss, {
            "error_per_step": per_step,
            "error_last": per_step[-1],
            "valid_fraction": weight.mean(),
        }

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Returns ``loss_prediction`` and detached diagnostics (the input is not modified)."""
        loss, metadata = self.prediction_loss(tensordict)
        return TensorDict({"loss_prediction": loss, **metadata}, batch_size=[])
