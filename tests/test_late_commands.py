"""Late commands cost prediction accuracy, not the cycle (in-process, deterministic).

The controller node runs cycle by cycle against the drive firmware (``firmware_model``) with no
bus in between: each command is handed to the drive before its tick (on time) or after it (late:
the drive latches it at the next tick, unless a newer one came). The law then acts on every
reading, predicting from what the drive applied; holding 0 V for every cycle whose reading
shows a late command (the policy this replaces) is run beside it as the negative control.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from bus.transport import open_bus
from firmware_model.node import build_firmware
from rtforce.controller_node import ControllerNode
from rtforce.core.config import Config
from rtforce.laws import MODE_SAFE
from rtforce.metrics import tracking_metrics_of
from rtforce.protocol import Segment
from rtforce.safety_monitor import Stopped

SAMPLES = 2000  # one reference window: the 10 N step, the 5 N step and the return to 0 N
_channels = itertools.count()


@dataclass
class Frame:
    """What FrameReceiver.accept returns, as far as the controller reads it."""

    signals: dict[str, Any]
    name: str = "ForceMeasurement"


@dataclass
class Run:
    fitness: float
    zero_volt_share: float  # cycles the controller held 0 V (mode safe)
    beyond_band: float  # N beyond the band after entry, at worst
    late_commands: int
    late_applied: int
    fault: str


def _hold_on_every_late_command(node: ControllerNode) -> None:
    """The negative control: a cycle whose reading shows a late command holds 0 V."""
    cycle = node.loop.cycle

    def holding(force: float, position: float, fresh: bool, in_flight: float | None, _pending: float | None):
        if in_flight is not None:
            return node.loop.hold_fresh(force, position)
        return cycle(force, position, fresh)

    node.loop.cycle = holding


def run_with_late_commands(late: Callable[[int], bool], *, hold_on_late: bool = False) -> Run:
    """One window with the command of cycle k delivered after the drive's tick where ``late(k)``."""
    config = Config()
    bus = open_bus(f"virtual:late-commands-{next(_channels)}")
    try:
        node = ControllerNode(config, bus, None, mode="realtime", gains=config.gains.initial)
        if hold_on_late:
            _hold_on_every_late_command(node)
        node.loop.begin(Segment("run", node.loop.gains, SAMPLES, 0))
        drive = build_firmware(config)
        measurement, fault = drive.measure(), "none"
        for k in range(SAMPLES):
            frame = Frame(
                {
                    "force": measurement.force,
                    "position": measurement.position,
                    "applied_command_counter": measurement.applied_counter % 16,
                }
            )
            try:
                node.cycle(frame)
            except Stopped as stop:
                fault = stop.fault
                break
            command = (node.loop.last_command, node.io.last_counter)
            if not late(k):
                drive.command(*command)
            measurement = drive.tick()
            if late(k):
                drive.command(*command)
        result = node.loop.finish()
    finally:
        bus.shutdown()
    metrics = tracking_metrics_of(result.force, result.reference, result.mode, config.loop.ts, config)
    return Run(
        fitness=float(metrics["fitness"][0]),
        zero_volt_share=float(np.mean(result.mode == MODE_SAFE)),
        beyond_band=float(metrics["max_excursion_beyond_band_after_entry"][0]),
        late_commands=node.monitor.late_commands,
        late_applied=node.monitor.late_applied,
        fault=fault,
    )


@pytest.fixture(scope="module")
def on_time() -> Run:
    run = run_with_late_commands(lambda k: False)
    assert run.late_commands == 0 and run.zero_volt_share == 0.0 and run.fault == "none"
    return run


_random_late = np.random.default_rng(1).random(SAMPLES) < 0.3

# pattern -> (when a command is late, the fitness bound against the on-time run)
PATTERNS = {
    # a slow bus: every command reaches the drive after its tick (a second sample of delay)
    "every command a tick late": (lambda k: True, 1.4),
    # jitter: every other command late; the next one, on time, replaces it, so the drive applies
    # [firmware] missing_command (0 V) over every other interval: half its intervals are lost
    "every other command late": (lambda k: k % 2 == 0, 2.0),
    "30 % of the commands late (seeded)": (lambda k: bool(_random_late[k]), 1.1),
}


@pytest.mark.parametrize("pattern", PATTERNS)
def test_a_late_command_costs_accuracy_not_the_cycle(pattern, on_time):
    late, bound = PATTERNS[pattern]
    run = run_with_late_commands(late)
    assert run.fault == "none"
    assert run.late_commands > 0
    assert run.zero_volt_share == 0.0  # the law acted on every reading
    assert run.beyond_band == 0.0  # the hybrid layer kept the band
    assert run.fitness <= bound * on_time.fitness, (run.fitness, on_time.fitness)


@pytest.mark.slow
@pytest.mark.parametrize("pattern", PATTERNS)
def test_holding_0_v_on_a_late_command_loses_far_more(pattern, on_time):
    late, _ = PATTERNS[pattern]
    acting = run_with_late_commands(late)
    holding = run_with_late_commands(late, hold_on_late=True)
    assert holding.zero_volt_share > 0.1  # 21-63 % of the cycles at 0 V
    assert holding.fitness > acting.fitness
    if pattern != "30 % of the commands late (seeded)":
        assert holding.zero_volt_share > 0.4 and holding.fitness > 2.0 * on_time.fitness


def test_a_slow_bus_latches_every_command_of_ours_late():
    run = run_with_late_commands(lambda k: True)
    assert run.late_applied == run.late_commands > 0  # each one a command of ours, latched late
    jitter = run_with_late_commands(lambda k: k % 2 == 0)
    assert jitter.late_applied == 0 < jitter.late_commands  # each one replaced before its tick
