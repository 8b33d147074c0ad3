"""The stability gate: cvxpy certificates before any gains are accepted (docs/stability.md).

Offline only. The controller process never imports this package (nor cvxpy); the names below are
loaded on first use, so ``rtforce.stability.model`` (numpy and scipy only) can be imported alone.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "ClosedLoop",
    "IntervalVerdict",
    "StabilityGate",
    "Verdict",
    "balance",
    "certified_margins",
    "certify_interval",
    "classical_margins",
    "closed_loop",
    "k_env_envelope",
    "make_gate_screen",
]

_WHERE = {
    "ClosedLoop": "model",
    "balance": "model",
    "closed_loop": "model",
    "certified_margins": "margins",
    "classical_margins": "margins",
    "StabilityGate": "gate",
    "Verdict": "gate",
    "make_gate_screen": "gate",
    "certify_interval": "gate",
    "IntervalVerdict": "interval_gate",
    "k_env_envelope": "interval_gate",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f"rtforce.stability.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'rtforce.stability' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
