"""Real-time set-up of the calling thread, applied where the system allows it, reported where not.

What :func:`realtime_section` does, in order, and undoes on exit in reverse order:

1. ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through ctypes, so page faults cannot stall the loop
   (needs CAP_IPC_LOCK or a large enough ``ulimit -l``);
2. CPU affinity (``os.sched_setaffinity``) when ``cpus`` is given;
3. ``SCHED_FIFO`` at ``priority`` (``os.sched_setscheduler``; needs root, CAP_SYS_NICE or
   ``ulimit -r`` >= priority);
4. timer slack of the thread set to ``timer_slack_ns`` (``prctl(PR_SET_TIMERSLACK)``), which
   shortens sleep overshoot for a thread that did not get SCHED_FIFO;
5. garbage collection frozen: ``gc.collect(); gc.freeze(); gc.disable()``.

Nothing here raises on a refused privilege (EPERM, ENOMEM, missing call on this platform): each
step records what was applied or why not in an :class:`RtSetup`, whose :meth:`RtSetup.describe`
gives one line for logs and reports. The scheduling calls act on the calling thread (pid 0).
"""

from __future__ import annotations

import ctypes
import errno
import gc
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import asdict, dataclass, field
from typing import Any

MCL_CURRENT = 1
MCL_FUTURE = 2
"""mlockall flags for x86-64 and aarch64 Linux (alpha, sparc and powerpc use other values)."""
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30

_HINTS = {
    ("sched", errno.EPERM): "needs root, CAP_SYS_NICE or ulimit -r >= priority",
    ("sched", errno.EINVAL): "priority out of range for SCHED_FIFO",
    ("mlock", errno.EPERM): "needs CAP_IPC_LOCK",
    ("mlock", errno.ENOMEM): "RLIMIT_MEMLOCK too small (ulimit -l)",
    ("mlock", errno.EAGAIN): "some memory could not be locked",
    ("affinity", errno.EINVAL): "cpus not in the allowed set",
    ("affinity", errno.EPERM): "not permitted to change affinity",
}


@dataclass(frozen=True)
class RtConfig:
    """What real-time set-up to attempt (each part can be switched off)."""

    fifo: bool = True
    priority: int = 80
    cpus: tuple[int, ...] | None = None
    lock_memory: bool = True
    freeze_gc: bool = True
    timer_slack_ns: int | None = 1

    def __post_init__(self) -> None:
        if not 1 <= self.priority <= 99:
            raise ValueError(f"SCHED_FIFO priority must be 1..99, got {self.priority}")
        if self.cpus is not None:
            object.__setattr__(self, "cpus", tuple(int(c) for c in self.cpus))
        if self.timer_slack_ns is not None and self.timer_slack_ns < 1:
            raise ValueError("timer_slack_ns must be >= 1 ns (0 means 'default' to the kernel)")


@dataclass
class RtSetup:
    """What the set-up achieved; ``*_error`` fields say why a requested step was not applied."""

    policy: str = "SCHED_OTHER"
    priority: int | None = None
    policy_error: str | None = None
    cpus: tuple[int, ...] = ()
    affinity_error: str | None = None
    memory_locked: bool = False
    memory_error: str | None = None
    gc_frozen: bool = False
    timer_slack_ns: int | None = None
    timer_slack_error: str | None = None
    requested: dict[str, Any] = field(default_factory=dict)

    @property
    def fifo(self) -> bool:
        """Whether the thread runs under SCHED_FIFO."""
        return self.policy == "SCHED_FIFO"

    @property
    def problems(self) -> list[str]:
        """Requested steps that were not applied, with the reason."""
        pairs = (
            ("SCHED_FIFO", self.policy_error),
            ("affinity", self.affinity_error),
            ("mlockall", self.memory_error),
            ("timer slack", self.timer_slack_error),
        )
        return [f"{name}: {why}" for name, why in pairs if why]

    def describe(self) -> str:
        """One line, e.g. ``SCHED_FIFO prio 80, cpus [1], memory locked, gc frozen``."""
        policy = f"{self.policy} prio {self.priority}" if self.fifo else self.policy
        parts = [
            policy,
            f"cpus {list(self.cpus)}",
            "memory locked" if self.memory_locked else "memory not locked",
            "gc frozen" if self.gc_frozen else "gc running",
        ]
        if self.timer_slack_ns is not None:
            parts.append(f"timer slack {self.timer_slack_ns} ns")
        line = ", ".join(parts)
        problems = self.problems
        return f"{line} (not applied: {'; '.join(problems)})" if problems else line

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable record (tuples become lists), plus ``describe``."""
        out = asdict(self)
        out["cpus"] = list(self.cpus)
        out["fifo"] = self.fifo
        out["describe"] = self.describe()
        return out


@dataclass
class _Saved:
    """State to restore on exit from :func:`realtime_section`."""

    sched: tuple[int, int] | None = None
    affinity: set[int] | None = None
    unlock_memory: bool = False
    timer_slack_ns: int | None = None
    gc_enabled: bool | None = None
    gc_unfreeze: bool = False


def _explain(step: str, exc: OSError) -> str:
    code = errno.errorcode.get(exc.errno or 0, str(exc.errno))
    hint = _HINTS.get((step, exc.errno or 0))
    return f"{code} ({hint})" if hint else f"{code}: {exc.strerror or exc}"


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def _locked_kib() -> int:
    """VmLck of this process in KiB (0 when unknown)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmLck:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _lock_memory(setup: RtSetup, saved: _Saved) -> None:
    libc = _libc()
    if libc is None or not hasattr(libc, "mlockall"):
        setup.memory_error = f"mlockall not available on {sys.platform}"
        return
    already_locked = _locked_kib() > 0
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        setup.memory_error = _explain("mlock", OSError(err, os.strerror(err)))
        return
    setup.memory_locked = True
    saved.unlock_memory = not already_locked  # leave a lock someone else took in place


def _unlock_memory() -> None:
    libc = _libc()
    if libc is not None:
        libc.munlockall()


def _set_affinity(cpus: tuple[int, ...], setup: RtSetup, saved: _Saved) -> None:
    if not hasattr(os, "sched_setaffinity"):
        setup.affinity_error = f"sched_setaffinity not available on {sys.platform}"
        return
    previous = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, cpus)
    except OSError as exc:
        setup.affinity_error = _explain("affinity", exc)
        return
    except (ValueError, OverflowError) as exc:  # negative or absurd CPU numbers
        setup.affinity_error = f"invalid cpus {list(cpus)}: {exc}"
        return
    saved.affinity = previous


def _current_cpus() -> tuple[int, ...]:
    if hasattr(os, "sched_getaffinity"):
        return tuple(sorted(os.sched_getaffinity(0)))
    return tuple(range(os.cpu_count() or 1))


def _set_fifo(priority: int, setup: RtSetup, saved: _Saved) -> None:
    if not hasattr(os, "sched_setscheduler"):
        setup.policy_error = f"sched_setscheduler not available on {sys.platform}"
        return
    previous = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        setup.policy_error = _explain("sched", exc)
        return
    saved.sched = previous
    setup.policy = "SCHED_FIFO"
    setup.priority = priority


def _restore_sched(previous: tuple[int, int]) -> None:
    policy, priority = previous
    with suppress(OSError):  # lowering the policy is always allowed; nothing to do otherwise
        os.sched_setscheduler(0, policy, os.sched_param(priority))


def _prctl(option: int, value: int) -> int | None:
    libc = _libc()
    if libc is None or not hasattr(libc, "prctl"):
        return None
    return libc.prctl(ctypes.c_int(option), ctypes.c_ulong(value), 0, 0, 0)


def _set_timer_slack(slack_ns: int, setup: RtSetup, saved: _Saved) -> None:
    previous = _prctl(PR_GET_TIMERSLACK, 0)
    if previous is None or previous < 0:
        setup.timer_slack_error = f"prctl(PR_SET_TIMERSLACK) not available on {sys.platform}"
        return
    if _prctl(PR_SET_TIMERSLACK, slack_ns) != 0:
        err = ctypes.get_errno()
        setup.timer_slack_error = _explain("slack", OSError(err, os.strerror(err)))
        return
    saved.timer_slack_ns = previous
    setup.timer_slack_ns = slack_ns


def _freeze_gc(saved: _Saved) -> None:
    saved.gc_enabled = gc.isenabled()
    saved.gc_unfreeze = gc.get_freeze_count() == 0
    gc.collect()
    gc.freeze()
    gc.disable()


def _thaw_gc(saved: _Saved) -> None:
    if saved.gc_unfreeze:
        gc.unfreeze()
    if saved.gc_enabled:
        gc.enable()


@contextmanager
def frozen_gc() -> Iterator[None]:
    """Collect, then freeze and disable the cyclic GC for the block; restore it afterwards.

    Objects that existed before the block are moved to the permanent generation (never
    scanned); the GC is re-enabled on exit only if it was enabled on entry. If something else
    had already frozen objects, they stay frozen (``gc.unfreeze`` is then not called).
    """
    saved = _Saved()
    _freeze_gc(saved)
    try:
        yield
    finally:
        _thaw_gc(saved)


def _apply(config: RtConfig) -> tuple[RtSetup, _Saved]:
    setup = RtSetup(requested=asdict(config))
    saved = _Saved()
    try:
        _apply_steps(config, setup, saved)
    except BaseException:
        _restore(saved)  # undo the steps already taken, then let the unexpected error through
        raise
    return setup, saved


def _apply_steps(config: RtConfig, setup: RtSetup, saved: _Saved) -> None:
    if config.lock_memory:
        _lock_memory(setup, saved)
    if config.cpus is not None:
        _set_affinity(config.cpus, setup, saved)
    setup.cpus = _current_cpus()
    if config.fifo:
        _set_fifo(config.priority, setup, saved)
    if config.timer_slack_ns is not None:
        _set_timer_slack(config.timer_slack_ns, setup, saved)
    if config.freeze_gc:
        _freeze_gc(saved)
        setup.gc_frozen = True


def _restore(saved: _Saved) -> None:
    if saved.gc_enabled is not None:
        _thaw_gc(saved)
    if saved.timer_slack_ns is not None:
        _prctl(PR_SET_TIMERSLACK, saved.timer_slack_ns)
    if saved.sched is not None:
        _restore_sched(saved.sched)
    if saved.affinity is not None:
        with suppress(OSError):  # a CPU went offline meanwhile: keep the current mask
            os.sched_setaffinity(0, saved.affinity)
    if saved.unlock_memory:
        _unlock_memory()


@contextmanager
def realtime_section(config: RtConfig | None = None) -> Iterator[RtSetup]:
    """Apply ``config`` (default :class:`RtConfig`) for the block, yield the :class:`RtSetup`,
    and restore the previous policy, affinity, memory locking, timer slack and GC on exit."""
    setup, saved = _apply(config or RtConfig())
    try:
        yield setup
    finally:
        _restore(saved)
