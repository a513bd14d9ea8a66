"""Test problems of the paper (Section IV), one module per problem family.

Importing this package registers every built-in problem.
"""

from sidechannel.problems.base import Batch, Problem, Task, get_problem, list_problems, register_problem, register_variant

# Each module below registers its problems on import.
from sidechannel.problems import line_collision  # noqa: E402,F401  (2D Block, 2D Indep, 3D Block)
from sidechannel.problems import col2d  # noqa: E402,F401  (Col 2D F, Col 2D V)
from sidechannel.problems import simulation  # noqa: E402,F401  (Simulation)
from sidechannel.problems import col_arm  # noqa: E402,F401  (Col Arm)
from sidechannel.problems.check import ProblemCheckError, check_problem  # noqa: E402

__all__ = [
    "Batch", "Problem", "ProblemCheckError", "Task", "check_problem", "get_problem", "list_problems", "register_problem",
    "register_variant",
]
