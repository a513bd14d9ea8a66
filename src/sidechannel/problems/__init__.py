"""Test problems of the paper (Section IV), one module per problem family.

Importing this package registers every built-in problem.
"""

from sidechannel.problems.base import Batch, Problem, Task, get_problem, list_problems, register_problem

# Each module below registers its problems on import.

__all__ = ["Batch", "Problem", "Task", "get_problem", "list_problems", "register_problem"]
