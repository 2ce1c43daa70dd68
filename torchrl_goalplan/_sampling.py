"""Random draws: on a target device from a generator on another, and PDDM's correlated noise.

``torch.randn(..., generator=g, device=d)`` raises when ``g`` and ``d`` differ (a CPU
generator for a CUDA tensor, the usual case: ``torch.Generator()`` is a CPU generator).
:func:`draw` then samples on the generator's device and moves the result, so that a seeded CPU
generator gives the same numbers whatever device the models run on. Without a generator, or
with one on the target device, it is the plain call (the same numbers as before).

The correlated noise of Nagabandi et al. (PDDM, 2020, https://arxiv.org/abs/1909.11652), which
MBOLD uses to collect its data, to make its test goals and to sample CEM's candidates, is
defined here once, in its two equivalent forms: the step :func:`correlated_noise_step` (a
policy acting in an env, one step at a time) and the matrix :func:`correlated_noise_filter_matrix`
(a planner filtering a whole horizon at once). Both start from ``u_0 = c n_0``, with ``c`` set
by :data:`NoiseStart`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import torch
from torch import Tensor

__all__ = [
    "NoiseStart",
    "correlated_noise_filter_matrix",
    "correlated_noise_start_scale",
    "correlated_noise_step",
    "draw",
    "filter_correlated_noise",
    "make_generator",
]

NoiseStart = Literal["noise", "zero", "stationary"]
"""How the correlated noise starts: ``u_0 = c n_0`` with ``c = 1`` (``"noise"``: PDDM's and
visual_foresight's sampler), ``c = beta`` (``"zero"``: the filter run from ``u_{-1} = 0``) or
``c = beta / sqrt(1 - (1 - beta)^2)`` (``"stationary"``: ``u_0`` drawn from the stationary
law)."""


def _same_device(a: torch.device, b: torch.device) -> bool:
    """Whether ``a`` and ``b`` name the same device (``cuda`` matches any ``cuda:i``)."""
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


def draw(
    fn: Callable[..., Tensor],
    *args: Any,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    **kwargs: Any,
) -> Tensor:
    """Calls the sampling function ``fn`` (``torch.randn``, ``torch.randint``, ...) on ``device``.

    Args:
        fn: a torch factory that takes ``generator=`` and ``device=`` keywords.
        *args: its positional arguments (sizes, bounds).
        generator: the random generator, on any device; ``None`` for the global RNG.
        device: where the result goes; ``None`` for torch's default.
        **kwargs: its other keyword arguments (``dtype``, ...).

    Returns:
        The sample on ``device``: drawn there, or on the generator's device and moved.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> a = draw(torch.randn, 3, generator=g, device="cpu")
        >>> torch.equal(a, torch.randn(3, generator=torch.Generator().manual_seed(0)))
        True
        >>> draw(torch.randint, 5, (2,), generator=g, device="meta").device
        device(type='meta')
    """
    if generator is None or device is None or _same_device(generator.device, torch.device(device)):
        return fn(*args, generator=generator, device=device, **kwargs)
    return fn(*args, generator=generator, device=generator.device, **kwargs).to(device)


def make_generator(seed: int | None) -> torch.Generator:
    """A CPU random generator seeded with ``seed`` (``None``: a non-deterministic seed).

    The behaviour policies draw their noise with it on the CPU and move it to the data's
    device, so that a seed gives the same actions whatever the device.

    Args:
        seed: the seed, or ``None``.

    Returns:
        The generator.

    Examples:
        >>> torch.equal(torch.rand(2, generator=make_generator(0)),
        ...             torch.rand(2, generator=make_generator(0)))
        True
    """
    gen = torch.Generator()
    if seed is None:
        gen.seed()
    else:
        gen.manual_seed(int(seed))
    return gen


def correlated_noise_start_scale(beta: float, start: NoiseStart = "noise") -> float:
    """The factor ``c`` of the first step ``u_0 = c n_0`` (see :data:`NoiseStart`).

    Args:
        beta: filter coefficient in ``(0, 1]``.
        start: ``"noise"``, ``"zero"`` or ``"stationary"``.

    Returns:
        ``c``.

    Raises:
        ValueError: if ``beta`` is outside ``(0, 1]`` or ``start`` is unknown.

    Examples:
        >>> correlated_noise_start_scale(0.5, "zero")
        0.5
        >>> round(correlated_noise_start_scale(0.5, "stationary"), 4)
        0.5774
    """
    if not 0.0 < beta <= 1.0:
        raise ValueError(f"beta must be in (0, 1], got {beta}")
    if start == "noise":
        return 1.0
    if start == "zero":
        return float(beta)
    if start == "stationary":
        return beta / math.sqrt(1.0 - (1.0 - beta) ** 2)
    raise ValueError(f"start must be 'noise', 'zero' or 'stationary', got {start!r}")


def correlated_noise_step(
    noise: Tensor,
    beta: float,
    previous: Tensor | None = None,
    *,
    start: NoiseStart = "noise",
    restart: Tensor | None = None,
) -> Tensor:
    r"""One step of PDDM's filter: ``u_t = beta n_t + (1 - beta) u_{t-1}``.

    Where there is no previous state (``previous is None``) or ``restart`` is true, the filter
    starts again: ``u_t = c n_t`` (:func:`correlated_noise_start_scale`).

    Args:
        noise: ``(..., A)`` white noise ``n_t``, already scaled by its standard deviation.
        beta: filter coefficient in ``(0, 1]``; ``1`` gives white noise.
        previous: ``(..., A)`` previous filter state ``u_{t-1}``, unclipped, or ``None``.
        start: how a (re)start draws ``u_t`` (:data:`NoiseStart`).
        restart: optional boolean mask broadcastable to ``noise`` (e.g. ``(..., 1)``): where
            true, the filter restarts.

    Returns:
        ``(..., A)`` filter state ``u_t`` (clip it to the action box yourself).

    Raises:
        ValueError: if ``beta`` or ``start`` is invalid.

    Examples:
        >>> n = torch.ones(3, 2)
        >>> u = correlated_noise_step(n[0], 0.5, start="zero")
        >>> correlated_noise_step(n[1], 0.5, u)
        tensor([0.7500, 0.7500])
        >>> correlated_noise_step(n[2], 0.5, u, restart=torch.tensor([True]))
        tensor([1., 1.])
    """
    scale = correlated_noise_start_scale(beta, start)
    fresh = noise if scale == 1.0 else scale * noise
    if previous is None:
        return fresh
    u = beta * noise + (1.0 - beta) * previous
    return u if restart is None else torch.where(restart, fresh, u)


def correlated_noise_filter_matrix(
    horizon: int,
    beta: float,
    *,
    start: NoiseStart = "noise",
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    r"""Lower-triangular matrix ``F`` with ``u = F @ n``: :func:`correlated_noise_step` unrolled.

    .. math::

        u_0 = c\, n_0, \qquad u_t = \beta n_t + (1 - \beta) u_{t-1},

    so ``F[t, 0] = c (1 - beta)^t`` and ``F[t, s] = beta (1 - beta)^(t - s)`` for
    ``1 <= s <= t``. ``beta = 1`` with ``start="noise"`` gives the identity.

    Args:
        horizon: number of time steps ``h``.
        beta: filter coefficient in ``(0, 1]``.
        start: the first step's factor ``c`` (:data:`NoiseStart`; PDDM's ``"noise"``: 1).
        device: device of the result.
        dtype: dtype of the result.

    Returns:
        ``(h, h)`` matrix.

    Raises:
        ValueError: if ``beta`` or ``start`` is invalid.

    Examples:
        >>> correlated_noise_filter_matrix(3, 0.5)
        tensor([[1.0000, 0.0000, 0.0000],
                [0.5000, 0.5000, 0.0000],
                [0.2500, 0.2500, 0.5000]])
    """
    first = correlated_noise_start_scale(beta, start)
    t = torch.arange(horizon, device=device, dtype=dtype)
    lag = (t[:, None] - t[None, :]).clamp_min(0.0)
    powers = torch.full_like(lag, 1.0 - beta).pow(lag)
    coef = torch.where(t[None, :] == 0, torch.full_like(lag, first), torch.full_like(lag, beta))
    return torch.where(t[None, :] <= t[:, None], coef * powers, torch.zeros_like(lag))


def filter_correlated_noise(noise: Tensor, beta: float, *, start: NoiseStart = "noise") -> Tensor:
    """Filters white noise ``(..., h, A)`` along ``h`` (the second-to-last dimension).

    The whole horizon at once, as one matrix product with
    :func:`correlated_noise_filter_matrix`: batched over any leading dimensions and traceable
    by ``torch.compile``. Equal, up to rounding, to :func:`correlated_noise_step` applied step
    by step.

    Args:
        noise: ``(..., h, A)`` white noise, already scaled by its standard deviation.
        beta: filter coefficient in ``(0, 1]``.
        start: the first step's factor (:data:`NoiseStart`).

    Returns:
        ``(..., h, A)`` correlated noise.

    Raises:
        ValueError: if ``beta`` or ``start`` is invalid.

    Examples:
        >>> n = torch.randn(2, 5, 3)
        >>> u, prev = filter_correlated_noise(n, 0.5), None
        >>> for t in range(5):
        ...     prev = correlated_noise_step(n[:, t], 0.5, prev)
        >>> torch.allclose(u[:, -1], prev)
        True
    """
    f = correlated_noise_filter_matrix(
        noise.shape[-2], beta, start=start, device=noise.device, dtype=noise.dtype
    )
    return torch.matmul(f, noise)
