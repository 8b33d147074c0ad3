"""PNG histograms of loop timing (matplotlib is imported only when a plot is drawn)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from rtforce.runtime.stats import LatencyRecorder, LoopStatistics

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
