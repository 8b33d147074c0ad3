"""What a live run leaves on disk while it runs, so that a killed supervisor loses at most the
last second: traces.csv appended as the controller hands its samples over, the bus log flushed,
and a partial report.json rewritten in the background until the final one replaces it.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import logging
import threading
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np

from bus.local import LocalBus, candump_lines, decode_frame, packet_id
from bus.logging import open_bus_log
from rtforce.core.files import replace_atomically
from rtforce.laws import MODE_NAMES
from rtforce.protocol import SegmentResult

__all__ = [
    "FLUSH_S",
    "TRACE_COLUMNS",
    "BusRecorder",
    "FlushingLog",
    "PartialReport",
    "TraceStream",
    "samples_from_traces",
]

_log = logging.getLogger(__name__)

FLUSH_S = 0.5  # s: the longest a row or a frame waits in a buffer before it reaches the file
#: how long the raw recorder sleeps when it finds no frame waiting (the local bus queues about
#: 2,700 frames per sender: 150 ms of the fastest lockstep)
RECORD_BATCH_S = 0.02
TRACE_COLUMNS = (
    "sample",
    "time_s",
    "segment",
    "tag",
    "reference",
    "force",
    "position",
    "command",
    "k_estimate",
    "k_estimate_std",
    "mode",
    "fresh",
)
_TRACE_VALUES = ("reference", "force", "position", "command", "k_estimate", "k_estimate_std")


class TraceStream:
    """traces.csv, one row per control cycle, written piece by piece (the memory it holds does
    not grow with the run) and flushed at least every ``flush_s`` seconds of pieces."""

    def __init__(self, path: Path, ts: float, *, flush_s: float = FLUSH_S) -> None:
        self.path = path
        self._ts = ts
        self._flush_s = flush_s
        self._handle = path.open("w", newline="", encoding="utf-8")
        csv.writer(self._handle).writerow(TRACE_COLUMNS)  # the rows: one %-format each (write)
        self._handle.flush()
        self._flushed = time.monotonic()
        self.rows = 0  # read by the partial report's thread (an int: no lock needed)
        self.last_sample = -1

    def write(self, result: SegmentResult) -> None:
        """Append the samples of ``result`` (a finished segment or a piece of a running one)."""
        seg, ts, count = result.segment, self._ts, len(result.force)
        if count:
            first = result.start_sample
            # column by column, each row one %-format (tolist, map and repr run in C): the csv
            # module, a row at a time, cost the supervisor 5 us a sample in lockstep, CPU time
            # the loop's nodes need. The fields hold no comma or quote, so no quoting is lost.
            columns = [np.asarray(getattr(result, name), float).tolist() for name in _TRACE_VALUES]
            rows = zip(
                range(first, first + count),
                [k * ts for k in range(first, first + count)],
                *columns,
                map(MODE_NAMES.__getitem__, result.mode.tolist()),
                map(int, result.fresh.astype(bool).tolist()),
                strict=True,
            )
            kind = str(seg.kind).replace("%", "%%")
            row = f"%d,%.6f,{kind},{int(seg.tag)},%r,%r,%r,%r,%r,%r,%s,%d\r\n"
            self._handle.write("".join([row % values for values in rows]))
            self.last_sample = first + count - 1
        self.rows += count
        if time.monotonic() - self._flushed >= self._flush_s:
            self.flush()

    def flush(self) -> None:
        self._handle.flush()
        self._flushed = time.monotonic()

    def close(self) -> None:
        if not self._handle.closed:
            self._handle.close()


def samples_from_traces(path: Path, segments: list[SegmentResult]) -> list[SegmentResult]:
    """``segments`` (in sample order, as the supervisor kept them, without samples) with their
    samples read back from the traces.csv that :class:`TraceStream` wrote: each one's rows run
    from its ``start_sample`` to the next one's."""
    with path.open(encoding="utf-8") as handle:
        if handle.readline().rstrip("\r\n").split(",") != list(TRACE_COLUMNS):
            raise ValueError(f"{path}: not a traces.csv of this version (its header differs)")
    columns = _read_columns(path)
    samples = np.asarray(columns["sample"], dtype=np.int64)
    starts = [int(np.searchsorted(samples, result.start_sample)) for result in segments]
    filled = []
    for i, result in enumerate(segments):
        rows = slice(starts[i], starts[i + 1] if i + 1 < len(starts) else len(samples))
        arrays = {name: np.asarray(columns[name][rows], dtype=float) for name in _TRACE_VALUES}
        arrays["mode"] = np.asarray(columns["mode"][rows], dtype=result.mode.dtype)
        arrays["fresh"] = np.asarray(columns["fresh"][rows], dtype=result.fresh.dtype)
        filled.append(dataclasses.replace(result, **arrays))
    return filled


def _read_columns(path: Path) -> dict[str, np.ndarray]:
    """The columns of traces.csv, parsed by numpy's C reader: the csv module took 2.8 s for the
    940,000 rows of the paper's online PSO, numpy 1.1 s."""
    numeric = ("sample", *_TRACE_VALUES, "fresh")
    index = {name: i for i, name in enumerate(TRACE_COLUMNS)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # a run that recorded no sample: no rows
        values = np.loadtxt(
            path, delimiter=",", skiprows=1, usecols=[index[name] for name in numeric], ndmin=2, dtype=float
        )
        modes = np.loadtxt(path, delimiter=",", skiprows=1, usecols=index["mode"], ndmin=1, dtype=str)
    columns = {name: values[:, i] for i, name in enumerate(numeric)}
    code_of = {name: code for code, name in enumerate(MODE_NAMES)}
    columns["mode"] = np.fromiter(map(code_of.__getitem__, modes.tolist()), np.int64, len(modes))
    columns["sample"] = columns["sample"].astype(np.int64)
    columns["fresh"] = columns["fresh"] == 1
    return columns


class FlushingLog(can.Listener):
    """A python-can file writer whose file is flushed at least every ``flush_s`` seconds of
    traffic (in the notifier's thread, the one that writes: no second writer on the file)."""

    def __init__(self, writer: Any, *, flush_s: float = FLUSH_S) -> None:
        self._writer = writer
        self._file = getattr(writer, "file", None)
        self._flush_s = flush_s
        self._flushed = time.monotonic()

    def on_message_received(self, msg: can.Message) -> None:
        self._writer.on_message_received(msg)
        now = time.monotonic()
        if self._file is not None and now - self._flushed >= self._flush_s:
            self._file.flush()
            self._flushed = now

    def stop(self) -> None:
        self._writer.stop()


class BusRecorder:
    """Every frame of ``bus`` into the bus log ``path`` (python-can's format by suffix), from a
    thread of its own, the file flushed at least every ``flush_s``; the frames whose identifier
    is in ``watch_ids`` also go, as ``can.Message``, to ``watcher``. :meth:`start`, then
    :meth:`stop`, which reads what is still waiting before it closes the file.

    On a listen-only local bus writing candump -L (``.log``) it reads the frames' raw records
    (:meth:`bus.local.LocalBus.drain`) and writes the lines python-can's writer would write
    (:func:`bus.local.candump_lines`) without a ``can.Message`` per frame: in lockstep this
    recorder reads 30,000 frames a second, and a can.Notifier with python-can's writer spent
    about 6 us of Python on each, a CPU the loop's two nodes needed (docs/local-bus.md).
    Elsewhere: a can.Notifier with python-can's writer.
    """

    def __init__(
        self,
        bus: can.BusABC,
        path: Path,
        *,
        channel: str,
        watch_ids: frozenset[int] = frozenset(),
        watcher: can.Listener | None = None,
        flush_s: float = FLUSH_S,
    ) -> None:
        self._bus = bus
        self._watch_ids = watch_ids
        self._watcher = watcher
        self._flush_s = flush_s
        self._raw = isinstance(bus, LocalBus) and bus.listen_only and path.suffix.lower() == ".log"
        # python-can's candump writer names a numbered channel canN
        self._channel = f"can{channel}" if channel.isdigit() else channel
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._notifier: can.Notifier | None = None
        self._first: float | None = None
        self.frames = 0
        self.error: OSError | None = None
        if self._raw:
            self._file = open(path, "w", encoding="utf-8")  # noqa: SIM115 (closed by stop)
        else:
            self._writer = FlushingLog(open_bus_log(path, channel=channel), flush_s=flush_s)

    def start(self) -> BusRecorder:
        if not self._raw:
            listeners: list[Any] = [self._writer]
            if self._watcher is not None:
                listeners.append(self._watched)
            self._notifier = can.Notifier(self._bus, listeners, timeout=0.1)
        else:
            self._thread = threading.Thread(target=self._record_raw, name="bus-recorder", daemon=True)
            self._thread.start()
        return self

    def _watched(self, msg: can.Message) -> None:
        if self._watcher is not None and msg.arbitration_id in self._watch_ids:
            self._watcher.on_message_received(msg)

    def stop(self) -> None:
        """Read what is waiting, then close the log."""
        if self._notifier is not None:
            self._notifier.stop()
            self._writer.stop()
            return
        self._stopping.set()
        if self._thread is not None:
            self._thread.join()
        with contextlib.suppress(OSError):
            if self.error is None and (records := self._bus.drain()):
                self._write(records)
            self._file.close()

    def _record_raw(self) -> None:
        flushed = time.monotonic()
        try:
            while not self._stopping.is_set():
                records = self._bus.drain()
                if records:
                    self._write(records)
                now = time.monotonic()
                if now - flushed >= self._flush_s:
                    self._file.flush()
                    flushed = now
                if not records:
                    self._stopping.wait(RECORD_BATCH_S)
        except OSError as err:  # the disk is full, the folder was removed: the run goes on
            self.error = err
            _log.error("bus log %s: %s; frames from now on are not recorded", self._file.name, err)

    def _write(self, records: list[tuple[float, bytes]]) -> None:
        if self._first is None:
            self._first = records[0][0]
        self._file.writelines(candump_lines(records, self._channel, self._first))
        self.frames += len(records)
        if self._watcher is not None and self._watch_ids:
            for timestamp, packet in records:
                if packet_id(packet) in self._watch_ids:
                    self._watcher.on_message_received(decode_frame(packet, timestamp=timestamp))


class PartialReport:
    """report.json with ``"partial": true`` and what is known so far, rewritten every
    ``every_s`` seconds by a daemon thread until :meth:`stop`; ``known()`` gives the fields."""

    def __init__(self, path: Path, known: Callable[[], dict], *, every_s: float = FLUSH_S) -> None:
        self._path = path
        self._known = known
        self._every_s = every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="partial-report", daemon=True)

    def __enter__(self) -> PartialReport:
        self._write()
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def _run(self) -> None:
        while not self._stop.wait(self._every_s):
            self._write()

    def _write(self) -> None:
        report = {"partial": True, **self._known(), "written_unix_s": time.time()}
        replace_atomically(self._path, json.dumps(report, indent=2, allow_nan=False, default=str) + "\n")
