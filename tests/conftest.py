"""Session-wide reporting: how many tests a host stall kept from making their check."""

from __future__ import annotations

import pytest

from tests.stall_support import is_host_stall_skip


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
