"""The package's one input standardiser, and the wrapper MBOLD's flat-state networks use.

:class:`Standardize` keeps ``(loc, scale)`` as buffers inside a network, so that raw
observations (from the env, the data or a model) can be passed everywhere; it is the identity
until :meth:`Standardize.fit` or :meth:`Standardize.set_stats` is called. The original codes
differ in how they treat dimensions that barely vary, and :class:`Standardize` offers both:

- GOPlan's (``StandardScaler`` fitted on ``data + noise``): ``scale = sqrt(var + noise^2)``,
  at least ``eps`` (``small_scale="clamp"``); the GOPlan networks, GCBC's actor, TAP;
- MBOLD's: the sample std, replaced by 1 where it is below ``eps`` (``small_scale="one"``);
  :class:`StandardizedInputs` and
  :class:`~torchrl_goalplan.modules.state_predictor.ResidualStatePredictor`.

:class:`StandardizedInputs` wraps a network ``net(s, g, *rest)`` and feeds it the state and
goal standardised with dataset statistics, optionally with the goal relative to its achieved
counterpart in the state (MBOLD's recipe on flat states uses it for its critics and actor).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, Literal

import torch
from torch import Tensor, nn

__all__ = [
    "LEGACY_KEYS",
    "Standardize",
    "StandardizedInputs",
    "load_legacy_keys",
    "upgrade_legacy_keys",
]

SmallScale = Literal["clamp", "one"]


class Standardize(nn.Module):
    """Affine standardisation ``(x - loc) / scale`` with the statistics kept as buffers.

    Identity (``loc = 0``, ``scale = 1``) until fitted. The buffers travel with ``state_dict`` and
    ``.to(device)``.

    Args:
        dim: size of the last dimension of the inputs.
        eps: the smallest scale a dimension keeps (see ``small_scale``).

    Keyword Args:
        small_scale: what a scale below ``eps`` becomes: ``"clamp"`` (default, GOPlan's code)
            ``eps``; ``"one"`` (MBOLD's) ``1``, so that a constant input passes unscaled.

    Raises:
        ValueError: if ``small_scale`` is unknown or ``eps`` is not positive.

    Examples:
        >>> norm = Standardize(2)
        >>> norm.fit(torch.tensor([[0.0, 10.0], [2.0, 30.0]]))
        >>> norm(torch.tensor([[1.0, 20.0]]))
        tensor([[0., 0.]])
        >>> norm.inverse(torch.zeros(1, 2))
        tensor([[ 1., 20.]])
        >>> mbold = Standardize(2, small_scale="one")
        >>> mbold.fit(torch.tensor([[0.0, 5.0], [2.0, 5.0]]), unbiased=True)
        >>> mbold.scale
        tensor([1.4142, 1.0000])
    """

    loc: Tensor
    scale: Tensor

    def __init__(self, dim: int, eps: float = 1e-6, *, small_scale: SmallScale = "clamp") -> None:
        super().__init__()
        if small_scale not in ("clamp", "one"):
            raise ValueError(f"small_scale must be 'clamp' or 'one', got {small_scale!r}")
        if not eps > 0:
            raise ValueError(f"eps must be > 0, got {eps}")
        self.eps = float(eps)
        self.small_scale = small_scale
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))

    def _floor(self, scale: Tensor) -> Tensor:
        if self.small_scale == "clamp":
            return scale.clamp_min(self.eps)
        return torch.where(scale > self.eps, scale, torch.ones_like(scale))

    @torch.no_grad()
    def set_stats(self, loc: Tensor | float, scale: Tensor | float) -> None:
        """Sets ``loc`` and ``scale`` (broadcast to ``(dim,)``; small scales as ``small_scale``).

        Args:
            loc: the mean, ``(dim,)`` or a scalar.
            scale: the standard deviation, ``(dim,)`` or a scalar.
        """
        self.loc.copy_(torch.as_tensor(loc, dtype=self.loc.dtype).expand_as(self.loc))
        scale = torch.as_tensor(scale, dtype=self.scale.dtype).expand_as(self.scale)
        self.scale.copy_(self._floor(scale))

    @torch.no_grad()
    def fit(
        self,
        data: Tensor,
        noise_std: float = 0.0,
        *,
        unbiased: bool = False,
        center: bool = True,
    ) -> None:
        """Fits mean and standard deviation over all leading dimensions of ``data``.

        Args:
            data: samples ``(..., dim)``.
            noise_std: GOPlan's code fits its ``StandardScaler`` on ``data + noise_std *
                N(0, I)`` (0.05 for states and goals, 0.01 for state differences); the same
                effect, without sampling, is ``scale = sqrt(var + noise_std ** 2)``, a floor on
                the scale of (nearly) constant dimensions. ``0``: the std itself.

        Keyword Args:
            unbiased: Bessel's correction (``N - 1``; MBOLD's and TAP's statistics) or not
                (``N``; GOPlan's ``StandardScaler``).
            center: fit ``loc`` (``False``: it stays 0, only the scale is fitted).

        Raises:
            ValueError: if ``data``'s last dimension is not ``dim`` or ``noise_std < 0``.
        """
        if data.shape[-1] != self.loc.shape[0]:
            raise ValueError(
                f"data has {data.shape[-1]} features in its last dimension, expected "
                f"{self.loc.shape[0]}"
            )
        if noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        flat = data.reshape(-1, data.shape[-1]).to(self.loc.dtype)
        if flat.shape[0] <= int(unbiased):
            scale = torch.full_like(self.scale, float(noise_std))
        elif noise_std == 0:
            scale = flat.std(dim=0, unbiased=unbiased)
        else:
            scale = (flat.var(dim=0, unbiased=unbiased) + noise_std**2).sqrt()
        self.set_stats(flat.mean(dim=0) if center else 0.0, scale)

    def forward(self, x: Tensor) -> Tensor:
        """Returns ``(x - loc) / scale``."""
        return (x - self.loc) / self.scale

    def inverse(self, x: Tensor) -> Tensor:
        """Returns ``x * scale + loc``."""
        return x * self.scale + self.loc


LEGACY_KEYS = {  # the buffer names of checkpoints saved before Standardize was shared
    "obs_loc": "observation_norm.loc",
    "obs_scale": "observation_norm.scale",
    "goal_loc": "goal_norm.loc",
    "goal_scale": "goal_norm.scale",
    "diff_loc": "difference_norm.loc",
    "diff_scale": "difference_norm.scale",
    "delta_scale": "delta_norm.scale",
}


def upgrade_legacy_keys(state_dict: dict[str, Any], expected: Iterable[str]) -> dict[str, Any]:
    """Renames a saved state dict's former standardiser keys to the current ones, in place.

    Checkpoints saved before the package had one standardiser keep ``obs_loc``, ``goal_scale``,
    ``delta_scale``, ... (:data:`LEGACY_KEYS`) where the modules now hold
    ``observation_norm.loc``, ... A key is renamed only where the module expects the new name
    and not the old one, so nothing else is touched; a former ``delta_scale`` brings a zero
    ``delta_norm.loc`` (the former residual had no offset). It works on any prefix, so also on
    TorchRL loss modules, whose parameters sit under ``<network>_params.module...``.

    Args:
        state_dict: the saved state dict (modified in place).
        expected: the keys of the module's current ``state_dict()``.

    Returns:
        ``state_dict``.

    Example:
        >>> sd = {"net.obs_loc": torch.zeros(2), "net.delta_scale": torch.ones(2)}
        >>> expected = {"net.observation_norm.loc", "net.delta_norm.scale", "net.delta_norm.loc"}
        >>> sorted(upgrade_legacy_keys(sd, expected))
        ['net.delta_norm.loc', 'net.delta_norm.scale', 'net.observation_norm.loc']
    """
    expected = set(expected)
    for key in [k for k in state_dict if k not in expected]:
        head, _, name = key.rpartition(".")
        if name not in LEGACY_KEYS:
            continue
        new = f"{head}.{LEGACY_KEYS[name]}" if head else LEGACY_KEYS[name]
        if new in expected and new not in state_dict:
            state_dict[new] = state_dict.pop(key)
            if name == "delta_scale":
                loc = new[: -len("scale")] + "loc"
                if loc in expected and loc not in state_dict:
                    state_dict[loc] = torch.zeros_like(state_dict[new])
    return state_dict


def load_legacy_keys(module: nn.Module) -> None:
    """Makes ``module.load_state_dict`` accept the former standardiser keys (a pre-hook).

    Args:
        module: a module holding :class:`Standardize` children where it once held buffers.

    Example:
        >>> net = nn.Module()
        >>> net.observation_norm = Standardize(2)
        >>> load_legacy_keys(net)
        >>> net.load_state_dict({"obs_loc": torch.ones(2), "obs_scale": torch.full((2,), 2.0)})
        <All keys matched successfully>
        >>> net.observation_norm.scale
        tensor([2., 2.])
    """

    def hook(state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        if any(k.startswith(prefix) and k.rpartition(".")[2] in LEGACY_KEYS for k in state_dict):
            upgrade_legacy_keys(state_dict, (prefix + k for k in module.state_dict()))

    module._register_load_state_dict_pre_hook(hook)


class StandardizedInputs(nn.Module):
    """Calls ``net((s - mu_s) / sd_s [, (g - s[slice]) / 1 cm], (g - mu_g) / sd_g, *rest)``.

    The input normalisation of MBOLD's goal-conditioned networks on flat states: state and
    goal standardised with dataset statistics, and (``relative``) the goal minus its achieved
    counterpart in the state, in centimetres, appended to the state features.

    Args:
        net: a goal-conditioned network ``net(s, g, *rest)``.
        observation: ``(N, D)`` states whose statistics are used.
        goal: ``(N, G)`` goals whose statistics are used.
        relative: append the relative goal.
        goal_slice: where the achieved goal sits in the state.
        standardize: standardise with the statistics (``False``: raw state and goal, only the
            relative goal is added; an ablation).

    Examples:
        >>> from torchrl_goalplan.modules import GCStateActor
        >>> s, g = torch.randn(100, 6), torch.randn(100, 3)
        >>> net = StandardizedInputs(GCStateActor(9, 3, 2, num_cells=(8,)), s, g, relative=True)
        >>> net(s[:4], g[:4]).shape
        torch.Size([4, 2])
    """

    def __init__(
        self,
        net: nn.Module,
        observation: torch.Tensor,
        goal: torch.Tensor,
        relative: bool = False,
        goal_slice: slice = slice(0, 3),
        standardize: bool = True,
    ) -> None:
        super().__init__()
        self.net = net
        self.relative = relative
        self.goal_slice = goal_slice
        self.default_in_keys = net.default_in_keys
        self.observation_norm = Standardize(observation.shape[-1], small_scale="one")
        self.goal_norm = Standardize(goal.shape[-1], small_scale="one")
        if standardize:
            self.observation_norm.fit(observation, unbiased=True)
            self.goal_norm.fit(goal, unbiased=True)
        load_legacy_keys(self)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor, *rest: torch.Tensor):
        """Standardises the state and goal, then calls the wrapped network."""
        s = self.observation_norm(observation)
        g = self.goal_norm(goal)
        if self.relative:
            s = torch.cat([s, (goal - observation[..., self.goal_slice]) / 0.01], -1)
        return self.net(s, g, *rest)
