"""rtforce.plots: a long trace is drawn as its envelope, with the same extremes and gaps."""

from __future__ import annotations

import numpy as np

from rtforce.plots import ENVELOPE_BINS, PLOT_MAX_SAMPLES, _drawn, _drawn_band


def test_a_short_trace_is_drawn_sample_by_sample() -> None:
    t = np.arange(PLOT_MAX_SAMPLES) * 1e-3
    y = np.sin(t)
    drawn_t, drawn_y = _drawn(t, y)
    assert drawn_t is t and drawn_y is y
    assert _drawn_band(t, y - 1, y + 1)[0] is t


def test_a_long_trace_keeps_every_extreme_and_gap_of_each_bin() -> None:
    rng = np.random.default_rng(3)
    n = 940_000
    t = np.arange(n) * 1e-3
    y = rng.normal(size=n)
    y[123_456] = 50.0  # one sample's spike must still show
    y[470_000:470_200] = np.nan  # a whole bin or more without a sample: a gap
    drawn_t, drawn_y = _drawn(t, y)
    size = n // ENVELOPE_BINS  # samples per bin; a tail of fewer than a bin is left out
    assert len(drawn_t) == len(drawn_y) == 2 * ENVELOPE_BINS
    assert np.all(np.diff(drawn_t) > 0) and drawn_t[0] == 0.0 and drawn_t[-1] < t[-1]
    assert np.nanmax(drawn_y) == 50.0 and np.nanmin(drawn_y) == np.nanmin(y[: size * ENVELOPE_BINS])
    assert np.isnan(drawn_y).any()
    first = y[:size]
    assert (drawn_y[0], drawn_y[1]) == (first.min(), first.max())


def test_a_long_band_is_shaded_wherever_any_of_its_samples_is() -> None:
    n = 400_000
    t = np.arange(n) * 1e-3
    lower, upper = -np.ones(n), np.ones(n)
    upper[1000] = 7.0
    where = np.zeros(n, bool)
    where[200_000] = True  # a single shaded sample shades its bin
    band_t, below, above, shaded = _drawn_band(t, lower, upper, where)
    assert len(band_t) == len(below) == len(above) == len(shaded) == ENVELOPE_BINS
    assert above.max() == 7.0 and below.min() == -1.0
    assert shaded.sum() == 1 and shaded[200_000 // (n // ENVELOPE_BINS)]
