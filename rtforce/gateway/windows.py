"""The gateway's supervisor: the reference profile in windows of the certified gains, each scored.

With ``[gateway] supervisor = true`` the controller runs segments it is sent (over its pipe, as
under ``rtforce hil``) instead of the profile on its own: this keeps two windows queued, so the
loop never holds between them, and scores each whole window with the tracking metrics of
``rtforce simulate``. Online tuning stays on the HIL bench.

With a gain memory (``[gateway] gain_memory``) the planner recalls: after each window it takes the
window's stiffness estimate (:func:`rtforce.adaptation.window_estimate`, as the adapter of
``rtforce hil --adapt`` does); when the running gains are not certified over an interval that
contains it (the gains file's gains are certified at the prior ``[model] k_env`` only) and a memory
entry is (:meth:`GainMemory.recall`), that entry's gains go into the next window planned
(``change_detected``, ``recalled``, then ``gains_applied`` with the window they start). It never
re-tunes: an estimate no entry covers keeps the running gains.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

from rtforce.core.config import Config
from rtforce.gain_memory import GainMemory, MemoryEntry

__all__ = ["EVENTS_KEPT", "WindowPlanner"]

EVENTS_KEPT = 60  # the status file lists the most recent recall events (a gateway runs for months)


class WindowPlanner:
    """The supervisor of a gateway: the profile in windows of the certified gains, each scored."""

    AHEAD = 2

    def __init__(
        self, config: Config, gains: tuple[float, float, float], link, memory: GainMemory | None = None
    ) -> None:
        self.config = config
        self.link = link
        self.window = round(config.reference.window * config.loop.rate_hz)
        self._use_gains(gains)
        self.tag = 0
        self.pending = 0
        self.memory = memory
        self.running: MemoryEntry | None = None  # the entry whose gains run; None: the gains file's
        self._recalled: MemoryEntry | None = None  # recalled, for the next window planned
        self.events: list[dict[str, Any]] = []
        self.summary: dict[str, Any] = {"windows": 0, "window_s": config.reference.window}
        if memory is not None:
            self.summary.update(gains=list(self.gains), events=self.events)

    def _use_gains(self, gains: tuple[float, float, float]) -> None:
        from rtforce.laws import impedance_coefficients

        self.gains = tuple(float(g) for g in gains)
        self.impedance = tuple(impedance_coefficients(*self.gains, self.config.loop.ts).tolist())

    def fill(self) -> None:
        from rtforce.protocol import Segment

        while self.pending < self.AHEAD:
            self.tag += 1
            if self._recalled is not None:
                self._apply_recalled()
            with contextlib.suppress(BrokenPipeError, OSError):
                self.link.send(Segment("run", self.gains, self.window, self.tag, impedance=self.impedance))
            self.pending += 1

    def scored(self, result: Any) -> dict[str, Any]:
        from rtforce.metrics import metrics_to_json, tracking_metrics_of
        from rtforce.protocol import SegmentResult

        if not isinstance(result, SegmentResult) or not getattr(result, "final", True):
            return self.summary  # (the gateway's node does not stream pieces)
        if result.segment.kind == "run":
            self.pending -= 1
            if len(result.force) < self.window:  # cut short by the stop: not comparable
                self.summary = {**self.summary, "partial_samples": len(result.force)}
                return self.summary
            config = self.config
            metrics = tracking_metrics_of(result.force, result.reference, result.mode, config.loop.ts, config)
            last = metrics_to_json({key: value[0] for key, value in metrics.items()})
            worst = self.summary.get("worst_fitness")
            self.summary = {
                **self.summary,
                "windows": self.summary["windows"] + 1,
                "last": last,
                "worst_fitness": last["fitness"] if worst is None else max(worst, last["fitness"] or 0.0),
                "missed_measurements": self.summary.get("missed_measurements", 0)
                + int((~result.fresh.astype(bool)).sum()),
            }
            if self.memory is not None:
                self._recall_for(result)
            self.fill()
        return self.summary

    def _recall_for(self, result: Any) -> None:
        """Recall the memory's gains for the window's estimate if the running ones do not cover it."""
        from rtforce.adaptation import window_estimate

        k_estimate, _ = window_estimate(result.k_estimate, result.force)
        if not math.isfinite(k_estimate) or (self.running is not None and self.running.covers(k_estimate)):
            return
        entry = self.memory.recall(k_estimate) if self.memory is not None else None
        if entry is None or entry == self._recalled:
            return
        t = (result.start_sample + len(result.force)) * self.config.loop.ts
        base = {"t": t, "window": result.segment.tag, "k_estimate": k_estimate}
        interval = None if self.running is None else [self.running.k_lo, self.running.k_hi]
        self.events.append({**base, "kind": "change_detected", "reason": "estimate_outside_interval",
                            "interval": interval})  # fmt: skip
        self.events.append({**base, "kind": "recalled", "gains": list(entry.gains),
                            "interval": [entry.k_lo, entry.k_hi], "k_tuned": entry.k_tuned})  # fmt: skip
        self._recalled = entry
        del self.events[:-EVENTS_KEPT]

    def _apply_recalled(self) -> None:
        """The recalled entry's gains from the window about to be planned (``self.tag``) on."""
        entry, self._recalled = self._recalled, None
        assert entry is not None
        self.running = entry
        self._use_gains(entry.gains)
        self.events.append({"window": self.tag, "kind": "gains_applied", "gains": list(self.gains),
                            "interval": [entry.k_lo, entry.k_hi]})  # fmt: skip
        del self.events[:-EVENTS_KEPT]
        self.summary = {**self.summary, "gains": list(self.gains)}
