"""The gate's verdicts as JSON: their leading keys and the conversion, without any solver.

cvxpy-free, so the gain memory and the gateway read certificates without loading the gate.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any

__all__ = [
    "INTERVAL_VERDICT_KEYS",
    "REVERIFIED_SOURCE",
    "SOLVED_SOURCE",
    "STORED_REJECTION_SOURCE",
    "VERDICT_KEYS",
    "finite_or_none",
    "verdict_json",
]

# where a verdict's certificate came from (a verdict's ``certificate_source``; tune's JSON says it)
SOLVED_SOURCE = "solved"  # solved now (cvxpy, or Clarabel directly for an interval piece)
REVERIFIED_SOURCE = "stored, re-verified"  # the matrices of a past solve, checked again in float64
STORED_REJECTION_SOURCE = "stored rejection"  # a past refusal, read back (refusing is always safe)

# the keys of the CLI's verdict at one stiffness, in order; Verdict.to_json() has these and a few more
VERDICT_KEYS = (
    "accepted",
    "reason",
    "spectral_radius",
    "rho",
    "gamma",
    "modulus_margin",
    "gain_margin",
    "phase_margin_deg",
    "solve_ms",
)

# the keys of a verdict over a stiffness interval, in order (IntervalVerdict.to_json() leads with them)
INTERVAL_VERDICT_KEYS = (
    "accepted",
    "status",
    "reason",
    "k_lo",
    "k_hi",
    "spectral_radius",
    "rho",
    "gamma",
    "modulus_margin",
    "gain_margin",
    "phase_margin_deg",
    "solve_ms",
    "p_digest",
)


def finite_or_none(value: object) -> object:
    """``value``, or None for a non-finite float (strict JSON has no NaN or infinity)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def verdict_json(verdict: Any, leading: tuple[str, ...]) -> dict[str, Any]:
    """A verdict dataclass as strict-JSON-ready dict: the ``leading`` keys first, then the rest.

    Its ``certificate_source`` is left out: the verdict is the same wherever its matrices came from
    (a command that wants it says it beside the verdict, as tune's ``certificate_source``)."""
    raw = asdict(verdict)
    raw.pop("certificate_source", None)
    ordered = {key: raw.pop(key) for key in leading} | raw
    return {key: finite_or_none(value) for key, value in ordered.items()}
