"""Choosing a backend by name from a table of factories."""

from __future__ import annotations

from typing import Any, Callable, Mapping, TypeVar

from p2r_ros.errors import BackendError

T = TypeVar('T')


def make_backend(factories: Mapping[str, Callable[[Any], T]], name: str, kind: str, config: Any) -> T:
    """``factories[name](config)``, or a :class:`BackendError` listing the ``kind``'s known names."""
    try:
        factory = factories[name]
    except KeyError:
        msg = f'unknown {kind} {name!r}; choose one of {", ".join(factories)}'
        raise BackendError(msg) from None
    return factory(config)
