"""python-control's margins keep their sign, and are null for an unstable closed loop."""

from __future__ import annotations

import math

import pytest

from rtforce.core.config import Config
from rtforce.stability.gate import StabilityGate
from rtforce.stability.margins import classical_margins

# open loop stable, closed loop unstable: python-control's phase margin is negative (about -14 deg)
PAST_MINUS_180 = (6.0, 8.46, 20.8)
# closed loop unstable, yet python-control reports +47 deg and an infinite gain margin
MISLEADING = (0.01, 0.01, 1.0)


@pytest.fixture(scope="module")
def gate() -> StabilityGate:
    return StabilityGate(Config())


def test_a_phase_margin_past_minus_180_stays_negative(gate):
    margins = classical_margins(gate.loop(*PAST_MINUS_180))
    assert margins.phase_margin_deg == pytest.approx(-13.9, abs=1.0)


@pytest.mark.parametrize("gains", [PAST_MINUS_180, MISLEADING])
def test_an_unstable_loop_reports_null_margins(gate, gains):
    verdict = gate.check(*gains)
    assert not verdict.accepted and verdict.reason.startswith("unstable")
    assert math.isnan(verdict.pc_phase_margin_deg) and math.isnan(verdict.pc_gain_margin)
    payload = verdict.to_json()
    assert payload["pc_phase_margin_deg"] is None
    assert payload["pc_gain_margin"] is None
    assert payload["pc_modulus_margin"] is None


def test_a_stable_loop_keeps_its_positive_margins(gate):
    verdict = gate.check(0.01, 0.1, 9.263)
    assert verdict.pc_phase_margin_deg == pytest.approx(18.77, abs=0.05)
    assert verdict.pc_gain_margin == pytest.approx(4.025, abs=0.01)
