"""Real-time set-up: applied where allowed, reported (never raised) where not, always restored."""

from __future__ import annotations

import errno
import gc
import json
import os
import shutil
import subprocess
import sys

import pytest

from rtforce.core.runtime import realtime
from rtforce.core.runtime.realtime import RtConfig, frozen_gc, realtime_section

linux_sched = pytest.mark.skipif(
    not hasattr(os, "sched_setscheduler"), reason="needs os.sched_setscheduler (Linux)"
)


def _state() -> tuple:
    sched = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    return sched, cpus, gc.isenabled(), gc.get_freeze_count()


def test_section_applies_what_it_can_and_restores_everything() -> None:
    before = _state()
    with realtime_section(RtConfig()) as setup:
        assert setup.gc_frozen
        assert not gc.isenabled()
        assert setup.fifo == (setup.policy_error is None)
        if setup.fifo and hasattr(os, "sched_getscheduler"):
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
        json.dumps(setup.to_dict(), allow_nan=False)
        line = setup.describe()
        assert "\n" not in line
        assert setup.policy in line
    assert _state() == before


@linux_sched
def test_eperm_is_reported_not_raised(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_args: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with realtime_section(RtConfig(lock_memory=False)) as setup:
        assert setup.policy == "SCHED_OTHER"
        assert not setup.fifo
        assert "EPERM" in setup.policy_error
        assert "CAP_SYS_NICE" in setup.policy_error
        assert "not applied" in setup.describe()


def test_missing_mlockall_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(realtime, "_libc", lambda: None)
    with realtime_section(RtConfig(fifo=False)) as setup:
        assert not setup.memory_locked
        assert "mlockall not available" in setup.memory_error
        assert "memory not locked" in setup.describe()


@linux_sched
def test_affinity_is_applied_and_restored() -> None:
    before = os.sched_getaffinity(0)
    cpu = min(before)
    with realtime_section(RtConfig(fifo=False, lock_memory=False, cpus=(cpu,))) as setup:
        assert os.sched_getaffinity(0) == {cpu}
        assert setup.cpus == (cpu,)
        assert setup.affinity_error is None
    assert os.sched_getaffinity(0) == before


@linux_sched
def test_impossible_affinity_is_reported() -> None:
    before = os.sched_getaffinity(0)
    with realtime_section(RtConfig(fifo=False, lock_memory=False, cpus=(4095,))) as setup:
        assert setup.affinity_error is not None
        assert setup.cpus == tuple(sorted(before))
    assert os.sched_getaffinity(0) == before


@linux_sched
def test_negative_cpu_is_reported() -> None:
    with realtime_section(RtConfig(fifo=False, lock_memory=False, cpus=(-1,))) as setup:
        assert setup.affinity_error is not None


def test_nothing_requested_changes_nothing() -> None:
    before = _state()
    config = RtConfig(fifo=False, lock_memory=False, freeze_gc=False, timer_slack_ns=None)
    with realtime_section(config) as setup:
        assert _state() == before
        assert setup.problems == []
    assert _state() == before


def test_frozen_gc_restores_enabled_state() -> None:
    assert gc.isenabled()
    with frozen_gc():
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0
    gc.disable()
    try:
        with frozen_gc():
            pass
        assert not gc.isenabled()  # was disabled on entry: stays disabled
    finally:
        gc.enable()


@pytest.mark.parametrize("priority", [0, 100])
def test_config_rejects_priority_out_of_range(priority: int) -> None:
    with pytest.raises(ValueError):
        RtConfig(priority=priority)


_UNPRIVILEGED_CHILD = """
from rtforce.core.runtime import RtConfig, realtime_section
with realtime_section(RtConfig()) as setup:
    print(setup.describe())
"""


@pytest.mark.skipif(
    not hasattr(os, "geteuid") or os.geteuid() != 0 or shutil.which("setpriv") is None,
    reason="needs root and setpriv to run a child without capabilities",
)
@pytest.mark.slow
def test_without_capabilities_the_section_reports_and_does_not_raise() -> None:
    drop = ["setpriv", "--bounding-set", "-all", "--inh-caps", "-all", "--"]
    child = subprocess.run(
        [*drop, sys.executable, "-c", _UNPRIVILEGED_CHILD], capture_output=True, text=True, check=False
    )
    if child.returncode != 0 and "setpriv" in child.stderr:
        pytest.skip(f"setpriv cannot drop capabilities here: {child.stderr.strip()}")
    assert child.returncode == 0, child.stderr
    line = child.stdout.strip()
    assert line.startswith("SCHED_OTHER")
    assert "SCHED_FIFO: EPERM" in line
