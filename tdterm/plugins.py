"""Handler plug-ins: terminal handlers from installed packages and from named modules, loaded
the same way in the driver (to check a spec) and in every worker (before training).

* An installed package declares its handler modules in the entry-point group
  ``tdterm.handlers`` (``[project.entry-points."tdterm.handlers"]`` in its pyproject.toml:
  ``pessimistic = "my_pkg.handlers"``); every process of tdterm imports them.
* A grid spec names modules in ``handler_modules = ["my_pkg.handlers"]`` (and ``tdterm train
  --handler-module``); each run carries the list, so its worker imports them too.

Importing such a module registers its handlers (:func:`tdterm.handlers.register_handler`).
A module that fails to import, or a handler name two sources define, is a
:class:`PluginError` naming them. See :mod:`tdterm.handlers` for a rule's contract.
"""

from __future__ import annotations

import importlib
from typing import Iterable

__all__ = ["ENTRY_POINT_GROUP", "PluginError", "load_handler_plugins"]

ENTRY_POINT_GROUP = "tdterm.handlers"
_LOADED: set[str] = set()  # modules imported by this process (each once)
_ENTRY_POINTS_LOADED = False


class PluginError(ValueError):
    """A handler plug-in that cannot be used; the message names the module."""


def _import(module: str, origin: str) -> None:
    if module in _LOADED:
        return
    try:
        importlib.import_module(module)
    except PluginError:
        raise
    except ValueError as exc:  # register_handler: a name defined twice, a bad rule
        raise PluginError(f"handler plug-in {module!r} ({origin}): {exc}") from None
    except Exception as exc:  # ImportError, SyntaxError, whatever its import raised
        raise PluginError(
            f"handler plug-in {module!r} ({origin}) failed to import: {type(exc).__name__}: {exc}"
        ) from None
    _LOADED.add(module)


def load_handler_plugins(modules: Iterable[str] = ()) -> None:
    """Import the handler modules of every installed ``tdterm.handlers`` entry point (once a
    process) and then ``modules``."""
    global _ENTRY_POINTS_LOADED
    if not _ENTRY_POINTS_LOADED:
        from importlib.metadata import entry_points

        _ENTRY_POINTS_LOADED = True
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            _import(ep.value.split(":")[0], f"entry point {ep.name!r} of {ep.dist.name if ep.dist else 'a package'}")
    for module in modules:
        if not isinstance(module, str) or not module.strip():
            raise PluginError(f"handler_modules must list module names, got {module!r}")
        _import(module.strip(), "handler_modules")
