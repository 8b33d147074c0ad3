"""Session-wide reporting: how many tests a host stall kept from making their check."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

from tests.stall_support import is_host_stall_skip

REPO = Path(__file__).resolve().parents[1]


class CompiledCache(NamedTuple):
    env: dict[str, str]  # the environment whose NUMBA_CACHE_DIR holds the built code
    first: subprocess.CompletedProcess  # `rtforce compile` into the empty cache


@pytest.fixture(scope="session")
def compiled_cache(tmp_path_factory: pytest.TempPathFactory) -> CompiledCache:
    """``rtforce compile`` once into an empty cache, shared by tests/test_compile.py and
    tests/test_aot.py (a build takes 15-20 s of CPU); the certificate store off."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path_factory.mktemp("numba-cache"))}
    env["RTFORCE_CERTIFICATE_STORE"] = "0"
    for name in ("RTFORCE_AOT", "RTFORCE_NUMBA_CACHE"):
        env.pop(name, None)
    first = subprocess.run(
        [sys.executable, "-m", "rtforce.cli.main", "compile"], env=env, cwd=REPO,
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert first.returncode == 0, first.stderr
    return CompiledCache(env, first)


def _skip_reason(report: pytest.TestReport) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        return str(longrepr[2])
    return str(longrepr)


def host_stall_skips(skipped: list) -> list[pytest.TestReport]:
    """The skip reports (terminal reporter's ``stats["skipped"]``) that tests/stall_support.py made."""
    return [r for r in skipped if getattr(r, "skipped", False) and is_host_stall_skip(_skip_reason(r))]


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    stalled = host_stall_skips(terminalreporter.stats.get("skipped", []))
    terminalreporter.write_sep("-", f"host stalls: {len(stalled)} test(s) skipped, their check not made")
    for report in stalled:
        terminalreporter.write_line(f"{report.nodeid}: {_skip_reason(report).removeprefix('Skipped: ')}")
    if exitstatus == pytest.ExitCode.NO_TESTS_COLLECTED:
        terminalreporter.write_line("no tests collected (pytest exit code 5): nothing was checked", red=True)
