"""Test problems of the paper (Section IV), one module per problem family.

Importing this package registers every built-in problem, then those of plugins
(entry point group `sidechannel.problems`, see sidechannel/plugins.py).
"""

from sidechannel.problems.base import Batch, Problem, Task, get_problem, list_problems, problem_spec, register_problem, register_variant

# Each module below registers its problems on import, in Table I's order (the registry's).
# isort: off
from sidechannel.problems import line_collision  # noqa: E402,F401  (2D Block, 2D Indep, 3D Block)
from sidechannel.problems import col2d  # noqa: E402,F401  (Col 2D F, Col 2D V)
from sidechannel.problems import simulation  # noqa: E402,F401  (Simulation)
from sidechannel.problems import col_arm  # noqa: E402,F401  (Col Arm)
from sidechannel.problems.check import ProblemCheckError, check_problem  # noqa: E402
from sidechannel.plugins import PROBLEMS as _GROUP, PluginError as _PluginError, load_plugins as _load_plugins, what as _what  # noqa: E402
from sidechannel.problems.base import _REGISTRY as _PROBLEMS  # noqa: E402
# isort: on


def _register_plugin(ep, obj) -> None:
    # A class (a module registered its problems as it was imported), under its own id
    # unless it registered itself already.
    if not (isinstance(obj, type) and issubclass(obj, Problem)):
        raise _PluginError(f"{_what(obj)} is not a problem (a subclass of sidechannel.problems.Problem)")
    if obj not in _PROBLEMS.values():
        register_problem(obj)


_load_plugins(_GROUP, _register_plugin)  # last: a plugin imports the names above

__all__ = [
    "Batch",
    "Problem",
    "ProblemCheckError",
    "Task",
    "check_problem",
    "get_problem",
    "list_problems",
    "problem_spec",
    "register_problem",
    "register_variant",
]
