"""Plugins: problems and architectures from other installed packages (beyond the paper).

A package registers its own through Python entry points, in its pyproject.toml:

    [project.entry-points."sidechannel.problems"]
    my-problem = "my_package.problems"            # a module that calls @register_problem
    [project.entry-points."sidechannel.models"]
    my-net = "my_package.models:MyNet"            # or the class itself, registered as "my-net"

An entry point may name a module (importing it registers what it decorates) or a class:
a Problem subclass is registered under its own `id`, an architecture (a `SideChannelNet`
subclass) under the entry point's name, which must be a valid architecture name
(letters, digits, `.`, `_`, `-`; at most 64 characters). They are loaded when
`sidechannel.problems` and `sidechannel.models` are imported, after the built-ins, so
they appear in `sidechannel problems`, `sidechannel architectures` and every command,
in this process and in the ones `compare` starts.

A plugin that fails is skipped with one line on stderr naming it, its package and what
went wrong, and the command goes on with the built-ins and the other plugins. Failing
is: any exception while its module is imported, `SystemExit` (a `sys.exit()` at import)
and `KeyboardInterrupt` included; an entry point whose value is not `module` or
`module:attribute`, or (an architecture class) whose name is not a valid architecture
name; an object that is not a module, a `Problem` subclass (group `sidechannel.problems`)
or a `SideChannelNet` subclass (group `sidechannel.models`); a class registered under
another name already; a name or id a registry already holds, which the line says of
which registry. Whatever a failed plugin registered before it failed is removed again.
SIDECHANNEL_NO_PLUGINS=1 loads none.
"""

from __future__ import annotations

import os
import re
import sys
import types
from collections.abc import Callable
from importlib.metadata import EntryPoint, entry_points

from sidechannel.limits import MAX_NAME, short

PROBLEMS = "sidechannel.problems"
MODELS = "sidechannel.models"

# The syntax importlib.metadata loads (`module.path:attr.path [extras]`).
_VALUE = re.compile(r"(?P<module>[\w.]+)\s*(:\s*(?P<attr>[\w.]+)\s*)?((?P<extras>\[.*\])?)\s*$")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
_LINE_MAX = 300  # characters of a failure's message quoted in its line

_failed: list[str] = []  # one line per plugin that did not load, in this process
_registries: list[dict] = []  # what a failed plugin's registrations are undone in


class PluginError(Exception):
    """A plugin's entry point or object is not what its group takes (reported, not raised)."""


class DuplicateError(ValueError):
    """A name or id that a registry already holds; the message names the registry."""


def track(registry: dict) -> dict:
    """Have `load_plugins` undo in `registry` what a failing plugin registered there."""
    _registries.append(registry)
    return registry


def load_plugins(group: str, register: Callable[[EntryPoint, object], None]) -> list[str]:
    """Load every entry point of `group`, calling `register(entry_point, loaded_object)`
    for each that is not a module (a module registered what it holds as it was
    imported); returns the names loaded. Failures are reported, not raised (see the
    module doc)."""
    if os.environ.get("SIDECHANNEL_NO_PLUGINS", "") not in ("", "0"):
        return []
    try:
        eps = sorted(entry_points(group=group), key=lambda e: str(e.name))
    except Exception as err:  # a broken distribution's metadata
        _report(f"sidechannel: the entry points of group {group} cannot be read, no plugins loaded: {_describe(err)}")
        return []
    loaded = []
    for ep in eps:
        before = [(r, dict(r)) for r in _registries]
        try:
            _check_entry_point(ep, group)
            obj = ep.load()
            if not isinstance(obj, types.ModuleType):
                register(ep, obj)
        except BaseException as err:  # a broken plugin must not take the built-ins (or the command) down
            for registry, saved in before:
                registry.clear()
                registry.update(saved)
            dist = _dist_name(ep)
            _report(f"sidechannel: plugin {str(ep.name)!r} ({ep.value}{dist}, group {group}) failed to load, skipped: {_describe(err)}")
            continue
        loaded.append(ep.name)
    return loaded


def failed_plugins() -> list[str]:
    """The report line of every plugin that failed to load in this process."""
    return list(_failed)


def valid_name(name: object) -> bool:
    """Whether `name` may name an architecture or a problem: letters, digits, `.`, `_`,
    `-`, a letter or digit first, at most MAX_NAME (64) characters."""
    return isinstance(name, str) and len(name) <= MAX_NAME and _NAME.fullmatch(name) is not None


def what(obj: object) -> str:
    """`class pkg.mod.Name`, `module pkg.mod`, `function pkg.mod.f`: an object, for messages."""
    if isinstance(obj, type):
        return f"class {obj.__module__}.{obj.__qualname__}"
    if isinstance(obj, types.ModuleType):
        return f"module {obj.__name__}"
    name = getattr(obj, "__qualname__", None)
    if isinstance(name, str):
        return f"{type(obj).__name__} {getattr(obj, '__module__', None) or '?'}.{name}"
    return f"a {type(obj).__name__} object"


def _check_entry_point(ep: EntryPoint, group: str) -> None:
    match = _VALUE.match(ep.value) if isinstance(ep.value, str) else None
    if match is None:
        raise PluginError(f"entry point value {ep.value!r} is not `module` or `module:attribute`")
    if group == MODELS and match["attr"] and not valid_name(ep.name):
        raise PluginError(
            f"entry point name {short(ep.name)} is not an architecture name (letters, digits, '.', '_', '-'; at most {MAX_NAME} characters)"
        )


def _dist_name(ep: EntryPoint) -> str:
    try:
        return f" from {ep.dist.name}" if getattr(ep, "dist", None) is not None else ""
    except Exception:
        return ""


def _describe(err: BaseException) -> str:
    if isinstance(err, PluginError):
        return _first_line(err)
    if isinstance(err, SystemExit):
        return f"SystemExit: it called sys.exit({err.code!r}) while being imported"
    if isinstance(err, KeyboardInterrupt):
        return "KeyboardInterrupt while it was being imported"
    text = _first_line(err)
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _first_line(err: BaseException) -> str:
    try:
        text = str(err)
    except Exception:  # an exception whose message itself fails
        return ""
    line = (text.strip().splitlines() or [""])[0]
    return line if len(line) <= _LINE_MAX else line[:_LINE_MAX] + "..."


def _report(line: str) -> None:
    _failed.append(line)
    print(line, file=sys.stderr)
