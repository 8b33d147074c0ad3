"""bus.local: the private local bus (broadcast, joining and leaving, who is refused) and
python-can's tools on it through the ``rtforce_local`` entry point."""

from __future__ import annotations

import copy
import itertools
import os
import shutil
import signal
import stat
import subprocess
import sys
import textwrap
import threading
import time
import tomllib
from collections.abc import Iterator
from importlib.metadata import entry_points
from pathlib import Path

import can
import pytest

from bus.errors import BusUnavailableError
from bus.local import (
    FEED_SUFFIX,
    SOCKET_SUFFIX,
    TAP_SUFFIX,
    LocalBus,
    PrivateBus,
    candump_line,
    candump_lines,
    check_private_directory,
    encode_frame,
    local_channel_path,
)
from bus.transport import LOCKSTEP_SPIN_US, open_bus, open_loop_bus, parse_bus_spec

REPO_ROOT = Path(__file__).resolve().parent.parent
RECV_TIMEOUT_S = 3.0
ENTRY_POINT = "rtforce_local"
SETPRIV = shutil.which("setpriv")
AS_NOBODY = [SETPRIV or "setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups"]
SYSTEM_PYTHON = "/usr/bin/python3" if os.path.exists("/usr/bin/python3") else sys.executable


def frame(arbitration_id: int = 0x110, data: bytes = b"\x01\x02") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def fields(msg: can.Message) -> tuple:
    """What a frame carries on a CAN bus (not where or when it was received)."""
    return (
        msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
        msg.is_fd, msg.bitrate_switch, msg.error_state_indicator, msg.dlc, bytes(msg.data),
    )  # fmt: skip


@pytest.fixture
def run_dir() -> Iterator[Path]:
    with PrivateBus() as private:
        yield private.path


@pytest.fixture
def nodes(run_dir: Path) -> Iterator[list[LocalBus]]:
    opened = [LocalBus(str(run_dir)) for _ in range(3)]
    try:
        yield opened
    finally:
        for node in opened:
            node.shutdown()


def sockets_in(directory: Path) -> list[str]:
    return sorted(name for name in os.listdir(directory) if name.endswith(SOCKET_SUFFIX))


# --- broadcast ------------------------------------------------------------------------------


def test_every_frame_reaches_every_other_node_and_not_the_sender(nodes: list[LocalBus]) -> None:
    for sender_index, sender in enumerate(nodes):
        sender.send(frame(0x100 + sender_index))
        for index, node in enumerate(nodes):
            got = node.recv(RECV_TIMEOUT_S if index != sender_index else 0.05)
            if index == sender_index:
                assert got is None
            else:
                assert got is not None and got.arbitration_id == 0x100 + sender_index and got.is_rx


def test_frame_fields_survive(nodes: list[LocalBus]) -> None:
    sent = [
        can.Message(arbitration_id=0x1ABCDE, data=b"\xff" * 8, is_extended_id=True),
        can.Message(arbitration_id=0x123, data=bytes(range(64)), is_fd=True, bitrate_switch=True),
        can.Message(arbitration_id=0x7FF, is_remote_frame=True, dlc=3, is_extended_id=False),
        can.Message(arbitration_id=0x10, data=b"", is_extended_id=False),
    ]
    for msg in sent:
        nodes[0].send(msg)
        got = nodes[1].recv(RECV_TIMEOUT_S)
        assert got is not None and fields(got) == fields(msg)


def test_receive_own_messages_echoes_to_the_sender(run_dir: Path) -> None:
    with LocalBus(str(run_dir), receive_own_messages=True) as node, LocalBus(str(run_dir)) as other:
        node.send(frame(0x321))
        own = node.recv(RECV_TIMEOUT_S)
        assert own is not None and own.arbitration_id == 0x321 and not own.is_rx
        assert other.recv(RECV_TIMEOUT_S) is not None


def test_burst_is_received_in_order_by_every_node(nodes: list[LocalBus]) -> None:
    for index in range(300):
        nodes[0].send(frame(0x110, index.to_bytes(2, "little")))
    for node in nodes[1:]:
        received = [int.from_bytes(node.recv(RECV_TIMEOUT_S).data, "little") for _ in range(300)]
        assert received == list(range(300))
    assert nodes[0].dropped == 0


def test_a_reader_that_stalls_loses_frames_but_never_blocks_the_sender(nodes: list[LocalBus]) -> None:
    started = time.monotonic()
    for _ in range(20_000):
        nodes[0].send(frame())
    assert time.monotonic() - started < 10.0
    assert nodes[0].dropped > 0  # both readers are far behind: counted, not waited for
    assert nodes[1].recv(RECV_TIMEOUT_S) is not None


# --- joining and leaving ----------------------------------------------------------------------


def test_a_late_node_hears_and_is_heard_by_a_node_that_only_sends(run_dir: Path) -> None:
    with LocalBus(str(run_dir)) as sender_only, LocalBus(str(run_dir)) as late:
        sender_only.send(frame(0x200))  # never called recv(): accepts the newcomer on send
        got = late.recv(RECV_TIMEOUT_S)
        assert got is not None and got.arbitration_id == 0x200
        late.send(frame(0x201))
        back = sender_only.recv(RECV_TIMEOUT_S)
        assert back is not None and back.arbitration_id == 0x201


def test_shutdown_removes_the_socket_and_the_others_forget_the_node(run_dir: Path) -> None:
    first, second = LocalBus(str(run_dir)), LocalBus(str(run_dir))
    assert len(sockets_in(run_dir)) == 2 and first.peer_count == 1
    second.shutdown()
    assert len(sockets_in(run_dir)) == 1
    first.send(frame())  # finds the closed connection
    first.recv(0.05)
    assert first.peer_count == 0
    first.shutdown()
    assert sockets_in(run_dir) == []


def test_a_killed_node_leaves_a_stale_socket_that_the_next_node_clears(run_dir: Path) -> None:
    child = subprocess.Popen(
        [sys.executable, "-c", f"from bus.local import LocalBus; b = LocalBus({str(run_dir)!r}); "
         "print('joined', flush=True); import time; time.sleep(60)"],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
    )  # fmt: skip
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "joined"
    finally:
        child.kill()
        child.wait(10)
    assert len(sockets_in(run_dir)) == 1
    with LocalBus(str(run_dir)) as node:
        assert node.peer_count == 0
        assert len(sockets_in(run_dir)) == 1  # its own
        assert len([name for name in os.listdir(run_dir) if name.endswith(FEED_SUFFIX)]) == 1


def test_fileno_is_readable_when_a_frame_waits(nodes: list[LocalBus]) -> None:
    import select

    assert nodes[1].recv(0) is None  # accepts the nodes that joined after it
    assert select.select([nodes[1]], [], [], 0)[0] == []
    nodes[0].send(frame())
    assert select.select([nodes[1]], [], [], RECV_TIMEOUT_S)[0] == [nodes[1]]


# --- the directory ------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", [0o750, 0o705, 0o777, 0o711])
def test_a_directory_others_can_enter_is_refused(run_dir: Path, mode: int) -> None:
    os.chmod(run_dir, mode)
    with pytest.raises(can.CanInitializationError, match=f"mode {mode:o}"):
        LocalBus(str(run_dir))
    with pytest.raises(BusUnavailableError, match="needs 700"):
        open_bus(f"local:{run_dir}")


def test_a_directory_of_another_uid_is_refused(run_dir: Path) -> None:
    if os.geteuid() != 0:
        pytest.skip("only root can give a directory to another uid")
    os.chown(run_dir, 65534, 65534)
    with pytest.raises(can.CanInitializationError, match="belongs to uid 65534"):
        check_private_directory(run_dir)


def test_a_link_or_a_missing_directory_is_refused(run_dir: Path, tmp_path: Path) -> None:
    link = tmp_path / "link"
    link.symlink_to(run_dir)
    with pytest.raises(can.CanInitializationError, match="link"):
        LocalBus(str(link))
    with pytest.raises(can.CanInitializationError, match="No such file"):
        LocalBus(str(run_dir / "absent"))


def test_a_named_channel_is_created_private(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    path = local_channel_path("bench-1")
    assert path == tmp_path / f"rtforce-{os.geteuid()}" / "bench-1"
    assert stat.S_IMODE(path.stat().st_mode) == 0o700
    with open_bus("local:bench-1") as first, open_bus("local:bench-1") as second:
        first.send(frame())
        assert second.recv(RECV_TIMEOUT_S) is not None


def test_private_bus_removes_its_directory() -> None:
    with PrivateBus() as private:
        path = private.path
        assert stat.S_IMODE(path.stat().st_mode) == 0o700 and path.stat().st_uid == os.geteuid()
        assert parse_bus_spec(private.spec).channel == str(path)
        LocalBus(str(path))  # left open: the directory still goes
    assert not path.exists()


# --- another uid --------------------------------------------------------------------------------

requires_setpriv = pytest.mark.skipif(
    SETPRIV is None or os.geteuid() != 0, reason="needs setpriv (util-linux) and root to switch uid"
)

CONNECT_AS_OTHER_UID = textwrap.dedent("""
    import socket, struct, sys
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        sock.connect(sys.argv[1])
    except PermissionError:
        print("EACCES"); sys.exit(0)
    sock.settimeout(5)
    try:
        sock.send(struct.pack("<IBB", 0x100, 0, 2) + b"\\x0c\\x00")  # a 12 V command, say
        print("closed" if sock.recv(128) == b"" else "received")
    except (BrokenPipeError, ConnectionResetError):
        print("closed")
""")


@requires_setpriv
def test_another_uid_cannot_even_reach_the_sockets(nodes: list[LocalBus], run_dir: Path) -> None:
    target = run_dir / sockets_in(run_dir)[0]
    result = subprocess.run(
        [*AS_NOBODY, SYSTEM_PYTHON, "-c", CONNECT_AS_OTHER_UID, str(target)],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert result.stdout.strip() == "EACCES", result.stderr


@requires_setpriv
def test_a_connection_from_another_uid_is_refused_by_its_credentials(run_dir: Path) -> None:
    """The directory and socket opened on purpose: SO_PEERCRED alone must refuse the peer."""
    with LocalBus(str(run_dir)) as node, LocalBus(str(run_dir)) as other:
        os.chmod(run_dir, 0o711)
        target = run_dir / sockets_in(run_dir)[0]
        os.chmod(target, 0o666)
        with subprocess.Popen(
            [*AS_NOBODY, SYSTEM_PYTHON, "-c", CONNECT_AS_OTHER_UID, str(target)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        ) as intruder:  # fmt: skip
            deadline = time.monotonic() + 10
            received = []
            while intruder.poll() is None and time.monotonic() < deadline:
                for bus in (node, other):
                    if (msg := bus.recv(0.05)) is not None:
                        received.append(msg)
            out, err = intruder.communicate(timeout=10)
        assert out.strip() == "closed", err
        assert received == []
        assert node.refused + other.refused == 1
        node.send(frame(0x300))  # the two nodes of this uid still talk
        assert other.recv(RECV_TIMEOUT_S) is not None


LISTEN_AS_OTHER_UID = textwrap.dedent("""
    import socket, sys, time
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    sock.bind(sys.argv[1]); sock.listen(4)
    print("listening", flush=True)
    conn, _ = sock.accept()
    conn.settimeout(5)
    try:
        print("got a frame" if conn.recv(128) else "closed", flush=True)
    except (ConnectionResetError, TimeoutError):
        print("closed", flush=True)
""")


@requires_setpriv
def test_a_listener_of_another_uid_is_not_joined(run_dir: Path) -> None:
    os.chmod(run_dir, 0o777)
    planted = run_dir / f"0-intruder{SOCKET_SUFFIX}"
    with subprocess.Popen(
        [*AS_NOBODY, SYSTEM_PYTHON, "-c", LISTEN_AS_OTHER_UID, str(planted)],
        stdout=subprocess.PIPE, text=True,
    ) as intruder:  # fmt: skip
        assert intruder.stdout is not None and intruder.stdout.readline().strip() == "listening"
        os.chmod(run_dir, 0o700)
        with LocalBus(str(run_dir)) as node:
            assert node.refused == 1 and node.peer_count == 0
            node.send(frame())
        out, _ = intruder.communicate(timeout=10)
    assert out.strip() == "closed"


# --- python-can's entry point and tools ---------------------------------------------------------


def _registered() -> bool:
    return any(point.name == ENTRY_POINT for point in entry_points(group="can.interface"))


@pytest.mark.skipif(
    not _registered(),
    reason=f"entry point can.interface:{ENTRY_POINT} not installed in this environment "
    "(reinstall rtforce: pip install -e .)",
)
def test_can_bus_finds_the_local_bus_by_its_entry_point(run_dir: Path) -> None:
    assert ENTRY_POINT in can.interfaces.BACKENDS
    with can.Bus(interface=ENTRY_POINT, channel=str(run_dir)) as first, LocalBus(str(run_dir)) as second:
        assert isinstance(first, LocalBus)
        first.send(frame(0x150))
        got = second.recv(RECV_TIMEOUT_S)
        assert got is not None and got.arbitration_id == 0x150


@pytest.fixture
def tool_env(tmp_path: Path) -> dict[str, str]:
    """Environment in which python-can finds ``rtforce_local``: the installed entry point,
    or else the one pyproject.toml declares, as a dist-info of its own on PYTHONPATH."""
    path = [str(REPO_ROOT)]
    if not _registered():
        declared = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())
        points = declared["project"]["entry-points"]["can.interface"]
        dist_info = tmp_path / "site" / "rtforce_bus_probe-0.dist-info"
        dist_info.mkdir(parents=True)
        (dist_info / "METADATA").write_text("Metadata-Version: 2.1\nName: rtforce-bus-probe\nVersion: 0\n")
        lines = "".join(f"{name} = {target}\n" for name, target in points.items())
        (dist_info / "entry_points.txt").write_text(f"[can.interface]\n{lines}")
        path.append(str(dist_info.parent))
    return {**os.environ, "PYTHONPATH": os.pathsep.join(path)}


def _wait_for_sockets(directory: Path, count: int, *, suffix: str = SOCKET_SUFFIX) -> None:
    timeout = 30.0
    deadline = time.monotonic() + timeout
    while len([name for name in os.listdir(directory) if name.endswith(suffix)]) < count:
        assert time.monotonic() < deadline, f"no {count} nodes in {directory} after {timeout} s"
        time.sleep(0.05)


@pytest.mark.slow
@pytest.mark.parametrize("listen_only", [False, True])
def test_can_logger_records_and_can_player_replays(
    run_dir: Path, tmp_path: Path, tool_env: dict[str, str], listen_only: bool
) -> None:
    log = tmp_path / "x.log"
    sent = [frame(0x100 + index, bytes([index, 0xAA])) for index in range(20)]
    extra = ["--bus-kwargs", "listen_only=True"] if listen_only else []
    with subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", ENTRY_POINT, "-c", str(run_dir), *extra, "-f", str(log)],
        env=tool_env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    ) as logger:  # fmt: skip
        _wait_for_sockets(run_dir, 1, suffix=TAP_SUFFIX if listen_only else SOCKET_SUFFIX)
        with LocalBus(str(run_dir)) as node:
            for msg in sent:
                node.send(msg)
            time.sleep(0.5)
        logger.send_signal(signal.SIGINT)
        _, err = logger.communicate(timeout=30)
    assert logger.returncode == 0, err
    logged = list(can.LogReader(str(log)))
    assert [(m.arbitration_id, bytes(m.data)) for m in logged] == [
        (m.arbitration_id, bytes(m.data)) for m in sent
    ]

    with LocalBus(str(run_dir)) as listener:
        replay = subprocess.run(
            [sys.executable, "-m", "can.player", "-i", ENTRY_POINT, "-c", str(run_dir),
             "--ignore-timestamps", str(log)],
            env=tool_env, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert replay.returncode == 0, replay.stderr
        replayed = []
        while (msg := listener.recv(0.5)) is not None:
            replayed.append((msg.arbitration_id, bytes(msg.data)))
    assert replayed == [(m.arbitration_id, bytes(m.data)) for m in sent]


def test_filters_apply_on_the_local_bus(run_dir: Path) -> None:
    filters = [{"can_id": 0x110, "can_mask": 0x7FF, "extended": False}]
    with LocalBus(str(run_dir)) as sender, LocalBus(str(run_dir), can_filters=filters) as node:
        sender.send(frame(0x100))
        sender.send(frame(0x110))
        got = node.recv(RECV_TIMEOUT_S)
        assert got is not None and got.arbitration_id == 0x110
        assert node.recv(0.05) is None


@pytest.mark.slow
def test_send_in_one_thread_while_a_notifier_receives_in_another(run_dir: Path) -> None:
    with LocalBus(str(run_dir)) as node:
        heard = can.BufferedReader()
        notifier = can.Notifier(node, [heard], timeout=0.05)
        try:
            joiners = []
            for index in range(5):  # nodes join while the notifier's thread polls
                joiners.append(LocalBus(str(run_dir)))
                node.send(frame(0x400 + index))
            for index, joiner in enumerate(joiners):
                joiner.send(frame(0x500 + index))
            for index, joiner in enumerate(joiners):
                got = []
                while (msg := joiner.recv(0.3)) is not None:
                    got.append(msg.arbitration_id)
                from_node = [arbitration_id for arbitration_id in got if arbitration_id < 0x500]
                assert from_node == list(range(0x400 + index, 0x405))  # all sent after it joined
            received = sorted(heard.get_message(RECV_TIMEOUT_S).arbitration_id for _ in joiners)
            assert received == list(range(0x500, 0x505))
        finally:
            notifier.stop()
            for joiner in joiners:
                joiner.shutdown()


def test_a_short_timeout_ends_on_time_not_on_the_next_millisecond(run_dir):
    """A real-time loop waits on the bus until shortly before its deadline: a 300 us wait must
    end after about 300 us (epoll alone rounds it up to a whole millisecond)."""
    waits = []
    with LocalBus(channel=str(run_dir)) as bus:
        for _ in range(60):
            start = time.monotonic_ns()
            assert bus.recv(timeout=0.0003) is None
            waits.append(time.monotonic_ns() - start)
    median_us = sorted(waits)[len(waits) // 2] / 1e3
    assert 300 <= median_us < 900, f"median wait {median_us:.0f} us for a 300 us timeout"


def test_a_frame_read_late_keeps_its_send_time(nodes: list[LocalBus]) -> None:
    sender, reader, _ = nodes
    before = time.time()
    sender.send(frame())
    after = time.time()
    time.sleep(0.2)  # read long after: the stamp is the kernel's, at send
    msg = reader.recv(RECV_TIMEOUT_S)
    assert msg is not None
    assert before - 0.001 <= msg.timestamp <= after + 0.001


def test_a_batching_listener_is_not_woken_by_each_frame_but_misses_none(run_dir: Path) -> None:
    sender = LocalBus(str(run_dir))
    listener = LocalBus(str(run_dir), batch_ms=50)
    try:
        assert sender.peer_count == 1
        sent = []
        for i in range(40):
            sent.append(time.time())
            sender.send(frame(data=bytes([i])))
            time.sleep(0.001)
        got = [listener.recv(RECV_TIMEOUT_S) for _ in range(40)]
        assert [bytes(m.data) for m in got] == [bytes([i]) for i in range(40)]
        assert all(abs(m.timestamp - t) < 0.002 for m, t in zip(got, sent, strict=True))
        # nothing waiting: it sleeps a batch, and a shorter timeout still ends the receive on time
        start = time.monotonic()
        assert listener.recv(0.01) is None
        assert time.monotonic() - start < 0.045
        start = time.monotonic()
        assert listener.recv(0.2) is None
        assert 0.19 <= time.monotonic() - start < 0.4
        # a frame sent 5 ms into its sleep is read when the batch ends, not when it arrives
        timer = threading.Timer(0.005, sender.send, (frame(),))
        start = time.monotonic()
        timer.start()
        msg = listener.recv(RECV_TIMEOUT_S)
        waited = time.monotonic() - start
        timer.join()
        assert msg is not None and waited >= 0.045
        assert msg.timestamp - (time.time() - waited) < 0.04  # stamped at its send, ~5 ms in
    finally:
        sender.shutdown()
        listener.shutdown()


@pytest.mark.parametrize("batch_ms", [-1, 5000, float("nan")])
def test_a_batch_outside_0_to_1000_ms_is_refused(run_dir: Path, batch_ms: float) -> None:
    with pytest.raises(can.CanInitializationError, match="batch_ms"):
        LocalBus(str(run_dir), batch_ms=batch_ms)


def test_a_batching_listener_keeps_up_with_a_lockstep_pace(run_dir: Path) -> None:
    """Thousands of frames between two of its sleeps: it reads them all before it sleeps again."""
    sender = LocalBus(str(run_dir))
    listener = LocalBus(str(run_dir), batch_ms=20)
    try:
        assert sender.peer_count == 1
        count = 2000
        for i in range(count):
            sender.send(frame(data=i.to_bytes(2, "little")))
        got = []
        start = time.monotonic()
        while len(got) < count and (msg := listener.recv(0.5)) is not None:
            got.append(int.from_bytes(msg.data, "little"))
        assert got == list(range(count)) and sender.dropped == 0
        assert time.monotonic() - start < 0.5  # one batch's sleep at most, not one per frame
    finally:
        sender.shutdown()
        listener.shutdown()


def test_a_batching_listener_hands_out_two_senders_frames_in_bus_order(run_dir: Path) -> None:
    """A log is in the order the frames went on the bus, not one connection after the other."""
    senders = [LocalBus(str(run_dir)) for _ in range(2)]
    listener = LocalBus(str(run_dir), batch_ms=50)
    try:
        assert all(sender.peer_count == 2 for sender in senders)
        for i in range(300):
            senders[i % 3 == 0].send(frame(data=i.to_bytes(2, "little")))
        got = [listener.recv(RECV_TIMEOUT_S) for _ in range(300)]
        assert [int.from_bytes(m.data, "little") for m in got] == list(range(300))
        assert all(a.timestamp <= b.timestamp for a, b in itertools.pairwise(got))
    finally:
        for node in (*senders, listener):
            node.shutdown()


# --- listen-only nodes: frames over one stream per sender -------------------------------------


def test_a_listen_only_node_hears_nodes_that_joined_before_and_after_it_in_bus_order(run_dir: Path) -> None:
    early = LocalBus(str(run_dir))
    listener = LocalBus(str(run_dir), listen_only=True)
    late = LocalBus(str(run_dir))
    try:
        assert listener.listen_only and listener.peer_count == 2
        assert early.tap_count == late.tap_count == 1 and early.peer_count == late.peer_count == 1
        sent = []
        for i in range(200):
            sent.append(time.time())
            (early, late)[i % 3 == 0].send(frame(data=i.to_bytes(2, "little")))
        got = [listener.recv(RECV_TIMEOUT_S) for _ in range(200)]
        assert [int.from_bytes(m.data, "little") for m in got] == list(range(200))
        assert all(abs(m.timestamp - t) < 0.002 for m, t in zip(got, sent, strict=True))
        assert listener.recv(0.05) is None
        assert late.recv(RECV_TIMEOUT_S) is not None  # the two nodes still hear each other
    finally:
        for node in (early, listener, late):
            node.shutdown()


def test_a_listen_only_node_carries_every_kind_of_frame(run_dir: Path) -> None:
    kinds = [
        frame(0x123, b""),
        can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\x01\x02\x03"),
        can.Message(arbitration_id=0x55, is_extended_id=False, is_remote_frame=True, dlc=4),
        can.Message(arbitration_id=0x1, is_error_frame=True, data=b"\x00\x04"),
        can.Message(arbitration_id=0x42, is_extended_id=False, is_fd=True, bitrate_switch=True,
                    error_state_indicator=True, data=bytes(range(64))),
    ]  # fmt: skip
    with LocalBus(str(run_dir), listen_only=True, batch_ms=5) as listener, LocalBus(str(run_dir)) as node:
        for msg in kinds:
            node.send(msg)
        got = [listener.recv(RECV_TIMEOUT_S) for _ in kinds]
    assert [fields(m) for m in got] == [fields(m) for m in kinds]


def test_a_listen_only_node_does_not_send_and_drain_hands_out_raw_records(run_dir: Path) -> None:
    with LocalBus(str(run_dir), listen_only=True) as listener, LocalBus(str(run_dir)) as node:
        with pytest.raises(can.CanOperationError, match="listen-only"):
            listener.send(frame())
        before = time.time()
        node.send(frame(0x110, b"\x07"))
        node.send(frame(0x111, b"\x08"))
        deadline = time.monotonic() + RECV_TIMEOUT_S
        records: list[tuple[float, bytes]] = []
        while len(records) < 2 and time.monotonic() < deadline:
            records += listener.drain()
        expected = [encode_frame(frame(0x110, b"\x07")), encode_frame(frame(0x111, b"\x08"))]
        assert [packet for _, packet in records] == expected
        assert all(before - 0.001 <= stamp <= time.time() for stamp, _ in records)
        assert listener.drain() == []


def test_nodes_and_listeners_forget_each_other_when_one_leaves(run_dir: Path) -> None:
    node = LocalBus(str(run_dir))
    listener = LocalBus(str(run_dir), listen_only=True)
    assert node.tap_count == 1
    listener.shutdown()
    node.send(frame())  # finds the closed stream, never raises
    node.send(frame())
    assert node.tap_count == 0 and not [n for n in os.listdir(run_dir) if n.endswith(TAP_SUFFIX)]
    listener = LocalBus(str(run_dir), listen_only=True)
    assert listener.peer_count == 1
    node.shutdown()
    assert listener.recv(0.1) is None and listener.peer_count == 0  # the end of its stream
    assert not [n for n in os.listdir(run_dir) if n.endswith((SOCKET_SUFFIX, FEED_SUFFIX))]
    listener.shutdown()


def test_a_malformed_record_closes_that_feed_and_is_counted(run_dir: Path) -> None:
    import socket

    with LocalBus(str(run_dir), listen_only=True) as listener, LocalBus(str(run_dir)) as node:
        tap = next(name for name in os.listdir(run_dir) if name.endswith(TAP_SUFFIX))
        rogue = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)  # our uid: admitted, then caught
        rogue.connect(str(run_dir / tap))
        rogue.sendall(b"\x00" * 8 + b"\xff" + b"\x00" * 16)  # a record longer than any frame
        node.send(frame(0x120))
        msg = listener.recv(RECV_TIMEOUT_S)
        assert msg is not None and msg.arbitration_id == 0x120
        assert listener.recv(0.1) is None
        assert listener.malformed == 1 and listener.peer_count == 1  # the node's feed is kept
        rogue.close()


@requires_setpriv
def test_a_feed_from_another_uid_is_refused_by_its_credentials(run_dir: Path) -> None:
    with LocalBus(str(run_dir), listen_only=True) as listener:
        os.chmod(run_dir, 0o711)
        target = run_dir / next(name for name in os.listdir(run_dir) if name.endswith(TAP_SUFFIX))
        os.chmod(target, 0o666)
        script = CONNECT_AS_OTHER_UID.replace("SOCK_SEQPACKET", "SOCK_STREAM")
        with subprocess.Popen(
            [*AS_NOBODY, SYSTEM_PYTHON, "-c", script, str(target)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        ) as intruder:  # fmt: skip
            received = []
            deadline = time.monotonic() + 10
            while intruder.poll() is None and time.monotonic() < deadline:
                if (msg := listener.recv(0.05)) is not None:
                    received.append(msg)
            out, err = intruder.communicate(timeout=10)
        assert out.strip() == "closed", err
        assert received == [] and listener.refused == 1 and listener.peer_count == 0


CANDUMP_CASES = [
    frame(0x7FF, bytes(range(8))),
    frame(0x000, b""),
    can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=b"\xde\xad"),
    can.Message(arbitration_id=0x12, is_extended_id=False, is_remote_frame=True, dlc=3),
    can.Message(arbitration_id=0x12345, is_extended_id=True, is_remote_frame=True),
    can.Message(arbitration_id=0x0, is_error_frame=True, data=b"\x00\x04\x00\x00"),
    can.Message(arbitration_id=0x42, is_extended_id=False, is_fd=True, data=bytes(12)),
    can.Message(arbitration_id=0x42, is_extended_id=False, is_fd=True, bitrate_switch=True, data=b"\x01"),
    can.Message(arbitration_id=0x42, is_extended_id=True, is_fd=True, bitrate_switch=True,
                error_state_indicator=True, data=bytes(range(64))),
]  # fmt: skip


@pytest.mark.parametrize("channel", ["can0", "vcan0", "3"])
def test_candump_lines_are_python_cans_own(tmp_path: Path, channel: str) -> None:
    """The raw fast path writes exactly what python-can's CanutilsLogWriter writes, older stamps
    included, and python-can's reader reads the frames back."""
    from can.io.canutils import CanutilsLogWriter

    stamps = [1798093838.885405 + 0.000137 * i for i in range(len(CANDUMP_CASES))]
    stamps[4] = stamps[0] - 1.0  # older than the first: python-can writes the first's time
    path = tmp_path / "reference.log"
    writer = CanutilsLogWriter(path, channel=channel)
    for stamp, msg in zip(stamps, CANDUMP_CASES, strict=True):
        received = copy.copy(msg)
        received.timestamp, received.is_rx = stamp, True
        writer.on_message_received(received)
    writer.stop()
    records = [(stamp, encode_frame(msg)) for stamp, msg in zip(stamps, CANDUMP_CASES, strict=True)]
    name = f"can{channel}" if channel.isdigit() else channel
    lines = candump_lines(records, name, not_before=stamps[0])
    assert "".join(lines) == path.read_text()
    assert lines[0] == candump_line(stamps[0], records[0][1], name)
    fast = tmp_path / "fast.log"
    fast.write_text("".join(lines))
    read = list(can.LogReader(str(fast)))
    assert [m.is_error_frame for m in read] == [m.is_error_frame for m in CANDUMP_CASES]
    assert [fields(m) for m in read if not m.is_error_frame and not m.is_remote_frame] == [
        fields(m) for m in CANDUMP_CASES if not m.is_error_frame and not m.is_remote_frame
    ]


# --- lockstep: a receive that polls before it blocks ------------------------------------------


@pytest.mark.parametrize("spin_us", [-1, 20_000, float("nan")])
def test_a_spin_outside_0_to_10_ms_is_refused(run_dir: Path, spin_us: float) -> None:
    with pytest.raises(can.CanInitializationError, match="spin_us"):
        LocalBus(str(run_dir), spin_us=spin_us)


def test_a_spinning_receive_returns_a_frame_sent_while_it_polls(run_dir: Path) -> None:
    sender, spinner = LocalBus(str(run_dir)), LocalBus(str(run_dir), spin_us=10_000)
    try:
        assert sender.peer_count == 1
        timer = threading.Timer(0.002, sender.send, (frame(data=b"\x07"),))
        timer.start()
        msg = spinner.recv(RECV_TIMEOUT_S)
        timer.join()
        assert msg is not None and bytes(msg.data) == b"\x07"
    finally:
        sender.shutdown()
        spinner.shutdown()


def test_a_spin_never_outlasts_the_receive_timeout(run_dir: Path) -> None:
    """recv(0) does not poll at all, and a spin longer than the timeout stops at the timeout."""
    spinner = LocalBus(str(run_dir), spin_us=10_000)
    try:
        for timeout, bound in ((0.0, 0.002), (0.001, 0.009)):
            times = []
            for _ in range(5):
                start = time.monotonic()
                assert spinner.recv(timeout) is None
                times.append(time.monotonic() - start)
            assert min(times) < bound, (timeout, times)  # the best of 5: a stall is not the spin's
    finally:
        spinner.shutdown()


def test_a_node_that_joins_during_a_spin_is_accepted_and_heard(run_dir: Path) -> None:
    spinner = LocalBus(str(run_dir), spin_us=10_000)
    late: list[LocalBus] = []

    def join_and_send() -> None:
        late.append(LocalBus(str(run_dir)))
        late[0].send(frame(data=b"\x09"))

    try:
        timer = threading.Timer(0.001, join_and_send)
        timer.start()
        msg = spinner.recv(RECV_TIMEOUT_S)
        timer.join()
        assert msg is not None and bytes(msg.data) == b"\x09" and spinner.peer_count == 1
    finally:
        for node in (spinner, *late):
            node.shutdown()


@pytest.mark.parametrize(
    ("mode", "cpus", "spin_us"),
    [("lockstep", {0, 1}, LOCKSTEP_SPIN_US), ("realtime", {0, 1}, 0.0), ("lockstep", {1}, 0.0)],
)
def test_a_loop_node_polls_in_lockstep_on_more_than_one_cpu_only(
    run_dir: Path, monkeypatch: pytest.MonkeyPatch, mode: str, cpus: set[int], spin_us: float
) -> None:
    """On one CPU the poll would only hold off the node it waits for."""
    import bus.transport

    monkeypatch.setattr(bus.transport.os, "sched_getaffinity", lambda _pid: cpus)
    node = open_loop_bus(f"local:{run_dir}", mode)
    try:
        assert isinstance(node, LocalBus) and node.spin_us == pytest.approx(spin_us)
    finally:
        node.shutdown()
    assert LOCKSTEP_SPIN_US > 0.0
