"""Zero false accepts over a fixed sample of 10,000 candidates from the PSO box, plus its corners and edges.

Every candidate goes through the gate as the tuner's ``screen`` sends it: the eigenvalue pre-filter
rejects the ones with spectral radius >= rho at once, the certificate decides the others, on every
core (``verdict_stream``, as ``check-gains --csv`` runs them). Minutes of cvxpy, hence ``slow``; CI
still runs it.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from rtforce.core.config import Config
from rtforce.stability import StabilityGate
from rtforce.stability.screen_parallel import verdict_stream

BOX = np.array([[0.01, 20.0], [0.01, 20.0], [1.0, 700.0]])


def _sample(n: int = 10_000, seed: int = 20240) -> np.ndarray:
    rng = np.random.default_rng(seed)
    uniform = rng.uniform(BOX[:, 0], BOX[:, 1], size=(n, 3))
    corners = np.array(list(itertools.product(*BOX)))
    edges = []
    for axis in range(3):  # ten points along each of the twelve edges of the box
        for others in itertools.product(*np.delete(BOX, axis, axis=0)):
            for value in np.linspace(BOX[axis, 0], BOX[axis, 1], 10):
                point = list(others)
                point.insert(axis, value)
                edges.append(point)
    return np.vstack([uniform, corners, np.array(edges)])


@pytest.mark.slow
def test_no_false_accepts_over_ten_thousand_candidates():
    gate = StabilityGate(Config())
    candidates = _sample()
    rows = [(*row, None) for row in candidates]  # gate.check(*row, cross_check=False) per row, as screen()
    verdicts = list(verdict_stream(rows, Config(), cross_check=False))
    accepted = np.array([v["accepted"] for v in verdicts])
    radius = np.array([np.max(np.abs(np.linalg.eigvals(gate.loop(*row).a))) for row in candidates])
    false_accepts = candidates[accepted & (radius >= 1.0)]
    assert len(false_accepts) == 0, false_accepts
    assert np.all(radius[accepted] < gate.rho)
    assert np.array_equal(accepted[:50], gate.screen(candidates[:50]))
    # and the gate is not merely timid: about 6 % of the box is unstable, and almost every candidate
    # that decays faster than rho gets its certificate (then it is judged on its modulus margin)
    assert np.count_nonzero(radius >= 1.0) > 400
    fast = radius < gate.rho
    uncertified = [v for v, f in zip(verdicts, fast, strict=True) if f and "no certificate" in v["reason"]]
    assert len(uncertified) <= 0.005 * np.count_nonzero(fast), uncertified[:3]
    assert 0.85 < accepted.mean() < 0.95
