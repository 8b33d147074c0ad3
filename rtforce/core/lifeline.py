"""A child process that stops with its parent: no node keeps driving or sending once its
supervisor is gone, whichever bus it is on.

Two layers: ``PR_SET_PDEATHSIG`` asks the kernel for a SIGTERM when the parent dies (Linux; the
signal comes when the *thread* that started the child ends, so start children from the main
thread), and a watcher thread that polls ``getppid()`` as a fallback (a re-parented child sees
another parent id). Either way the child gets SIGTERM, its ordinary stop: 0 V, a final status.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import threading
import time

__all__ = ["PARENT_POLL_S", "die_with_parent"]

PARENT_POLL_S = 0.2  # s between two liveness checks of the parent
_PR_SET_PDEATHSIG = 1


def _set_death_signal(signum: int) -> bool:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0) == 0
    except (OSError, AttributeError):  # not Linux, or no prctl
        return False


def _terminate_self(signum: int) -> None:
    with contextlib.suppress(OSError):
        os.kill(os.getpid(), signum)


def _watch(parent_pid: int, signum: int, poll_s: float) -> None:
    while True:
        time.sleep(poll_s)
        if os.getppid() != parent_pid:
            _terminate_self(signum)
            return


def die_with_parent(parent_pid: int, *, signum: int = signal.SIGTERM, poll_s: float = PARENT_POLL_S) -> bool:
    """Send ourselves ``signum`` when process ``parent_pid`` (our parent) ends; True when the
    kernel's death signal was set (the watcher thread runs either way). A parent already gone
    when this is called gets the signal at once."""
    armed = _set_death_signal(signum)
    threading.Thread(
        target=_watch, args=(parent_pid, signum, poll_s), name="parent-watch", daemon=True
    ).start()
    if os.getppid() != parent_pid:
        _terminate_self(signum)
    return armed
