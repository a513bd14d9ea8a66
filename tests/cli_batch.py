"""Many command lines in one fresh process, each run as the console script runs it.

A table of one-line-error cases would pay a process start per case (torch's import: 3 to 8 s
of CPU on the 2-core machines). `run_many` starts one process that calls
`sidechannel.cli.main` once per case, with the case's argv, working folder and its own
captured stdout and stderr, and takes the exit status from SystemExit as a shell would.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

_MARK = "cli_batch results: "

_RUNNER = r"""
import contextlib, io, json, os, sys
from sidechannel.cli import main

results = []
for args, cwd in json.load(sys.stdin):
    os.chdir(cwd)
    sys.argv = ["sidechannel", *args]
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main()
        except SystemExit as exit:
            code = exit.code if isinstance(exit.code, int) else (0 if exit.code is None else 1)
    results.append([code, out.getvalue(), err.getvalue()])
print(MARK + json.dumps(results))
"""


def run_many(cases: Sequence[tuple[Sequence[str], Path]], env: Mapping[str, str] | None = None) -> list[subprocess.CompletedProcess]:
    """One CompletedProcess per (argv, working folder) in `cases`, in order."""
    payload = json.dumps([[list(args), str(cwd)] for args, cwd in cases])
    proc = subprocess.run(
        [sys.executable, "-c", f"MARK = {_MARK!r}\n{_RUNNER}"], input=payload, capture_output=True, text=True, env=env, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]  # a case that escaped main() with a traceback
    line = next(line for line in reversed(proc.stdout.splitlines()) if line.startswith(_MARK))
    results = json.loads(line[len(_MARK) :])
    return [subprocess.CompletedProcess(["sidechannel", *args], code, out, err) for (args, _), (code, out, err) in zip(cases, results)]
