"""The force reference: a piecewise-constant profile that repeats every evaluation window."""

from __future__ import annotations

import numpy as np

from rtforce.core.config import ReferenceConfig

__all__ = ["reference_samples", "step_indices"]


def _window_samples(reference: ReferenceConfig, ts: float) -> np.ndarray:
    n = round(reference.window / ts)
    t = np.arange(n) * ts
    times = np.array([s[0] for s in reference.steps])
    forces = np.array([s[1] for s in reference.steps])
    # a step at time t_i applies from the first sample at or after t_i (tolerant to rounding)
    index = np.searchsorted(times, t + 1e-9 * ts, side="right") - 1
    return forces[index]


def reference_samples(reference: ReferenceConfig, ts: float, n: int) -> np.ndarray:
    """Reference force (N) at samples 0..n-1, the window profile repeated."""
    window = _window_samples(reference, ts)
    reps = -(-n // len(window))
    return np.tile(window, reps)[:n]


def step_indices(reference: ReferenceConfig, ts: float, n: int) -> np.ndarray:
    """Sample indices where the reference changes value (and 0): each starts a new band entry."""
    ref = reference_samples(reference, ts, n)
    changes = np.flatnonzero(np.diff(ref) != 0.0) + 1
    return np.concatenate(([0], changes))
