"""Online estimate of the environment stiffness k in F = k * theta, with its own uncertainty.

Both the force and the motor angle arrive in the same ForceMeasurement frame, so the spring is
observable from the first sample of contact. The estimator is exponentially weighted least
squares (recursive least squares with forgetting, written with its sufficient statistics):

    k = sum(w F theta) / sum(w theta^2),    var(k) = sigma^2 / sum(w theta^2)

with sigma^2 the residual variance (floored at the sensors' quantization). It has no offset term:
the frame's angle is zero at contact, and an offset would leave k unobservable while the force
rests on one plateau (one equation, two unknowns).

- Forgetting is directional: a sample forgets old data in proportion to its own information
  ((F / F_INFORMATIVE)^2, at most 1), so a long rest at 0 N does not wash the estimate out.
- A change of spring shows as innovations ``F - k theta`` far outside their predicted spread
  (and beyond ``OUTLIER_SHARE`` of the force):
  such samples are held out of the statistics, and ``OUTLIER_RUN`` of them in a row restart the
  estimate from the new data alone.
- The estimate is *trusted* once its relative standard deviation is below ``trust_rel_std`` and
  it rests on at least ``TRUST_MIN_INFORMATION`` N^2 of force data, and only while it is
  confirmed: not after an outlier, and not after ``STALE_SAMPLES`` without a sample of at least
  ``F_CONFIRM`` (the spring may have changed while unloaded). The variance then reads infinite.

Pure functions over a float64 state array (:data:`ESTIMATOR_SIZE`; all zeros = no data yet),
compiled with numba; the control law calls :func:`stiffness_update` once per fresh measurement
and reads :func:`stiffness_estimate`.
"""

from __future__ import annotations

import math

import numpy as np

from rtforce.core.jit import njit

__all__ = [
    "ESTIMATOR_PARAMS",
    "ESTIMATOR_SIZE",
    "E_K",
    "E_TRUSTED",
    "E_VAR",
    "estimator_parameters",
    "stiffness_estimate",
    "stiffness_update",
]

# state indices: weighted sums, estimate, variance, trusted flag, outlier run, samples unloaded
E_STT, E_SFT, E_SFF, E_W, E_K, E_VAR, E_TRUSTED, E_OUTLIERS, E_UNLOADED = range(9)
ESTIMATOR_SIZE = 9

# parameter indices
P_FORGET, P_FLOOR_F2, P_FLOOR_T2, P_TRUST, P_PRIOR = range(5)
ESTIMATOR_PARAMS = 5

F_INFORMATIVE = 2.0  # N; a sample at or above this forgets old data at the full rate
TRUST_MIN_INFORMATION = 40.0  # N^2 of sum(w F^2): about ten samples at 2 N
OUTLIER_SIGMAS = 5.0  # innovation beyond this many predicted standard deviations is an outlier
OUTLIER_RUN = 3  # consecutive outliers that mean the spring has changed
# ...and at least this share of the force: a smaller change does not matter to the safety layer,
# and a sensor whose quantization the configuration understates must not read as a change
OUTLIER_SHARE = 0.05
F_CONFIRM = 0.25  # N; a sample this loaded confirms (or refutes) the estimate: > 10 noise sigmas
STALE_SAMPLES = 20  # samples below F_CONFIRM after which the estimate needs confirming again


def estimator_parameters(
    *,
    ts: float,
    memory: float,
    force_noise_std: float,
    force_resolution: float,
    position_resolution: float,
    trust_rel_std: float,
    k_prior: float,
) -> np.ndarray:
    """Pack the parameters: forgetting per sample from ``memory`` (s), noise floors, trust level."""
    params = np.zeros(ESTIMATOR_PARAMS)
    params[P_FORGET] = math.exp(-ts / memory)
    params[P_FLOOR_F2] = force_noise_std * force_noise_std + force_resolution * force_resolution / 12.0
    params[P_FLOOR_T2] = position_resolution * position_resolution / 12.0
    params[P_TRUST] = trust_rel_std
    params[P_PRIOR] = k_prior
    return params


@njit
def stiffness_estimate(est: np.ndarray, params: np.ndarray) -> tuple[float, float, bool]:
    """(k in N/rad, its variance, trusted); the prior with infinite variance before any data, an
    unconfirmed estimate (stale or after an outlier) with infinite variance."""
    if est[E_SFT] <= 0.0 or est[E_STT] <= 0.0:
        return params[P_PRIOR], math.inf, False
    if est[E_OUTLIERS] > 0.0 or (est[E_TRUSTED] > 0.5 and est[E_UNLOADED] >= STALE_SAMPLES):
        return est[E_K], math.inf, False
    return est[E_K], est[E_VAR], est[E_TRUSTED] > 0.5


@njit
def _restart(est: np.ndarray) -> None:
    est[E_STT] = 0.0
    est[E_SFT] = 0.0
    est[E_SFF] = 0.0
    est[E_W] = 0.0
    est[E_VAR] = math.inf
    est[E_TRUSTED] = 0.0
    est[E_OUTLIERS] = 0.0
    est[E_UNLOADED] = 0.0


@njit
def _residual_variance(est: np.ndarray, params: np.ndarray, k: float) -> float:
    """sigma^2 of F - k theta: the weighted residual, floored at the sensors' quantization (N^2)."""
    floor = params[P_FLOOR_F2] + k * k * params[P_FLOOR_T2]
    if est[E_W] <= 2.0:
        return floor
    residual = max(est[E_SFF] - k * est[E_SFT], 0.0) / (est[E_W] - 1.0)
    return max(residual, floor)


@njit
def _is_outlier(est: np.ndarray, params: np.ndarray, force: float, theta: float) -> bool:
    k = est[E_K]
    spread = _residual_variance(est, params, k) + theta * theta * est[E_VAR]
    innovation = abs(force - k * theta)
    return innovation > max(OUTLIER_SIGMAS * math.sqrt(spread), OUTLIER_SHARE * abs(force))


@njit
def stiffness_update(est: np.ndarray, params: np.ndarray, force: float, theta: float) -> None:
    """Add one measurement (force in N, angle in rad, same frame) to the estimate, in place."""
    if est[E_TRUSTED] > 0.5 and _is_outlier(est, params, force, theta):
        est[E_OUTLIERS] += 1.0
        if est[E_OUTLIERS] < OUTLIER_RUN:
            return
        _restart(est)
    else:
        est[E_OUTLIERS] = 0.0
    est[E_UNLOADED] = 0.0 if abs(force) >= F_CONFIRM else est[E_UNLOADED] + 1.0
    share = min((force / F_INFORMATIVE) ** 2, 1.0)
    keep = 1.0 - (1.0 - params[P_FORGET]) * share
    est[E_STT] = keep * est[E_STT] + theta * theta
    est[E_SFT] = keep * est[E_SFT] + force * theta
    est[E_SFF] = keep * est[E_SFF] + force * force
    est[E_W] = keep * est[E_W] + 1.0
    if est[E_STT] <= 0.0 or est[E_SFT] <= 0.0:
        return
    k = est[E_SFT] / est[E_STT]
    variance = _residual_variance(est, params, k) / est[E_STT]
    est[E_K] = k
    est[E_VAR] = variance
    informed = est[E_SFF] >= TRUST_MIN_INFORMATION
    est[E_TRUSTED] = 1.0 if informed and math.sqrt(variance) <= params[P_TRUST] * k else 0.0
