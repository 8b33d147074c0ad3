"""Figures (matplotlib, Agg backend chosen when a figure is drawn, never at import)."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rtforce.laws import MODE_BANG_DOWN, MODE_BANG_UP, UPPER_SIGMAS
from rtforce.metrics import beyond_band_after_entry

if TYPE_CHECKING:
    from rtforce.core.config import ModelConfig

__all__ = ["plot_adaptation", "plot_comparison", "plot_convergence", "plot_response", "response_title"]

#: (time in s, label): a fault, a stop or a divergence, drawn as a vertical line on the force plot
PlotEvent = tuple[float, str]

#: a trace of more samples than this is drawn as its envelope over ENVELOPE_BINS bins: a figure
#: is 1,320 pixels wide, and matplotlib spent 1.7 s drawing the 940,000 samples of the paper's
#: online PSO run sample by sample, for the same picture
PLOT_MAX_SAMPLES = 100_000
ENVELOPE_BINS = 20_000


def _bins(t: np.ndarray, *columns: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]] | None:
    """``t`` and ``columns`` cut into ENVELOPE_BINS equal bins (a short tail dropped), or None
    when the trace is short enough to draw as it is."""
    if len(t) <= PLOT_MAX_SAMPLES:
        return None
    size = len(t) // ENVELOPE_BINS
    cut = size * ENVELOPE_BINS
    return t[:cut:size], [np.asarray(column[:cut]).reshape(ENVELOPE_BINS, size) for column in columns]


def _drawn(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t, y) as a line draws them: each bin's minimum then maximum, where the trace is long
    (:data:`PLOT_MAX_SAMPLES`); a bin of no finite sample stays a gap."""
    binned = _bins(t, y)
    if binned is None:
        return t, y
    starts, (values,) = binned
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN bin: a gap, as before
        low, high = np.nanmin(values, axis=1), np.nanmax(values, axis=1)
    width = starts[1] - starts[0]
    return np.column_stack([starts, starts + width / 2]).ravel(), np.column_stack([low, high]).ravel()


def _drawn_band(
    t: np.ndarray, lower: np.ndarray, upper: np.ndarray, where: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(t, lower, upper, where) of a shaded band as it is drawn: per bin the lowest lower, the
    highest upper, and shaded where any of its samples is, where the trace is long."""
    mask = np.ones(len(t), bool) if where is None else where
    binned = _bins(t, lower, upper, mask)
    if binned is None:
        return t, lower, upper, where
    starts, (low, high, inside) = binned
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return starts, np.nanmin(low, axis=1), np.nanmax(high, axis=1), inside.any(axis=1)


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
    model: ModelConfig | None = None,
) -> None:
    """Force vs reference with the band, the band excursions (beyond the band after entering it
    for a reference value) and ``events``; below it the controller's stiffness estimate (see
    :func:`_draw_estimate`; ``model`` adds the prior, the envelope and when the estimate settled);
    then the voltage command and where bang-bang acted."""
    plt = _pyplot()
    t = np.arange(traces.force.shape[1]) * traces.ts
    fig, (ax_f, ax_k, ax_u) = plt.subplots(3, 1, sharex=True, figsize=(11, 8.5), height_ratios=[2, 1.2, 1])
    ref = traces.reference
    force = traces.force[row]
    band_t, below, above, _ = _drawn_band(t, ref - band, ref + band)
    ax_f.fill_between(band_t, below, above, color="tab:green", alpha=0.15, label=f"±{band:g} N band")
    ax_f.plot(*_drawn(t, ref), "k--", lw=1, label="reference")
    ax_f.plot(*_drawn(t, force), lw=1.2, label="force")
    excursion = beyond_band_after_entry(np.abs(ref - force), ref, band)[0] & np.isfinite(force)
    if excursion.any():  # shaded where they last, dotted so that a single sample shows too
        shade_t, bottom, top, shaded = _drawn_band(t, np.zeros(len(t)), np.ones(len(t)), excursion)
        ax_f.fill_between(
            shade_t, bottom, top, where=shaded, transform=ax_f.get_xaxis_transform(),
            color="tab:red", alpha=0.2, lw=0,
        )  # fmt: skip
        ax_f.plot(t[excursion], force[excursion], ".", ms=3, color="tab:red", label="band excursion")
    for time_s, label in events:
        for ax in (ax_f, ax_k, ax_u):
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
    _draw_estimate(
        ax_k, t, _recorded(traces.k_estimate, row, t), _recorded(traces.k_estimate_std, row, t), model
    )
    ax_u.plot(*_drawn(t, traces.command[row]), lw=0.8, label="command")
    bang = (traces.mode[row] == MODE_BANG_UP) | (traces.mode[row] == MODE_BANG_DOWN)
    ax_u.plot(t[bang], traces.command[row][bang], ".", ms=2, color="tab:red", label="bang-bang")
    ax_u.set_ylabel("voltage (V)")
    ax_u.set_xlabel("time (s)")
    ax_u.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def _recorded(values: np.ndarray | None, row: int, t: np.ndarray) -> np.ndarray | None:
    """Row ``row`` of a per-sample record, None where the run did not record it."""
    if values is None or values.ndim != 2 or values.shape[1] != len(t):
        return None
    return values[row]


def _settled_at(t: np.ndarray, k: np.ndarray, std: np.ndarray, trust_rel_std: float) -> float | None:
    """The first time (s) the estimate's standard deviation is within ``trust_rel_std`` of it."""
    with np.errstate(invalid="ignore"):
        settled = np.flatnonzero(np.isfinite(std) & (std <= trust_rel_std * np.abs(k)))
    return float(t[settled[0]]) if settled.size else None


def _draw_estimate(
    ax, t: np.ndarray, k: np.ndarray | None, std: np.ndarray | None, model: ModelConfig | None
) -> None:
    """The stiffness estimate (N/rad, log scale) with its ±UPPER_SIGMAS band where the estimate
    is confirmed (the layer's bound is its top), the prior and the envelope ``[model]`` gives,
    and a mark where the estimate first settled (std within ``trust_rel_std`` of it)."""
    ax.set_ylabel("stiffness (N/rad)")
    if k is None:
        ax.text(0.5, 0.5, "no stiffness estimate recorded", transform=ax.transAxes, ha="center")
        return
    if std is not None:
        finite = np.isfinite(std) & np.isfinite(k)
        spread = UPPER_SIGMAS * np.where(finite, std, 0.0)
        band_t, below, above, shaded = _drawn_band(t, np.maximum(k - spread, 1e-3), k + spread, finite)
        ax.fill_between(
            band_t, below, above, where=shaded, color="tab:purple", alpha=0.2, lw=0,
            label=f"±{UPPER_SIGMAS:g} std",
        )  # fmt: skip
    ax.plot(*_drawn(t, k), lw=1.2, color="tab:purple", label="estimate")
    if model is not None or np.any(k > 0):
        ax.set_yscale("log")
    if model is not None:
        low, high = model.k_env_range
        ax.axhline(model.k_env, color="k", ls="--", lw=0.8, label=f"prior {model.k_env:g}")
        for bound in (low, high):
            ax.axhline(bound, color="tab:gray", ls=":", lw=1.0)
        ax.plot([], [], color="tab:gray", ls=":", lw=1.0, label=f"envelope [{low:g}, {high:g}]")
        ax.set_ylim(low / 1.5, high * 1.5)
        settled = _settled_at(t, k, std, model.trust_rel_std) if std is not None else None
        if settled is not None:
            ax.axvline(settled, color="tab:purple", lw=1.0, ls="-.")
            ax.annotate(
                f"settled at {settled:.3g} s", (settled, 0.0), xycoords=("data", "axes fraction"),
                xytext=(4, 4), textcoords="offset points", fontsize=8, color="tab:purple",
            )  # fmt: skip
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)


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


# text row of each kind's label at the top of the force plot
_LABEL_ROW = {"change_detected": 0, "retuned": 1, "recalled": 1, "gains_applied": 2}


def _event_label(event: dict) -> str:
    kind = event["kind"]
    if kind == "change_detected":
        return f"k ≈ {event['k_estimate']:.0f}: change"
    if kind in ("retuned", "recalled"):
        return kind
    return "applied"


_EVENT_STYLE = {  # kind -> colour, line style
    "change_detected": ("tab:red", (0, (2, 2))),
    "retuned": ("tab:orange", "-."),
    "recalled": ("tab:blue", "-."),
    "gains_applied": ("tab:green", "-"),
}


def plot_adaptation(
    run, path: str | Path, *, band: float, title: str, envelope: tuple[float, float] | None = None
) -> None:
    """An adaptive run (:class:`rtforce.adaptive_run.AdaptiveRun`) on one page: force in its band,
    the stiffness estimate against the truth, the gains per window and each window's fitness,
    every event marked on all four (change detected, re-tuned, recalled, gains applied)."""
    plt = _pyplot()
    traces = run.traces
    t = np.arange(traces.force.shape[1]) * traces.ts
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(12, 10), height_ratios=[2.2, 1.4, 1.4, 1])
    ax_f, ax_k, ax_g, ax_j = axes
    ref, force = traces.reference, traces.force[0]
    ax_f.fill_between(t, ref - band, ref + band, color="tab:green", alpha=0.15, label=f"±{band:g} N band")
    ax_f.plot(t, ref, "k--", lw=0.8, label="reference")
    ax_f.plot(t, force, lw=0.8, label="force")
    ax_f.set_ylim(min(0.0, float(np.min(ref))) - band - 0.5, float(np.max(ref)) + band + 3.5)  # label room
    ax_f.set_ylabel("force (N)")
    ax_k.plot(t, run.k_true, "k-", lw=2, alpha=0.35, label="true k_env (plant)")
    ax_k.plot(t, traces.k_estimate[0], lw=1, color="tab:purple", label="estimate (controller)")
    for window in run.windows:
        gains_interval = next(
            (e["interval"] for e in reversed(run.events)
             if e["kind"] == "gains_applied" and e["t"] <= window["t_start"] + 1e-9),
            None,
        )  # fmt: skip
        if gains_interval:
            ax_k.fill_between(
                [window["t_start"], window["t_start"] + traces.force.shape[1] * traces.ts / len(run.windows)],
                *gains_interval, color="tab:green", alpha=0.3, lw=0,
            )  # fmt: skip
    ax_k.fill_between([], [], [], color="tab:green", alpha=0.3, label="certified interval of the gains")
    ax_k.set_yscale("log")
    if envelope is not None:
        ax_k.set_ylim(envelope[0] / 1.5, envelope[1] * 1.5)
    ax_k.set_ylabel("stiffness (N/rad)")
    starts = [w["t_start"] for w in run.windows]
    step = traces.force.shape[1] * traces.ts / max(len(run.windows), 1)
    edges = [*starts, starts[-1] + step] if starts else []
    for index, name in enumerate(("M (kg)", "K (N/m)", "B (N s/m)")):
        values = [w["gains"][index] for w in run.windows]
        ax_g.stairs(values, edges, lw=1.5, label=name, baseline=None)
    ax_g.set_yscale("log")
    ax_g.set_ylabel("gains")
    fitness = [w["fitness"] if w["fitness"] is not None else np.nan for w in run.windows]
    ax_j.bar(starts, fitness, width=0.9 * step, align="edge", color="tab:gray", label="fitness per window")
    ax_j.set_ylabel("fitness")
    ax_j.set_xlabel("time (s)")
    seen: set[str] = set()
    for event in sorted(run.events, key=lambda e: e["kind"] == "change_detected"):  # drawn last
        if event["kind"] not in _EVENT_STYLE or event["t"] <= 0.0:
            continue
        colour, style = _EVENT_STYLE[event["kind"]]
        label = _event_label(event)
        if label:
            offset = (2, -4 - 11 * _LABEL_ROW[event["kind"]])
            ax_f.annotate(
                label, (event["t"], 1.0), xycoords=("data", "axes fraction"), xytext=offset,
                textcoords="offset points", ha="left", va="top", fontsize=7.5, color=colour,
                backgroundcolor="white",
            )  # fmt: skip
        for ax in axes:
            ax.axvline(event["t"], color=colour, ls=style, lw=1.2,
                       label=event["kind"] if ax is ax_f and event["kind"] not in seen else None)  # fmt: skip
        seen.add(event["kind"])
    for ax in axes:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax_f.set_title(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)
