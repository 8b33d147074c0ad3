"""Cost of the wire per frame: encode, decode + E2E check, and the hub round trip.

    .venv/bin/python benchmarks/bench_codec.py [--frames 20000] [--rtt-frames 2000] [--no-hub]

A script, not a test: it prints figures. "cantools" rows are what the codec would cost
with cantools alone (Message.encode/decode and cantools.autosar.end_to_end's profile-2
CRC through crccheck); "bus" rows are bus.codec's FrameCodec.encode and
FrameReceiver.accept (cantools packing + table CRC + can.Message / DecodedFrame).
The round trip sends a frame through a bus.hub process to an echo client in another
process and back, paced at 1 kHz like the control loop.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import can
from cantools.autosar.end_to_end import apply_profile2_crc, check_profile2_crc

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bus.codec import FrameCodec, FrameReceiver, profile2_crc
from bus.hub import Hub
from bus.transport import open_bus

FORCE = {"force": 12.3456, "position": -0.5, "applied_command_counter": 3}
COMMAND = {"voltage_cmd": 4.321, "controller_mode": "adaptive"}
ECHO_ID_OFFSET = 1


def per_call_us(function: Callable[[], object], calls: int, repeats: int = 5) -> float:
    """Best-of-``repeats`` mean cost of one call, in microseconds."""
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        for _ in range(calls):
            function()
        best = min(best, (time.perf_counter() - started) / calls)
    return best * 1e6


def codec_figures(frames: int) -> list[tuple[str, float]]:
    codec = FrameCodec()
    message = codec.message("ForceMeasurement")
    full = {**FORCE, "measurement_counter": 5, "crc": 0}
    payload = bytes(apply_profile2_crc(message.encode(full), message))

    def cantools_encode() -> object:
        return apply_profile2_crc(message.encode(full), message)

    def cantools_decode() -> object:
        return check_profile2_crc(payload, message) and message.decode(payload)

    encoded = [codec.encode("ForceMeasurement", FORCE) for _ in range(frames)]
    receiver = FrameReceiver(["ForceMeasurement"], codec=codec)
    stream = iter(encoded * 5)
    figures = [
        ("cantools encode + profile-2 CRC", per_call_us(cantools_encode, frames)),
        ("cantools decode + profile-2 check", per_call_us(cantools_decode, frames)),
        ("cantools compute_profile2_crc alone",
         per_call_us(lambda: check_profile2_crc(payload, message), frames)),
        ("bus profile2_crc (table) alone", per_call_us(lambda: profile2_crc(payload, 0x35), frames)),
        ("bus FrameCodec.encode -> can.Message",
         per_call_us(lambda: codec.encode("ForceMeasurement", FORCE), frames)),
        ("bus FrameReceiver.accept (check+decode)",
         per_call_us(lambda: receiver.accept(next(stream)), frames)),
    ]  # fmt: skip
    assert receiver.stats["accepted"] == 5 * frames and receiver.stats["lost"] == 0
    return figures


def echo(spec: str) -> int:
    """Child side of the round trip: send every frame back with ID + 1 until ID 0x7FF."""
    bus = open_bus(spec)
    print("ready", flush=True)
    try:
        while (msg := bus.recv(10.0)) is not None and msg.arbitration_id != 0x7FF:
            bus.send(can.Message(arbitration_id=msg.arbitration_id + ECHO_ID_OFFSET,
                                 data=msg.data, is_extended_id=False))  # fmt: skip
    finally:
        bus.shutdown()
    return 0


def hub_round_trip_us(frames: int, period_s: float = 1e-3) -> list[float]:
    codec = FrameCodec()
    with Hub() as hub:
        child = subprocess.Popen(
            [sys.executable, __file__, "--echo", hub.spec], stdout=subprocess.PIPE, text=True
        )
        bus = open_bus(hub.spec)
        try:
            assert child.stdout is not None and child.stdout.readline().strip() == "ready"
            samples = []
            next_tick = time.perf_counter()
            for _ in range(frames):
                next_tick += period_s
                msg = codec.encode("VoltageCommand", COMMAND)
                started = time.perf_counter()
                bus.send(msg)
                reply = bus.recv(1.0)
                if reply is not None:
                    samples.append((time.perf_counter() - started) * 1e6)
                while time.perf_counter() < next_tick:
                    pass
            bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))
            child.wait(10)
        finally:
            bus.shutdown()
            if child.poll() is None:
                child.kill()
    return samples


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--rtt-frames", type=int, default=2_000)
    parser.add_argument("--no-hub", action="store_true")
    parser.add_argument("--echo", metavar="SPEC", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo:
        return echo(args.echo)
    print(f"per frame, ForceMeasurement, best of 5 x {args.frames} (Python {sys.version.split()[0]})")
    for label, micros in codec_figures(args.frames):
        print(f"  {label:42s} {micros:7.2f} us")
    if not args.no_hub:
        samples = sorted(hub_round_trip_us(args.rtt_frames))
        p99 = samples[int(0.99 * (len(samples) - 1))]
        print(f"hub round trip (this process -> bus.hub -> echo process -> back), 1 kHz, "
              f"{len(samples)}/{args.rtt_frames} frames:")  # fmt: skip
        late = sum(sample > 1000.0 for sample in samples)
        print(f"  median {statistics.median(samples):7.1f} us   p99 {p99:7.1f} us   "
              f"max {samples[-1]:9.1f} us   over 1 ms: {late}")  # fmt: skip
        print(f"  (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
