"""Random draws on a target device with a generator that may live on another device.

``torch.randn(..., generator=g, device=d)`` raises when ``g`` and ``d`` differ (a CPU
generator for a CUDA tensor, the usual case: ``torch.Generator()`` is a CPU generator).
:func:`draw` then samples on the generator's device and moves the result, so that a seeded CPU
generator gives the same numbers whatever device the models run on. Without a generator, or
with one on the target device, it is the plain call (the same numbers as before).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

__all__ = ["draw", "make_generator"]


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
