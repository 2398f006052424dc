"""Backends chosen by name: one table per kind (``tracker``, ``matcher``), filled by registration.

The core registers its own backends (``lk``; ``ncc`` and ``sift``) where it defines them. Backends that
live outside the core (torch models, LightGlue, CoTracker) register from their package's ``__init__``
(:mod:`p2r_ros.backends`), which the registry imports the first time a table is read: the one place where
plugins come in. Plugins point one way: a backend imports the core's types and calls :func:`register`;
the core never imports a backend module. A plugin's factory imports its heavy module (torch) only when
the backend is first built.
"""

from __future__ import annotations

import importlib
import threading
from typing import Any, Callable

from p2r_ros.errors import BackendError

KINDS = ('tracker', 'matcher')
#: Packages whose import registers backends (each calls :func:`register`).
PLUGIN_PACKAGES = ('p2r_ros.backends',)

_TABLES: dict[str, dict[str, Callable[[Any], Any]]] = {k: {} for k in KINDS}
_loaded = False
_lock = threading.Lock()


def register(kind: str, name: str, factory: Callable[[Any], Any]) -> None:
    """Make ``factory(config)`` the backend ``name`` of ``kind``; a name registered again is replaced."""
    if kind not in _TABLES:
        msg = f'unknown backend kind {kind!r}; one of {", ".join(KINDS)}'
        raise BackendError(msg)
    _TABLES[kind][name] = factory


def _load_plugins() -> None:
    global _loaded
    if _loaded:
        return
    with _lock:
        if not _loaded:
            _loaded = True
            for pkg in PLUGIN_PACKAGES:
                importlib.import_module(pkg)


def factories(kind: str) -> dict[str, Callable[[Any], Any]]:
    """The table of ``kind``: ``{name: factory}``, the core's backends first, then the plugins'."""
    _load_plugins()
    table = _TABLES[kind]
    core = [n for n, f in table.items() if getattr(f, '__module__', '').startswith('p2r_ros.core')]
    return {n: table[n] for n in core + [n for n in table if n not in core]}


def names(kind: str) -> tuple[str, ...]:
    """The backend names of ``kind``, as a parameter's choices."""
    return tuple(factories(kind))


def make_backend(kind: str, name: str, config: Any) -> Any:
    """``factory(config)`` of the backend ``name`` of ``kind``, or a :class:`BackendError` listing the known names."""
    table = factories(kind)
    try:
        factory = table[name]
    except KeyError:
        msg = f'unknown {kind} {name!r}; choose one of {", ".join(table)}'
        raise BackendError(msg) from None
    return factory(config)
