"""One signal's facts as the DBC states them, in a module without cantools: :mod:`bus.frames`
reads them from the DBC, :mod:`rtforce.core.dbc_facts` keeps them between runs, and both hand out
this one type."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SignalFacts"]


@dataclass(frozen=True, slots=True)
class SignalFacts:
    """One signal's physical scale and the range the frame can carry, in its unit."""

    scale: float
    minimum: float
    maximum: float
    unit: str
