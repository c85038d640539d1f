"""Plug-ins: terminal handlers and tasks from installed packages and from named modules, loaded
the same way in the driver (to check a spec) and in every worker (before training).

* An installed package declares its modules in the entry-point groups ``tdterm.handlers`` and
  ``tdterm.tasks`` (``[project.entry-points."tdterm.handlers"]`` in its pyproject.toml:
  ``pessimistic = "my_pkg.handlers"``); every process of tdterm imports them.
* A grid spec names modules in ``handler_modules = ["my_pkg.handlers"]`` and ``task_modules``
  (and ``tdterm train --handler-module / --task-module``); each run carries the lists, so its
  worker imports them too.

Importing such a module registers its handlers (:func:`tdterm.core.handlers.register_handler`) or
tasks (:func:`tdterm.core.task_table.register_task`). A module that fails to import, or a name two
sources define, is a :class:`PluginError` naming them. See :mod:`tdterm.core.handlers` for a rule's
contract.

Importing runs code, so a module is imported only where the user named it: in a spec, on
``tdterm train``'s command line or in their own code (``trusted``), or with ``--allow-plugins``
for the modules a database's runs name (``resume``, ``verify``, ``evaluate``, ``run`` on a database holding
other grids). The consent travels to workers in ``$TDTERM_ALLOW_PLUGINS`` and in each
worker's spec. A module is never imported from the current folder: a ``.py`` file beside a
database is not code tdterm runs. Installed packages' entry points are imported as before:
installing a package is the consent.
"""

from __future__ import annotations

import importlib
import os
import re
import sys
from collections.abc import Iterable, Mapping
from importlib import metadata
from importlib.metadata import entry_points
from typing import Any

from tdterm import __version__

__all__ = [
    "ALLOW_ENV",
    "ENTRY_POINT_GROUP",
    "TASK_ENTRY_POINT_GROUP",
    "PluginError",
    "allow_plugins",
    "allowed",
    "describe_source",
    "load_handler_plugins",
    "load_plugins",
    "module_names",
    "refused",
    "source_of",
]

ENTRY_POINT_GROUP = "tdterm.handlers"
TASK_ENTRY_POINT_GROUP = "tdterm.tasks"
ALLOW_ENV = "TDTERM_ALLOW_PLUGINS"  # comma-separated module names this process may import
_LOADED: set[str] = set()  # modules imported by this process (each once)
_ENTRY_POINTS_LOADED = False


def source_of(module: str) -> dict:
    """The module and, where an installed distribution provides it, that distribution's name
    and version."""

    top = module.split(".")[0]
    if top == "tdterm":
        return {"module": module, "distribution": "tdterm", "version": __version__}
    try:
        names = metadata.packages_distributions().get(top) or []
    except Exception:  # a broken distribution on the path must not stop a handler
        names = []
    for name in names:
        try:
            return {"module": module, "distribution": name, "version": metadata.version(name)}
        except metadata.PackageNotFoundError:
            continue
    return {"module": module, "distribution": None, "version": None}


def describe_source(source: Mapping[str, Any] | None) -> str:
    if not source:
        return "an unknown module"
    version = f" {source['version']}" if source.get("version") else ""
    dist = f" ({source['distribution']}{version})" if source.get("distribution") else ""
    return f"module {source['module']}{dist}"


class PluginError(ValueError):
    """A handler plug-in that cannot be used; the message names the module."""


_MODULE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")


def module_names(value: Any, key: str = "handler_modules") -> tuple[str, ...]:
    """The one reading of a list of module names, wherever it comes from (a spec, a command
    line, a database's stored configuration): absent (None) or a list (or tuple) of dotted
    Python module names, each at most 200 characters. Anything else -- a JSON object, a
    string (which would be read letter by letter), a number, a name that is not a module's --
    is a :class:`PluginError` naming ``key``, never a list of names to import."""
    if value is None:
        return ()
    if not isinstance(value, (list, tuple)):
        raise PluginError(f"{key} must be a list of module names, got {type(value).__name__} {_short(value)}")
    for name in value:
        if not isinstance(name, str) or len(name) > 200 or not _MODULE_NAME.fullmatch(name):
            raise PluginError(f"{key} must list module names, got {_short(name)}")
    return tuple(value)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def allowed() -> tuple[str, ...]:
    """The module names this process may import for a run's ``handler_modules``."""
    return tuple(m for m in os.environ.get(ALLOW_ENV, "").split(",") if m)


def allow_plugins(modules: Iterable[str]) -> None:
    """Consent to importing ``modules`` in this process and the workers it starts."""
    names = [m.strip() for m in modules if isinstance(m, str) and m.strip()]
    if names:
        os.environ[ALLOW_ENV] = ",".join(dict.fromkeys([*allowed(), *names]))


def refused(modules: Iterable[str]) -> list[str]:
    """Which of ``modules`` this process has no consent to import."""
    ok = set(allowed()) | _LOADED
    return [m for m in modules if isinstance(m, str) and m.strip() not in ok]


def _without_current_folder():
    """sys.path less the current folder (what ``python -m`` and ``python -c`` put first),
    unless $PYTHONPATH names it."""
    explicit = {os.path.abspath(p) for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p}
    here = os.path.abspath(os.getcwd())
    return [p for p in sys.path if os.path.abspath(p or ".") != here or os.path.abspath(p or ".") in explicit]


def _import(module: str, origin: str, what: str = "handler") -> None:
    if module in _LOADED:
        return
    saved = sys.path[:]
    sys.path[:] = _without_current_folder()
    try:
        importlib.import_module(module)
    except PluginError:
        raise
    except ValueError as exc:  # register_handler/register_task: a name defined twice, a bad rule
        raise PluginError(f"{what} plug-in {module!r} ({origin}): {exc}") from None
    except Exception as exc:  # ImportError, SyntaxError, whatever its import raised
        raise PluginError(
            f"{what} plug-in {module!r} ({origin}) failed to import: {type(exc).__name__}: {exc}"
        ) from None
    finally:
        sys.path[:] = saved
    _LOADED.add(module)


def load_handler_plugins(modules: Iterable[str] = (), *, trusted: bool = True) -> None:
    """Import the modules of every installed ``tdterm.handlers`` and ``tdterm.tasks`` entry
    point (once a process) and then the handler modules ``modules``: names the caller gives
    (``trusted``: a spec, a command line, a library user's own RunConfig), or, with
    ``trusted=False``, names read from a database or a worker's spec, which this process must
    have been allowed to import (:func:`allow_plugins`, ``--allow-plugins``)."""
    load_plugins(modules, trusted=trusted, what="handler")


def load_plugins(modules: Iterable[str] = (), *, trusted: bool = True, what: str = "handler") -> None:
    """:func:`load_handler_plugins` for ``what`` ("handler" or "task") modules."""
    key = f"{what}_modules"
    if not isinstance(modules, (list, tuple, str, Mapping)):
        modules = list(modules)  # a generator, a set, typer's list
    modules = module_names(modules, key)
    if trusted:
        allow_plugins(modules)
    else:
        denied = refused(modules)
        if denied:
            raise PluginError(
                f"a stored run names {what} modules to import ({', '.join(denied)}); tdterm imports code a "
                f"database names only with your consent: --allow-plugins {','.join(denied)}"
            )
    global _ENTRY_POINTS_LOADED
    if not _ENTRY_POINTS_LOADED:
        _ENTRY_POINTS_LOADED = True
        for group, kind in ((ENTRY_POINT_GROUP, "handler"), (TASK_ENTRY_POINT_GROUP, "task")):
            for ep in entry_points(group=group):
                dist = ep.dist.name if ep.dist else "a package"
                _import(ep.value.split(":")[0], f"entry point {ep.name!r} of {dist}", kind)
    for module in modules:
        _import(module, key, what)
