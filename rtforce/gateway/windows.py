"""The gateway's supervisor: the reference profile in windows of the certified gains, each scored.

With ``[gateway] supervisor = true`` the controller runs segments it is sent (over its pipe, as
under ``rtforce hil``) instead of the profile on its own: this keeps two windows queued, so the
loop never holds between them, and scores each whole window with the tracking metrics of
``rtforce simulate``. The gains never change: online tuning stays on the HIL bench.
"""

from __future__ import annotations

import contextlib
from typing import Any

from rtforce.core.config import Config

__all__ = ["WindowPlanner"]


class WindowPlanner:
    """The supervisor of a gateway: the profile in windows of the certified gains, each scored."""

    AHEAD = 2

    def __init__(self, config: Config, gains: tuple[float, float, float], link) -> None:
        from rtforce.laws import impedance_coefficients

        self.config = config
        self.gains = tuple(float(g) for g in gains)
        self.link = link
        self.window = round(config.reference.window * config.loop.rate_hz)
        self.impedance = tuple(impedance_coefficients(*self.gains, config.loop.ts).tolist())
        self.tag = 0
        self.pending = 0
        self.summary: dict[str, Any] = {"windows": 0, "window_s": config.reference.window}

    def fill(self) -> None:
        from rtforce.protocol import Segment

        while self.pending < self.AHEAD:
            self.tag += 1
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
            self.fill()
        return self.summary
