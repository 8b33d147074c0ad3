"""PNG histograms of loop timing (matplotlib is imported only when a plot is drawn)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from rtforce.core.runtime.stats import LatencyRecorder, LoopStatistics

if TYPE_CHECKING:
    from matplotlib.axes import Axes

_PANELS = (
    ("period_error_us", "period error (actual - nominal period) [us]"),
    ("exec_us", "control step (the law) execution time [us]"),
    ("cycle_us", "whole cycle (wake to command sent) [us]"),
)
_MARKERS = (("p50", "tab:green"), ("p99", "tab:orange"), ("p999", "tab:red"))


def _draw_histogram(ax: Axes, recorder: LatencyRecorder, label: str, bins: int) -> None:
    ax.set_xlabel(label)
    ax.set_ylabel("count (log)")
    if not recorder.stored:
        ax.text(0.5, 0.5, "no samples", ha="center", va="center", transform=ax.transAxes)
        ax.set_xticks([])
        ax.set_yticks([])
        return
    counts, edges = recorder.histogram(bins=bins)
    ax.stairs(counts, edges, fill=True, color="tab:blue", alpha=0.6)
    ax.set_yscale("log")
    summary = recorder.summary()
    for key, color in _MARKERS:
        value = summary[key]
        if value is not None:
            ax.axvline(value, color=color, linewidth=1, label=f"{key} {value:.1f}")
    ax.set_title(
        f"n={summary['count']}  mean={summary['mean']:.1f}  max={summary['max']:.1f}",
        fontsize=9,
    )
    ax.legend(fontsize=8)


def plot_loop_histograms(
    stats: LoopStatistics, path: str | Path, *, bins: int = 100, title: str | None = None
) -> Path:
    """Write a PNG with the period-error, control-step and whole-cycle histograms (log counts).

    Uses the Agg canvas directly (no pyplot, no global backend change). Empty recorders get a
    "no samples" panel. Returns the path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(14, 4), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, len(_PANELS))
    for ax, (name, label) in zip(axes, _PANELS, strict=True):
        _draw_histogram(ax, getattr(stats, name), label, bins)
    if title is None and stats.rate_hz:
        title = f"loop timing at {stats.rate_hz:g} Hz, overruns {stats.overruns}"
    if title:
        figure.suptitle(title)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=100, format="png")
    return out


def _stairs_clipped(
    ax: Axes, recorder: LatencyRecorder, value_range: tuple[float, float], bins: int, **style: object
) -> int:
    """Histogram of the stored samples inside ``value_range``; returns how many fell outside."""
    if not recorder.stored:
        return 0
    counts, edges = recorder.histogram(bins=bins, value_range=value_range)
    ax.stairs(counts, edges, **style)
    return recorder.stored - int(counts.sum())


def _upper(recorders: Sequence[LatencyRecorder]) -> float:
    """A display range end that holds the body of the distributions (3 x p99, at least 1 us);
    on this kind of machine p99.9 is often a stall and would squeeze the body into one bin."""
    tops = [r.percentiles((99.0,))[0] for r in recorders if r.stored]
    return max([1.0, *(3.0 * t for t in tops if t is not None)])


def plot_bench_runs(
    runs: Sequence[tuple[str, LoopStatistics, LoopStatistics]], path: str | Path, *, bins: int = 120
) -> Path:
    """One row per ``(title, loop, bare_timer)``: period error of the loop over the bare timer's
    (from -1 to +1.5 periods, so that one skipped deadline, +1 period, shows; the samples beyond
    are counted in the panel title), the control step, the whole cycle and the frame round trip
    (each up to 3 x its p99, the rest counted). Log-scale counts."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(16, 3.2 * max(1, len(runs))), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(max(1, len(runs)), 4, squeeze=False)
    for row, (title, loop, bare) in zip(axes, runs, strict=False):
        period_us = 1e6 / loop.rate_hz if loop.rate_hz else 1000.0
        ax = row[0]
        window = (-period_us, 1.5 * period_us)
        outside_bare = _stairs_clipped(
            ax, bare.period_error_us, window, bins, color="tab:gray", label="bare timer"
        )
        outside_loop = _stairs_clipped(ax, loop.period_error_us, window, bins, color="tab:blue", label="loop")
        ax.set_title(f"{title}: beyond 1.5 T loop {outside_loop}, bare {outside_bare}", fontsize=9)
        ax.set_xlabel("period error [us]")
        panels = (
            (row[1], loop.exec_us, "control step (the law) [us]"),
            (row[2], loop.cycle_us, "whole cycle (wake to command sent) [us]"),
            (row[3], loop.rtt_us, "frame round trip [us]"),
        )
        for ax_, recorder, label in panels:
            top = _upper([recorder])
            outside = _stairs_clipped(ax_, recorder, (0.0, top), bins, color="tab:blue", fill=True, alpha=0.6)
            summary = recorder.summary()
            for key, color in _MARKERS:
                value = summary[key]
                if value is not None and value <= top:
                    ax_.axvline(value, color=color, linewidth=1, label=f"{key} {value:.1f}")
            ax_.set_title(f"n={summary['count']}, beyond {top:.0f} us: {outside}", fontsize=9)
            ax_.set_xlabel(label)
        for ax_ in row:
            ax_.set_yscale("log")
            ax_.set_ylabel("count (log)")
            if ax_.get_legend_handles_labels()[0]:
                ax_.legend(fontsize=7)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=90, format="png")
    return out
