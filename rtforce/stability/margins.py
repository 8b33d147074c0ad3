"""Cross-checks of a certificate: python-control's classical margins of the same discrete loop.

The loop is ``L_F(z)``, the force path opened at the measurement with the position loop closed,
built as a discrete state-space model (sample time ts) that contains the bus's one-sample delay as
the state ``applied_voltage`` (w_{k+1} = u_k), and the ZOH plant. python-control's
``stability_margins`` is called on its frequency response on a dense logarithmic grid
(``method="frd"``, crossings refined by interpolation): its polynomial method falls back to the
same anyway, warning about badly conditioned coefficients (the current pole sits at z ~ 1e-4
next to modes at z ~ 0.9998).

The margins keep python-control's sign (a negative phase margin: the crossover is past -180 deg).
They describe a stable closed loop only; the gate does not report them for an unstable one.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from rtforce.stability.model import ClosedLoop

__all__ = ["ClassicalMargins", "certified_margins", "classical_margins"]

GRID_POINTS = 600  # ~110 per decade; crossings and the minimum of |1 + L| are refined between points
LOWEST_FREQUENCY = 1e-2  # rad/s; L_F has no integrator (its DC gain is k_env / K), nothing crosses below


@dataclass(frozen=True)
class ClassicalMargins:
    """python-control's answer. ``gain_margins`` lists every crossing of the negative real axis."""

    gain_margin: float  # smallest gain-increase margin (> 1), inf if the plot never crosses beyond
    gain_margins: tuple[float, ...]
    phase_margin_deg: float  # at the crossover nearest to -180 deg, python-control's sign; inf if none
    modulus_margin: float  # min |1 + L|, i.e. 1 / ||S||_inf on the grid
    crossover_rad_s: float


def certified_margins(gamma: float) -> tuple[float, float, float]:
    """(modulus margin, gain margin, phase margin in degrees) guaranteed by ||S||_inf <= gamma.

    |1 + L| >= m = 1/gamma everywhere: the Nyquist plot crosses the negative real axis only at
    |L| <= 1 - m or |L| >= 1 + m, so any gain factor in (1/(1+m), 1/(1-m)) keeps it stable
    (upper gain margin gamma / (gamma - 1)); and at |L| = 1 the phase is at least 2 asin(m/2)
    away from -180 deg.
    """
    if not (math.isfinite(gamma) and gamma > 0):
        return 0.0, 1.0, 0.0
    m = 1.0 / gamma
    gain = math.inf if m >= 1.0 else 1.0 / (1.0 - m)
    phase = 180.0 if m >= 2.0 else math.degrees(2.0 * math.asin(m / 2.0))
    return m, gain, phase


def classical_margins(loop: ClosedLoop) -> ClassicalMargins:
    """python-control's gain, phase and stability (modulus) margins of L_F."""
    import control

    system = control.ss(loop.a_open, loop.b[:, None], loop.c_open[None, :], 0.0, dt=loop.ts)
    nyquist = math.pi / loop.ts
    omega = np.logspace(math.log10(LOWEST_FREQUENCY), math.log10(nyquist), GRID_POINTS)[:-1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        response = control.frd(system, omega)
        gms, pms, sms, _, wgc, _ = control.stability_margins(response, returnall=True, method="frd")
    gms = np.atleast_1d(np.asarray(gms, dtype=float))
    pms = np.atleast_1d(np.asarray(pms, dtype=float))
    above = gms[gms > 1.0]
    data = getattr(response, "frdata", None)
    if data is None:  # python-control < 0.10.2
        data = response.fresp
    modulus = float(np.min(np.abs(1.0 + data[0, 0])))
    if len(np.atleast_1d(sms)):
        modulus = min(modulus, float(np.min(sms)))
    if len(pms):
        index = int(np.argmin(np.abs(pms)))
        phase, crossover = float(pms[index]), float(np.atleast_1d(wgc)[index])
    else:
        phase, crossover = math.inf, math.nan
    return ClassicalMargins(
        gain_margin=float(np.min(above)) if len(above) else math.inf,
        gain_margins=tuple(float(g) for g in gms),
        phase_margin_deg=phase,
        modulus_margin=modulus,
        crossover_rad_s=crossover,
    )
