"""bus.transport, bus.hub, bus.logging: spec parsing, every transport back to back, the hub."""

from __future__ import annotations

import os
import queue
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from collections.abc import Iterator
from http.client import HTTPConnection
from pathlib import Path
from urllib.parse import urlsplit

import can
import pytest

from bus import transport
from bus.codec import FrameCodec, FrameReceiver
from bus.errors import BusError, BusSpecError, BusUnavailableError
from bus.hub import Hub, serve
from bus.local import LocalBus, PrivateBus
from bus.logging import open_bus_log
from bus.transport import BusSpec, open_bus, parse_bus_spec, resolve_auto, vcan_available
from tests.vcan_support import VCAN_CHANNEL, requires_vcan

REPO_ROOT = Path(__file__).resolve().parent.parent
RECV_TIMEOUT_S = 3.0
FAST_S = 1.0  # "fails quickly"


def frame(arbitration_id: int = 0x110, data: bytes = bytes(range(1, 9))) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


# --- spec parsing ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("socketcan:vcan0", BusSpec("socketcan", "vcan0")),
        ("socketcan:can0", BusSpec("socketcan", "can0")),
        ("virtual:rtforce", BusSpec("virtual", "rtforce")),
        ("remote:ws://127.0.0.1:54701", BusSpec("remote", "ws://127.0.0.1:54701/")),
        ("remote:ws://127.0.0.1:54701/", BusSpec("remote", "ws://127.0.0.1:54701/")),
        ("remote:127.0.0.1:54701", BusSpec("remote", "ws://127.0.0.1:54701/")),
        ("remote:ws://localhost:9", BusSpec("remote", "ws://localhost:9/")),
        ("remote:ws://[::1]:9", BusSpec("remote", "ws://[::1]:9/")),
        ("remote:ws://127.8.9.10:9", BusSpec("remote", "ws://127.8.9.10:9/")),
        ("  Virtual:x ", BusSpec("virtual", "x")),
        ("auto", BusSpec("auto", "")),
        ("slcan:/dev/ttyUSB0", BusSpec("slcan", "/dev/ttyUSB0")),
        ("local:/run/user/1000/rtforce-bus-x", BusSpec("local", "/run/user/1000/rtforce-bus-x")),
        ("local:bench-1", BusSpec("local", "bench-1")),
        ("rtforce_local:/tmp/r", BusSpec("local", "/tmp/r")),
    ],
)
def test_parse_good_specs(spec: str, expected: BusSpec) -> None:
    assert parse_bus_spec(spec) == expected


def test_spec_round_trips_through_str() -> None:
    for text in ("virtual:a", "socketcan:vcan0", "remote:ws://127.0.0.1:5/", "local:/r/d", "auto"):
        assert str(parse_bus_spec(text)) == text


def test_unknown_interface_names_the_valid_ones() -> None:
    with pytest.raises(BusSpecError, match="unknown interface 'carrier_pigeon'") as caught:
        parse_bus_spec("carrier_pigeon:coop1")
    message = str(caught.value)
    for valid in ("socketcan", "remote", "virtual", "local", "auto"):
        assert valid in message
    assert "udp_multicast" not in message.split("valid:")[1]
    assert isinstance(caught.value, ValueError) and isinstance(caught.value, BusError)


@pytest.mark.parametrize("spec", ["udp_multicast:239.74.163.2", "UDP_MULTICAST:ff15::1"])
def test_udp_multicast_is_refused(spec: str) -> None:
    with pytest.raises(BusSpecError, match=r"udp_multicast.*refused.*leaves this machine"):
        parse_bus_spec(spec)
    with pytest.raises(BusSpecError):
        open_bus(spec)


@pytest.mark.parametrize(
    "spec",
    [
        "remote:ws://10.0.0.1:5000",
        "remote:ws://192.168.1.2:5000",
        "remote:ws://0.0.0.0:5000",
        "remote:ws://example.com:5000",
        "remote:ws://[2001:db8::1]:5000",
        "remote:ws://[ff02::1]:5000",
    ],
)
def test_non_loopback_remote_hosts_are_refused(spec: str) -> None:
    started = time.monotonic()
    with pytest.raises(BusSpecError, match="not a loopback address"):
        open_bus(spec)
    assert time.monotonic() - started < FAST_S


@pytest.mark.parametrize(
    "spec",
    [
        "",
        "virtual",
        "virtual:",
        ":vcan0",
        "remote:ws://127.0.0.1",  # no port
        "remote:http://127.0.0.1:80",  # not a WebSocket URL
        "remote:ws://127.0.0.1:notaport",
        "socketcan:vcan0; rm -rf /",
        "local:relative/dir",
        "local:../up",
    ],
)
def test_malformed_specs_are_refused(spec: str) -> None:
    with pytest.raises(BusSpecError):
        parse_bus_spec(spec)


def test_non_string_spec_is_refused() -> None:
    with pytest.raises(BusSpecError):
        parse_bus_spec(42)  # type: ignore[arg-type]


# --- unreachable buses fail quickly with BusUnavailableError ---------------------------------


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_unreachable_hub_port_fails_quickly() -> None:
    started = time.monotonic()
    with pytest.raises(BusUnavailableError, match="cannot connect to the python-can-remote hub"):
        open_bus(f"remote:ws://127.0.0.1:{_free_port()}")
    assert time.monotonic() - started < FAST_S


def test_silent_peer_is_bounded_by_the_connect_timeout() -> None:
    """A port that accepts but never answers (python-can-remote would wait forever)."""
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        port = listener.getsockname()[1]
        started = time.monotonic()
        with pytest.raises(BusUnavailableError, match=r"timeout 0\.3 s") as caught:
            open_bus(f"remote:ws://127.0.0.1:{port}", connect_timeout=0.3)
        assert time.monotonic() - started < 0.3 + FAST_S
        assert isinstance(caught.value, ConnectionError) and caught.value.__cause__ is not None


@pytest.mark.slow
def test_http_server_that_is_not_a_hub_is_refused() -> None:
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        port = listener.getsockname()[1]
        responder = subprocess.Popen(
            [sys.executable, "-c", textwrap.dedent(f"""
                import socket
                s = socket.socket(fileno={listener.fileno()})
                c, _ = s.accept()
                c.recv(4096)
                c.sendall(b"HTTP/1.1 200 OK\\r\\nContent-Length: 0\\r\\n\\r\\n")
                c.close()
            """)],
            pass_fds=[listener.fileno()],
        )  # fmt: skip
        try:
            with pytest.raises(BusUnavailableError, match="status 200"):
                open_bus(f"remote:ws://127.0.0.1:{port}", connect_timeout=2.0)
        finally:
            responder.wait(10)


@pytest.mark.skipif(vcan_available(), reason="vcan0 exists here")
def test_missing_socketcan_interface_is_unavailable() -> None:
    started = time.monotonic()
    with pytest.raises(BusUnavailableError, match="vcan0"):
        open_bus("socketcan:vcan0")
    assert time.monotonic() - started < FAST_S


@pytest.mark.skipif(vcan_available(), reason="vcan0 exists here")
def test_auto_without_vcan_points_to_resolve_auto() -> None:
    with pytest.raises(BusUnavailableError, match="resolve_auto"):
        open_bus("auto")


# --- one back-to-back contract, every transport -------------------------------------------------


class BackToBackContract:
    """The same checks on every transport: subclasses provide ``bus_spec``."""

    @pytest.fixture
    def buses(self, bus_spec: str) -> Iterator[tuple[can.BusABC, can.BusABC]]:
        first, second = open_bus(bus_spec), open_bus(bus_spec)
        try:
            yield first, second
        finally:
            first.shutdown()
            second.shutdown()

    def test_is_a_python_can_bus(self, buses: tuple[can.BusABC, can.BusABC]) -> None:
        assert all(isinstance(bus, can.BusABC) for bus in buses)

    def test_frame_goes_both_ways(self, buses: tuple[can.BusABC, can.BusABC]) -> None:
        first, second = buses
        first.send(frame(0x100, b"\x11\x22"))
        got = second.recv(RECV_TIMEOUT_S)
        assert got is not None and got.arbitration_id == 0x100 and bytes(got.data) == b"\x11\x22"
        second.send(frame(0x110))
        back = first.recv(RECV_TIMEOUT_S)
        assert back is not None and back.arbitration_id == 0x110 and back.dlc == 8

    def test_burst_keeps_order(self, buses: tuple[can.BusABC, can.BusABC]) -> None:
        first, second = buses
        for index in range(200):
            first.send(frame(0x110, index.to_bytes(2, "little")))
        received = []
        while len(received) < 200 and (msg := second.recv(RECV_TIMEOUT_S)) is not None:
            received.append(int.from_bytes(msg.data, "little"))
        assert received == list(range(200))

    def test_encoded_frames_survive_the_wire(self, buses: tuple[can.BusABC, can.BusABC]) -> None:
        controller_bus, plant_bus = buses
        codec = FrameCodec()
        plant_rx = FrameReceiver(["VoltageCommand"], codec=codec)
        for volts in (-30.0, 0.0, 12.345, 30.0):
            controller_bus.send(
                codec.encode("VoltageCommand", {"voltage_cmd": volts, "controller_mode": "safe"})
            )
            got = plant_bus.recv(RECV_TIMEOUT_S)
            assert got is not None
            decoded = plant_rx.accept(got)
            assert decoded is not None and decoded.signals["voltage_cmd"] == pytest.approx(volts)
        assert plant_rx.stats["accepted"] == 4 and plant_rx.stats["lost"] == 0

    def test_recv_times_out_with_none(self, buses: tuple[can.BusABC, can.BusABC]) -> None:
        started = time.monotonic()
        assert buses[1].recv(0.1) is None
        assert time.monotonic() - started < 0.1 + FAST_S


class TestLocalBackToBack(BackToBackContract):
    @pytest.fixture
    def bus_spec(self) -> Iterator[str]:
        with PrivateBus() as private:
            yield private.spec


class TestVirtualBackToBack(BackToBackContract):
    @pytest.fixture
    def bus_spec(self) -> str:
        return f"virtual:rtforce-test-{uuid.uuid4().hex}"


@pytest.fixture(scope="module")
def hub() -> Iterator[Hub]:
    with Hub() as running:
        yield running


@pytest.mark.slow
class TestRemoteHubBackToBack(BackToBackContract):
    @pytest.fixture
    def bus_spec(self, hub: Hub) -> str:
        return hub.spec


@pytest.fixture(scope="module")
def hub_in_this_process() -> Iterator[str]:
    """The hub's server (``bus.hub.serve``) on a thread here: its wire without starting a process."""
    stop, ready, token = threading.Event(), queue.Queue(), secrets.token_urlsafe(24)
    kwargs = {"token": token, "stop": stop, "on_ready": ready.put}
    server = threading.Thread(target=serve, kwargs=kwargs, daemon=True)
    server.start()
    try:
        yield f"remote:ws://127.0.0.1:{ready.get(timeout=10)}/{token}"
    finally:
        stop.set()
        server.join(10)


class TestInProcessHubBackToBack(BackToBackContract):
    @pytest.fixture
    def bus_spec(self, hub_in_this_process: str) -> str:
        return hub_in_this_process


@requires_vcan  # marked vcan; skipped without the interface (fails under RTFORCE_REQUIRE_VCAN=1)
class TestSocketcanBackToBack(BackToBackContract):
    @pytest.fixture
    def bus_spec(self) -> str:
        return f"socketcan:{VCAN_CHANNEL}"


@requires_vcan
def test_auto_opens_vcan0_when_present() -> None:
    if VCAN_CHANNEL != "vcan0":
        pytest.skip("auto means vcan0")
    assert resolve_auto() == ("socketcan:vcan0", None)
    with open_bus("auto") as first, open_bus("auto") as second:
        first.send(frame())
        assert second.recv(RECV_TIMEOUT_S) is not None


# --- the hub --------------------------------------------------------------------------------


@pytest.mark.slow
def test_hub_reports_where_it_listens(hub: Hub) -> None:
    assert hub.running and hub.pid != os.getpid()
    prefix = f"ws://127.0.0.1:{hub.port}/"
    assert hub.url.startswith(prefix) and len(hub.url) > len(prefix) + 16  # the token
    assert parse_bus_spec(hub.spec) == BusSpec("remote", hub.url)
    assert hub.url.rsplit("/", 1)[1] not in repr(hub)


def _http_get(port: int, path: str, headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    """One GET with ``path`` sent as it is (no normalisation, like curl --path-as-is)."""
    conn = HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        conn.request("GET", path, headers=headers or {})
        response = conn.getresponse()
        return response.status, response.read()
    finally:
        conn.close()


def _websocket_status(url: str, headers: dict[str, str] | None = None) -> int:
    """HTTP status of a WebSocket upgrade to ``url`` (101 when the hub lets it in)."""
    parts = urlsplit(url)
    conn = HTTPConnection(parts.netloc, timeout=5)
    try:
        transport._upgrade(conn, parts.path, ["can.binary+json.v1"], headers)
    except transport._HandshakeError as refused:
        return int(str(refused).split()[2])
    finally:
        conn.close()
    return 101


@pytest.mark.parametrize(
    "path",
    [
        "/../../../../../../../../etc/passwd",
        "/%2e%2e/%2e%2e/%2e%2e/%2e%2e/etc/passwd",
        "/index.html",
        "/",
        f"/../../../../..{REPO_ROOT}/pyproject.toml",
    ],
)
def test_hub_serves_no_file(hub: Hub, path: str) -> None:
    status, body = _http_get(hub.port, path)
    assert status == 404
    assert b"root:" not in body and b"[project]" not in body


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_hub_path_traversal_with_curl_gets_no_file(hub: Hub) -> None:
    result = subprocess.run(
        ["curl", "-s", "--path-as-is", "-o", "-", "-w", "%{http_code}",
         f"http://127.0.0.1:{hub.port}/../../../../../../../../etc/passwd"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert result.stdout.endswith("404") and "root:" not in result.stdout


def test_hub_refuses_a_client_without_the_token(hub: Hub) -> None:
    token = hub.url.rsplit("/", 1)[1]
    base = f"ws://127.0.0.1:{hub.port}"
    assert _websocket_status(f"{base}/") == 403
    wrong_last = "y" if token.endswith("x") else "x"
    assert _websocket_status(f"{base}/{token[:-1]}{wrong_last}") == 403
    assert _websocket_status(f"{base}/rtforce") == 403
    with pytest.raises(BusUnavailableError, match="403"):
        open_bus(f"remote:{base}/")
    assert _websocket_status(hub.url) == 101  # negative control: the token lets it in


@pytest.mark.parametrize(
    "origin", ["http://evil.example", "null", "http://127.0.0.1:1", "https://localhost.evil.example"]
)
def test_hub_refuses_a_foreign_origin(hub: Hub, origin: str) -> None:
    assert _websocket_status(hub.url, {"Origin": origin}) == 403


def test_hub_lets_its_own_origin_in(hub: Hub) -> None:
    for name in ("127.0.0.1", "localhost"):
        assert _websocket_status(hub.url, {"Origin": f"http://{name}:{hub.port}"}) == 101


CHILD_ECHO = textwrap.dedent("""
    import sys
    from bus.transport import open_bus
    bus = open_bus(sys.argv[1])
    print("ready", flush=True)
    msg = bus.recv(10)
    msg.arbitration_id += 1
    bus.send(msg)
    bus.shutdown()
""")


@pytest.mark.slow
def test_client_in_a_child_process_exchanges_with_one_here(hub: Hub) -> None:
    here = open_bus(hub.spec)
    with subprocess.Popen(
        [sys.executable, "-c", CHILD_ECHO, hub.spec],
        stdout=subprocess.PIPE, text=True, cwd=REPO_ROOT,
        env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
    ) as child:  # fmt: skip
        try:
            assert child.stdout is not None and child.stdout.readline().strip() == "ready"
            here.send(frame(0x700, b"ping"))
            reply = here.recv(RECV_TIMEOUT_S * 3)
            assert reply is not None and reply.arbitration_id == 0x701
            assert bytes(reply.data) == b"ping"
            assert child.wait(10) == 0
        finally:
            here.shutdown()
            if child.poll() is None:
                child.kill()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.slow
def test_hub_process_exits_cleanly_on_signals(signum: int) -> None:
    with Hub() as running:
        bus = open_bus(running.spec)  # a connected client must not keep it alive
        os.kill(running.pid, signum)
        deadline = time.monotonic() + 10
        while running.running and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not running.running
        assert running.stop() == 0
        bus.shutdown()


@pytest.mark.slow
def test_bus_to_a_stopped_hub_raises_can_errors() -> None:
    running = Hub().start()
    bus = open_bus(running.spec)
    running.stop()
    with pytest.raises(can.CanOperationError, match="lost"):
        for _ in range(20):  # the first sends may still land in the socket buffer
            bus.send(frame())
            bus.recv(0.05)
    started = time.monotonic()
    bus.shutdown()
    assert time.monotonic() - started < FAST_S


@pytest.mark.slow
def test_hub_command_line_prints_its_url_with_a_token() -> None:
    with subprocess.Popen(
        [sys.executable, "-m", "bus.hub", "--port", "0"],
        stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True, cwd=REPO_ROOT,
    ) as process:  # fmt: skip
        try:
            assert process.stdout is not None
            url = process.stdout.readline().strip()
            parts = urlsplit(url)
            assert parts.hostname == "127.0.0.1" and len(parts.path) > 16
            client = open_bus(f"remote:{url}")
            client.shutdown()
            with pytest.raises(BusUnavailableError, match="403"):
                open_bus(f"remote:ws://127.0.0.1:{parts.port}/")
        finally:
            process.terminate()
        assert process.wait(10) == 0


@pytest.mark.slow
def test_hub_refuses_non_loopback_hosts() -> None:
    with pytest.raises(BusSpecError, match="loopback"):
        Hub(host="0.0.0.0")
    result = subprocess.run(
        [sys.executable, "-m", "bus.hub", "--host", "0.0.0.0"],
        capture_output=True, text=True, cwd=REPO_ROOT, timeout=30,
    )  # fmt: skip
    assert result.returncode == 2 and "loopback" in result.stderr and result.stdout == ""


def test_hub_port_before_start_is_an_error() -> None:
    with pytest.raises(BusUnavailableError, match="not running"):
        _ = Hub().port


# --- auto ---------------------------------------------------------------------------------------


def test_resolve_auto_picks_vcan_when_present(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(transport, "vcan_available", lambda name="vcan0": True)
    assert resolve_auto() == ("socketcan:vcan0", None)


def test_resolve_auto_creates_a_private_local_bus_otherwise(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(transport, "vcan_available", lambda name="vcan0": False)
    spec, private = resolve_auto()
    assert private is not None
    with private:
        run_dir = private.path
        assert spec == f"local:{run_dir}" and (run_dir.stat().st_mode & 0o777) == 0o700
        first, second = open_bus(spec), open_bus(spec)
        assert isinstance(first, LocalBus)
        first.send(frame())
        assert second.recv(RECV_TIMEOUT_S) is not None
        first.shutdown()
        second.shutdown()
    assert not run_dir.exists()


@pytest.mark.parametrize(
    ("spec", "channel"),
    [
        ("socketcan:vcan0", "vcan0"),
        ("local:/tmp/rtforce-bus-x", "can0"),
        ("remote:ws://127.0.0.1:9/secret-token", "can0"),
    ],
)
def test_log_channel_name_never_holds_a_path_or_a_token(spec: str, channel: str) -> None:
    assert transport.log_channel_name(spec) == channel


# --- logs -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("suffix", "writer"),
    [
        (".log", can.CanutilsLogWriter),
        (".asc", can.ASCWriter),
        (".blf", can.BLFWriter),
        (".csv", can.CSVWriter),
    ],
)
def test_log_writer_is_chosen_by_suffix(tmp_path: Path, suffix: str, writer: type) -> None:
    log = open_bus_log(tmp_path / f"run{suffix}")
    try:
        assert isinstance(log, writer)
        log.on_message_received(frame())
    finally:
        log.stop()
    assert (tmp_path / f"run{suffix}").stat().st_size > 0


def test_candump_log_format(tmp_path: Path) -> None:
    path = tmp_path / "run.log"
    log = open_bus_log(path)
    msg = frame(0x110, bytes.fromhex("0130 40E2 01E0 5EF8"))
    msg.timestamp = 1_700_000_000.25
    log.on_message_received(msg)
    log.stop()
    assert path.read_text().split() == ["(1700000000.250000)", "vcan0", "110#013040E201E05EF8", "R"]


@pytest.mark.parametrize("name", ["run.pcap", "run", "run.LOGX"])
def test_unknown_log_suffix_is_refused(tmp_path: Path, name: str) -> None:
    with pytest.raises(BusSpecError, match=r"\.log"):
        open_bus_log(tmp_path / name)


@pytest.mark.parametrize(
    ("raised", "expected"),
    [
        (TypeError("__init__() missing 2 required positional arguments: 'host' and 'port'"), BusSpecError),
        (ValueError("bad channel"), BusSpecError),
        (OSError(19, "No such device"), BusUnavailableError),
        (can.CanError("controller gone"), BusUnavailableError),
    ],
    ids=["TypeError", "ValueError", "OSError", "CanError"],
)
def test_an_interface_that_fails_to_open_raises_a_bus_error_from_it(monkeypatch, raised, expected) -> None:
    def refuse(**_kwargs):
        raise raised

    monkeypatch.setattr(can, "Bus", refuse)
    with pytest.raises(expected, match=r"cannot open socketcand:127\.0\.0\.1: ") as caught:
        open_bus("socketcand:127.0.0.1")
    assert caught.value.__cause__ is raised


class TestListenerReceiveBuffer:
    """A SocketCAN logger's buffer holds seconds of traffic, not the kernel's default ~0.1 s."""

    def test_a_socket_bus_gets_the_buffer_asked_for(self):
        import socket

        from bus.transport import LISTENER_RCVBUF_BYTES, enlarge_receive_buffer

        class SocketBus:  # what python-can's SocketcanBus exposes: its socket
            def __init__(self) -> None:
                self.socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)

        bus = SocketBus()
        try:
            before = bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            granted = enlarge_receive_buffer(bus, LISTENER_RCVBUF_BYTES)
            assert granted == bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            if os.geteuid() == 0:  # SO_RCVBUFFORCE: the kernel doubles what it grants
                assert granted >= LISTENER_RCVBUF_BYTES > before
            else:  # SO_RCVBUF, capped at net.core.rmem_max
                assert granted >= before
        finally:
            bus.socket.close()

    def test_a_bus_without_a_socket_is_left_alone(self):
        from bus.transport import enlarge_receive_buffer

        bus = can.Bus(interface="virtual", channel="rcvbuf-test")
        try:
            assert enlarge_receive_buffer(bus, 1 << 22) == 0
        finally:
            bus.shutdown()
