"""Worker processes that die with their parent: a ``kill -9`` of a stage leaves no
worker behind still writing outputs and racing the re-run."""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Callable

PR_SET_PDEATHSIG = 1
WATCH_SECONDS = 0.5


def die_with_parent(parent: int, then: Callable[[], object] | None = None) -> None:
    """Pool initializer: end this process as soon as process ``parent`` is gone.

    Linux: the kernel sends SIGKILL on the parent's death (``PR_SET_PDEATHSIG``);
    elsewhere, and as a fallback, a daemon thread polls ``os.getppid()``. ``then``: the
    stage's own initializer, run after.
    """
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # it died before the line above
        os._exit(1)
    watch_parent(parent)
    if then is not None:
        then()


def watch_parent(parent: int) -> threading.Thread:
    """A daemon thread that ends this process when its parent is no longer ``parent``."""
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(WATCH_SECONDS)
        os._exit(1)

    thread = threading.Thread(target=watch, name="geoprep-parent-watch", daemon=True)
    thread.start()
    return thread
