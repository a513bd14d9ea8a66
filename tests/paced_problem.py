"""Toy lookup at a set pace, for the tests that stop a command while a run trains: with
SIDECHANNEL_TEST_PACE=SECONDS in its environment, every call of the generator sleeps that
long, so that an online run (fresh examples every step) takes at least that long a step,
however fast the machine, and a signal reliably finds it training. Without the variable it
is Toy lookup, as fast (the same examples: the pace changes no draw), so that a test can
resume the stopped run in its own process at full speed.

A fresh process of the command line knows it through `command_line` (its registration
runs before the command, and the training processes, started by spawn with the parent's
sys.path, import this module as the problem's own)."""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from toy_problem import ToyLookup

from sidechannel.problems import list_problems, register_problem

PACE = "SIDECHANNEL_TEST_PACE"
TESTS = Path(__file__).resolve().parent


@dataclass(frozen=True)
class ToyPaced(ToyLookup):
    """Toy lookup, each generator call `SIDECHANNEL_TEST_PACE` seconds long (none if unset).

    | Item         | Value                                                            |
    |--------------|------------------------------------------------------------------|
    | Main channel | as Toy lookup                                                    |
    | Side channel | as Toy lookup                                                    |
    | Target       | as Toy lookup                                                    |
    | Pace         | each generator call sleeps `SIDECHANNEL_TEST_PACE` seconds first |

    Version history: v1, first version.
    """

    id = "toy-paced-v1"
    name = "Toy paced"

    def generate(self, n, rng):
        time.sleep(float(os.environ.get(PACE, 0)))
        return super().generate(n, rng)


if ToyPaced.id not in list_problems():
    register_problem(ToyPaced)


def command_line(*args: str) -> list[str]:
    """The argv of `sidechannel ARGS` in a fresh Python that knows the paced problem."""
    code = f"import sys; sys.path.insert(0, {str(TESTS)!r}); import paced_problem; from sidechannel.cli import main; sys.argv[0] = 'sidechannel'; main()"
    return [sys.executable, "-c", code, *args]
