"""The gateway's rotating bus log: python-can's ``SizedRotatingLogger`` plus a file count limit.

``DIR/bus.log`` is the file being written; at ``max_bytes`` it is closed and renamed to
``DIR/bus_<YYYY-mm-ddTHHMMSS>_#NNN.log`` (python-can's names) and a new ``bus.log`` begins. Of the
rotated files only the newest ``count - 1`` are kept, so at most ``count`` files exist. Every file
is complete in itself (``.log`` is candump -L: ``python -m cantools decode bus/rtforce.dbc`` and
``can.LogReader`` read each one).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import can

__all__ = ["RotatingBusLog", "log_files"]


def log_files(folder: str | Path, name: str) -> list[Path]:
    """The rotated files of log ``name`` in ``folder``, oldest first, then the current one.

    Safe while the log rotates: a file deleted between the listing and its stat is left out.
    """
    folder, base = Path(folder), Path(name)
    stem, suffix = base.name.split(".")[0], "".join(base.suffixes)
    rotated = []
    for path in folder.glob(f"{stem}_*_#*{suffix}"):
        try:
            rotated.append((path.stat().st_mtime_ns, path.name, path))
        except FileNotFoundError:
            continue
    current = folder / base.name
    return [path for _, _, path in sorted(rotated)] + ([current] if current.exists() else [])


class RotatingBusLog(can.Listener):
    """A python-can listener: every frame into ``folder/name``, rotated by size, ``count`` files kept."""

    def __init__(self, folder: str | Path, name: str, *, max_bytes: int, count: int, channel: str) -> None:
        self.folder = Path(folder)
        self.name = name
        self.count = count
        # candump -L names the interface; .asc and .blf number channels (their default: 1)
        kwargs: dict[str, Any] = {"channel": channel} if name.lower().endswith(".log") else {}
        self.logger = can.SizedRotatingLogger(str(self.folder / name), max_bytes=max_bytes, **kwargs)
        self.logger.rotator = self._rotate
        self.deleted = 0
        self.kept = 1  # files on disk, the current one included (kept up to date by the rotator)

    @property
    def rotations(self) -> int:
        return self.logger.rollover_count

    @property
    def current(self) -> Path:
        return self.folder / self.name

    def _rotate(self, source: str, dest: str) -> None:
        if os.path.exists(source):
            os.replace(source, dest)
        rotated = [p for p in log_files(self.folder, self.name) if p != self.current]
        excess = rotated[: max(0, len(rotated) - (self.count - 1))]
        for old in excess:
            try:
                old.unlink()
                self.deleted += 1
            except FileNotFoundError:
                pass
        self.kept = len(rotated) - len(excess) + 1

    def on_message_received(self, msg: can.Message) -> None:
        self.logger.on_message_received(msg)

    def stop(self) -> None:
        self.logger.stop()
