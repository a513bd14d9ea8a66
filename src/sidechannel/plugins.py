"""Plugins: problems and architectures from other installed packages (beyond the paper).

A package registers its own through Python entry points, in its pyproject.toml:

    [project.entry-points."sidechannel.problems"]
    my-problem = "my_package.problems"            # a module that calls @register_problem
    [project.entry-points."sidechannel.models"]
    my-net = "my_package.models:MyNet"            # or the class itself, registered as "my-net"

An entry point may name a module (importing it registers what it decorates) or a class:
a Problem subclass is registered under its own `id`, an architecture class under the
entry point's name. They are loaded when `sidechannel.problems` and `sidechannel.models`
are imported, after the built-ins, so they appear in `sidechannel problems`,
`sidechannel architectures` and every command, in this process and in the ones
`compare` starts. A plugin that fails (an import error, a duplicate name) is skipped
with one line on stderr naming it; the built-ins and the other plugins still work.
SIDECHANNEL_NO_PLUGINS=1 loads none.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from importlib.metadata import EntryPoint, entry_points

PROBLEMS = "sidechannel.problems"
MODELS = "sidechannel.models"

_failed: list[str] = []  # one line per plugin that did not load, in this process


def load_plugins(group: str, register: Callable[[EntryPoint, object], None]) -> list[str]:
    """Load every entry point of `group`, calling `register(entry_point, loaded_object)`;
    returns the names loaded. Failures are reported, not raised (see the module doc)."""
    if os.environ.get("SIDECHANNEL_NO_PLUGINS", "") not in ("", "0"):
        return []
    loaded = []
    for ep in sorted(entry_points(group=group), key=lambda e: e.name):
        try:
            register(ep, ep.load())
        except Exception as err:  # a broken plugin must not take the built-ins down
            dist = f" from {ep.dist.name}" if getattr(ep, "dist", None) is not None else ""
            line = f"sidechannel: plugin {ep.name!r} ({ep.value}{dist}, group {group}) failed to load, skipped: {type(err).__name__}: {_first_line(err)}"
            _failed.append(line)
            print(line, file=sys.stderr)
            continue
        loaded.append(ep.name)
    return loaded


def failed_plugins() -> list[str]:
    """The report line of every plugin that failed to load in this process."""
    return list(_failed)


def _first_line(err: Exception) -> str:
    return (str(err).strip().splitlines() or [""])[0]
