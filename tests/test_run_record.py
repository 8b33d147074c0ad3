"""rtforce.run_record: traces streamed piece by piece and read back unchanged; the partial report."""

from __future__ import annotations

import json
import time
from pathlib import Path

import can
import numpy as np
import pytest

from rtforce.protocol import Segment, SegmentResult
from rtforce.run_record import BusRecorder, PartialReport, TraceStream, samples_from_traces
from rtforce.supervisor import without_samples


def _result(kind: str, tag: int, start: int, n: int, *, final: bool = True, seed: int = 0) -> SegmentResult:
    rng = np.random.default_rng(seed)
    return SegmentResult(
        segment=Segment(kind, (0.01, 0.1, 9.0), max(n, 1), tag),
        start_sample=start,
        reference=rng.normal(size=n),
        force=rng.normal(size=n),
        position=rng.normal(size=n),
        command=rng.normal(size=n),
        k_estimate=rng.normal(size=n),
        k_estimate_std=np.where(rng.random(n) > 0.2, rng.random(n), np.inf),  # inf: not confirmed
        mode=rng.integers(0, 4, size=n).astype(np.int8),
        fresh=rng.random(n) > 0.1,
        final=final,
    )


def test_streamed_traces_read_back_bit_for_bit_per_segment(tmp_path: Path) -> None:
    # a run segment in two pieces, then two hold segments sharing one tag, then an empty one
    pieces = [
        _result("run", 1, 0, 700, final=False, seed=1),
        _result("run", 1, 700, 300, seed=2),
        _result("hold", 0, 1000, 50, seed=3),
        _result("hold", 0, 1050, 20, seed=4),
        _result("run", 2, 1070, 0, seed=5),
    ]
    stream = TraceStream(tmp_path / "traces.csv", 0.001)
    for piece in pieces:
        stream.write(piece)
    stream.close()
    assert stream.rows == 1070 and stream.last_sample == 1069
    kept = [without_samples(p) for p in (pieces[0], *pieces[2:])]  # the run's pieces joined: one
    filled = samples_from_traces(tmp_path / "traces.csv", kept)
    run = filled[0]
    for name in (
        "reference",
        "force",
        "position",
        "command",
        "k_estimate",
        "k_estimate_std",
        "mode",
        "fresh",
    ):
        expected = np.concatenate([getattr(pieces[0], name), getattr(pieces[1], name)])
        np.testing.assert_array_equal(getattr(run, name), expected)
        for got, original in zip(filled[1:], pieces[2:], strict=True):
            np.testing.assert_array_equal(getattr(got, name), getattr(original, name))
    assert run.mode.dtype == pieces[0].mode.dtype and len(filled[-1].force) == 0


def test_the_stream_reaches_the_file_within_its_flush_interval(tmp_path: Path) -> None:
    path = tmp_path / "traces.csv"
    stream = TraceStream(path, 0.001, flush_s=0.0)
    stream.write(_result("run", 1, 0, 10, final=False))
    assert len(path.read_text().splitlines()) == 11  # header + 10 rows, with the file still open
    stream.close()


def test_the_partial_report_is_rewritten_until_stopped(tmp_path: Path) -> None:
    path = tmp_path / "report.json"
    counter = {"samples": 0}

    def known() -> dict:
        counter["samples"] += 1
        return dict(counter)

    with PartialReport(path, known, every_s=0.02):
        first = json.loads(path.read_text())
        time.sleep(0.2)
        later = json.loads(path.read_text())
    assert first["partial"] is True and later["samples"] > first["samples"]
    stopped = json.loads(path.read_text())
    time.sleep(0.1)
    assert json.loads(path.read_text()) == stopped  # no write after stop


class _LinkOf:
    """A supervisor link that delivers ``messages`` and then says the controller is gone."""

    def __init__(self, messages: list) -> None:
        self._messages = list(messages)

    def send(self, _message: object) -> None:
        pass

    def poll(self, _timeout: float | None = None) -> bool:
        return True

    def recv(self) -> object:
        if not self._messages:
            raise EOFError
        return self._messages.pop(0)


def test_a_supervisor_without_samples_keeps_a_killed_controllers_pieces_with_their_length() -> None:
    from rtforce.core.config import Config
    from rtforce.supervisor import Supervisor

    pieces = [_result("run", 1, start, 500, final=False, seed=start) for start in (0, 500)]
    seen: list[SegmentResult] = []
    supervisor = Supervisor(Config(), _LinkOf(pieces), on_result=seen.append, keep_samples=False)
    assert supervisor.stop(timeout=1.0) is None  # killed: no report
    (kept,) = supervisor.collected.segments
    assert kept.segment.samples == 1000 and len(kept.force) == 0 and kept.start_sample == 0
    assert [len(s.force) for s in seen] == [500, 500]  # the stream got every sample


# --- the bus recorder ---------------------------------------------------------------------------


class _Collect(can.Listener):
    def __init__(self) -> None:
        self.frames: list[can.Message] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.append(msg)


def _read_back_through_python_can(path: Path, channel: str) -> str:
    """The log's frames written again by python-can's own candump writer."""
    from can.io.canutils import CanutilsLogWriter

    again = path.with_name("again.log")
    writer = CanutilsLogWriter(again, channel=channel)
    for msg in can.LogReader(str(path)):
        msg.channel = None
        writer.on_message_received(msg)
    writer.stop()
    return again.read_text()


def test_the_recorder_logs_every_frame_of_the_local_bus_as_python_can_would(tmp_path: Path) -> None:
    from bus.local import LocalBus, PrivateBus

    sent = [can.Message(arbitration_id=0x100 + i % 3, is_extended_id=False, data=bytes([i % 256, 1, 2]))
            for i in range(3000)]  # fmt: skip
    sent.insert(1500, can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, is_fd=True, data=bytes(12)))
    watched = _Collect()
    with PrivateBus() as private:
        listener = LocalBus(str(private.path), listen_only=True, batch_ms=20)
        nodes = [LocalBus(str(private.path)) for _ in range(2)]
        recorder = BusRecorder(
            listener, tmp_path / "bus.log", channel="can0", watch_ids=frozenset({0x101}), watcher=watched
        ).start()
        for i, msg in enumerate(sent):
            nodes[i % 2].send(msg)
        recorder.stop()
        for bus in (*nodes, listener):
            bus.shutdown()
    logged = list(can.LogReader(str(tmp_path / "bus.log")))
    assert [(m.arbitration_id, m.is_fd, bytes(m.data)) for m in logged] == [
        (m.arbitration_id, m.is_fd, bytes(m.data)) for m in sent
    ]
    assert recorder.frames == len(sent) and recorder.error is None
    assert [m.data for m in watched.frames] == [m.data for m in sent if m.arbitration_id == 0x101]
    assert (tmp_path / "bus.log").read_text() == _read_back_through_python_can(tmp_path / "bus.log", "can0")


def test_the_recorder_reaches_the_file_within_its_flush_interval(tmp_path: Path) -> None:
    from bus.local import LocalBus, PrivateBus

    with PrivateBus() as private:
        listener = LocalBus(str(private.path), listen_only=True, batch_ms=20)
        node = LocalBus(str(private.path))
        recorder = BusRecorder(listener, tmp_path / "bus.log", channel="can0", flush_s=0.2).start()
        try:
            node.send(can.Message(arbitration_id=0x110, is_extended_id=False, data=b"\x01"))
            deadline = time.monotonic() + 3.0
            while not (tmp_path / "bus.log").read_text() and time.monotonic() < deadline:
                time.sleep(0.02)
            assert (tmp_path / "bus.log").read_text().endswith("can0 110#01 R\n")
        finally:
            recorder.stop()
            node.shutdown()
            listener.shutdown()


def test_the_recorder_writes_other_buses_and_formats_with_python_cans_writer(tmp_path: Path) -> None:
    channel = f"recorder-{time.monotonic_ns()}"
    sender = can.Bus(interface="virtual", channel=channel)
    listener = can.Bus(interface="virtual", channel=channel)
    watched = _Collect()
    recorder = BusRecorder(
        listener, tmp_path / "bus.asc", channel="1", watch_ids=frozenset({0x7}), watcher=watched
    ).start()
    try:
        for i in range(20):
            sender.send(can.Message(arbitration_id=i % 8, is_extended_id=False, data=bytes([i])))
        time.sleep(0.3)
    finally:
        recorder.stop()
        sender.shutdown()
        listener.shutdown()
    logged = can.LogReader(str(tmp_path / "bus.asc"))
    assert [bytes(m.data) for m in logged] == [bytes([i]) for i in range(20)]
    assert [m.arbitration_id for m in watched.frames] == [7, 7]


def test_traces_of_a_run_without_samples_or_of_another_layout_read_back_as_such(tmp_path: Path) -> None:
    path = tmp_path / "traces.csv"
    TraceStream(path, 0.001).close()
    (empty,) = samples_from_traces(path, [_result("run", 1, 0, 0)])
    assert len(empty.force) == 0 and len(empty.mode) == 0
    one = TraceStream(path, 0.001)
    one.write(_result("run", 1, 0, 1, seed=7))
    one.close()
    (single,) = samples_from_traces(path, [_result("run", 1, 0, 0)])
    np.testing.assert_array_equal(single.force, _result("run", 1, 0, 1, seed=7).force)
    path.write_text("sample,force\n0,1.0\n")
    with pytest.raises(ValueError, match="header"):
        samples_from_traces(path, [])


def test_a_recorder_that_heard_nothing_leaves_an_empty_log(tmp_path: Path) -> None:
    from bus.local import LocalBus, PrivateBus

    with PrivateBus() as private:
        listener = LocalBus(str(private.path), listen_only=True, batch_ms=20)
        recorder = BusRecorder(listener, tmp_path / "bus.log", channel="can0").start()
        recorder.stop()
        listener.shutdown()
    assert (tmp_path / "bus.log").read_text() == "" and recorder.frames == 0 and recorder.error is None
