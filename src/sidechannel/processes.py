"""Worker processes that end with their parent, and the signals that stop a command (not
in the paper; it keeps a long experiment resumable however it is stopped).

- `die_with_parent`: the initializer every pool of this package's workers takes
  (generation's chunk workers, compare's and tune's training processes).
- `own_signals`: what a training worker does first, so that a Ctrl-C at the terminal
  reaches its parent alone, which stops each worker once (a worker's trainer stops at the
  next step and checkpoints on the first SIGINT; a second one would stop it at once).
- `interruptible`: for a command's block, SIGINT and SIGTERM both stop it as a Ctrl-C does
  (SIGTERM would otherwise end Python at once, skipping every `finally`), and the command
  ends with `Interrupted`: one line, and the exit status a shell gives a process the
  signal ended (130 for SIGINT, 143 for SIGTERM).

Standard library and `sidechannel.errors` only.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator

from sidechannel.errors import UserError

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def die_with_parent(parent: int) -> None:
    """Worker initializer: end this worker when its parent dies, however it dies
    (`kill -9` included), instead of working on for nobody (generate's chunk workers,
    compare's and tune's training processes). On Linux the kernel
    sends SIGKILL at the parent's death (PR_SET_PDEATHSIG); everywhere a daemon
    thread also checks once a second that the parent is still the one that started
    the worker (a dead parent's children are adopted by another process)."""
    if sys.platform == "linux":
        import ctypes

        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the line above took effect
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


# ----------------------------------------------------------------------------- stopping


class Interrupted(UserError):
    """A command stopped by SIGINT or SIGTERM: a one-line message saying how to resume, and
    `exit_code`, 128 + the signal's number (130, 143), as a shell reports a process the
    signal ended."""

    def __init__(self, message: str, signum: int = signal.SIGINT):
        super().__init__(message)
        self.signum = signum
        self.exit_code = 128 + signum


@contextlib.contextmanager
def signals_blocked() -> Iterator[None]:
    """SIGINT and SIGTERM held back from this thread for the block (they go to another
    thread, or wait until the block ends); a process started inside inherits the mask, so
    that neither can reach it before it has set up its own handling (`own_signals`)."""
    if not hasattr(signal, "pthread_sigmask"):  # Windows
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def own_signals() -> None:
    """First thing in a training worker started under `signals_blocked`: its own process
    group (a Ctrl-C at the terminal goes to the parent's group, and the parent stops this
    worker with one SIGINT of its own), a terminal signal that came before that dropped,
    then SIGINT as KeyboardInterrupt (the trainer's own handler takes it while it trains)
    and SIGTERM as the system's default."""
    if hasattr(os, "setpgid"):
        with contextlib.suppress(OSError):  # already a group leader (a session of its own)
            os.setpgid(0, 0)
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)  # a pending one is discarded when its action is to ignore it
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


_received: list[int] = []  # the stop signals received in the innermost `interruptible` block, first first


def received_signal() -> int:
    """The first stop signal the running `interruptible` block received (SIGINT if none:
    a Ctrl-C that a trainer's own handler took)."""
    return _received[0] if _received else signal.SIGINT


def _on_signal(signum: int, frame) -> None:
    _received.append(signum)
    if signum == signal.SIGTERM:
        trainer = signal.getsignal(signal.SIGINT)
        if callable(trainer) and trainer is not _on_signal and trainer is not signal.default_int_handler:
            trainer(signal.SIGINT, frame)  # a trainer in this process stops at its next step, as on a Ctrl-C
            return
    raise KeyboardInterrupt


@contextlib.contextmanager
def interruptible(message: str) -> Iterator[None]:
    """For the block: SIGINT and SIGTERM raise KeyboardInterrupt in the main thread (a
    trainer running in this process takes SIGTERM as its first Ctrl-C), and the block ends
    on one with `Interrupted(message)`, whose exit status names the signal. Outside the
    main thread (where Python takes no handler) the block runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, _on_signal) for sig in STOP_SIGNALS}
    outer = list(_received)
    _received.clear()
    try:
        yield
    except KeyboardInterrupt:
        raise Interrupted(message, received_signal()) from None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)  # None: a handler set outside Python
        _received[:] = outer


def stops_on_signals(message: str) -> Callable:
    """Decorator: the call runs `interruptible(message)`."""

    def wrap(func: Callable) -> Callable:
        @functools.wraps(func)
        def call(*args, **kwargs):
            with interruptible(message):
                return func(*args, **kwargs)

        return call

    return wrap
