"""The Python work of one lockstep cycle, both nodes in one process: the ceiling of lockstep.

    .venv/bin/python benchmarks/bench_lockstep_work.py [--cycles 20000] [--repeat 3]

A script, not a test: it prints figures. The controller (rtforce.controller_node.ControllerNode)
and the plant emulator (firmware_model.node.PlantNode) each get their own end of a private local
bus (bus.local) in this one process, and take turns as in ``rtforce hil --mode lockstep``: the
controller reads the force frame that answers its last command, runs its cycle (safety monitor,
law, command out) and what follows it (segments, heartbeat); the plant reads the command, ticks
and publishes. Nothing waits: no process is woken, no CPU is crossed, so the figure is the work
of the nodes alone (their codec, law, monitor, tick and the socket calls), the most cycles per
second any placement of the two processes can reach. The paper's online PSO over the local bus
ran 940,000 cycles (docs/hil.md); the last line says what this ceiling gives for it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bus.local import LocalBus, PrivateBus
from firmware_model.node import PlantNode
from rtforce.controller_node import ControllerNode
from rtforce.core.config import Config

PSO_CYCLES = 940_000  # the paper's 24 x 20 online over the local bus (docs/hil.md, 2026-12-23)


def measure(cycles: int) -> tuple[float, float]:
    """(controller, plant) microseconds of work per cycle over ``cycles`` lockstep cycles."""
    config = Config()
    with PrivateBus() as private:
        plant_bus, controller_bus = LocalBus(str(private.path)), LocalBus(str(private.path))
        try:
            plant = PlantNode(config, plant_bus, mode="lockstep")
            node = ControllerNode(
                config, controller_bus, None, mode="lockstep", gains=config.gains.initial,
                duration=cycles / config.loop.rate_hz + 1.0,
            )  # fmt: skip
            node.next_segment(wait=True)
            plant._publish(plant.firmware.measure())
            controller_ns = plant_ns = 0
            for _ in range(cycles):
                start = time.perf_counter_ns()
                _controller_turn(node)
                middle = time.perf_counter_ns()
                _plant_turn(plant)
                controller_ns += middle - start
                plant_ns += time.perf_counter_ns() - middle
        finally:
            plant_bus.shutdown()
            controller_bus.shutdown()
    return controller_ns / cycles / 1e3, plant_ns / cycles / 1e3


def _controller_turn(node: ControllerNode) -> None:
    io = node.io
    frame = None
    while frame is None:  # as drivers._await_answer: stash, check, take the newest force frame
        io.stash(io.bus.recv(timeout=1.0))
        frame = io.take_newest_measurement()
    node.cycle(frame)
    node.after_cycle(wait=True)


def _plant_turn(plant: PlantNode) -> None:
    while not plant._accept(plant.bus.recv(timeout=1.0)):  # as PlantNode._run_lockstep
        pass
    plant._publish(plant.firmware.tick())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=20_000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    measure(1000)  # warm: the first cycles load code and fill the caches
    rounds = [measure(args.cycles) for _ in range(args.repeat)]
    for i, (controller, plant) in enumerate(rounds, 1):
        print(f"round {i}: controller {controller:.1f} us, plant {plant:.1f} us, "
              f"both {controller + plant:.1f} us per cycle")  # fmt: skip
    controller, plant = min(rounds, key=sum)
    ceiling = 1e6 / (controller + plant)
    print(f"best round: {controller + plant:.1f} us of work per cycle -> at most {ceiling:,.0f} cycles/s")
    print(f"the paper's online PSO ({PSO_CYCLES:,} cycles) at that ceiling: {PSO_CYCLES / ceiling:.0f} s "
          f"(goal 60 s: {PSO_CYCLES / 60:,.0f} cycles/s, {60e6 / PSO_CYCLES:.0f} us per cycle)")  # fmt: skip


if __name__ == "__main__":
    main()
