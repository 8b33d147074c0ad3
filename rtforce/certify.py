"""Certified gains: the file that carries (M, K, B) from a tuning run to the gateway.

``rtforce certify`` writes it; ``rtforce gateway`` refuses gains that do not come in one. The file
holds the gains, the stability gate's verdict, with ``--k-env-range`` the interval certificate
(``certified_interval``: the gate's verdict for every k_env in [k_lo, k_hi]), what they were
certified for (the parts of the configuration the gate's model depends on: rate, plant model,
the assumed k_env ([model]), PI gains, the gate's thresholds and solvers) and two SHA-256 hashes:

- ``certified_for_hash``: of ``certified_for`` alone. The gateway computes it from its own
  configuration; a different value means "certified for another configuration", and
  :func:`conditions_mismatch` names the fields that differ.
- ``hash``: of everything else in the file, so an edited or truncated file is refused.

The hashes are integrity checks, not signatures: anyone who can write the file can recompute them.
Who may write ``/etc/rtforce`` is the file system's business (docs/deployment.md).

This module never imports cvxpy at import time (the gate is loaded inside :func:`certify` and
:func:`recheck`), so the gateway can read certificates without it.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rtforce import __version__
from rtforce.core.config import Config, gains_problem
from rtforce.core.errors import UsageError

__all__ = [
    "FORMAT",
    "CertifiedGains",
    "certification_conditions",
    "certify",
    "conditions_hash",
    "conditions_mismatch",
    "gains_from_file",
    "load_certified",
    "recheck",
]

FORMAT = "rtforce-certified-gains"
VERSION = 1
GAIN_NAMES = ("mass", "spring", "damper")

# condition key -> where it lives in the configuration (for messages)
_WHERE = {
    "rate_hz": "[loop] rate_hz",
    "plant_model": "[plant] model",
    "k_env": "[model] k_env",
    "kp": "[pi] kp",
    "ki": "[pi] ki",
}


def _canonical(payload: Any) -> bytes:
    return json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _sha256(payload: Any) -> str:
    return "sha256:" + hashlib.sha256(_canonical(payload)).hexdigest()


def certification_conditions(config: Config) -> dict[str, Any]:
    """What a verdict depends on: the gate's model and thresholds (StabilityGate's inputs)."""
    gate = config.gate
    return {
        "rate_hz": config.loop.rate_hz,
        "plant_model": config.plant.model,
        "k_env": config.model.k_env,
        "kp": config.pi.kp,
        "ki": config.pi.ki,
        "gate": {
            "decay_rate": gate.decay_rate,
            "min_modulus_margin": gate.min_modulus_margin,
            "lmi_margin": gate.lmi_margin,
            "solver": gate.solver,
            "fallback_solver": gate.fallback_solver,
        },
    }


def conditions_hash(config: Config) -> str:
    return _sha256(certification_conditions(config))


def conditions_mismatch(certified: dict[str, Any], config: Config) -> list[str]:
    """Each field where ``certified`` differs from ``config``: 'k_env: certified 1000, here 1500'."""
    here = certification_conditions(config)
    problems = []
    for key, value in here.items():
        if key == "gate":
            old = certified.get("gate") or {}
            for name, current in value.items():
                if old.get(name) != current:
                    problems.append(f"[gate] {name}: certified {old.get(name)!r}, here {current!r}")
        elif certified.get(key) != value:
            problems.append(f"{_WHERE[key]}: certified {certified.get(key)!r}, here {value!r}")
    return problems


@dataclass(frozen=True)
class CertifiedGains:
    """A certified gains file, read and checked against its own hashes (not yet a configuration)."""

    path: Path
    gains: tuple[float, float, float]
    verdict: dict[str, Any]
    certified_for: dict[str, Any]
    certified_for_hash: str
    hash: str
    payload: dict[str, Any]
    interval: tuple[float, float] | None = None  # (k_lo, k_hi) N/rad, when certified over one

    def covers(self, k_env: float) -> bool:
        """Whether the certified interval contains ``k_env`` (N/rad); False without an interval."""
        return self.interval is not None and self.interval[0] <= k_env <= self.interval[1]

    def check_for(self, config: Config) -> None:
        """Raise UsageError unless this certificate holds for ``config``."""
        if self.certified_for_hash == conditions_hash(config):
            return
        problems = conditions_mismatch(self.certified_for, config) or ["the certified_for hash differs"]
        raise UsageError(
            f"gains {self.path}: certified for another configuration: {'; '.join(problems)} "
            f"(re-certify: rtforce certify --from {self.path} --config CONFIG --out {self.path})"
        )


def _valid_gains(values: Any, where: str) -> tuple[float, float, float]:
    try:
        gains = tuple(float(values[name]) for name in GAIN_NAMES)
    except (KeyError, TypeError, ValueError):
        raise UsageError(f"{where}: needs numbers mass, spring, damper") from None
    problem = gains_problem(gains)
    if problem:
        raise UsageError(f"{where}: {problem}, got {list(gains)}")
    return gains  # type: ignore[return-value]


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"{what} {path}: no such file") from None
    except IsADirectoryError:
        raise UsageError(f"{what} {path}: is a directory") from None
    except (OSError, UnicodeDecodeError) as err:
        raise UsageError(f"{what} {path}: cannot read: {err}") from None
    except json.JSONDecodeError as err:
        raise UsageError(f"{what} {path}: not JSON: {err}") from None


def gains_from_file(path: str | Path) -> tuple[tuple[float, float, float], str]:
    """(M, K, B) and the kind of file: a ``rtforce tune --json`` result ('tune'), a
    ``rtforce hil --tune`` report.json ('hil') or a certified gains file ('certified')."""
    path = Path(path)
    data = _read_json(path, "--from")
    if not isinstance(data, dict):
        raise UsageError(f"--from {path}: expected a JSON object")
    if data.get("format") == FORMAT:
        return _valid_gains(data.get("gains"), f"--from {path}: gains"), "certified"
    if isinstance(data.get("tune"), dict) and "best" in data["tune"]:
        return _valid_gains(data["tune"]["best"], f"--from {path}: tune.best"), "hil"
    if "best" in data:
        return _valid_gains(data["best"], f"--from {path}: best"), "tune"
    hint = " (a hil report has a 'tune' section only after `rtforce hil --tune`)" if "faults" in data else ""
    raise UsageError(
        f"--from {path}: no gains found: expected a `rtforce tune --json` result ('best'), a "
        f"`rtforce hil --tune` report.json ('tune.best') or a certified gains file{hint}"
    )


def certify(
    config: Config,
    gains: tuple[float, float, float],
    *,
    source: dict[str, Any] | None = None,
    k_env_range: tuple[float, float] | None = None,
) -> tuple[bool, dict[str, Any]]:
    """Run the gate on ``gains`` for ``config``: (accepted, the certified gains file's payload).

    With ``k_env_range`` (k_lo, k_hi) N/rad the gains must also be certified for every stiffness
    of that interval, and the payload carries that verdict as ``certified_interval`` (UsageError for
    an interval outside the envelope). The payload is only meant to be written when accepted; it is
    returned either way so that the caller can show the verdict.
    """
    from rtforce.stability.gate import StabilityGate

    gate = StabilityGate(config)
    verdict = gate.check(*gains, cross_check=True).to_json()
    accepted = bool(verdict["accepted"])
    body = {
        "format": FORMAT,
        "version": VERSION,
        "gains": dict(zip(GAIN_NAMES, (float(g) for g in gains), strict=True)),
        "verdict": verdict,
        "certified_for": certification_conditions(config),
        "certified_for_hash": conditions_hash(config),
        "source": source or {},
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "rtforce_version": __version__,
    }
    if k_env_range is not None:
        interval = gate.check_interval(*gains, *k_env_range).to_json()
        body["certified_interval"] = interval
        accepted = accepted and bool(interval["accepted"])
    body["hash"] = _sha256(body)
    return accepted, body


def load_certified(path: str | Path) -> CertifiedGains:
    """Read a certified gains file; raise UsageError when it is not one, or not intact, or rejected."""
    path = Path(path)
    data = _read_json(path, "gains")
    certify_hint = f"certify them first: rtforce certify --from {path} --config CONFIG --out gains.json"
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise UsageError(f"gains {path}: not a certified gains file (no format {FORMAT!r}); {certify_hint}")
    if data.get("version") != VERSION:
        raise UsageError(
            f"gains {path}: certified gains format version {data.get('version')!r}, not {VERSION}"
        )
    missing = [
        k for k in ("gains", "verdict", "certified_for", "certified_for_hash", "hash") if k not in data
    ]
    if missing:
        raise UsageError(f"gains {path}: uncertified: missing {', '.join(missing)}; {certify_hint}")
    body = {key: value for key, value in data.items() if key != "hash"}
    try:
        content_hash = _sha256(body)
    except ValueError as err:
        raise UsageError(f"gains {path}: not strict JSON: {err}") from None
    if content_hash != data["hash"]:
        raise UsageError(f"gains {path}: the file was edited or is damaged (hash mismatch); re-certify it")
    if (
        not isinstance(data["certified_for"], dict)
        or _sha256(data["certified_for"]) != data["certified_for_hash"]
    ):
        raise UsageError(f"gains {path}: certified_for does not match certified_for_hash; re-certify it")
    gains = _valid_gains(data["gains"], f"gains {path}: gains")
    verdict = data["verdict"]
    if not isinstance(verdict, dict) or verdict.get("accepted") is not True:
        reason = verdict.get("reason") if isinstance(verdict, dict) else None
        raise UsageError(f"gains {path}: uncertified: the stability gate rejected them ({reason})")
    said = tuple(verdict.get(name) for name in GAIN_NAMES)
    if said != gains:
        raise UsageError(f"gains {path}: the verdict is for {list(said)}, not for the gains {list(gains)}")
    return CertifiedGains(
        path,
        gains,
        verdict,
        data["certified_for"],
        data["certified_for_hash"],
        data["hash"],
        data,
        interval=_certified_interval(data.get("certified_interval"), gains, path),
    )


def _certified_interval(
    interval: Any, gains: tuple[float, float, float], path: Path
) -> tuple[float, float] | None:
    """(k_lo, k_hi) of an accepted interval verdict for ``gains``, None without one, else UsageError."""
    if interval is None:
        return None
    if not isinstance(interval, dict) or interval.get("accepted") is not True:
        reason = interval.get("reason") if isinstance(interval, dict) else None
        raise UsageError(f"gains {path}: the interval certificate is not an accepted verdict ({reason})")
    if tuple(interval.get(name) for name in GAIN_NAMES) != gains:
        raise UsageError(f"gains {path}: the interval certificate is for other gains")
    bounds = interval.get("k_lo"), interval.get("k_hi")
    if not all(isinstance(b, int | float) and math.isfinite(b) for b in bounds) or not bounds[0] < bounds[1]:
        raise UsageError(f"gains {path}: the interval certificate has no interval k_lo < k_hi")
    return float(bounds[0]), float(bounds[1])


def recheck(config: Config, gains: tuple[float, float, float]) -> dict[str, Any]:
    """The gate's verdict now (no python-control cross-check), JSON-ready, with its
    ``certificate_source``: solved, or a certificate solved before for the same gains and
    configuration, read from the certificate store and proved again in float64 against the LMIs
    (:class:`~rtforce.stability.screen.CertifiedGate`; no cvxpy then: a restarted gateway re-checks
    in milliseconds)."""
    from rtforce.stability.screen import CertifiedGate

    return _recheck_json(CertifiedGate(config).certify(gains))


def recheck_stored(config: Config, gains: tuple[float, float, float]) -> dict[str, Any] | None:
    """:func:`recheck`'s verdict when the certificate store holds an accepted one for ``gains``
    whose matrices prove it again; None when only a solve can decide. Never imports cvxpy, so the
    gateway runs it in its own process and starts a one-shot process only to solve."""
    from rtforce.stability.screen import CertifiedGate

    verdict = CertifiedGate(config).stored_verdict(gains)
    return None if verdict is None else _recheck_json(verdict)


def _recheck_json(verdict: Any) -> dict[str, Any]:
    return {**verdict.to_json(), "certificate_source": verdict.certificate_source}
