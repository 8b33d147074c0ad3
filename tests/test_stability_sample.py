"""Zero false accepts over a fixed sample of candidates from the PSO box, plus its corners and edges.

Every candidate goes through the gate as the tuner's ``screen`` sends it: the eigenvalue pre-filter
rejects the ones with spectral radius >= rho at once, the certificate decides the others, on every
core (``verdict_stream``, as ``check-gains --csv`` runs them). The test draws 3,000 (a minute of
cvxpy on 2 cores, hence ``slow``; CI runs it); ``benchmarks/bench_false_accepts.py --candidates
10000`` runs the same audit on the 10,000-candidate sample of docs/stability.md (the same seed: its
first 3,000 are this test's).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np
import pytest

from rtforce.core.config import Config
from rtforce.stability import StabilityGate
from rtforce.stability.screen_parallel import verdict_stream

BOX = np.array([[0.01, 20.0], [0.01, 20.0], [1.0, 700.0]])
TEST_SAMPLE = 3_000
SEED = 20240


def draw_sample(n: int, seed: int = SEED) -> np.ndarray:
    """``n`` candidates uniform in the box (the first rows of any larger draw with the same seed),
    then its 8 corners and 10 points along each of its 12 edges."""
    rng = np.random.default_rng(seed)
    uniform = rng.uniform(BOX[:, 0], BOX[:, 1], size=(n, 3))
    corners = np.array(list(itertools.product(*BOX)))
    edges = []
    for axis in range(3):
        for others in itertools.product(*np.delete(BOX, axis, axis=0)):
            for value in np.linspace(BOX[axis, 0], BOX[axis, 1], 10):
                point = list(others)
                point.insert(axis, value)
                edges.append(point)
    return np.vstack([uniform, corners, np.array(edges)])


class Audit(NamedTuple):
    candidates: np.ndarray
    accepted: np.ndarray  # the gate's verdicts, as the tuner's screen gets them
    radius: np.ndarray  # each candidate's spectral radius, from numpy's eigenvalues
    verdicts: list[dict]
    rho: float

    @property
    def false_accepts(self) -> np.ndarray:
        return self.candidates[self.accepted & (self.radius >= 1.0)]

    @property
    def uncertified_fast(self) -> list[dict]:
        """Candidates that decay faster than rho and still got no certificate."""
        fast = self.radius < self.rho
        return [v for v, f in zip(self.verdicts, fast, strict=True) if f and "no certificate" in v["reason"]]


def audit(n: int) -> Audit:
    gate = StabilityGate(Config())
    candidates = draw_sample(n)
    rows = [(*row, None) for row in candidates]  # gate.check(*row, cross_check=False) per row, as screen()
    verdicts = list(verdict_stream(rows, Config(), cross_check=False))
    accepted = np.array([v["accepted"] for v in verdicts])
    radius = np.array([np.max(np.abs(np.linalg.eigvals(gate.loop(*row).a))) for row in candidates])
    assert np.array_equal(accepted[:50], gate.screen(candidates[:50]))
    return Audit(candidates, accepted, radius, verdicts, gate.rho)


@pytest.mark.slow
def test_no_false_accepts_over_three_thousand_candidates():
    result = audit(TEST_SAMPLE)
    assert len(result.false_accepts) == 0, result.false_accepts
    assert np.all(result.radius[result.accepted] < result.rho)
    # and the gate is not merely timid: about 5.5 % of the box is unstable, and almost every candidate
    # that decays faster than rho gets its certificate (then it is judged on its modulus margin)
    assert np.count_nonzero(result.radius >= 1.0) > 0.04 * TEST_SAMPLE
    fast = np.count_nonzero(result.radius < result.rho)
    assert len(result.uncertified_fast) <= 0.005 * fast, result.uncertified_fast[:3]
    assert 0.85 < result.accepted.mean() < 0.95
