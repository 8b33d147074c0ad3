#!/usr/bin/env python3
"""CI's vcan step: run ``pytest -m vcan`` on real SocketCAN and check that tests really ran.

Natively when ``$RTFORCE_VCAN_CHANNEL`` (default vcan0) exists, else inside the VM of
tests/vm/vcan_vm.py.  ``RTFORCE_REQUIRE_VCAN=1`` is set either way, so a broken SocketCAN
path fails instead of skipping.  Prints ``vcan tests run: N`` (passed tests) and exits
non-zero when N == 0, when any test failed or errored, or when pytest collected nothing
(its exit code 5).  Only test files that use ``tests.vcan_support`` or ``mark.vcan`` are
handed to pytest, so the (slow, emulated) VM does not import the rest of the suite;
arguments, when given, replace that file list (e.g. a single test file).

Then, in a second VM with systemd as PID 1 (``vcan_vm.py --init systemd``), the gateway's unit
under a real systemd: tests/vm/gateway_systemd_check.py (``RTFORCE_VM_CONCURRENT=1``: beside it).
It prints ``gateway under systemd: N checks passed`` and fails when any check failed or none ran.
It runs only with the default file list (not when arguments are given) and not under
``RTFORCE_VM_SYSTEMD=0``.

Usage: .venv/bin/python tests/vm/vcan_ci.py [PYTEST_ARGS...]
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from tests.vcan_support import VCAN_CHANNEL, have_vcan  # noqa: E402

VM_TIMEOUT_S = 2400  # beside the tiers at nice 19 a VM took 15 min; this bound only stops a hung one
SYSTEMD_TIMEOUT_S = 2400
SYSTEMD_COUNTS = re.compile(r"^systemd checks: (\d+) passed, (\d+) failed", re.MULTILINE)
PYTEST_NO_TESTS = 5
VCAN_USE = re.compile(r"vcan_support|mark\.vcan\b")
# Checked in the VM by the systemd check instead (the same gateway on vcan0, stopped by SIGTERM,
# the same bus-log, heartbeat and start-up checks): the VM does not run it twice (~70 s there).
# Natively on vcan0 it runs.
IN_THE_SYSTEMD_CHECK = (
    "tests/test_gateway_service.py::test_gateway_runs_and_stops_into_the_safe_state_on_sigterm[vcan]",
)


class Counts(NamedTuple):
    passed: int
    failed: int
    skipped: int


def junit_counts(path: Path) -> Counts | None:
    """Passed/failed(+errors)/skipped test cases of a junit file, None when there is none."""
    try:
        cases = list(ET.parse(path).iter("testcase"))
    except (OSError, ET.ParseError):
        return None
    failed = sum(1 for c in cases if c.find("failure") is not None or c.find("error") is not None)
    skipped = sum(1 for c in cases if c.find("skipped") is not None)
    return Counts(len(cases) - failed - skipped, failed, skipped)


def vcan_test_files() -> list[str]:
    """Test files that use tests.vcan_support or pytest.mark.vcan."""
    files = sorted({*ROOT.glob("tests/**/test_*.py"), *ROOT.glob("tests/**/*_test.py")})
    return [str(f.relative_to(ROOT)) for f in files if VCAN_USE.search(f.read_text(errors="replace"))]


def run_pytest(junit: Path, extra: list[str], *, systemd_check: bool = False) -> tuple[int, str]:
    """Run the vcan set natively or in the VM; (pytest's exit code, where it ran). In the VM,
    with ``systemd_check``, the tests it covers (:data:`IN_THE_SYSTEMD_CHECK`) are left out."""
    pytest = [sys.executable, "-m", "pytest", "-q", "-m", "vcan", "-p", "no:cacheprovider",
              "--durations=8", f"--junitxml={junit}", *extra]  # fmt: skip
    env = {**os.environ, "RTFORCE_REQUIRE_VCAN": "1"}
    if have_vcan():
        print(f"vcan: {VCAN_CHANNEL} exists, running natively", flush=True)
        return subprocess.run(pytest, cwd=ROOT, env=env).returncode, "native"
    print(f"vcan: no {VCAN_CHANNEL} here, running in a VM (tests/vm/vcan_vm.py)", flush=True)
    if systemd_check:
        pytest += [f"--deselect={test}" for test in IN_THE_SYSTEMD_CHECK]
    vm = [sys.executable, str(ROOT / "tests/vm/vcan_vm.py"), "--timeout", str(VM_TIMEOUT_S),
          "--cwd", str(ROOT), "--share", str(junit.parent), "--", *pytest]  # fmt: skip
    return subprocess.run(vm, cwd=ROOT, env=env).returncode, "VM"


def verdict(rc: int, counts: Counts | None) -> str | None:
    """Why the vcan step failed, or None when it passed."""
    if rc == PYTEST_NO_TESTS:
        return "pytest collected no vcan tests (exit code 5)"
    if counts is None:
        return f"no junit results (exit code {rc}: the VM or pytest broke)"
    if counts.failed:
        return f"{counts.failed} vcan test(s) failed or errored"
    if counts.passed == 0:
        return "no vcan test passed (all skipped?)"
    if rc != 0:
        return f"pytest exit code {rc}"
    return None


def prepare_systemd_vm() -> subprocess.Popen:
    """The systemd VM's host set-up (its apt packages, kernel, initramfs: ``vcan_vm.py
    --prepare-only``; then its gateway's certificate in the host's store, which the VM takes with
    the compiled code: ``gateway_systemd_check.py --prepare-host``), started in the background
    while the vcan tests run (their VM's own set-up first, so that the two never run apt-get at
    once); its output comes with ``communicate()``."""
    vm = [sys.executable, str(ROOT / "tests/vm/vcan_vm.py")]
    if not have_vcan():
        subprocess.run([*vm, "--prepare-only"], cwd=ROOT, check=False)
    store = [sys.executable, str(ROOT / "tests/vm/gateway_systemd_check.py"), "--prepare-host"]
    script = f"{shlex.join([*vm, '--init', 'systemd', '--prepare-only'])} && {shlex.join(store)}"
    return subprocess.Popen(["sh", "-c", script], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip


def start_systemd_check() -> tuple[subprocess.Popen, Path]:
    """tests/vm/gateway_systemd_check.py in a VM with systemd as PID 1, started; its output goes
    to a file (beside the vcan VM their lines would interleave), which :func:`finish_systemd_check`
    prints."""
    vm = [sys.executable, str(ROOT / "tests/vm/vcan_vm.py"), "--init", "systemd",
          "--timeout", str(SYSTEMD_TIMEOUT_S), "--cwd", str(ROOT), "--",
          sys.executable, str(ROOT / "tests/vm/gateway_systemd_check.py")]  # fmt: skip
    print("systemd: the gateway's unit in a VM with systemd as PID 1", flush=True)
    output = Path(tempfile.mkstemp(prefix="rtforce-systemd-", suffix=".log")[1])
    with output.open("w") as sink:
        process = subprocess.Popen(vm, cwd=ROOT, stdout=sink, stderr=subprocess.STDOUT, text=True)
    return process, output


def finish_systemd_check(process: subprocess.Popen, output: Path) -> int:
    """Wait for the systemd check, printing its output as it comes (what it printed before, at
    once); 0 when every check passed."""
    parts = []
    with output.open(errors="replace") as log:
        while True:
            ended = process.poll() is not None
            if part := log.read():
                sys.stdout.write(part)
                sys.stdout.flush()
                parts.append(part)
            if ended:
                break
            time.sleep(0.5)
    rc = process.returncode
    output.unlink(missing_ok=True)
    text = "".join(parts)
    found = SYSTEMD_COUNTS.search(text)
    passed, failed = (int(found[1]), int(found[2])) if found else (0, None)
    print(f"gateway under systemd: {passed} checks passed (VM; failed {failed if found else '?'}, rc {rc})")
    if rc != 0 or not found or failed or not passed:
        why = "" if found else ": no count line (the VM or the check broke)"
        print(f"systemd: FAILED{why}", file=sys.stderr)
        return rc or 1
    return 0


def main() -> int:
    """The vcan tests, then the systemd check; ``RTFORCE_VM_CONCURRENT=1`` boots the check's VM
    beside the tests' (each guest then runs at about half speed: its timing-bound checks may
    fail where a single guest's pass)."""
    systemd = not sys.argv[1:] and os.environ.get("RTFORCE_VM_SYSTEMD", "1") != "0"
    concurrent = os.environ.get("RTFORCE_VM_CONCURRENT", "0") == "1"
    started = start_systemd_check() if systemd and concurrent else None
    preparing = prepare_systemd_vm() if systemd and started is None else None
    vcan_rc = run_vcan_tests(systemd_check=systemd)
    if preparing is not None:
        print(preparing.communicate()[0], end="", flush=True)
    if systemd and started is None:
        started = start_systemd_check()
    systemd_rc = finish_systemd_check(*started) if started else 0
    return vcan_rc or systemd_rc


def run_vcan_tests(*, systemd_check: bool) -> int:
    args = sys.argv[1:] or vcan_test_files()
    if not args:
        print("vcan tests run: 0\nvcan: FAILED: no test file uses tests.vcan_support", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory(prefix="rtforce-vcan-") as tmp:
        junit = Path(tmp) / "vcan-junit.xml"
        rc, where = run_pytest(junit, args, systemd_check=systemd_check)
        counts = junit_counts(junit)
    ran = counts.passed if counts else 0
    print(f"vcan tests run: {ran} ({where}; failed {counts.failed if counts else '?'}, "
          f"skipped {counts.skipped if counts else '?'}, pytest rc {rc})")  # fmt: skip
    if (why := verdict(rc, counts)) is not None:
        print(f"vcan: FAILED: {why}", file=sys.stderr)
        return rc or 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
