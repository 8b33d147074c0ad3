"""Control laws: impedance filter, PI position loop, hybrid bang-bang safety layer.

The laws are small functions with explicit state, compiled with numba so that the very same code
runs one sample at a time inside the real-time loop (a few microseconds per call) and inside the
offline simulator for a whole swarm at once. They do no I/O and keep no hidden state.

Sign convention: the force error is ``e = reference - measured`` (N). The paper writes
``e_r = measured - reference`` (its pseudo-code sets U = -V when e_r > e_upper); both push the
force back toward the band: here ``e > +band`` (force too low) gives ``+V``.

Timing model (the same in simulation, lockstep and real time): the command computed from the
sample taken at k is applied by the drive over [k+1, k+2] (one-sample transport delay). The
hybrid layer therefore judges a candidate command by the force error it predicts at k+2, using
the nominal motor model driven by the commands already sent: it acts before the band edge, not
after it. Where the drive applied something else over [k, k+1] (a command latched late, or the
missing-command policy's 0 V), the runtime says so first (:func:`correct_in_flight`): a late
command costs prediction accuracy, not the cycle. While the last command is not latched yet it
may act over [k+1, k+2] and the new one a sample later (:func:`expect_pending`): the layer
then requires the band for both outcomes.

The spring the layer protects is not assumed: every fresh measurement updates an online
stiffness estimate (:mod:`rtforce.stiffness`). The layer's prediction and its bang-bang magnitude
use the estimate's upper confidence bound once it is trusted, and the envelope's stiffest spring
(``[model] k_env_range``) until then. While bang-bang holds the force, the adaptive law is kept at
the plant (position reference on the motor, integral at rest), so leaving bang-bang is bumpless.

Arrays (float64):
- impedance coefficients ``imp`` (IMP_SIZE): ZOH discretization of 1/(M s^2 + B s + K) with the
  physical state [x, x'] so that a change of gains keeps the position reference continuous.
- loop parameters ``loop`` (LOOP_SIZE): PI, limits, hybrid band, the nominal motor predictor and
  the stiffness estimator's parameters.
- controller state ``state`` (STATE_SIZE), updated in place by :func:`controller_step`; its tail
  ``state[S_EST:]`` is the stiffness estimator's state.
"""

from __future__ import annotations

import math

import numpy as np

from rtforce.core.dbc_facts import value_names
from rtforce.core.jit import njit
from rtforce.core.physics import batched_expm
from rtforce.stiffness import ESTIMATOR_PARAMS, ESTIMATOR_SIZE, stiffness_estimate, stiffness_update

__all__ = [
    "IMP_SIZE",
    "LOOP_SIZE",
    "MODE_ADAPTIVE",
    "MODE_BANG_DOWN",
    "MODE_BANG_UP",
    "MODE_NAMES",
    "MODE_SAFE",
    "STATE_SIZE",
    "controller_step",
    "correct_in_flight",
    "expect_pending",
    "hold_step",
    "impedance_coefficients",
    "impedance_step",
    "layer_stiffness",
    "loop_parameters",
    "new_state",
    "pi_output",
    "pi_update",
    "rebase_state",
    "state_estimate",
]

MODE_ADAPTIVE, MODE_BANG_UP, MODE_BANG_DOWN, MODE_SAFE = 0, 1, 2, 3
#: Names by MODE_* number: the VoltageCommand controller_mode value table of bus/rtforce.dbc.
MODE_NAMES = value_names("VoltageCommand", "controller_mode")

# impedance coefficient indices: x+ = a11 x + a12 v + b1 e ; v+ = a21 x + a22 v + b2 e
I_A11, I_A12, I_A21, I_A22, I_B1, I_B2 = range(6)
IMP_SIZE = 6

# loop parameter indices
(
    L_KP,
    L_KI,
    L_TS,
    L_UMAX,
    L_TRACK,
    L_HYBRID,
    L_BAND,
    L_MARGIN,
    L_VBB,
    L_G1,
    L_G2,
    L_B0,
    L_AF11,
    L_AF12,
    L_AF21,
    L_AF22,
    L_BF1,
    L_BF2,
    L_STEADY,
    L_KLO,
    L_KHI,
    L_R1,
    L_R2,
    L_HOLD,
) = range(24)
L_EST = 24  # the stiffness estimator's parameters follow
LOOP_SIZE = L_EST + ESTIMATOR_PARAMS

# controller state indices; S_PENDING_ON = 1.0 for one step: our last command is not latched yet
S_X, S_V, S_INTEG, S_Z1, S_Z2, S_INFLIGHT, S_PENDING_ON, S_PENDING = range(8)
S_EST = 8  # the stiffness estimator's state follows
STATE_SIZE = S_EST + ESTIMATOR_SIZE

UPPER_SIGMAS = 3.0  # the layer's stiffness: estimate + this many standard deviations...
UNTRUSTED_SIGMAS = 6.0  # ...and this many before the estimate is trusted


def impedance_coefficients(mass: float, spring: float, damper: float, ts: float) -> np.ndarray:
    """ZOH discretization of x'' = (e - B x' - K x) / M at sample time ``ts`` (s).

    Raises ValueError for non-finite or non-positive gains.
    """
    for name, value in (("mass", mass), ("spring", spring), ("damper", damper), ("ts", ts)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    aug = np.zeros((3, 3))
    aug[0, 1] = 1.0
    aug[1, 0] = -spring / mass
    aug[1, 1] = -damper / mass
    aug[1, 2] = 1.0 / mass
    phi = batched_expm((aug * ts)[None])[0]
    return np.array([phi[0, 0], phi[0, 1], phi[1, 0], phi[1, 1], phi[0, 2], phi[1, 2]])


def loop_parameters(
    *,
    kp: float,
    ki: float,
    ts: float,
    voltage_limit: float,
    tracking_time: float,
    hybrid: bool,
    band: float,
    margin: float,
    bang_bang_voltage: float | None,
    k_range: tuple[float, float],
    steady_increment_per_volt: float,
    estimator: np.ndarray,
    plant_ad: np.ndarray,
    plant_bd: np.ndarray,
    hold_law: bool = True,
) -> np.ndarray:
    """Pack the loop parameters; ``plant_ad``/``plant_bd`` are the nominal discrete motor model.

    ``hold_law``: while bang-bang acts, hold the adaptive law at the plant (bumpless hand-back);
    False lets it run on, its integrator tracking the applied command (the paper's pseudo-code).

    ``bang_bang_voltage`` None sizes the bang-bang online: one sample moves the force band/2 at
    the layer's stiffness. ``steady_increment_per_volt`` is theta's increment per sample under 1 V
    (rad/V); ``estimator`` is :func:`rtforce.stiffness.estimator_parameters`.
    """
    loop = np.zeros(LOOP_SIZE)
    loop[L_KP], loop[L_KI], loop[L_TS] = kp, ki, ts
    loop[L_UMAX] = voltage_limit
    loop[L_TRACK] = ts / tracking_time
    loop[L_HYBRID] = 1.0 if hybrid else 0.0
    loop[L_HOLD] = 1.0 if hold_law else 0.0
    loop[L_BAND], loop[L_MARGIN] = band, margin
    loop[L_VBB] = -1.0 if bang_bang_voltage is None else min(bang_bang_voltage, voltage_limit)
    loop[L_KLO], loop[L_KHI] = k_range
    loop[L_STEADY] = steady_increment_per_volt
    loop[L_EST:] = estimator
    loop[L_G1], loop[L_G2], loop[L_B0] = plant_ad[0, 1], plant_ad[0, 2], plant_bd[0]
    loop[L_AF11], loop[L_AF12] = plant_ad[1, 1], plant_ad[1, 2]
    loop[L_AF21], loop[L_AF22] = plant_ad[2, 1], plant_ad[2, 2]
    loop[L_BF1], loop[L_BF2] = plant_bd[1], plant_bd[2]
    # theta's remaining travel from the fast states z with no further voltage: g (I - Af)^-1 z
    rest = np.linalg.solve((np.eye(2) - plant_ad[1:, 1:]).T, plant_ad[0, 1:])
    loop[L_R1], loop[L_R2] = rest[0], rest[1]
    return loop


def new_state() -> np.ndarray:
    """A controller state at rest, with no stiffness data yet."""
    return np.zeros(STATE_SIZE)


@njit
def state_estimate(state: np.ndarray, loop: np.ndarray) -> tuple[float, float, bool]:
    """The stiffness estimate a state carries: (k in N/rad, variance, trusted)."""
    return stiffness_estimate(state[S_EST:], loop[L_EST:])


@njit
def layer_stiffness(state: np.ndarray, loop: np.ndarray) -> float:
    """The spring the safety layer sizes itself for (N/rad).

    The estimate's upper confidence bound (a stiffer spring moves the force further per volt);
    until the estimate is trusted, a wider bound capped at the envelope's stiffest spring, which
    is where the layer starts before any data.
    """
    k, variance, trusted = state_estimate(state, loop)
    if trusted:
        return k + UPPER_SIGMAS * math.sqrt(variance)
    return min(max(loop[L_KHI], k), k + UNTRUSTED_SIGMAS * math.sqrt(variance))


@njit
def rebase_state(state: np.ndarray, theta: float) -> None:
    """Start a new gain set from where the plant is: bumpless, without the old filter's history.

    The position reference restarts on the measured position and the integral on the command
    in flight, so the next command continues the last one; the predictor's plant states are kept.
    An impedance state left by other gains (a sluggish particle's reference can drift far from
    the plant while the safety layer holds the band) would otherwise spoil the next window.
    """
    state[S_X] = theta
    state[S_V] = 0.0
    state[S_INTEG] = state[S_INFLIGHT]


@njit
def impedance_step(imp: np.ndarray, x: float, v: float, error: float) -> tuple[float, float]:
    """One sample of the impedance filter: force error (N) -> position reference (rad)."""
    return (
        imp[I_A11] * x + imp[I_A12] * v + imp[I_B1] * error,
        imp[I_A21] * x + imp[I_A22] * v + imp[I_B2] * error,
    )


@njit
def pi_output(loop: np.ndarray, integ: float, position_error: float) -> float:
    """Unsaturated PI output (V)."""
    return loop[L_KP] * position_error + integ


@njit
def pi_update(loop: np.ndarray, integ: float, position_error: float, u_pi: float, u_applied: float) -> float:
    """Integrate, with back-calculation toward the command actually applied.

    The term handles voltage saturation, so the integrator never winds up; while bang-bang
    overrides the law, :func:`controller_step` holds the law at the plant instead.
    """
    return integ + loop[L_KI] * loop[L_TS] * position_error + loop[L_TRACK] * (u_applied - u_pi)


@njit
def _clip(value: float, limit: float) -> float:
    if value > limit:
        return limit
    if value < -limit:
        return -limit
    return value


@njit
def _predict(loop: np.ndarray, state: np.ndarray) -> tuple[float, float, float]:
    """Nominal position increments: (delta over [k, k+1], z1 and z2 at k+1).

    The fast states z = [omega, current] do not depend on theta (the spring does not load the
    motor in eq. 8), so the increment of theta is a function of z and the voltage only.
    """
    z1, z2, w = state[S_Z1], state[S_Z2], state[S_INFLIGHT]
    delta = loop[L_G1] * z1 + loop[L_G2] * z2 + loop[L_B0] * w
    z1_next = loop[L_AF11] * z1 + loop[L_AF12] * z2 + loop[L_BF1] * w
    z2_next = loop[L_AF21] * z1 + loop[L_AF22] * z2 + loop[L_BF2] * w
    return delta, z1_next, z2_next


@njit
def _travel_to_rest(loop: np.ndarray, z1: float, z2: float, u: float) -> float:
    """Theta's travel (rad) from fast states z at k+1 under ``u`` over [k+1, k+2], then 0 V."""
    delta = loop[L_G1] * z1 + loop[L_G2] * z2 + loop[L_B0] * u
    z1_after = loop[L_AF11] * z1 + loop[L_AF12] * z2 + loop[L_BF1] * u
    z2_after = loop[L_AF21] * z1 + loop[L_AF22] * z2 + loop[L_BF2] * u
    return delta + loop[L_R1] * z1_after + loop[L_R2] * z2_after


@njit
def _hybrid(
    loop: np.ndarray,
    error_now: float,
    predicted_error_coast: float,
    late_error_coast: float,
    u_adaptive: float,
    k_layer: float,
) -> tuple[float, int]:
    """Choose the adaptive command or bang-bang. ``predicted_error_coast`` is e(k+2) for u = 0,
    ``late_error_coast`` the same for a command that acts one sample later (equal to it when no
    command is pending), and ``k_layer`` the spring the layer assumes (N/rad)."""
    push = k_layer * loop[L_B0] * u_adaptive
    predicted, predicted_late = predicted_error_coast - push, late_error_coast - push
    band = loop[L_BAND]
    inner = band - loop[L_MARGIN]
    if abs(error_now) <= band and abs(predicted) <= inner and abs(predicted_late) <= inner:
        return u_adaptive, MODE_ADAPTIVE
    vbb = loop[L_VBB]
    if vbb < 0.0:
        vbb = min(0.5 * band / (k_layer * loop[L_STEADY]), loop[L_UMAX])
    if late_error_coast > 0.0:  # with a command pending, its late outcome is the likely one
        return vbb, MODE_BANG_UP
    return -vbb, MODE_BANG_DOWN


@njit
def hold_step(state: np.ndarray, loop: np.ndarray) -> tuple[float, int]:
    """A cycle without a fresh measurement: command 0 V and keep the predictor's model moving.

    With the spring model of eq. (8) the force is proportional to the motor angle, and 0 V stops
    the motor within a fraction of a millisecond: zero volts holds the force where it is, the
    safest command while the controller is blind.
    """
    _, z1_next, z2_next = _predict(loop, state)
    state[S_Z1], state[S_Z2] = z1_next, z2_next
    state[S_INFLIGHT] = 0.0
    state[S_PENDING_ON] = 0.0
    return 0.0, MODE_SAFE


@njit
def correct_in_flight(state: np.ndarray, voltage: float) -> None:
    """Replace the command the predictor assumes over [k, k+1] by what the drive applies (V).

    A fresh reading at k reports the command the drive latched at its tick (the frame's
    ``applied_command_counter``); when that is not the last command sent (it came late, or none
    came and ``[firmware] missing_command`` applied), the next :func:`controller_step` must
    predict from what really acts, so the hybrid layer judges e(k+2) on the applied voltage.
    """
    state[S_INFLIGHT] = voltage


@njit
def expect_pending(state: np.ndarray, voltage: float) -> None:
    """Our last command (V) is not latched yet: for the next :func:`controller_step` only, the
    drive may apply it over [k+1, k+2] (if the coming command is late too) and the coming one
    over [k+2, k+3]; the hybrid layer then requires the band for both."""
    state[S_PENDING_ON], state[S_PENDING] = 1.0, voltage


@njit
def _late_coast_force(
    loop: np.ndarray, force: float, delta1: float, z1: float, z2: float, k: float, pending: float
) -> float:
    """Force (N) at k+3 with the pending command over [k+1, k+2] and 0 V after, from z at k+1."""
    delta2 = loop[L_G1] * z1 + loop[L_G2] * z2 + loop[L_B0] * pending
    z1_after = loop[L_AF11] * z1 + loop[L_AF12] * z2 + loop[L_BF1] * pending
    z2_after = loop[L_AF21] * z1 + loop[L_AF22] * z2 + loop[L_BF2] * pending
    delta3 = loop[L_G1] * z1_after + loop[L_G2] * z2_after
    return force + k * (delta1 + delta2 + delta3)


@njit
def controller_step(
    state: np.ndarray,
    imp: np.ndarray,
    loop: np.ndarray,
    force: float,
    theta: float,
    reference_now: float,
    reference_ahead: float,
) -> tuple[float, int]:
    """One control cycle: measurement at k in, voltage command (applied over [k+1, k+2]) out.

    ``reference_ahead`` is the force reference at k+2, when this command has acted. A
    non-finite measurement gives 0 V and MODE_SAFE; the state is left untouched then.
    """
    if not (math.isfinite(force) and math.isfinite(theta)):
        return 0.0, MODE_SAFE
    stiffness_update(state[S_EST:], loop[L_EST:], force, theta)
    error = reference_now - force
    x_ref, v_ref = impedance_step(imp, state[S_X], state[S_V], error)
    position_error = x_ref - theta
    u_pi = pi_output(loop, state[S_INTEG], position_error)
    u_adaptive = _clip(u_pi, loop[L_UMAX])

    delta1, z1_next, z2_next = _predict(loop, state)
    delta2_coast = loop[L_G1] * z1_next + loop[L_G2] * z2_next
    if loop[L_HYBRID] > 0.5:
        k_layer = layer_stiffness(state, loop)
        coast = reference_ahead - (force + k_layer * (delta1 + delta2_coast))
        late_coast, error_acting = coast, error
        if state[S_PENDING_ON] > 0.5:  # (the reference at k+2 stands for k+3's)
            late_force = _late_coast_force(loop, force, delta1, z1_next, z2_next, k_layer, state[S_PENDING])
            late_coast = reference_ahead - late_force
            # the error when the applied command has acted: a pending one is already on its way
            error_acting = reference_now - (force + k_layer * delta1)
        u, mode = _hybrid(loop, error_acting, coast, late_coast, u_adaptive, k_layer)
    else:
        u, mode = u_adaptive, MODE_ADAPTIVE
    state[S_PENDING_ON] = 0.0
    if not math.isfinite(u):
        return 0.0, MODE_SAFE

    if mode == MODE_ADAPTIVE or loop[L_HOLD] < 0.5:
        state[S_X], state[S_V] = x_ref, v_ref
        state[S_INTEG] = pi_update(loop, state[S_INTEG], position_error, u_pi, u)
    else:
        # held at the plant: the reference where the motor comes to rest after this command
        # (zero volts after it), at rest itself, the integral at the rest voltage
        state[S_X], state[S_V] = theta + delta1 + _travel_to_rest(loop, z1_next, z2_next, u), 0.0
        state[S_INTEG] = 0.0
    state[S_Z1], state[S_Z2] = z1_next, z2_next
    state[S_INFLIGHT] = u
    return u, mode
