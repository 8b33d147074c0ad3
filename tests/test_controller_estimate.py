"""The stiffness estimate on the wire: the ControllerEstimate frame, its signals, who sends it."""

from __future__ import annotations

import csv
import itertools
import math

import can
import cantools
import numpy as np
import pytest

from bus.codec import DEFAULT_DBC, FrameCodec
from bus.frames import signal_facts
from rtforce.controller_io import estimate_signals
from rtforce.controller_node import ControllerNode
from rtforce.core.config import Config
from rtforce.protocol import Segment
from tests.hil_support import WIRE_TOML, cantools_decode, read_report, rtforce
from tests.test_dbc_third_party import third_party_crc_ok

STEP = signal_facts("ControllerEstimate", "k_env").scale  # N/rad
K_MAX = signal_facts("ControllerEstimate", "k_env").maximum
UNKNOWN_STD = signal_facts("ControllerEstimate", "k_env_std").maximum
_channels = itertools.count()


@pytest.fixture(scope="module")
def database() -> cantools.database.can.Database:
    return cantools.database.load_file(DEFAULT_DBC)


def test_the_frame_carries_the_envelope_with_margin_and_a_step_far_below_5_percent() -> None:
    k_env = signal_facts("ControllerEstimate", "k_env")
    assert (k_env.unit, k_env.minimum) == ("N/rad", 0.0)
    assert k_env.maximum >= 10 * 5000.0  # the default envelope [200, 5000], with margin
    assert k_env.scale <= 0.05 * 200.0 / 100  # 1 % of 5 % of the envelope's softest spring


@pytest.mark.parametrize(
    "estimate, expected",
    [
        ((1000.0, math.inf, False), {"trusted": 0, "k_env": 1000.0, "k_env_std": UNKNOWN_STD}),
        ((2999.5, 4.0, True), {"trusted": 1, "k_env": 2999.5, "k_env_std": 2.0}),
        ((1e9, 1e12, True), {"trusted": 1, "k_env": K_MAX, "k_env_std": UNKNOWN_STD}),
        ((math.nan, math.nan, False), {"trusted": 0, "k_env": K_MAX, "k_env_std": UNKNOWN_STD}),
    ],
    ids=["prior", "trusted", "beyond-the-range", "non-finite"],
)
def test_estimate_signals_fit_the_frame(estimate, expected) -> None:
    assert estimate_signals(*estimate) == expected


@pytest.mark.parametrize(
    "estimate", [(1000.0, math.inf, False), (3000.123, 0.0009, True), (212.5, 25.0, False)]
)
def test_the_frame_round_trips_through_cantools_alone_with_its_crc(
    database: cantools.database.can.Database, estimate
) -> None:
    codec = FrameCodec()
    sent = estimate_signals(*estimate)
    for _ in range(16):  # every counter, so every data ID
        msg = codec.encode("ControllerEstimate", sent)
        data = bytes(msg.data)
        assert third_party_crc_ok(database, msg.arbitration_id, data)
        decoded = database.decode_message(msg.arbitration_id, data)
        assert decoded["trusted"] == sent["trusted"]
        assert decoded["k_env"] == pytest.approx(sent["k_env"], abs=STEP / 2 + 1e-9)
        assert decoded["k_env_std"] == pytest.approx(sent["k_env_std"], abs=STEP / 2 + 1e-9)
        flipped = bytearray(data)
        flipped[3] ^= 0x10  # a bit of k_env
        assert not third_party_crc_ok(database, msg.arbitration_id, bytes(flipped))


class _Reading:
    """A force frame as far as the controller reads it (FrameReceiver.accept's result)."""

    name = "ForceMeasurement"

    def __init__(self, signals: dict[str, float]) -> None:
        self.signals = signals


@pytest.fixture
def node_and_listener():
    """A controller node on a virtual channel, and a listener on the same channel."""
    from bus.transport import open_bus

    channel = f"estimate-{next(_channels)}"
    listener = can.Bus(interface="virtual", channel=channel)
    config = Config()
    node = ControllerNode(
        config, open_bus(f"virtual:{channel}"), None, mode="realtime", gains=config.gains.initial
    )
    node.loop.begin(Segment("run", node.loop.gains, 100_000, 0))
    yield node, listener
    node.io.bus.shutdown()
    listener.shutdown()


def _estimates_on(listener: can.BusABC) -> tuple[list[dict], int]:
    """The ControllerEstimate frames sent on ``listener``'s channel, and the ControllerStatus count."""
    codec = FrameCodec()
    estimate, status = codec.message("ControllerEstimate"), codec.message("ControllerStatus")
    estimates, heartbeats = [], 0
    while (msg := listener.recv(timeout=0.0)) is not None:
        if msg.arbitration_id == estimate.frame_id:
            estimates.append(estimate.decode(bytes(msg.data)))
        heartbeats += msg.arbitration_id == status.frame_id
    return estimates, heartbeats


def test_the_controller_sends_its_estimate_with_each_heartbeat(node_and_listener) -> None:
    node, listener = node_and_listener
    for k in range(600):  # a spring of 3000 N/rad under the reference, a little ripple on it
        force = node.loop.reference_now + 0.05 * math.sin(0.3 * k)
        applied = max(node.io.last_counter, 0)  # each reading reports the last command applied
        node.cycle(_Reading({"force": force, "position": force / 3000.0, "applied_command_counter": applied}))
    node.enter_safe_state("none")
    estimates, heartbeats = _estimates_on(listener)
    assert len(estimates) == heartbeats == 600 // 100 + 1  # 10 Hz, and the final status
    assert estimates[-1]["trusted"] == 1
    assert estimates[-1]["k_env"] == pytest.approx(3000.0, abs=STEP)
    assert estimates[-1]["k_env_std"] < 0.01 * 3000.0


@pytest.mark.slow
def test_a_lockstep_runs_bus_log_decodes_to_estimates_near_the_true_spring(tmp_path) -> None:
    """The plant's spring is 2500 N/rad, the controller's prior 1000: the bus shows the prior
    first, untrusted, then trusted estimates within 1 % of the truth, ending on the report's."""
    config_file = tmp_path / "spring.toml"
    config_file.write_text(WIRE_TOML + "[plant]\nk_env = 2500.0\n[model]\nk_env = 1000.0\n")
    out = tmp_path / "run"
    result = rtforce("hil", "--mode", "lockstep", "--duration", "1", "--config", str(config_file),
                     "--report", str(out), timeout=600, plot=True)  # fmt: skip
    assert result.returncode == 0, result.stderr
    lines = [line for line in cantools_decode(out / "bus.log").splitlines() if "ControllerEstimate(" in line]
    assert len(lines) >= 10  # 1 s at 10 Hz
    database = cantools.database.load_file(DEFAULT_DBC)
    frame_id = database.get_message_by_name("ControllerEstimate").frame_id
    decoded = [
        database.decode_message(frame_id, bytes(msg.data))
        for msg in can.LogReader(str(out / "bus.log"))
        if msg.arbitration_id == frame_id and third_party_crc_ok(database, frame_id, bytes(msg.data))
    ]
    assert len(decoded) == len(lines)  # every frame passes the CRC check
    assert (decoded[0]["k_env"], decoded[0]["trusted"]) == (1000.0, 0)  # before contact: the prior
    trusted = np.array([frame["k_env"] for frame in decoded if frame["trusted"]])
    assert len(trusted) >= len(decoded) - 2
    np.testing.assert_allclose(trusted, 2500.0, rtol=0.01)
    assert decoded[-1]["k_env"] == pytest.approx(read_report(out)["k_env_estimate"], abs=STEP)
    with (out / "traces.csv").open() as handle:  # the std is recorded per cycle too
        std = np.array([float(row["k_estimate_std"]) for row in csv.DictReader(handle)])
    assert np.isinf(std[0]) and 0.0 < std[-1] < 0.01 * 2500.0
    assert (out / "force.png").stat().st_size > 0  # with the estimate's panel: tests/test_run_labels.py
