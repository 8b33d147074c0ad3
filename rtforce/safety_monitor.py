"""The controller's safety monitor: what it measured and commanded in, a verdict out.

Pure (no bus, no clock, no I/O), so the live loop (real time and lockstep) and the offline
simulator run the very same checks and trip at the same cycle. Fed once per cycle, before the
law runs, :meth:`SafetyMonitor.check` returns ``None`` (go on) or the :class:`Fault` that stops
the run; after the command is sent, :meth:`SafetyMonitor.commanded` records it.

The checks, in the order they run (docs/safety.md):

- ``sensor_fault``: a reading that is not finite, beyond ``[safety] force_limit``, or stuck while
  the commands the drive latched should have moved it (``stuck_cycles``, ``stuck_motion``);
- ``band_excursion``: once the force entered the band for a reference value, an error beyond
  band + ``[safety] band_excursion`` (a following-error limit; :func:`band_excursion_step`, which
  the tracking metrics use too);
- ``force_timeout``: no fresh force frame for ``[runtime] force_timeout_periods`` cycles;
- ``comm_quality``: fewer than ``comm_quality_min`` of the last ``comm_quality_window`` cycles had
  a fresh frame;
- ``plant_watchdog``: the drive reported its command watchdog tripped.

A fresh reading that shows the last command was not latched in time is no fault either. The
monitor keeps the voltages it was told were sent, by E2E counter, and works out from the frame's
``applied_command_counter`` what the drive applies over the interval that starts at this reading:
a command it latched late (the drive latches the newest valid command at each tick, however
late it came), or, when nothing new was latched, ``[firmware] missing_command`` (0 V, or the
voltage before held). Where that differs from the last command (:attr:`SafetyMonitor.late`),
the law runs on :attr:`SafetyMonitor.applied_voltage` instead of its own record
(:func:`rtforce.laws.correct_in_flight`): a late command costs prediction accuracy, not the cycle.
While the last command is not latched (:attr:`SafetyMonitor.pending`) the hybrid layer also
allows for it acting a sample late (:func:`rtforce.laws.expect_pending`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtforce.core.config import Config
from rtforce.core.jit import njit

__all__ = [
    "FAULTS",
    "Fault",
    "SafetyMonitor",
    "Stopped",
    "band_excursion_step",
    "max_excursion_after_entry",
]

# every way a controller run ends: "none" (planned end), the monitor's trips, and the process's
FAULTS = (
    "none", "force_timeout", "comm_quality", "sensor_fault", "band_excursion", "plant_watchdog",
    "supervisor_lost", "user_stop", "bus_error",
)  # fmt: skip
_COUNTERS = 16  # the E2E profile-2 command counter's values (bus/rtforce.dbc)


@dataclass(frozen=True)
class Fault:
    """Why a run stops. ``holds_reading``: the cycle's reading is finite and is recorded (with
    0 V, mode safe) before the safe state; otherwise that cycle is not recorded."""

    name: str
    reason: str
    holds_reading: bool = False


class Stopped(Exception):
    """Raised by the controller's parts to end the run with a named fault (see :data:`FAULTS`)."""

    def __init__(self, fault: str, reason: str, *, holds_reading: bool = False) -> None:
        super().__init__(reason)
        self.fault = fault
        self.reason = reason
        self.holds_reading = holds_reading

    @classmethod
    def of(cls, fault: Fault) -> Stopped:
        return cls(fault.name, fault.reason, holds_reading=fault.holds_reading)


@njit
def band_excursion_step(watch: np.ndarray, reference: float, abs_error: float, band: float) -> float:
    """How far beyond the band (N) the force error is, once it had entered it for this reference.

    ``watch`` = [the reference value followed, 1.0 once the error entered the band for it],
    updated in place; start it as [nan, 0]. 0 before the error entered the band (or whenever it
    is within it); infinity for a non-finite error after entry.
    """
    if reference != watch[0]:
        watch[0], watch[1] = reference, 0.0
    if abs_error <= band:
        watch[1] = 1.0
    if watch[1] == 0.0:
        return 0.0
    if not math.isfinite(abs_error):
        return math.inf
    return max(abs_error - band, 0.0)


@njit
def _excursions(abs_error: np.ndarray, reference: np.ndarray, band: float, out: np.ndarray) -> None:
    watch = np.empty(2)
    for row in range(abs_error.shape[0]):
        watch[0], watch[1] = math.nan, 0.0
        for k in range(abs_error.shape[1]):
            out[row, k] = band_excursion_step(watch, reference[k], abs_error[row, k], band)


def excursions_after_entry(abs_error: np.ndarray, reference: np.ndarray, band: float) -> np.ndarray:
    """Per sample of ``abs_error`` (particles x samples): :func:`band_excursion_step` (N)."""
    abs_error = np.atleast_2d(np.asarray(abs_error, dtype=float))
    out = np.zeros(abs_error.shape)
    _excursions(abs_error, np.asarray(reference, dtype=float), float(band), out)
    return out


def max_excursion_after_entry(abs_error: np.ndarray, reference: np.ndarray, band: float) -> np.ndarray:
    """Per row of ``abs_error`` (particles x samples): the largest :func:`band_excursion_step` (N)."""
    return np.max(excursions_after_entry(abs_error, reference, band), axis=1, initial=0.0)


class SafetyMonitor:
    """The per-cycle checks of one controller run (see the module's docstring)."""

    def __init__(self, config: Config, *, force_per_volt: float, command_step: float) -> None:
        """``force_per_volt``: the least force change per sample under 1 V (N/V), at the softest
        spring the controller allows for (the stuck-sensor check must not trip on a soft one);
        ``command_step``: the voltage command's resolution on the wire (V)."""
        safety = config.safety
        self._force_limit = safety.force_limit
        self._stuck_cycles, self._stuck_motion = safety.stuck_cycles, safety.stuck_motion
        self._band, self._band_limit = config.hybrid.band, safety.band_excursion
        self._timeout_cycles = config.runtime.force_timeout_periods
        self._rate_hz = config.loop.rate_hz
        self._quality_min = safety.comm_quality_min
        self._quality_max_misses = math.floor(
            safety.comm_quality_window * (1.0 - safety.comm_quality_min) + 1e-9
        )
        self._quality_ring = bytearray(safety.comm_quality_window)
        self._force_per_volt = force_per_volt
        self._step = command_step
        self._drive_zero_when_missing = config.firmware.missing_command == "zero"
        self._watch = np.array([math.nan, 0.0])
        band_excursion_step(self._watch, 0.0, 0.0, 1.0)  # compile now, not in the first cycle
        self._sent = [0.0] * _COUNTERS  # V: the command sent with each E2E counter
        self.late_commands = 0  # fresh frames that showed the drive applied other than our last command
        self.late_applied = 0  # of them: a command of ours latched late (not a missing-command tick)
        self.reset()

    def reset(self) -> None:
        """Forget the run's history (a new run); ``late_commands`` keeps counting."""
        self.misses = 0  # cycles in a row without a fresh frame
        self.quality_misses = 0  # cycles without a fresh frame in the quality window
        self._quality_ring[:] = bytes(len(self._quality_ring))
        self._quality_at = 0
        self._last_reading = math.nan
        self.stuck_run = 0
        self._stuck_push = 0.0
        self._watch[:] = (math.nan, 0.0)
        self._commanded_any = False
        self._u_last = 0.0  # the last command sent (V)
        self._seen_counter = -1  # applied_command_counter of the last fresh frame
        self._prev_fresh = False  # the previous cycle had a fresh frame (its applied voltage is known)
        self.applied_voltage = 0.0  # V the drive applies over the interval from this cycle's reading
        self.late = False  # this cycle's reading showed the drive applying other than our last command
        self.pending = False  # this cycle's reading showed our last command not latched (yet)

    def check(
        self,
        fresh: bool,
        force: float,
        position: float,
        reference: float,
        latched: bool,
        *,
        applied_counter: int = -1,
        excused: bool = False,
        plant_watchdog: bool = False,
    ) -> Fault | None:
        """One cycle, before the law runs: ``None`` to go on, or the fault that stops the run.

        ``force`` (N) and ``position`` (rad) are the fresh reading (ignored when not ``fresh``);
        ``reference``: the force reference of this cycle (N); ``latched``: the reading's frame
        shows the last command applied at this tick; ``applied_counter``: the frame's
        ``applied_command_counter`` (-1: not known, then a command not latched counts as missed);
        ``excused``: this process itself overran, so a missing frame says nothing about the
        plant; ``plant_watchdog``: the drive reported its watchdog tripped.
        """
        self.late = self.pending = False
        if fresh:
            self.misses = 0
            fault = self._check_reading(force, position) or self._check_band(force, reference)
            if fault is not None:
                return fault
            self._track_applied(latched, applied_counter)
        else:
            self.misses += 0 if excused else 1
            if self.misses >= self._timeout_cycles:
                return Fault(
                    "force_timeout",
                    f"no valid force frame for {self.misses} cycles "
                    f"({1e3 * self.misses / self._rate_hz:g} ms)",
                )
            self.applied_voltage = self._u_last  # not known: as the law assumes it
        self._prev_fresh = fresh
        fault = self._track_quality(not fresh and not excused)
        if fault is None and plant_watchdog:
            fault = Fault("plant_watchdog", "the drive reported its command watchdog tripped")
        return fault

    @property
    def last_command(self) -> float:
        """The last command sent (V)."""
        return self._u_last

    def commanded(self, voltage: float, counter: int = -1) -> None:
        """The command this cycle sent (V, as the law returned it) and its E2E counter (-1: not
        known; then a late command cannot be told from a missed one)."""
        self._u_last = voltage
        if counter >= 0:
            self._sent[counter % _COUNTERS] = voltage
        self._commanded_any = True

    def _check_reading(self, force: float, position: float) -> Fault | None:
        """Sensor plausibility: finite, within the force limit, not stuck while pushed."""
        if not (math.isfinite(force) and math.isfinite(position)):
            return Fault("sensor_fault", f"non-finite reading: force {force!r} N, position {position!r} rad")
        if abs(force) > self._force_limit:
            return Fault(
                "sensor_fault",
                f"force reading {force:g} N beyond the +-{self._force_limit:g} N limit "
                "([safety] force_limit)",
                holds_reading=True,
            )
        if force == self._last_reading:
            # what the drive applied over the interval that ends at this reading (known from the
            # last frame, if the last cycle had one); count the readings it should have moved,
            # as the wire carried it (0 V stays put)
            step = self._step
            push = abs(round(self.applied_voltage / step)) * step * self._force_per_volt
            if push > 0.0 and self._prev_fresh:
                self.stuck_run += 1
                self._stuck_push += push
            if self.stuck_run >= self._stuck_cycles and self._stuck_push >= self._stuck_motion:
                return Fault(
                    "sensor_fault",
                    f"force reading stuck at {force:g} N for {self.stuck_run} cycles while the commands "
                    f"should have moved it {self._stuck_push:.3g} N "
                    "(a frozen sensor, or a drive that does not act)",
                    holds_reading=True,
                )
        else:
            self.stuck_run, self._stuck_push = 0, 0.0
        self._last_reading = force
        return None

    def _check_band(self, force: float, reference: float) -> Fault | None:
        """Following error: once in the band for this reference, within band + band_excursion."""
        excursion = band_excursion_step(self._watch, reference, abs(reference - force), self._band)
        if self._band_limit > 0.0 and excursion > self._band_limit:
            return Fault(
                "band_excursion",
                f"force error {reference - force:+.4g} N beyond the +-{self._band:g} N band by more than "
                f"{self._band_limit:g} N ([safety] band_excursion) after it had entered it",
                holds_reading=True,
            )
        return None

    def _track_applied(self, latched: bool, applied_counter: int) -> None:
        """What the drive applies over the interval from this reading (:attr:`applied_voltage`),
        and whether that is other than our last command (:attr:`late`, counted)."""
        newly_latched = applied_counter >= 0 and applied_counter != self._seen_counter
        if applied_counter >= 0:
            self._seen_counter = applied_counter
        if not self._commanded_any or latched:
            self.applied_voltage = self._u_last
            return
        self.pending = True
        if newly_latched:  # a command of ours the drive latched at this tick, late
            applied = self._sent[applied_counter % _COUNTERS]
        elif self._drive_zero_when_missing:  # nothing new latched: the drive's policy
            applied = 0.0
        else:
            applied = self.applied_voltage  # "hold": the voltage before, again
        self.applied_voltage = applied
        step = self._step
        if round(applied / step) != round(self._u_last / step):  # else the drive did the same
            self.late = True
            self.late_commands += 1
            self.late_applied += int(newly_latched)

    def _track_quality(self, missed: bool) -> Fault | None:
        """libfranka-like communication quality: fresh frames over the last window cycles."""
        ring, at = self._quality_ring, self._quality_at
        self.quality_misses += int(missed) - ring[at]
        ring[at] = int(missed)
        self._quality_at = (at + 1) % len(ring)
        if self.quality_misses > self._quality_max_misses:
            window = len(ring)
            return Fault(
                "comm_quality",
                f"communication quality {1 - self.quality_misses / window:.2f} over the last "
                f"{window} cycles (< [safety] comm_quality_min {self._quality_min:g})",
            )
        return None
