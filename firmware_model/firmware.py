"""Drive firmware around the physics: command latch, limits, watchdog, arming, force sensor.

Pure logic, no I/O: the node (``firmware_model.node``) feeds it decoded commands and ticks it
at the drive's sample rate; the offline simulator uses the same arithmetic (``drive_voltage``,
``quantize``), so a lockstep run reproduces the simulation sample by sample.

One tick ends the interval [k, k+1]: the physics advances under the voltage applied over it,
then the newest valid command is latched for the next interval, then sample k+1 is measured.

The drive protects itself, as a servo drive does, whoever sends the commands: it follows the
controller's ControllerStatus (its voltage ceiling when it arms, 0 V latched while it is not
running) and has its own force limit (docs/safety.md, "The drive protects itself").

The environment's stiffness follows ``k_env_schedule`` (times in s) on the schedule's clock: the
firmware's own samples, or, after :meth:`DriveFirmware.hold_profile_clock`, the run's profile
time as :meth:`DriveFirmware.follow_profile` reports it (the experimenter swapping the object
between trials, unknown to the controller).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from rtforce.core.drive import drive_voltage, quantize
from rtforce.core.physics import DiscretePlant, plant_step

__all__ = ["DriveFirmware", "DriveState", "Measurement"]


class DriveState(enum.IntEnum):
    """Values of PlantStatus.state in the DBC."""

    INIT = 0
    RUNNING = 1
    WATCHDOG_FAULT = 2
    STOPPED = 3
    DISARMED = 4  # the controller reported a state other than running: 0 V until it arms again
    FORCE_FAULT = 5  # the drive's own force limit: 0 V until the controller arms again


_ZERO_VOLT_STATES = (
    DriveState.WATCHDOG_FAULT,
    DriveState.STOPPED,
    DriveState.DISARMED,
    DriveState.FORCE_FAULT,
)
_REFUSAL_REASONS = {
    DriveState.WATCHDOG_FAULT: "watchdog_fault",
    DriveState.STOPPED: "stopped",
    DriveState.DISARMED: "disarmed",
    DriveState.FORCE_FAULT: "force_fault",
}
ARMED_STATUS = "running"  # the ControllerStatus state that arms the drive


@dataclass(frozen=True, slots=True)
class Measurement:
    force: float  # N, as the sensor reports it
    position: float  # rad, as the encoder reports it
    applied_counter: int  # counter of the command latched at this tick (-1: none yet)


class DriveFirmware:
    """The drive node's behaviour, one tick per sample.

    Safe mode (moteus-like): when no valid command arrived for ``watchdog_periods`` ticks the
    output drops to 0 V and stays there (latched ``WATCHDOG_FAULT``) until the node restarts.

    A single tick without a new command (lost, corrupted or late) applies ``missing_command``:
    ``"zero"``, 0 V for that interval (in this plant 0 V holds the force where it is, as the
    controller's own blind cycle does), or ``"hold"``, the last command again (a zero-order
    hold: fine for a smooth command, but a lost bang-bang reversal then keeps pushing).

    Arming (:meth:`controller_status`): a ControllerStatus ``running`` after any other state (or
    the first one) arms the drive with the ceiling it declares, so commands are clipped to
    min(``voltage_limit``, ceiling); any other state latches 0 V (``DISARMED``) until the next
    arm, and a command that arrives meanwhile is refused and counted. Before the first status
    the drive applies commands within its own rating. ``force_limit`` (N, ``inf``: none): a
    force beyond it cuts to 0 V at that tick (``FORCE_FAULT``), latched until the next arm.
    """

    def __init__(
        self,
        plant: DiscretePlant,
        *,
        k_env: float,
        k_env_schedule: tuple[tuple[float, float], ...] = (),
        voltage_limit: float,
        slew_per_tick: float,
        command_resolution: float = 0.0,
        watchdog_periods: int,
        missing_command: str = "zero",
        force_resolution: float = 0.0,
        position_resolution: float = 0.0,
        force_noise_std: float = 0.0,
        seed: int = 0,
        force_limit: float = float("inf"),
    ) -> None:
        self._ad, self._bd = plant.ad, plant.bd
        self._k_env = k_env
        self._schedule = tuple((round(t / plant.ts), k) for t, k in k_env_schedule)
        self._profile: tuple[int, int, int] | None = None  # (firmware sample, profile sample, end)
        self.k_env_changes: list[list[float]] = []  # [firmware sample, schedule sample, k_env (N/rad)]
        self._limit, self._slew, self._command_res = voltage_limit, slew_per_tick, command_resolution
        self._watchdog_periods = watchdog_periods
        if missing_command not in ("zero", "hold"):
            raise ValueError(f"missing_command must be 'zero' or 'hold', got {missing_command!r}")
        self._zero_when_missing = missing_command == "zero"
        self._force_res, self._pos_res = force_resolution, position_resolution
        self._noise_std = force_noise_std
        self._rng = np.random.default_rng(seed)
        self.x = np.zeros(3)
        self.applied = 0.0
        self.sample = 0
        self.state = DriveState.INIT
        self._pending: tuple[float, int] | None = None
        self._latched_counter = -1
        self._ticks_without_command = 0
        self.last_command_sample = -1  # sample whose interval the last valid command started
        self.watchdog_trip_sample = -1  # sample from which the watchdog forced 0 V
        self._force_limit = force_limit
        self._ceiling = voltage_limit  # V: the rating, lowered by the controller's declared ceiling
        self._armed = False
        self.refused: dict[str, int] = {}  # valid commands not applied, by the drive state that refused them
        self.disarm_sample = -1  # sample at which the last non-running ControllerStatus arrived
        self.force_trip_sample = -1  # sample whose force passed force_limit
        self.zero_sample = -1  # first tick that applied 0 V after the last latch

    @property
    def voltage_ceiling(self) -> float:
        """The limit commands are clipped to now (V)."""
        return self._ceiling

    def controller_status(self, state: str, voltage_ceiling: float) -> None:
        """A valid ControllerStatus arrived: arm with its ceiling (V), or latch 0 V."""
        if self.state == DriveState.STOPPED:
            return
        if state != ARMED_STATUS:
            if self._armed or self.disarm_sample < 0:  # the controller left running: the cause
                self.disarm_sample = self.sample
            self._armed = False
            if self.state not in _ZERO_VOLT_STATES:  # a drive already at 0 V stays in its latch
                self._latch_zero(DriveState.DISARMED)
            return
        if self._armed:  # a heartbeat of the armed controller: the ceiling only goes down
            self._ceiling = min(self._ceiling, voltage_ceiling)
            return
        self._armed = True
        self._ceiling = min(self._limit, voltage_ceiling)
        if self.state in (DriveState.DISARMED, DriveState.FORCE_FAULT):  # the latch ends: a fresh record
            self.state = DriveState.INIT
            self._ticks_without_command = 0
            self.disarm_sample = self.force_trip_sample = self.zero_sample = -1

    def protection_report(self) -> dict:
        """The drive's own protection: ceiling, arming, force limit, refused commands, and the
        periods from the latch's cause (status or force sample) to the first 0 V tick."""

        def periods(cause: int) -> int | None:  # 0: the drive was at 0 V already
            return max(0, self.zero_sample - cause) if cause >= 0 and self.zero_sample >= 0 else None

        return {
            "voltage_ceiling": self._ceiling,
            "armed": self._armed,
            "force_limit": self._force_limit if np.isfinite(self._force_limit) else None,
            "refused": dict(self.refused),
            "disarm_sample": self.disarm_sample,
            "force_trip_sample": self.force_trip_sample,
            "zero_sample": self.zero_sample,
            "periods_to_zero_after_disarm": periods(self.disarm_sample),
            "periods_to_zero_after_force_limit": periods(self.force_trip_sample),
        }

    @property
    def watchdog_tripped(self) -> bool:
        return self.state == DriveState.WATCHDOG_FAULT

    def watchdog_report(self) -> dict:
        """When the watchdog tripped: periods from the last valid command to 0 V (excused
        ticks, the node's own overruns, included)."""
        tripped = self.watchdog_trip_sample >= 0
        return {
            "tripped": tripped,
            "watchdog_periods": self._watchdog_periods,
            "last_command_sample": self.last_command_sample,
            "trip_sample": self.watchdog_trip_sample,
            "periods_to_zero": self.watchdog_trip_sample - self.last_command_sample if tripped else None,
        }

    def hold_profile_clock(self) -> None:
        """Put the schedule on the run's profile clock, held at 0 until :meth:`follow_profile`."""
        self._profile = (self.sample, 0, 0)

    def follow_profile(self, profile_sample: int, end_sample: int) -> None:
        """The run's profile is at ``profile_sample`` now and runs one sample per tick up to
        ``end_sample``, where the schedule's clock stops (the rest between windows). The clock
        never goes back: a report that arrives late moves it forward only."""
        start = max(profile_sample, self.schedule_sample()) if self._profile is not None else profile_sample
        self._profile = (self.sample, start, max(start, end_sample))

    def schedule_sample(self) -> int:
        """The sample of the schedule's clock now: the firmware's own, or the run's profile."""
        if self._profile is None:
            return self.sample
        anchor, start, end = self._profile
        return min(start + self.sample - anchor, end)

    def k_env_now(self) -> float:
        """Environment stiffness (N/rad) at the schedule's clock now (schedule times in samples)."""
        k = self._k_env
        now = self.schedule_sample()
        for start, value in self._schedule:
            if now >= start:
                k = value
        return k

    def command(self, voltage: float, counter: int) -> None:
        """A valid (E2E-checked) command arrived; it is latched at the next tick."""
        self._pending = (voltage, counter)

    def measure(self) -> Measurement:
        """The sensor reading of the current sample."""
        force = self.k_env_now() * self.x[0]
        if self._noise_std > 0.0:
            force += self._rng.normal(0.0, self._noise_std)
        return Measurement(
            force=quantize(force, self._force_res),
            position=quantize(float(self.x[0]), self._pos_res),
            applied_counter=self._latched_counter,
        )

    def tick(self, *, excused: bool = False) -> Measurement:
        """Advance one sample: physics under the applied voltage, latch, watchdog, measure.

        ``excused``: the node itself overran (a CPU stall), so a missing command on this tick
        says nothing about the controller and does not count toward the watchdog.
        """
        plant_step(self._ad, self._bd, self.x, self.applied)
        self.sample += 1
        k_env = self.k_env_now()
        if self._schedule and (self.k_env_changes[-1][2] if self.k_env_changes else self._k_env) != k_env:
            self.k_env_changes.append([self.sample, self.schedule_sample(), k_env])
        if abs(k_env * self.x[0]) > self._force_limit and self.state not in _ZERO_VOLT_STATES:
            self._latch_zero(DriveState.FORCE_FAULT)
            self.force_trip_sample = self.sample
        self._latch(excused)
        return self.measure()

    def stop(self) -> None:
        self.applied = 0.0
        self.state = DriveState.STOPPED

    def _latch_zero(self, state: DriveState) -> None:
        """Enter a 0 V state; the next tick applies 0 V (``zero_sample``)."""
        self.state = state
        self.zero_sample = -1

    def _latch(self, excused: bool) -> None:
        """Latch the newest valid command that arrived since the last tick, however late.

        A command that came after its own tick is applied from this one (a newer one that came
        meanwhile replaces it); the drive does not judge age. Discarding commands older than a
        period would turn a bus slower than one period into 0 V at every tick and a watchdog
        trip, while a late command is the controller's own, within every limit, and the next
        sample's ``applied_counter`` reports it, so the controller predicts from it (a late
        bang-bang is one sample of it: the "auto" magnitude moves the force half the band)."""
        if self.state in _ZERO_VOLT_STATES:
            if self.zero_sample < 0:
                self.zero_sample = self.sample
            self.applied = 0.0
            if self._pending is not None:
                reason = _REFUSAL_REASONS[self.state]
                self.refused[reason] = self.refused.get(reason, 0) + 1
                self._pending = None
            return
        if self._pending is None:
            self._ticks_without_command += 0 if excused else 1
            if self.state == DriveState.RUNNING and self._ticks_without_command >= self._watchdog_periods:
                self.state = DriveState.WATCHDOG_FAULT
                self.applied = 0.0
                self.watchdog_trip_sample = self.zero_sample = self.sample
            elif self._zero_when_missing and self.state == DriveState.RUNNING:
                self.applied = drive_voltage(0.0, self.applied, self._ceiling, self._slew)
            return
        voltage, counter = self._pending
        self._pending = None
        self._ticks_without_command = 0
        self.state = DriveState.RUNNING
        self.applied = drive_voltage(
            quantize(voltage, self._command_res), self.applied, self._ceiling, self._slew
        )
        self._latched_counter = counter
        self.last_command_sample = self.sample
