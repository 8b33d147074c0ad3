"""The gateway's supervisor: the reference profile in windows of the certified gains, each scored.

With ``[gateway] supervisor = true`` the controller runs segments it is sent (over its pipe, as
under ``rtforce hil``) instead of the profile on its own: this keeps two windows queued, so the
loop never holds between them, and scores each whole window with the tracking metrics of
``rtforce simulate``. The online PSO of the paper stays on the HIL bench.

With a gain memory (``[gateway] gain_memory``) the planner recalls: after each window it takes the
window's stiffness estimate (:func:`rtforce.adaptation.window_estimate`, as the adapter of
``rtforce hil --adapt`` does); when the running gains are not certified over an interval that
contains it (the gains file's gains: the interval certified around the prior ``[model] k_env`` at
start, ``certified``) and a memory
entry is (:meth:`GainMemory.recall`), that entry's gains go into the next window planned
(``change_detected``, ``recalled``, then ``gains_applied`` with the window they start). When no
entry covers it, it re-tunes as ``rtforce hil --adapt`` does (:meth:`Adapter.retune_for`: the
model-based PSO at the estimate, the interval certificate around it), on a worker thread so the
service keeps reading the controller and the bus meanwhile: ``retuned`` (the new entry is
remembered in the memory it holds; the file is not rewritten) or ``retune_refused`` (the running
gains stay, the hybrid layer holding the band), then ``gains_applied`` from the next window planned
once it is done. No online refinement here: with two windows queued, a window's fitness belongs to
gains chosen two windows before, which the refining swarm does not model.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
from collections.abc import Callable
from typing import Any

from rtforce.core.config import Config
from rtforce.gain_memory import GainMemory, MemoryEntry

__all__ = ["EVENTS_KEPT", "WindowPlanner", "in_thread"]

EVENTS_KEPT = 60  # the status file lists the most recent recall events (a gateway runs for months)


def in_thread(work: Callable[[], None]) -> Callable[[], bool]:
    """Run ``work`` on a daemon thread; returns whether it is still running."""
    thread = threading.Thread(target=work, name="rtforce-gateway-retune", daemon=True)
    thread.start()
    return thread.is_alive


class WindowPlanner:
    """The supervisor of a gateway: the profile in windows of the certified gains, each scored.

    ``start_work`` runs a re-tune (default :func:`in_thread`; a test may run it at once) and
    returns whether it is still running."""

    AHEAD = 2

    def __init__(
        self,
        config: Config,
        gains: tuple[float, float, float],
        link,
        memory: GainMemory | None = None,
        start_work: Callable[[Callable[[], None]], Callable[[], bool]] = in_thread,
    ) -> None:
        self.config = config
        self.link = link
        self.window = round(config.reference.window * config.loop.rate_hz)
        self._use_gains(gains)
        self.tag = 0
        self.pending = 0
        self.memory = memory
        self.running: MemoryEntry | None = None  # the entry whose gains run (certified interval)
        self._recalled: MemoryEntry | None = None  # recalled, for the next window planned
        self.events: list[dict[str, Any]] = []
        self._start_work = start_work
        self._retuning: Callable[[], bool] | None = None  # a re-tune under way: is it still running?
        self._retuned: list[dict[str, Any]] = []  # its events, handed over once it is done
        self._tuner = None  # the Adapter that re-tunes (built at the first re-tune)
        self.summary: dict[str, Any] = {"windows": 0, "window_s": config.reference.window}
        if memory is not None:
            self.summary.update(gains=list(self.gains), events=self.events)
            self._certify_file_gains()

    def _use_gains(self, gains: tuple[float, float, float]) -> None:
        from rtforce.laws import impedance_coefficients

        self.gains = tuple(float(g) for g in gains)
        self.impedance = tuple(impedance_coefficients(*self.gains, self.config.loop.ts).tolist())

    def fill(self) -> None:
        from rtforce.protocol import Segment

        self._collect_retune()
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

        k_estimate, k_std = window_estimate(result.k_estimate, result.force)
        self._collect_retune()
        if self._retuning is not None or not math.isfinite(k_estimate):
            return  # a re-tune under way decides for this environment
        if self.running is not None and self.running.covers(k_estimate):
            return
        entry = self.memory.recall(k_estimate) if self.memory is not None else None
        if entry is not None and entry == self._recalled:
            return
        t = (result.start_sample + len(result.force)) * self.config.loop.ts
        base = {"t": t, "window": result.segment.tag, "k_estimate": k_estimate}
        interval = None if self.running is None else [self.running.k_lo, self.running.k_hi]
        self.events.append({**base, "kind": "change_detected", "reason": "estimate_outside_interval",
                            "interval": interval})  # fmt: skip
        if entry is None:
            self._start_retune(t, k_estimate, k_std, result.segment.tag)
        else:
            self.events.append({**base, "kind": "recalled", "gains": list(entry.gains),
                                "interval": [entry.k_lo, entry.k_hi], "k_tuned": entry.k_tuned})  # fmt: skip
            self._recalled = entry
        del self.events[:-EVENTS_KEPT]

    def _certify_file_gains(self) -> None:
        """The gains file's gains certified over an interval around the prior ``[model] k_env``
        (the adapter's widths, halved while refused), as ``Adapter.begin`` certifies ``[gains]
        initial``: they run only where an interval certificate holds. None certified: any estimate
        then recalls or re-tunes."""
        self._tuner = self._build_tuner()
        entry = self._tuner.entry_around(self.gains, self.config.model.k_env, source="gains file")
        if entry is not None:
            self.running = entry
            self.events.append({"window": 0, "kind": "certified", "gains": list(entry.gains),
                                "interval": [entry.k_lo, entry.k_hi]})  # fmt: skip

    def _start_retune(self, t: float, k_estimate: float, k_std: float, window: int) -> None:
        """Re-tune for ``k_estimate`` (N/rad) on :attr:`_start_work`; no recall or re-tune meanwhile."""
        tuner = self._tuner = self._tuner or self._build_tuner()

        def work() -> None:
            try:
                events = tuner.retune_for(t, k_estimate, k_std)
            except Exception as err:  # the supervisor's failure: the running gains stay, and say so
                events = [{"t": t, "kind": "retune_refused", "k_estimate": k_estimate, "error": repr(err)}]
            self._retuned = [{**event, "window": window} for event in events]

        self._retuned = []
        self._retuning = self._start_work(work)

    def _build_tuner(self) -> Any:
        """An Adapter over this planner's memory that only re-tunes (no online refinement)."""
        from rtforce.adaptation import Adapter
        from rtforce.adaptive_run import adaptation_settings, interval_certifier, model_based_retuner

        settings = dataclasses.replace(adaptation_settings(self.config), refine_windows=0)
        return Adapter(self.memory, model_based_retuner(self.config), interval_certifier(self.config),
                       None, settings)  # fmt: skip

    def _collect_retune(self) -> None:
        """A finished re-tune: its events, and its gains for the next window planned."""
        if self._retuning is None or self._retuning():
            return
        self._retuning = None
        self.events += self._retuned
        if self._tuner is not None and self._tuner.pending is not None:
            self._recalled, self._tuner.pending = self._tuner.pending, None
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
