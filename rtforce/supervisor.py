"""The supervisor: plans segments for the live loop and scores them; PSO runs here, never in
the controller process (so the loop never shares a GIL with it).

Online tuning follows the paper's learning period: each particle is evaluated on the live loop
for one evaluation window of the reference profile. A particle reaches the loop only if the
screen (the stability gate) accepts it; a rejected one is scored with the penalty and takes no
window. With ``[pso] evaluation = "from_rest"`` a settle segment at 0 N under the incumbent
(best so far, or the initial) gains precedes each window, so the window starts near rest as
in the offline tuner.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from rtforce.core.config import Config
from rtforce.laws import impedance_coefficients
from rtforce.metrics import tracking_metrics_of
from rtforce.protocol import ControllerReport, Segment, SegmentResult, Stop
from rtforce.pso import ParticleSwarm, bounds_of
from rtforce.tune import Screen

__all__ = ["OnlineTuneResult", "Supervisor"]

Progress = Callable[[str], None]


@dataclass
class OnlineTuneResult:
    best: tuple[float, float, float]
    best_fitness: float
    history: list[float]
    evaluations: int
    rejected: int
    windows: int


@dataclass
class _Collector:
    """Everything the controller reported, in order."""

    segments: list[SegmentResult] = field(default_factory=list)
    report: ControllerReport | None = None


_SAMPLE_FIELDS = (
    "reference",
    "force",
    "position",
    "command",
    "mode",
    "fresh",
    "k_estimate",
    "k_estimate_std",
)


def _joined(pieces: list[SegmentResult]) -> SegmentResult:
    """One segment's pieces as one result (the last piece's segment, the first's start)."""
    arrays = {name: np.concatenate([getattr(p, name) for p in pieces]) for name in _SAMPLE_FIELDS}
    return SegmentResult(
        segment=pieces[-1].segment, start_sample=pieces[0].start_sample, final=True, **arrays
    )


def without_samples(result: SegmentResult) -> SegmentResult:
    """``result`` with empty sample arrays: what it was, not what it measured."""
    return dataclasses.replace(result, **{name: getattr(result, name)[:0] for name in _SAMPLE_FIELDS})


class ControllerGone(Exception):
    """The controller stopped (fault or exit) before the plan was done."""


class Supervisor:
    def __init__(
        self,
        config: Config,
        link: Connection,
        *,
        progress: Progress | None = None,
        on_result: Callable[[SegmentResult], None] | None = None,
        keep_samples: bool = True,
    ) -> None:
        """``on_result``: called with every piece and segment as it arrives, in sample order
        (each sample once), e.g. to stream the traces to disk. ``keep_samples=False``: memory
        that does not grow with the run: ``collected.segments`` hold no samples, and only the
        segments it scores (PSO windows) are joined with theirs."""
        self.config = config
        self.link = link
        self.progress = progress or (lambda _line: None)
        self._on_result = on_result
        self._keep_samples = keep_samples
        self.collected = _Collector()
        self._tag = 0
        self._pieces: list[SegmentResult] = []  # of the segment still running
        self._piece_samples = 0  # their samples (the pieces may be kept without them)
        self.adapted: dict[str, list[dict[str, Any]]] = {"windows": [], "events": []}  # run_adapt's

    # --------------------------------------------------------------- link
    def _send(self, kind: str, gains: tuple[float, float, float], samples: int, **where: int) -> int:
        self._tag += 1
        gains = tuple(float(g) for g in gains)
        impedance = tuple(impedance_coefficients(*gains, self.config.loop.ts).tolist())
        try:
            self.link.send(Segment(kind, gains, samples, self._tag, impedance=impedance, **where))
        except (BrokenPipeError, OSError) as err:
            raise ControllerGone(f"the controller link closed: {err}") from None
        return self._tag

    def _receive(self, timeout: float | None = None) -> SegmentResult | None:
        """The next segment result; raises ControllerGone when the controller reported its end."""
        if timeout is not None and not self.link.poll(timeout):
            return None
        try:
            message = self.link.recv()
        except (EOFError, OSError) as err:
            raise ControllerGone(f"the controller link closed: {err or 'EOF'}") from None
        if isinstance(message, ControllerReport):
            self.collected.report = message
            raise ControllerGone(message.exit_reason)
        if self._on_result is not None:
            self._on_result(message)
        if not message.final:
            self._piece_samples += len(message.force)
        if not self._keep_samples and message.segment.kind != "evaluate":
            message = without_samples(message)
        if not message.final:
            self._pieces.append(message)
            return None
        if self._pieces:
            message = _joined([*self._pieces, message])
            self._pieces, self._piece_samples = [], 0
        self.collected.segments.append(message if self._keep_samples else without_samples(message))
        return message

    def _keep_pieces(self) -> None:
        """The controller is gone in the middle of a segment: keep what it streamed of it."""
        if self._pieces:
            joined = _joined(self._pieces)
            kept = dataclasses.replace(
                joined, segment=dataclasses.replace(joined.segment, samples=self._piece_samples)
            )
            self._pieces, self._piece_samples = [], 0
            self.collected.segments.append(kept if self._keep_samples else without_samples(kept))

    def _await_tag(self, tag: int) -> SegmentResult:
        while True:
            result = self._receive()
            if result is not None and result.segment.tag == tag:
                return result

    def stop(self, timeout: float = 10.0) -> ControllerReport | None:
        """Ask the controller to stop; collect what it still sends, up to its report."""
        with contextlib.suppress(BrokenPipeError, OSError):
            self.link.send(Stop())
        deadline = time.monotonic() + timeout
        while self.collected.report is None and time.monotonic() < deadline:
            try:
                self._receive(timeout=max(0.0, deadline - time.monotonic()))
            except ControllerGone:
                break
        self._keep_pieces()
        return self.collected.report

    # ---------------------------------------------------------------- jobs
    def run_fixed(self, gains: tuple[float, float, float], samples: int) -> SegmentResult:
        """One run segment with fixed gains (the plain HIL run)."""
        tag = self._send("run", gains, samples)
        self.progress(f"running {samples} cycles with M, K, B = {gains}")
        return self._await_tag(tag)

    def _score(self, result: SegmentResult) -> float:
        config = self.config
        metrics = tracking_metrics_of(result.force, result.reference, result.mode, config.loop.ts, config)
        return float(metrics["fitness"][0])

    def _while_receiving(self, work: Callable[[], Any]) -> Any:
        """``work()``, on a worker thread while this one keeps reading the link: in real time the
        controller streams its rest meanwhile, and a full pipe would block its loop."""
        outcome: dict[str, Any] = {}

        def run() -> None:
            try:
                outcome["value"] = work()
            except Exception as err:  # raised again below, in the caller's thread
                outcome["error"] = err

        worker = threading.Thread(target=run, name="rtforce-adapter", daemon=True)
        worker.start()
        while worker.is_alive():
            self._receive(timeout=0.05)
        if "error" in outcome:
            raise outcome["error"]
        return outcome["value"]

    def run_adapt(self, adapter: Any, windows: int) -> dict[str, Any]:
        """Windows back to back on the live loop, the gains of each chosen by ``adapter`` (an
        :class:`~rtforce.adaptation.Adapter` already begun) from what the loop measured, one
        window step as ``rtforce simulate --adapt`` takes it (:func:`rtforce.adaptive_run.adapt_window`).
        The next window is sent only once the adapter has decided: in lockstep the plant waits.
        ``self.adapted`` holds the windows and events so far, also when the controller stops."""
        from rtforce.adaptive_run import adapt_window

        samples = round(self.config.reference.window * self.config.loop.rate_hz)
        records: list[dict[str, Any]] = []
        events: list[dict[str, Any]] = []
        self.adapted = {"windows": records, "events": events}
        for index in range(windows):
            gains = adapter.gains
            tag = self._send("evaluate", gains, samples, iteration=index, particle=0)
            result = self._await_tag(tag)
            window = {name: getattr(result, name) for name in ("force", "reference", "mode", "k_estimate")}
            record, decided = self._while_receiving(
                lambda: adapt_window(adapter, self.config, index, gains, window)  # noqa: B023
            )
            records.append(record)
            events += decided
            self.progress(
                f"window {index + 1}/{windows}: k_estimate {record['k_estimate']:.1f} N/rad, "
                f"fitness {record['fitness']:.6g}" + "".join(f"; {event['kind']}" for event in decided)
            )
        return {"windows": records, "events": events}

    def run_tune(self, seed: int | None, screen: Screen | None = None) -> OnlineTuneResult:
        """The paper's PSO, each accepted particle evaluated online for one window."""
        config = self.config
        swarm = ParticleSwarm(bounds_of(config.pso), config.pso, seed=seed)
        window = round(config.reference.window * config.loop.rate_hz)
        settle = round(config.pso.settle * config.loop.rate_hz)
        from_rest = config.pso.evaluation == "from_rest" and settle > 0
        incumbent = config.gains.initial
        evaluations = rejected = windows = 0
        while not swarm.done:
            iteration = swarm.iteration
            positions = swarm.ask()
            allowed = np.ones(len(positions), bool) if screen is None else np.asarray(screen(positions))
            scores = np.full(len(positions), config.fitness.penalty)
            tags = {}
            for i in np.flatnonzero(allowed):
                if from_rest:
                    self._send("settle", incumbent, settle, iteration=iteration, particle=int(i))
                tags[self._send("evaluate", positions[i], window, iteration=iteration, particle=int(i))] = i
            best = swarm.best_fitness
            for tag, i in tags.items():
                scores[i] = self._score(self._await_tag(tag))
                windows += 1
                best = min(best, scores[i])
                self.progress(
                    f"iteration {iteration + 1}/{config.pso.iterations} particle {i + 1}/{len(positions)} "
                    f"fitness {scores[i]:.6g} best {best:.6g}"
                )
            swarm.tell(scores)
            evaluations += len(positions)
            rejected += int(np.count_nonzero(~allowed))
            if np.isfinite(swarm.best_fitness) and swarm.best_fitness < config.fitness.penalty:
                incumbent = tuple(float(v) for v in swarm.best_position)
        return OnlineTuneResult(
            best=tuple(float(v) for v in swarm.best_position),
            best_fitness=float(swarm.best_fitness),
            history=[float(h) for h in swarm.history],
            evaluations=evaluations,
            rejected=rejected,
            windows=windows,
        )
