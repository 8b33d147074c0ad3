"""The gain memory: certified gains remembered per stiffness interval, in one JSON file.

Each entry holds gains (M, K, B) with the interval certificate that proves them stable for every
k_env in ``[k_lo, k_hi]`` N/rad, the stiffness they were tuned for and their fitness there. A
return to a known environment recalls its gains (:meth:`GainMemory.recall`) with no re-tuning.
``rtforce simulate --adapt`` and ``rtforce sweep`` write the file, ``rtforce gateway`` reads it
(``[gateway] gain_memory``). The format is defined in docs/adaptation.md:

    {"format": "rtforce-gain-memory", "version": 1, "entries": [
      {"k_lo": 2400.0, "k_hi": 3750.0, "k_tuned": 3000.0,
       "gains": {"mass": .., "spring": .., "damper": ..}, "fitness": 824.5,
       "certificate": {"accepted": true, "status": "certified", "reason": .., "k_lo": .., "k_hi": ..,
                       "spectral_radius": .., "rho": .., "gamma": .., "modulus_margin": ..,
                       "gain_margin": .., "phase_margin_deg": .., "solve_ms": .., "p_digest": "sha256:.."},
       "source": "simulate --adapt"}]}

An entry is valid only when its certificate is an accepted verdict for exactly its gains over
exactly its interval; :func:`load_memory` refuses a file with any other entry.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtforce.core.config import gains_problem
from rtforce.core.errors import UsageError
from rtforce.core.files import replace_atomically
from rtforce.stability.verdicts import INTERVAL_VERDICT_KEYS

__all__ = ["FORMAT", "VERSION", "GainMemory", "MemoryEntry", "load_memory", "save_memory"]

FORMAT = "rtforce-gain-memory"
VERSION = 1
GAIN_NAMES = ("mass", "spring", "damper")


@dataclass(frozen=True)
class MemoryEntry:
    """Gains certified over [k_lo, k_hi] N/rad, tuned for ``k_tuned`` N/rad, with their fitness there."""

    k_lo: float
    k_hi: float
    k_tuned: float
    gains: tuple[float, float, float]
    fitness: float
    certificate: dict[str, Any]
    source: str = ""

    def covers(self, k_env: float) -> bool:
        """Whether the certified interval contains ``k_env`` (N/rad)."""
        return self.k_lo <= k_env <= self.k_hi

    def to_json(self) -> dict[str, Any]:
        return {
            "k_lo": self.k_lo,
            "k_hi": self.k_hi,
            "k_tuned": self.k_tuned,
            "gains": dict(zip(GAIN_NAMES, self.gains, strict=True)),
            "fitness": self.fitness if math.isfinite(self.fitness) else None,
            "certificate": {key: self.certificate.get(key) for key in INTERVAL_VERDICT_KEYS},
            "source": self.source,
        }

    @classmethod
    def from_verdict(
        cls, verdict: dict[str, Any], k_tuned: float, fitness: float, source: str = ""
    ) -> MemoryEntry:
        """An entry from an accepted interval verdict's JSON (``IntervalVerdict.to_json()``)."""
        gains = tuple(float(verdict[name]) for name in GAIN_NAMES)
        entry = cls(
            float(verdict["k_lo"]),
            float(verdict["k_hi"]),
            float(k_tuned),
            gains,  # type: ignore[arg-type]
            float(fitness),
            {key: verdict.get(key) for key in INTERVAL_VERDICT_KEYS},
            source,
        )
        problem = _entry_problem(entry)
        if problem:
            raise ValueError(f"not a memory entry: {problem}")
        return entry


def _entry_problem(entry: MemoryEntry) -> str | None:
    """Why ``entry`` may not reach a loop, or None."""
    if not (math.isfinite(entry.k_lo) and math.isfinite(entry.k_hi) and 0 < entry.k_lo < entry.k_hi):
        return f"no interval 0 < k_lo < k_hi: [{entry.k_lo}, {entry.k_hi}]"
    problem = gains_problem(entry.gains)
    if problem:
        return problem
    cert = entry.certificate
    if cert.get("accepted") is not True:
        return f"the certificate is not accepted ({cert.get('reason')})"
    if (cert.get("k_lo"), cert.get("k_hi")) != (entry.k_lo, entry.k_hi):
        return "the certificate is for another interval"
    if not isinstance(cert.get("p_digest"), str) or not cert["p_digest"]:
        return "the certificate has no p_digest"
    return None


@dataclass
class GainMemory:
    """Certified gains per stiffness interval (in memory; :func:`load_memory`, :func:`save_memory`)."""

    entries: list[MemoryEntry] = field(default_factory=list)

    def recall(self, k_estimate: float) -> MemoryEntry | None:
        """The entry whose certified interval contains ``k_estimate`` (N/rad), None if none does;
        among several, the one tuned nearest to it (relative distance)."""
        covering = [e for e in self.entries if e.covers(k_estimate)]
        if not covering:
            return None
        return min(covering, key=lambda e: (abs(math.log(e.k_tuned / k_estimate)), e.fitness))

    def remember(self, entry: MemoryEntry) -> None:
        """Add ``entry``; an older entry tuned for a stiffness inside its interval is replaced."""
        problem = _entry_problem(entry)
        if problem:
            raise ValueError(f"cannot remember gains: {problem}")
        self.entries = [e for e in self.entries if not entry.covers(e.k_tuned)] + [entry]
        self.entries.sort(key=lambda e: e.k_tuned)

    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "entries": [e.to_json() for e in self.entries]}


def _entry_from_json(raw: Any, where: str) -> MemoryEntry:
    if not isinstance(raw, dict):
        raise UsageError(f"{where}: expected an object")
    try:
        gains = tuple(float(raw["gains"][name]) for name in GAIN_NAMES)
        fitness = raw.get("fitness")
        entry = MemoryEntry(
            float(raw["k_lo"]),
            float(raw["k_hi"]),
            float(raw["k_tuned"]),
            gains,  # type: ignore[arg-type]
            math.inf if fitness is None else float(fitness),
            dict(raw["certificate"]),
            str(raw.get("source", "")),
        )
    except (KeyError, TypeError, ValueError) as err:
        raise UsageError(f"{where}: missing or malformed field: {err}") from None
    problem = _entry_problem(entry)
    if problem:
        raise UsageError(f"{where}: {problem}")
    return entry


def load_memory(path: str | Path) -> GainMemory:
    """Read a gain memory file; a missing file is an empty memory; UsageError for anything else
    that is not a valid one (every entry is checked)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return GainMemory()
    except (OSError, UnicodeDecodeError) as err:
        raise UsageError(f"gain memory {path}: cannot read: {err}") from None
    except json.JSONDecodeError as err:
        raise UsageError(f"gain memory {path}: not JSON: {err}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise UsageError(f"gain memory {path}: not a gain memory file (no format {FORMAT!r})")
    if data.get("version") != VERSION:
        raise UsageError(f"gain memory {path}: format version {data.get('version')!r}, not {VERSION}")
    entries = data.get("entries")
    if not isinstance(entries, list):
        raise UsageError(f"gain memory {path}: 'entries' must be a list")
    memory = GainMemory()
    for index, raw in enumerate(entries):
        memory.remember(_entry_from_json(raw, f"gain memory {path}: entry {index}"))
    return memory


def save_memory(memory: GainMemory, path: str | Path) -> None:
    """Write ``memory`` atomically and durably (:func:`rtforce.core.files.replace_atomically`)."""
    path = Path(path)
    text = json.dumps(memory.to_json(), indent=2, allow_nan=False) + "\n"
    try:
        replace_atomically(path, text, durable=True)
    except OSError as err:
        raise UsageError(f"gain memory {path}: cannot write: {err.strerror}") from None
