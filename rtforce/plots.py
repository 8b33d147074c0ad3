"""Figures (matplotlib, Agg backend chosen when a figure is drawn, never at import)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rtforce.laws import MODE_BANG_DOWN, MODE_BANG_UP
from rtforce.metrics import beyond_band_after_entry

__all__ = ["plot_comparison", "plot_convergence", "plot_response", "response_title"]

#: (time in s, label): a fault, a stop or a divergence, drawn as a vertical line on the force plot
PlotEvent = tuple[float, str]


def response_title(
    command: str,
    gains: str,
    *,
    bus: str,
    mode: str,
    fitness: float | None,
    note: str | None = None,
) -> str:
    """The force plot's title: which run (gains, bus, mode) and how it scored.

    ``note`` qualifies the fitness, e.g. "partial: stopped by sensor_fault after 1.2 s".
    """
    score = "fitness n/a" if fitness is None else f"fitness {fitness:.6g}"
    if note:
        score += f" ({note})"
    return f"{command}: M, K, B = {gains}\nbus: {bus}  |  mode: {mode}  |  {score}"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> None:
    """Write the figure into an existing folder (the caller checked or created it)."""
    fig.savefig(path, dpi=120)
    _pyplot().close(fig)


def plot_response(
    traces,
    path: str | Path,
    *,
    title: str,
    band: float,
    row: int = 0,
    events: Sequence[PlotEvent] = (),
) -> None:
    """Force vs reference with the band, the voltage command, where bang-bang acted, the band
    excursions (beyond the band after entering it for a reference value) and ``events``."""
    plt = _pyplot()
    t = np.arange(traces.force.shape[1]) * traces.ts
    fig, (ax_f, ax_u) = plt.subplots(2, 1, sharex=True, figsize=(11, 6.5), height_ratios=[2, 1])
    ref = traces.reference
    force = traces.force[row]
    ax_f.fill_between(t, ref - band, ref + band, color="tab:green", alpha=0.15, label=f"±{band:g} N band")
    ax_f.plot(t, ref, "k--", lw=1, label="reference")
    ax_f.plot(t, force, lw=1.2, label="force")
    excursion = beyond_band_after_entry(np.abs(ref - force), ref, band)[0] & np.isfinite(force)
    if excursion.any():  # shaded where they last, dotted so that a single sample shows too
        ax_f.fill_between(
            t, 0, 1, where=excursion, transform=ax_f.get_xaxis_transform(),
            color="tab:red", alpha=0.2, lw=0,
        )  # fmt: skip
        ax_f.plot(t[excursion], force[excursion], ".", ms=3, color="tab:red", label="band excursion")
    for time_s, label in events:
        for ax in (ax_f, ax_u):
            ax.axvline(time_s, color="tab:purple", lw=1.2, ls=":")
        left = time_s > 0.5 * t[-1]  # the label stays inside the axes
        ax_f.annotate(
            label, (time_s, 1.0), xycoords=("data", "axes fraction"), xytext=(-4 if left else 4, -4),
            textcoords="offset points", ha="right" if left else "left", va="top", fontsize=9,
            color="tab:purple", backgroundcolor="white",
        )  # fmt: skip
    ax_f.set_ylabel("force (N)")
    ax_f.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax_f.set_title(title, fontsize=10)
    ax_u.plot(t, traces.command[row], lw=0.8, label="command")
    bang = (traces.mode[row] == MODE_BANG_UP) | (traces.mode[row] == MODE_BANG_DOWN)
    ax_u.plot(t[bang], traces.command[row][bang], ".", ms=2, color="tab:red", label="bang-bang")
    ax_u.set_ylabel("voltage (V)")
    ax_u.set_xlabel("time (s)")
    ax_u.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_comparison(
    t: np.ndarray,
    reference: np.ndarray,
    series: dict[str, np.ndarray],
    path: str | Path,
    *,
    title: str,
    band: float,
    ylim: tuple[float, float] | None = None,
) -> None:
    """Several force traces over one reference (hybrid vs non-hybrid figures)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4.5))
    ax.fill_between(t, reference - band, reference + band, color="tab:green", alpha=0.15, label="band")
    ax.plot(t, reference, "k--", lw=1, label="reference")
    for label, force in series.items():
        ax.plot(t, force, lw=1, label=label)
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("force (N)")
    ax.set_title(title)
    ax.legend(loc="upper right")
    fig.tight_layout()
    _save(fig, path)


def plot_convergence(history: Sequence[float], path: str | Path, *, reference: float | None = None) -> None:
    """Best fitness per PSO iteration (paper Fig. 5)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(np.arange(1, len(history) + 1), history, "o-", label="best fitness")
    if reference is not None:
        ax.axhline(reference, color="tab:red", ls="--", label="paper's optimum, same configuration")
    ax.set_xlabel("iteration")
    ax.set_ylabel("fitness  w1·ISE + w2·SD")
    ax.set_title("PSO convergence")
    ax.legend()
    fig.tight_layout()
    _save(fig, path)
