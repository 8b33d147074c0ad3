"""Helpers for the multi-process HIL tests: run the real CLI, read its outputs."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from bus.frames import signal_facts

# the frame quantization of bus/rtforce.dbc, so the simulator sees exactly what the wire carries
WIRE_TOML = f"""
[sensor]
force_resolution = {signal_facts("ForceMeasurement", "force").scale!r}
position_resolution = {signal_facts("ForceMeasurement", "position").scale!r}
[drive]
command_resolution = {signal_facts("VoltageCommand", "voltage_cmd").scale!r}
[runtime]
lockstep_timeout = 30.0  # generous: the CI VM emulates its CPU
"""


def rtforce(
    *args: str, timeout: float = 240, env: dict | None = None, plot: bool = False
) -> subprocess.CompletedProcess:
    """``python -m rtforce.cli.main ARGS``. A ``hil`` run gets ``--no-plot`` unless ``plot``: its
    force.png costs about 1 s of matplotlib per run, and the tests that look at it ask for it."""
    if args[:1] == ("hil",) and not plot and "--no-plot" not in args:
        args = (*args, "--no-plot")
    return subprocess.run(
        [sys.executable, "-m", "rtforce.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def read_traces(folder: Path) -> dict[str, np.ndarray]:
    with (folder / "traces.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    out = {
        key: np.array([float(r[key]) for r in rows])
        for key in ("reference", "force", "position", "command", "k_estimate")
    }
    out["segment"] = np.array([r["segment"] for r in rows])
    out["sample"] = np.array([int(r["sample"]) for r in rows])
    return out


def read_report(folder: Path) -> dict:
    return json.loads((folder / "report.json").read_text())


def cantools_decode(bus_log: Path) -> str:
    """``python -m cantools decode bus/rtforce.dbc < bus_log``: what a person at the bus sees."""
    with bus_log.open() as handle:
        return subprocess.run(
            [sys.executable, "-m", "cantools", "decode", "bus/rtforce.dbc"],
            stdin=handle,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
