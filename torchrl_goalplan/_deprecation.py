"""Old names kept for one release: they work and warn, naming the new spelling."""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])


def renamed(old: str, new: F) -> F:
    """``new`` under its former name ``old``: the same call, with a :class:`DeprecationWarning`.

    Args:
        old: the former dotted name (shown in the warning).
        new: the function that replaces it.

    Returns:
        A wrapper with ``new``'s signature.

    Examples:
        >>> import warnings
        >>> def total(*xs): return sum(xs)
        >>> add = renamed("pkg.add", total)
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     add(1, 2), caught[0].category.__name__
        (3, 'DeprecationWarning')
    """
    target = f"{new.__module__}.{new.__qualname__}"

    @functools.wraps(new)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        warnings.warn(
            f"{old} is deprecated and will be removed in the next release; use {target}",
            DeprecationWarning,
            stacklevel=2,
        )
        return new(*args, **kwargs)

    wrapper.__doc__ = f"Deprecated alias of :func:`{target}` (the former ``{old}``)."
    return wrapper  # type: ignore[return-value]
