"""How the tests run the command line, and what they read of processes.

`in_process` runs `sidechannel ARGS` through the console script's own entry point
(`sidechannel.cli.main`) in the test's process: the exit status a shell would see and what
was printed, with no process start (torch's import: 3 to 8 s of CPU on the 2-core machines).
It is the runner for every check that is not about a process. `fresh_process` runs
`python -m sidechannel ARGS` with this checkout's `src` first on the path (`start_process`
starts it and returns), for what only a real process shows: a signal, a resource limit, a
lock another process holds, what a process loads at start-up. (`cli_batch.run_many` runs a
table of cases in one fresh process.) `children`, `alive` and `wait_until` read processes
from /proc; `end_all` leaves none of a started command's running. `stand_in` replaces a
library entry point under a command, to see what the command passed it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import pytest

from sidechannel.cli import main

SRC = Path(__file__).resolve().parents[1] / "src"


def fresh_env() -> dict[str, str]:
    """This process's environment as it is now, for a fresh process that imports this
    checkout (not another installed copy) and trains on one thread."""
    path = [str(SRC), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(path), "OMP_NUM_THREADS": "1"}


class Result(NamedTuple):
    """What a command did, under a CompletedProcess's names: `code, out, err = in_process(...)`
    or `result.returncode`."""

    returncode: int
    stdout: str
    stderr: str


def in_process(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture, *args) -> Result:
    """`sidechannel ARGS` in this process: its exit status (from SystemExit, as a shell
    takes it), stdout and stderr."""
    monkeypatch.setattr(sys, "argv", ["sidechannel", *map(str, args)])
    code = 0
    try:
        main()
    except SystemExit as done:
        code = done.code if isinstance(done.code, int) else (0 if done.code is None else 1)
    out = capsys.readouterr()
    return Result(code, out.out, out.err)


def fresh_process(*args, cwd: Path | None = None, env: dict[str, str] | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """`python -m sidechannel ARGS` in a new process (environment `fresh_env()` unless given)."""
    command = [sys.executable, "-m", "sidechannel", *map(str, args)]
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, env=fresh_env() if env is None else env, timeout=timeout)


def start_process(*args, **popen_kwargs) -> subprocess.Popen:
    """`python -m sidechannel ARGS` started in a new process (environment `fresh_env()`
    unless given), for a test that signals it or watches it while it runs."""
    popen_kwargs.setdefault("env", fresh_env())
    return subprocess.Popen([sys.executable, "-m", "sidechannel", *map(str, args)], **popen_kwargs)


def one_line_error(result: Result | subprocess.CompletedProcess) -> str:
    """The error of a refused command: exit status 2 and one line on stderr, returned."""
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1, result.stderr[-2000:]
    return result.stderr.strip()


def _stat(pid: int | str) -> list[str]:
    """The fields of /proc/PID/stat after the command name (which may hold spaces and
    parentheses): state, parent pid, ..."""
    return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()


def children(pid: int) -> list[int]:
    """The processes whose parent is `pid`."""
    kids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if int(_stat(entry.name)[1]) == pid:
                    kids.append(int(entry.name))
            except (OSError, IndexError, ValueError):  # it ended while being read
                pass
    return kids


def alive(pid: int) -> bool:
    """Running, not a zombie (an orphan's zombie waits for a reaper that may be slow)."""
    try:
        return _stat(pid)[0] != "Z"
    except (OSError, IndexError):
        return False


def wait_until(condition: Callable[[], bool], timeout: float) -> bool:
    """Poll `condition` until it holds or `timeout` seconds pass; whether it held."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


def end_all(proc: subprocess.Popen, workers: list[int]) -> None:
    """Kill `proc` if it still runs and each of its `workers` still alive: a test that
    failed half-way leaves no orphan of it training on."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    for pid in workers:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


def stand_in(seen: dict, name: str, folder: Path, keep: str, report: str = "") -> Callable[..., Path]:
    """A stand-in for a library entry point a command calls (compare, reproduce, tune,
    recipe_comparison): it keeps its call's keyword argument `keep` in `seen[name]` and,
    as the real one does, returns the path of the report it wrote (`folder/NAME.md`,
    holding `report`)."""

    def fake(*args: Any, **kw: Any) -> Path:
        seen[name] = kw[keep]
        path = folder / f"{name}.md"
        path.write_text(report)
        return path

    return fake
