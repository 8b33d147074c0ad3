"""The certificate store: the gate's verdicts and the matrices that prove them, kept between runs.

A warm ``rtforce tune --offline`` finds the same gains as the run before it, and solving their
certificate again costs little; importing cvxpy to do it costs most of the run (docs/performance.md).
:class:`~rtforce.stability.screen.CertifiedGate` therefore writes every verdict it solves here, with
the Lyapunov and bounded-real matrices (P, Q) that prove an accepted one, and reads it back
instead of solving when the same question is asked again. The store is not trusted:

- An accepted verdict read back counts only if its matrices prove it again: the closed loop is
  rebuilt from the configuration (:mod:`rtforce.stability.model`, no cvxpy), the gate's
  pre-filters run, and P and Q go through the float64 check that every solver's answer goes
  through before it counts (:mod:`rtforce.stability.lmi`: P >= I/2, A'PA - rho^2 P <= -(eps/2) I,
  the bounded-real inequality with Q, same margins), at each stiffness, or at both ends of each
  piece of an interval (which must tile it). The verdict so rebuilt must then be the one stored
  (reason, solver, pieces, P digest exactly, gamma and spectral radius within 1e-9 relative).
  Anything else (a file that cannot be read or parsed, another key, a field missing, a matrix that
  does not prove it, a different verdict) is a miss: the certificate is solved with cvxpy, as
  without a store, and the entry rewritten.
- A stored rejection is returned as a rejection: refusing is always safe.

So no gains reach a loop without a certificate that the float64 check accepted in this process;
the matrices were found by the solver (cvxpy/Clarabel) in an earlier one.

The key of an entry (:func:`gate_context`, :func:`point_key`, :func:`interval_key`): the gains and
the stiffness set or interval (floats by ``repr``, exact), the maximum number of pieces, every
value the gate reads from the configuration (``[gate]``, ``[loop]`` sample time, ``[pi]`` Kp and
Ki, ``[model] k_env_range``, the discretized plant's matrices), the gate's H-infinity margin, and
:func:`code_digest`: the sha256 of the certificate code's source files and of the installed
cvxpy and clarabel. An edit of the gate is a new key.

Where: ``certificates/`` in the compile cache's folder (:func:`rtforce.core.jit.data_folder`), one
small JSON file per key, named by the key's sha256; off when that cache is off
(``RTFORCE_NUMBA_CACHE=0``) or has no folder. ``$RTFORCE_CERTIFICATE_STORE`` overrides both: a
folder of its own, or ``0`` for no store. Writes go to a temporary file renamed into place
(``os.replace``), so processes that write at once (a sweep's pool) never leave a torn entry: a
reader sees the old file or the new one. At most :data:`MAX_ENTRIES` entries are kept (the least
recently used go first), and the folder goes with its digest folder when the compile cache prunes
it. A store that cannot be written is a store that misses, never an error.

numpy and the standard library only: reading the store imports no solver.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rtforce.core.config import Config
from rtforce.core.files import replace_atomically
from rtforce.core.jit import data_folder, sources_digest
from rtforce.stability.model import N_STATES
from rtforce.stability.verdicts import REVERIFIED_SOURCE, STORED_REJECTION_SOURCE

if TYPE_CHECKING:
    from rtforce.core.physics import DiscretePlant
    from rtforce.stability.gate import StabilityGate, Verdict
    from rtforce.stability.interval_gate import IntervalVerdict

__all__ = [
    "CODE_MODULES",
    "FOLDER_NAME",
    "MAX_ENTRIES",
    "CertificateStore",
    "code_digest",
    "gate_context",
    "interval_key",
    "point_key",
]

FOLDER_NAME = "certificates"
#: A folder of its own for the store, or ``0`` for no store (a benchmark's fresh campaigns).
STORE_VARIABLE = "RTFORCE_CERTIFICATE_STORE"
FORMAT = 1  # of an entry; another format is a miss
MAX_ENTRIES = 512  # entries kept (about 3 kB each at one stiffness, up to ~20 kB for 8 pieces)
_PRUNE_TO = MAX_ENTRIES * 3 // 4
_STALE_TEMPORARY_S = 3600.0  # a temporary file this old was left by a process that died writing it
_RELATIVE = 1e-9  # how close a re-checked gamma or spectral radius must be to the stored one
#: The modules whose source a certificate depends on: the gate, its LMIs and their checks, the
#: model of the loop (with the laws' impedance filter and the plant's discretization), the store.
CODE_MODULES: tuple[str, ...] = (
    "rtforce.stability.certificates",
    "rtforce.stability.gate",
    "rtforce.stability.interval",
    "rtforce.stability.interval_gate",
    "rtforce.stability.lmi",
    "rtforce.stability.margins",
    "rtforce.stability.model",
    "rtforce.stability.screen",
    "rtforce.stability.store",
    "rtforce.stability.verdicts",
    "rtforce.laws",
    "rtforce.core.physics",
)
_SOLVER_PACKAGES = ("cvxpy", "clarabel")  # their install: a new solver may answer a refusal otherwise


@functools.cache
def code_digest() -> str | None:
    """sha256 of :data:`CODE_MODULES`' source and of the solvers' installs; None if unreadable
    (found without importing them: :func:`rtforce.core.jit.sources_digest`)."""
    return sources_digest(f"rtforce certificate store {FORMAT}\0", _SOLVER_PACKAGES, CODE_MODULES)


def _exact(value: Any) -> Any:
    """A key's value as JSON, floats by repr (exact, and NaN or infinity spelt out)."""
    if isinstance(value, float | np.floating):
        return repr(float(value))
    if isinstance(value, np.ndarray):
        return _exact(value.tolist())
    if isinstance(value, list | tuple):
        return [_exact(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _exact(v) for k, v in value.items()}
    return value


def gate_context(config: Config, plant: DiscretePlant, hinf_margin: float) -> dict | None:
    """What every key of ``config``'s gate shares: the values the gate reads, and the code's digest
    (None when the code cannot be read: no store then)."""
    digest = code_digest()
    if digest is None:
        return None
    return {
        "format": FORMAT,
        "code": digest,
        "gate": _exact(asdict(config.gate)),
        "ts": _exact(config.loop.ts),
        "kp": _exact(config.pi.kp),
        "ki": _exact(config.pi.ki),
        "k_env_range": _exact(tuple(config.model.k_env_range)),
        "plant": _exact({"ad": plant.ad, "bd": plant.bd, "ts": plant.ts}),
        "hinf_margin": _exact(hinf_margin),
    }


def point_key(context: dict, gains: Sequence[float], stiffnesses: Sequence[float]) -> dict:
    """The key of :meth:`StabilityGate.check`'s verdict for ``gains`` at ``stiffnesses``."""
    return {**context, "kind": "point", "gains": _exact(tuple(gains)), "k_env": _exact(tuple(stiffnesses))}


def interval_key(context: dict, gains: Sequence[float], k_lo: float, k_hi: float, max_pieces: int) -> dict:
    """The key of :meth:`StabilityGate.check_interval`'s verdict for ``gains`` over [k_lo, k_hi]."""
    return {
        **context,
        "kind": "interval",
        "gains": _exact(tuple(gains)),
        "interval": _exact((k_lo, k_hi)),
        "max_pieces": int(max_pieces),
    }


class CertificateStore:
    """Entries under ``folder`` (None: a store that is off, every read a miss, writes dropped)."""

    def __init__(self, folder: Path | None) -> None:
        self.folder = folder

    @classmethod
    def default(cls) -> CertificateStore:
        """The store named by ``$RTFORCE_CERTIFICATE_STORE`` (a folder, or ``0`` for none), else
        the one in the compile cache's folder (off with the cache: ``RTFORCE_NUMBA_CACHE=0``)."""
        named = os.environ.get(STORE_VARIABLE, "").strip()
        if named:
            return cls(None if named.lower() in ("0", "off", "no", "false") else Path(named))
        return cls(data_folder(FOLDER_NAME))

    @property
    def enabled(self) -> bool:
        return self.folder is not None

    def path(self, key: dict) -> Path:
        name = hashlib.sha256(json.dumps(key, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
        assert self.folder is not None
        return self.folder / f"{name[:40]}.json"

    def read(self, key: dict) -> dict | None:
        """The entry stored for ``key`` (its verdict and matrices, not yet checked), or None."""
        if self.folder is None:
            return None
        path = self.path(key)
        try:
            entry = json.loads(path.read_text())
        except (OSError, ValueError, UnicodeDecodeError):
            return None
        if not isinstance(entry, dict) or entry.get("key") != key:
            return None
        with contextlib.suppress(OSError):
            os.utime(path)  # used: kept longer by the pruning
        return entry

    def write(self, key: dict, verdict: Any, matrices: list[dict]) -> None:
        """Store ``verdict`` (a dataclass) and the ``matrices`` that prove it; never raises."""
        if self.folder is None:
            return
        entry = {"key": key, "verdict": _verdict_fields(verdict), "matrices": matrices}
        try:
            text = json.dumps(entry)  # floats by repr: read back bit for bit
            self.folder.mkdir(parents=True, exist_ok=True)
            replace_atomically(self.path(key), text)
        except (OSError, TypeError, ValueError):
            return
        self._prune()

    def _prune(self) -> None:
        """Keep the :data:`MAX_ENTRIES` entries used last (down to 3/4 of it when over); remove
        temporary files left by a process that died writing. Races with other processes are
        harmless: a file already gone is skipped, a reader of a removed file misses."""
        assert self.folder is not None
        try:
            with os.scandir(self.folder) as scan:
                listed = [(entry.stat().st_mtime, entry.name) for entry in scan if entry.is_file()]
        except OSError:
            return
        now = time.time()
        stale = [
            name for mtime, name in listed if name.startswith(".tmp-") and now - mtime > _STALE_TEMPORARY_S
        ]
        entries = sorted((item for item in listed if not item[1].startswith(".")), reverse=True)
        if len(entries) > MAX_ENTRIES:
            stale += [name for _, name in entries[_PRUNE_TO:]]
        for name in stale:
            with contextlib.suppress(OSError):
                (self.folder / name).unlink()


def _verdict_fields(verdict: Any) -> dict:
    values = asdict(verdict)
    values.pop("certificate_source", None)
    return values


_FIELD_TYPES = {"float": (float, int), "str": (str,), "bool": (bool,)}


def _verdict_from(cls: type, values: Any) -> Any:
    """``cls(**values)`` with exactly ``cls``'s stored fields, each of its type, or None."""
    stored = [f for f in fields(cls) if f.name != "certificate_source"]
    if not isinstance(values, dict) or set(values) != {f.name for f in stored}:
        return None
    for f in stored:
        kinds = _FIELD_TYPES.get(str(f.type))
        value = values[f.name]
        if kinds is not None and not (
            isinstance(value, kinds) and (bool in kinds or not isinstance(value, bool))
        ):
            return None
    return cls(**values)


def _matrix(value: Any) -> np.ndarray:
    matrix = np.array(value, dtype=float)
    if matrix.shape != (N_STATES, N_STATES):
        raise ValueError(f"a {matrix.shape} matrix, {N_STATES} x {N_STATES} expected")
    return matrix


def _close(a: float, b: float) -> bool:
    return a == b or (math.isfinite(a) and math.isfinite(b) and math.isclose(a, b, rel_tol=_RELATIVE))


def point_matrices(certificates: Sequence[tuple[float, Any]]) -> list[dict]:
    """The stored form of :meth:`StabilityGate.check_with_certificates`' certificates (those with
    verified matrices)."""
    return [
        {"k_env": float(k_env), "p": c.p.tolist(), "q": c.q.tolist(), "solver": c.solver}
        for k_env, c in certificates
        if c.decay and c.p is not None and c.q is not None
    ]


def interval_matrices(pieces: Sequence[tuple[float, float, Any]]) -> list[dict]:
    """The stored form of the certified pieces of :meth:`StabilityGate.check_interval_with_certificates`."""
    return [
        {"k_lo": float(a), "k_hi": float(b), "p": c.p.tolist(), "q": c.q.tolist(), "solver": c.solver}
        for a, b, c in pieces
        if c.decay and c.p is not None and c.q is not None
    ]


def stored_point(entry: dict, gate: StabilityGate, gains: tuple[float, float, float]) -> Verdict | None:
    """The verdict an ``entry`` read for ``gains`` stands for: a stored rejection as it is, an
    accepted verdict only if its matrices prove it again (:meth:`StabilityGate.recheck`) for the
    stored reason, solver, stiffness and rate, at the stored spectral radius; None otherwise
    (solve). Its bound is the one the matrices prove here, never the stored number: another
    machine's float64 check of a Q near the repair threshold can prove another gamma from the same
    matrices (docs/stability.md), and a claimed gamma is only a claim."""
    from rtforce.stability.gate import Verdict

    stored = _verdict_from(Verdict, entry.get("verdict"))
    if stored is None or (stored.mass, stored.spring, stored.damper) != gains:
        return None
    if stored.accepted is False:
        return replace(stored, certificate_source=STORED_REJECTION_SOURCE)
    if stored.accepted is not True:
        return None
    try:
        matrices = {
            float(item["k_env"]): (_matrix(item["p"]), _matrix(item["q"]), str(item["solver"]))
            for item in entry["matrices"]
        }
    except (KeyError, TypeError, ValueError):
        return None
    verdict = gate.recheck(*gains, matrices)
    if verdict is None or not (
        verdict.reason == stored.reason
        and verdict.solver == stored.solver
        and verdict.k_env == stored.k_env
        and verdict.rho == stored.rho
        and _close(verdict.spectral_radius, stored.spectral_radius)
    ):
        return None
    return replace(verdict, certificate_source=REVERIFIED_SOURCE)


def stored_interval(
    entry: dict,
    gate: StabilityGate,
    gains: tuple[float, float, float],
    k_lo: float,
    k_hi: float,
    max_pieces: int,
) -> IntervalVerdict | None:
    """As :func:`stored_point`, for a verdict over [k_lo, k_hi] (:meth:`StabilityGate.recheck_interval`)."""
    from rtforce.stability.interval_gate import IntervalVerdict

    values = entry.get("verdict")
    if isinstance(values, dict) and isinstance(values.get("pieces"), list):
        try:
            values = {**values, "pieces": tuple((float(a), float(b)) for a, b in values["pieces"])}
        except (TypeError, ValueError):
            return None
    stored = _verdict_from(IntervalVerdict, values)
    if stored is None or (stored.mass, stored.spring, stored.damper) != gains:
        return None
    if stored.accepted is False:
        return replace(stored, certificate_source=STORED_REJECTION_SOURCE)
    if stored.accepted is not True:
        return None
    try:
        pieces = tuple(
            (
                float(item["k_lo"]),
                float(item["k_hi"]),
                _matrix(item["p"]),
                _matrix(item["q"]),
                str(item["solver"]),
            )
            for item in entry["matrices"]
        )
    except (KeyError, TypeError, ValueError):
        return None
    verdict = gate.recheck_interval(*gains, k_lo, k_hi, pieces, max_pieces=max_pieces)
    if verdict is None or not (
        verdict.reason == stored.reason
        and verdict.status == stored.status
        and verdict.solver == stored.solver
        and verdict.pieces == stored.pieces
        and verdict.p_digest == stored.p_digest
        and (verdict.k_lo, verdict.k_hi, verdict.rho) == (stored.k_lo, stored.k_hi, stored.rho)
        and _close(verdict.gamma, stored.gamma)
        and _close(verdict.spectral_radius, stored.spectral_radius)
    ):
        return None
    return replace(verdict, certificate_source=REVERIFIED_SOURCE)
