"""Behaviour policies for offline data collection.

Each policy is a :class:`tensordict.nn.TensorDictModuleBase`: it reads a TensorDict with any
number of leading batch dimensions and writes an action into it, so it can be passed as the
``policy`` of :meth:`torchrl.envs.EnvBase.rollout` or of :class:`torchrl.collectors.Collector`.

* :class:`CorrelatedNoisePolicy`: MBOLD's random data policy, Gaussian noise smoothed by the
  first-order filter of Nagabandi et al. (2020), ``u_t = beta * n_t + (1 - beta) * u_{t-1}``.
* :class:`UniformRandomPolicy`: actions drawn uniformly in the box of the action spec.
* :func:`make_policy`: builds one of the above (or the scripted Fetch expert of
  :mod:`torchrl_goalplan.data.collection.scripted`) by name for a given env.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, TensorSpec

from torchrl_goalplan._sampling import (
    correlated_noise_start_scale,
    correlated_noise_step,
    make_generator,
)
from torchrl_goalplan.data.collection.maze_expert import (
    MazeGeometry,
    MazeWaypointPolicy,
    OGBenchOraclePolicy,
)
from torchrl_goalplan.data.collection.scripted import FetchScriptedExpert
from torchrl_goalplan.envs import get_task, make_env

__all__ = [
    "CorrelatedNoisePolicy",
    "UniformRandomPolicy",
    "POLICY_NAMES",
    "make_policy",
]

#: Names accepted by :func:`make_policy`.
POLICY_NAMES: tuple[str, ...] = (
    "correlated_noise",
    "uniform",
    "scripted",
    "maze_waypoint",
    "ogbench_oracle",
)


def _action_bounds(spec: TensorSpec, action_key: NestedKey) -> tuple[torch.Tensor, torch.Tensor]:
    """Return the per-dimension ``(low, high)`` vectors, shape ``(action_dim,)``, of a spec.

    Leading (batch) dimensions of a batched env's spec are dropped: every sub-env of a
    ``SerialEnv``/``ParallelEnv`` shares the same action box.
    """
    if isinstance(spec, Composite):
        spec = spec[action_key]
    if not isinstance(spec, Bounded):
        raise TypeError(
            f"Behaviour policies need a bounded (Box) action spec, got {type(spec).__name__}."
        )
    low, high = spec.space.low, spec.space.high
    while low.ndim > 1:
        low, high = low[0], high[0]
    if not bool(torch.isfinite(low).all() and torch.isfinite(high).all()):
        raise ValueError("The action spec has infinite bounds; cannot clip or sample uniformly.")
    return low.detach().clone().float(), high.detach().clone().float()


class _RandomPolicyBase(TensorDictModuleBase):
    """Shared plumbing: bounds, generator, action shape and the output write."""

    def __init__(
        self,
        action_spec: TensorSpec,
        *,
        action_key: NestedKey = "action",
        seed: int | None = None,
    ) -> None:
        super().__init__()
        low, high = _action_bounds(action_spec, action_key)
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.action_key = action_key
        self.generator = make_generator(seed)

    @property
    def action_dim(self) -> int:
        """Number of action dimensions."""
        return int(self.low.shape[-1])

    def set_seed(self, seed: int) -> None:
        """Re-seed the policy's private random generator."""
        self.generator.manual_seed(int(seed))

    def _shape(self, tensordict: TensorDictBase) -> torch.Size:
        return torch.Size((*tensordict.batch_size, self.action_dim))

    def _device(self, tensordict: TensorDictBase) -> torch.device:
        return tensordict.device if tensordict.device is not None else self.low.device


class CorrelatedNoisePolicy(_RandomPolicyBase):
    r"""Random policy with temporally correlated Gaussian noise (MBOLD's data policy).

    The filter of Nagabandi et al., "Deep Dynamics Models for Learning Dexterous Manipulation"
    (CoRL 2019/2020, https://arxiv.org/abs/1909.11652), used by MBOLD
    (https://arxiv.org/abs/2012.15373) to collect its random datasets:

    .. math::

        u_t = \beta n_t + (1 - \beta) u_{t-1}, \qquad
        n_t \sim \mathcal{N}(0, \mathrm{diag}(\sigma^2)),

    and the action is ``clip(u_t, low, high)``. The unclipped filter state ``u_t`` is carried from
    step to step in the tensordict under ``state_key`` (like TorchRL's
    :class:`~torchrl.modules.OrnsteinUhlenbeckProcessModule`), and restarted wherever
    ``is_init_key`` is ``True`` (TorchRL's :class:`~torchrl.envs.InitTracker` writes it; our
    ``make_env`` always does) or where the state is absent. A restart draws
    ``u_0 = n_0`` (``init="noise"``, as the sampler of visual_foresight that MBOLD uses),
    ``u_0 = beta n_0`` (``init="zero"``: the filter run from rest) or ``u_0`` from the stationary
    law (``init="stationary"``); the filter is the package's one implementation,
    :func:`~torchrl_goalplan._sampling.correlated_noise_step`. Away from restarts the process is
    stationary with, per dimension,

    .. math::

        \mathrm{std}(u) = \sigma \beta / \sqrt{1 - (1 - \beta)^2}, \qquad
        \mathrm{corr}(u_t, u_{t-1}) = 1 - \beta,

    i.e. ``sigma / sqrt(3)`` and ``0.5`` for MBOLD's ``beta = 0.5``.

    Args:
        action_spec: a :class:`~torchrl.data.Bounded` spec (or a composite holding one under
            ``action_key``), batched or not; its box gives the clipping bounds.
        std: per-dimension noise std ``sigma``, a float or a sequence of ``action_dim`` floats.
            MBOLD uses ``[0.6, 0.6, 0.3, 0.3]`` for its Sawyer (Meta-World) tasks.
        beta: filter coefficient in ``(0, 1]``; ``1`` gives white noise. Default 0.5.

    Keyword Args:
        init: ``"noise"`` (default), ``"zero"`` or ``"stationary"``: how the filter restarts.
        action_key: where to write the action. Default ``"action"``.
        is_init_key: the episode-start flag. Default ``"is_init"``.
        state_key: where the filter state is carried. Default ``"_corr_noise"``.
        seed: seed of the policy's private :class:`torch.Generator` (``None``: random).

    Raises:
        ValueError: if ``beta`` is outside ``(0, 1]``, ``std`` is negative or does not match the
            action dimension, or ``init`` is unknown.
        TypeError: if the action spec is not bounded.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> spec = Bounded(-1.0, 1.0, shape=(4,))
        >>> policy = CorrelatedNoisePolicy(spec, std=[0.6, 0.6, 0.3, 0.3], seed=0)
        >>> td = TensorDict({"is_init": torch.ones(8, 1, dtype=torch.bool)}, batch_size=[8])
        >>> td = policy(td)
        >>> td["action"].shape, bool(td["action"].abs().max() <= 1)
        (torch.Size([8, 4]), True)
        >>> td["is_init"].zero_()  # later steps of the same episodes reuse the filter state
        tensor(...)
        >>> policy(td)["_corr_noise"].shape
        torch.Size([8, 4])
    """

    def __init__(
        self,
        action_spec: TensorSpec,
        std: float | Sequence[float] = 0.6,
        beta: float = 0.5,
        *,
        init: str = "noise",
        action_key: NestedKey = "action",
        is_init_key: NestedKey = "is_init",
        state_key: NestedKey = "_corr_noise",
        seed: int | None = None,
    ) -> None:
        super().__init__(action_spec, action_key=action_key, seed=seed)
        if not 0.0 < float(beta) <= 1.0:
            raise ValueError(f"beta must be in (0, 1], got {beta}.")
        if init not in ("noise", "zero", "stationary"):
            raise ValueError(f"init must be 'noise', 'zero' or 'stationary', got {init!r}.")
        std_t = torch.as_tensor(std, dtype=torch.float32).flatten()
        if std_t.numel() == 1:
            std_t = std_t.expand(self.action_dim).clone()
        if std_t.numel() != self.action_dim:
            raise ValueError(
                f"std has {std_t.numel()} entries but the action has {self.action_dim} dimensions."
            )
        if bool((std_t < 0).any()):
            raise ValueError(f"std must be non-negative, got {std_t.tolist()}.")
        self.register_buffer("std", std_t)
        self.beta = float(beta)
        self.init = init
        self.is_init_key = is_init_key
        self.state_key = state_key
        self.in_keys = [is_init_key]
        self.out_keys = [action_key, state_key]

    @property
    def stationary_std(self) -> torch.Tensor:
        """Per-dimension std of the unclipped filter output in steady state."""
        return self.std * correlated_noise_start_scale(self.beta, "stationary")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write a correlated-noise action and the updated filter state into ``tensordict``."""
        shape = self._shape(tensordict)
        device = self._device(tensordict)
        noise = torch.randn(shape, generator=self.generator).to(device) * self.std.to(device)
        prev = tensordict.get(self.state_key, None)
        is_init = None if prev is None else tensordict.get(self.is_init_key, None)
        if is_init is not None:
            is_init = is_init.to(device).reshape(*tensordict.batch_size, -1)[..., :1]
        u = correlated_noise_step(
            noise,
            self.beta,
            None if prev is None else prev.to(device),
            start=self.init,
            restart=is_init,
        )
        action = torch.clamp(u, self.low.to(device), self.high.to(device))
        tensordict.set(self.state_key, u)
        tensordict.set(self.action_key, action)
        return tensordict


class UniformRandomPolicy(_RandomPolicyBase):
    """Actions drawn independently and uniformly in the box of the action spec.

    Args:
        action_spec: a :class:`~torchrl.data.Bounded` spec (or a composite holding one under
            ``action_key``), batched or not.

    Keyword Args:
        action_key: where to write the action. Default ``"action"``.
        seed: seed of the policy's private :class:`torch.Generator` (``None``: random).

    Raises:
        TypeError: if the action spec is not bounded.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> policy = UniformRandomPolicy(Bounded(-2.0, 2.0, shape=(3,)), seed=0)
        >>> a = policy(TensorDict(batch_size=[5, 2]))["action"]
        >>> a.shape, bool(a.abs().max() <= 2)
        (torch.Size([5, 2, 3]), True)
    """

    def __init__(
        self,
        action_spec: TensorSpec,
        *,
        action_key: NestedKey = "action",
        seed: int | None = None,
    ) -> None:
        super().__init__(action_spec, action_key=action_key, seed=seed)
        self.in_keys = []
        self.out_keys = [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write a uniform random action into ``tensordict``."""
        device = self._device(tensordict)
        r = torch.rand(self._shape(tensordict), generator=self.generator).to(device)
        low, high = self.low.to(device), self.high.to(device)
        tensordict.set(self.action_key, low + r * (high - low))
        return tensordict


def make_policy(name: str, env: Any, **kwargs: Any) -> TensorDictModuleBase:
    """Build a behaviour policy by name for ``env``.

    Args:
        name: one of :data:`POLICY_NAMES`: ``"correlated_noise"`` (:class:`CorrelatedNoisePolicy`),
            ``"uniform"`` (:class:`UniformRandomPolicy`) or ``"scripted"`` (the noisy scripted
            Fetch expert :class:`~torchrl_goalplan.data.collection.FetchScriptedExpert`; needs
            ``task=<Fetch task name>``; ``std`` becomes its ``noise_std`` and
            ``seed`` seeds its generator) or ``"maze_waypoint"`` (the noisy PointMaze
            waypoint controller :class:`~torchrl_goalplan.data.MazeWaypointPolicy`
            on the maze of ``task=<PointMaze task name>``; ``std`` becomes its ``noise_std``)
            or ``"ogbench_oracle"`` (OGBench's noisy BFS oracle
            :class:`~torchrl_goalplan.data.OGBenchOraclePolicy` for
            ``task=<OGBench pointmaze task>``; ``std`` becomes its ``noise_std``, default 0.5).
        env: the TorchRL env (batched or not) the policy will act in; its action spec and
            ``action_key`` are used.
        **kwargs: forwarded to the policy's constructor (e.g. ``std``, ``beta``, ``seed``).
            ``None`` values are dropped so CLI defaults pass through.

    Returns:
        The policy module.

    Raises:
        ValueError: for an unknown name.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> env = GymEnv("Pendulum-v1")
        >>> policy = make_policy("correlated_noise", env, std=0.5, seed=0)
        >>> env.rollout(3, policy)["action"].shape
        torch.Size([3, 1])
    """
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    action_key = getattr(env, "action_key", "action")
    if name == "correlated_noise":
        return CorrelatedNoisePolicy(env.full_action_spec, action_key=action_key, **kwargs)
    if name == "uniform":
        kwargs.pop("std", None)
        kwargs.pop("beta", None)
        return UniformRandomPolicy(env.full_action_spec, action_key=action_key, **kwargs)
    if name == "scripted":
        task = kwargs.pop("task", None)
        if task is None:
            raise ValueError("make_policy('scripted', ...) needs task=<Fetch task name>.")
        if "std" in kwargs:  # the CLI's --noise-std
            std = torch.as_tensor(kwargs.pop("std"), dtype=torch.float32).flatten()
            kwargs["noise_std"] = float(std[0])
        kwargs.pop("beta", None)
        seed = kwargs.pop("seed", None)
        if seed is not None:
            kwargs["generator"] = make_generator(seed)
        return FetchScriptedExpert(task, **kwargs)
    if name in ("maze_waypoint", "ogbench_oracle"):
        task = kwargs.pop("task", None)
        if name == "maze_waypoint" and task is None:
            raise ValueError("make_policy('maze_waypoint', ...) needs task=<PointMaze task name>.")
        if name == "ogbench_oracle" and (
            task is None or get_task(task).family != "ogbench" or "pointmaze" not in task
        ):
            raise ValueError(
                "make_policy('ogbench_oracle', ...) needs task=<OGBench pointmaze task>, e.g. "
                f"'pointmaze-medium-navigate-v0' (got {task!r}); OGBench's antmaze data comes "
                "from a trained locomotion expert, which the oracle does not stand in for"
            )
        probe = make_env(task)
        try:
            if name == "maze_waypoint":
                geometry = MazeGeometry.from_env(probe)
            else:
                geometry = MazeGeometry.from_ogbench_env(probe)
        finally:
            probe.close()
        if "std" in kwargs:  # the CLI's --noise-std
            std = torch.as_tensor(kwargs.pop("std"), dtype=torch.float32).flatten()
            kwargs["noise_std"] = float(std[0])
        kwargs.pop("beta", None)
        cls = MazeWaypointPolicy if name == "maze_waypoint" else OGBenchOraclePolicy
        return cls(geometry, **kwargs)
    raise ValueError(f"Unknown policy {name!r}; expected one of {POLICY_NAMES}.")
