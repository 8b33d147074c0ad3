"""Run the fault-injection tests and write their measured reactions into docs/safety.md.

    .venv/bin/python benchmarks/safety_table.py [--doc docs/safety.md] [--keep FILE] [--from FILE]

Each test of tests/test_safety_hil.py and tests/test_node_safety.py that injects a fault records
what it measured (``tests.safety_support.record``: one JSON object per line in the file named by
``RTFORCE_SAFETY_OUT``). This script runs them that way (or reads such a file, ``--from``) and
replaces the part of the document between ``<!-- measured:begin -->`` and
``<!-- measured:end -->`` with the table, the machine and its load average.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BEGIN, END = "<!-- measured:begin -->", "<!-- measured:end -->"
TESTS = ["tests/test_safety_hil.py", "tests/test_node_safety.py"]
_SHOWN_APART = ("row", "reaction", "bus", "mode", "inject", "detection")


def _cell(value: object) -> str:
    if isinstance(value, float):
        value = float(f"{value:.4g}")  # measured, not exact: 0.3649, not 0.36490000000000045
    text = json.dumps(value) if isinstance(value, list | dict) else str(value)
    return text.replace("|", "\\|")


def _measured(row: dict) -> str:
    return "; ".join(
        f"{key} = {_cell(value)}" for key, value in sorted(row.items()) if key not in _SHOWN_APART
    )


def render(rows: list[dict], machine: str) -> str:
    lines = [
        f"Measured {time.strftime('%Y-%m-%d')} on {machine}.",
        "",
        "| Fault | Injected (bus, mode) | Detection | Reaction | Measured |",
        "|---|---|---|---|---|",
    ]
    seen = set()
    for row in rows:
        if row["row"] in seen:
            continue  # a test that ran again (a stalled attempt): the first complete one counts
        seen.add(row["row"])
        lines.append(
            f"| {_cell(row['row'])} | `{_cell(row.get('inject', ''))}` ({row.get('bus')}, {row.get('mode')}) "
            f"| {_cell(row.get('detection', ''))} | {_cell(row.get('reaction', ''))} | {_measured(row)} |"
        )
    return "\n".join(lines)


def _machine() -> str:
    load = os.getloadavg()
    return (
        f"{platform.node() or 'this machine'} ({os.cpu_count()} CPUs, Linux {platform.release()}, "
        f"Python {platform.python_version()}), load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--doc", default="docs/safety.md", help="document to update")
    parser.add_argument("--from", dest="source", help="read recorded rows from this file instead of running")
    parser.add_argument("--keep", help="also keep the recorded rows in this file")
    args = parser.parse_args()
    if args.source:
        path = Path(args.source)
    else:
        path = Path(args.keep or tempfile.mkstemp(suffix=".jsonl")[1])
        path.write_text("")
        env = {**os.environ, "RTFORCE_SAFETY_OUT": str(path)}
        command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *TESTS]
        result = subprocess.run(command, env=env, check=False)
        print(f"pytest exit status {result.returncode}", file=sys.stderr)
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    doc = Path(args.doc)
    text = doc.read_text(encoding="utf-8")
    if BEGIN not in text or END not in text:
        print(f"{doc}: no {BEGIN} ... {END} section", file=sys.stderr)
        return 2
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    doc.write_text(f"{head}{BEGIN}\n{render(rows, _machine())}\n{END}{tail}", encoding="utf-8")
    print(f"wrote {len(rows)} measurements into {doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
