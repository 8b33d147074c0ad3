"""A node's command-line I/O: its bus (DBC, transport, fault injector), its output files and folders.

Shared by every command line, the plant emulator's (``python -m firmware_model``) included, so it
sits in the core, below both nodes. A bad spec, DBC, bus or output path is a UsageError (one line,
exit 2).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any

from rtforce.core.errors import UsageError

__all__ = [
    "check_output_file",
    "check_output_folder",
    "node_bus",
    "node_payload",
    "open_node_bus",
    "write_json",
]


def check_output_file(path: str | None, option: str, suffixes: tuple[str, ...] | None = None) -> None:
    """Before any work: ``path`` ('-' = stdout) can be written, or UsageError naming ``option``.

    The folder must exist already: like ``cp`` or ``tee``, a file option never creates folders.
    """
    if path is None or path == "-":
        return
    target = Path(path)
    if suffixes is not None and target.suffix.lower() not in suffixes:
        raise UsageError(f"{option}: {path}: the suffix picks the format, one of {', '.join(suffixes)}")
    if target.is_dir():
        raise UsageError(f"{option}: {path} is a folder")
    folder = target.parent
    for parent in (folder, *folder.parents):
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"{option}: cannot write {path}: {parent} is not a folder")
            if parent != folder:
                raise UsageError(f"{option}: cannot write {path}: no such folder {folder}")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise UsageError(f"{option}: cannot write {path}: {parent} is not writable")
            return


def check_output_folder(path: str, option: str) -> Path:
    """Create the folder ``path`` now, or UsageError naming ``option``."""
    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UsageError(f"{option}: {path}: a file of that name exists") from None
    except OSError as err:
        raise UsageError(f"{option}: cannot create {path}: {err.strerror}") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UsageError(f"{option}: {path} is not writable")
    return folder


def write_json(path: str, payload: dict[str, Any]) -> None:
    """Write ``payload`` as JSON to ``path`` ('-' = stdout); strict JSON, no NaN."""
    text = json.dumps(payload, indent=2, allow_nan=False)
    if path == "-":
        sys.stdout.write(text + "\n")
        return
    try:
        Path(path).write_text(text + "\n", encoding="utf-8")
    except FileNotFoundError:
        raise UsageError(f"cannot write {path}: no such folder {Path(path).parent}") from None
    except OSError as err:
        raise UsageError(f"cannot write {path}: {err.strerror}") from None


def node_bus(spec: str, dbc: str | None, faults: str | None, mode: str = "realtime") -> tuple[Any, Any]:
    """A node's bus and codec: the DBC (default: the project's), the transport for ``mode``
    (:func:`bus.transport.open_loop_bus`), and around it the fault injector when ``faults`` is a
    SPEC; raises :class:`bus.errors.BusError`."""
    from bus.codec import FrameCodec
    from bus.faults import FaultyBus, parse_fault_spec
    from bus.transport import open_loop_bus

    codec = FrameCodec(dbc) if dbc else FrameCodec()
    injected = parse_fault_spec(faults) if faults else None
    bus = open_loop_bus(spec, mode)
    return (FaultyBus(bus, injected, codec=codec) if injected is not None else bus), codec


def open_node_bus(spec: str, dbc: str | None, faults: str | None, mode: str = "realtime") -> tuple[Any, Any]:
    """:func:`node_bus`, as ``rtforce control`` and ``python -m firmware_model`` open it: a bus
    that cannot be opened is a :class:`UsageError`."""
    from bus.errors import BusError

    try:
        return node_bus(spec, dbc, faults, mode)
    except BusError as err:
        raise UsageError(str(err)) from err


def node_payload(report: Any, bus: Any) -> dict[str, Any]:
    """A node's report as JSON, with what the fault injector did when there was one."""
    from bus.faults import FaultyBus

    payload = dataclasses.asdict(report)
    if isinstance(bus, FaultyBus):
        payload["injected"] = bus.stats
    return payload
