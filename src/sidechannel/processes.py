"""Worker processes that end with their parent: the initializer every pool of this
package's workers takes (generation's chunk workers, compare's and tune's training
processes). A leaf: standard library only."""

from __future__ import annotations

import os
import sys
import threading
import time


def die_with_parent(parent: int) -> None:
    """Worker initializer: end this worker when its parent dies, however it dies
    (`kill -9` included), instead of working on for nobody (generate's chunk workers,
    compare's and tune's training processes). On Linux the kernel
    sends SIGKILL at the parent's death (PR_SET_PDEATHSIG); everywhere a daemon
    thread also checks once a second that the parent is still the one that started
    the worker (a dead parent's children are adopted by another process)."""
    if sys.platform == "linux":
        import ctypes
        import signal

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
