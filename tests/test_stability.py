"""The stability gate: the closed-loop model, the certificates, their cross-checks and the CLI."""

from __future__ import annotations

import csv
import io
import json
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtforce.cli.main import main
from rtforce.core.config import Config, ConfigError, parse_config
from rtforce.reference import reference_samples
from rtforce.simulate import simulate_swarm
from rtforce.stability import StabilityGate, balance, make_gate_screen
from rtforce.stability.certificates import verify_decay
from rtforce.stability.verdicts import VERDICT_KEYS
from rtforce.system import build_system

PAPER_OPTIMUM = (0.01, 0.1, 9.263)
BOX = ((0.01, 20.0), (0.01, 20.0), (1.0, 700.0))
CORNERS = [(m, k, b) for m in BOX[0] for k in BOX[1] for b in BOX[2]]


@pytest.fixture(scope="module")
def gate() -> StabilityGate:
    return StabilityGate(Config())


def _raw_radius(gate: StabilityGate, gains) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(gate.loop(*gains).a))))


# --- the model ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "gains"),
    [
        ({}, PAPER_OPTIMUM),
        ({}, (1.0, 1.0, 50.0)),
        ({}, (20.0, 20.0, 700.0)),
        ({"plant": {"k_env": 2500.0}, "model": {"k_env": 2500.0}}, (0.5, 3.0, 120.0)),
        ({"loop": {"rate_hz": 2000.0}}, (0.05, 0.5, 30.0)),
        ({"plant": {"model": "table1"}}, (2.0, 5.0, 80.0)),
    ],
)
def test_the_linear_model_is_the_simulated_loop(overrides, gains):
    """Hybrid off and a voltage limit never reached: the simulator is linear, and it is this model."""
    data = {
        "drive": {"voltage_limit": 30.0, "command_resolution": 0.0},  # the most the frame carries
        "sensor": {"force_resolution": 0.0, "position_resolution": 0.0},
        "hybrid": {"enabled": False},
    } | overrides
    config = parse_config(data)
    system = build_system(config)
    traces = simulate_swarm(system, np.array([gains]), duration=1.5)
    assert not traces.diverged[0] and np.max(np.abs(traces.command)) < 10.0  # far from the limit
    loop = StabilityGate(config).loop(*gains)
    n = traces.force.shape[1]
    r = reference_samples(config.reference, config.loop.ts, n)
    x = np.zeros(7)
    force, error = np.empty(n), np.empty(n)
    for k in range(n):
        force[k] = loop.k_env * x[0]
        error[k] = loop.c @ x + loop.d * r[k]
        x = loop.a @ x + loop.b * r[k]
    scale = np.max(np.abs(traces.force[0]))
    assert np.max(np.abs(force - traces.force[0])) <= 1e-9 * scale
    assert np.max(np.abs(error - (r - traces.force[0]))) <= 1e-9 * scale
    # and the open loop closes into the same matrix: a = a_open - b c_open
    np.testing.assert_allclose(loop.a, loop.a_open - np.outer(loop.b, loop.c_open), rtol=0, atol=0)


def test_the_balanced_basis_is_a_similarity_with_the_same_frequency_response(gate):
    for gains in [PAPER_OPTIMUM, (20.0, 20.0, 700.0), (0.01, 0.01, 1.0)]:
        loop = gate.loop(*gains)
        bal = balance(loop)
        t_inv = np.linalg.inv(bal.t)
        np.testing.assert_allclose(t_inv @ loop.a @ bal.t, bal.a, atol=1e-10)
        # down to the floor set by the eigenvalues themselves (0.9998 next to the current pole at 1.8e-4)
        assert np.linalg.cond(bal.a) < 1e4 < 1e-2 * np.linalg.cond(loop.a)
        assert np.allclose(np.tril(bal.a, -2), 0.0)  # quasi-triangular (real Schur)
        omega = np.array([0.05, 1.0, 45.0, 700.0])
        z = np.exp(1j * omega * loop.ts)
        s_bal = np.array([bal.c @ np.linalg.solve(zi * np.eye(7) - bal.a, bal.b) + bal.d for zi in z])
        np.testing.assert_allclose(s_bal, loop.sensitivity(omega), rtol=1e-9)
        assert bal.spectral_radius() == pytest.approx(_raw_radius(gate, gains), rel=1e-12)


def test_the_slow_mode_sits_at_the_pi_zero(gate):
    """NOTES: every loop keeps a mode near -Ki/Kp = -0.2456 rad/s (|z| ~ 0.99975 at 1 kHz)."""
    floor = math.exp(-7.0 / 28.5 * 1e-3)
    for gains in [PAPER_OPTIMUM, (1.0, 1.0, 50.0), (20.0, 20.0, 700.0)]:
        eig = np.abs(np.linalg.eigvals(gate.loop(*gains).a))
        assert np.min(np.abs(eig - floor)) < 1e-6
    with pytest.raises(ConfigError, match=r"\[gate\] decay_rate: must be < Ki/Kp"):
        StabilityGate(Config().with_values("gate", decay_rate=0.25))


# --- the certificates -----------------------------------------------------------------------------


def test_the_problem_is_built_once_and_is_dpp(gate):
    problem = gate.problem.problem
    assert problem.is_dpp()
    gate.check(*PAPER_OPTIMUM, cross_check=False)
    gate.check(1.0, 1.0, 50.0, cross_check=False)
    assert gate.problem.problem is problem


def test_the_papers_optimum_is_certified_and_the_margins_agree(gate):
    v = gate.check(*PAPER_OPTIMUM)
    assert v.accepted, v.reason
    assert v.solver == "CLARABEL"
    assert v.rho == pytest.approx(math.exp(-0.1e-3))
    assert v.spectral_radius == pytest.approx(0.99975439, abs=1e-7)
    # the certified bound is tight: ||S||inf = 3.3345 (python-control's modulus margin 0.29989)
    assert v.gamma == pytest.approx(3.33455, rel=1e-4)
    assert v.modulus_margin <= v.pc_modulus_margin * (1 + 1e-6)
    assert v.pc_modulus_margin == pytest.approx(0.29989, abs=1e-4)
    # discrete loop with the bus delay: GM 4.03 and PM 18.8 deg (continuous, no delay: 7.3 and 21 deg)
    assert v.pc_gain_margin == pytest.approx(4.025, abs=0.01)
    assert v.pc_phase_margin_deg == pytest.approx(18.77, abs=0.05)
    assert 1.0 < v.gain_margin <= v.pc_gain_margin
    assert 0.0 < v.phase_margin_deg <= v.pc_phase_margin_deg


@pytest.mark.parametrize(
    "gains", [(0.01, 0.01, 1.0), (20.0, 0.01, 1.0), (0.01, 20.0, 1.0), (20.0, 20.0, 1.0)]
)
def test_known_unstable_candidates_are_rejected(gate, gains):
    v = gate.check(*gains)
    assert not v.accepted and v.reason.startswith("unstable") and v.spectral_radius >= 1.0
    assert v.gamma == math.inf and v.solve_ms == 0.0


@pytest.mark.parametrize("gains", [(0.01, 0.01, 1.0), (20.0, 0.01, 1.0), (8.85, 12.404, 40.489)])
def test_the_certificate_alone_rejects_what_the_prefilter_would(gate, gains):
    """Without the eigenvalue pre-filter the LMI still refuses: unstable, or stable but slower than rho."""
    bal = balance(gate.loop(*gains))
    assert bal.spectral_radius() >= gate.rho
    certificate = gate.problem.solve(bal, gate.rho)
    assert not certificate.decay and certificate.gamma == math.inf


def test_a_slow_but_stable_candidate_is_rejected_as_too_slow(gate):
    v = gate.check(8.85, 12.404, 40.489)
    assert gate.rho <= v.spectral_radius < 1.0
    assert not v.accepted and v.reason.startswith("too slow")


def test_too_small_a_modulus_margin_is_rejected_with_its_bound(gate):
    v = gate.check(0.01, 0.1, 5.0)
    assert not v.accepted and v.reason.startswith("modulus margin")
    assert v.gamma == pytest.approx(1.0 / v.pc_modulus_margin, rel=1e-4) and v.gamma > 4.0
    relaxed = StabilityGate(Config().with_values("gate", min_modulus_margin=0.1))
    assert relaxed.check(0.01, 0.1, 5.0, cross_check=False).accepted


@pytest.mark.parametrize(
    "status", ["optimal_inaccurate", "infeasible_inaccurate", "unbounded", "solver error"]
)
def test_an_indecisive_solver_means_rejected(status, monkeypatch):
    gate = StabilityGate(Config())
    calls = []
    monkeypatch.setattr(gate.problem, "_run", lambda solver: calls.append(solver) or status)
    v = gate.check(*PAPER_OPTIMUM, cross_check=False)
    assert not v.accepted and "no certificate" in v.reason and status in v.reason
    assert calls == ["CLARABEL", "SCS"]  # the fallback was tried, and did no better


def test_an_optimal_status_with_a_wrong_matrix_is_not_trusted(monkeypatch):
    """The solver's word is re-checked: a claimed "optimal" P that proves nothing is refused."""
    gate = StabilityGate(Config().with_values("gate", fallback_solver="none"))
    problem = gate.problem

    def fake_run(solver):
        problem.p.value = np.eye(7)
        problem.q.value = np.eye(7)
        return "optimal"

    monkeypatch.setattr(problem, "_run", fake_run)
    v = gate.check(20.0, 20.0, 700.0, cross_check=False)
    assert not v.accepted and "float64 check" in v.reason
    bal = balance(gate.loop(20.0, 20.0, 700.0))
    assert verify_decay(bal.a, np.eye(7), gate.rho, 1e-3) is not None


def test_the_scs_fallback_alone_certifies_the_papers_optimum():
    gate = StabilityGate(Config().with_values("gate", solver="scs", fallback_solver="none"))
    v = gate.check(*PAPER_OPTIMUM, cross_check=False)
    assert v.accepted and v.solver == "SCS" and v.gamma == pytest.approx(3.3346, rel=1e-3)


def test_the_gate_certifies_the_assumed_stiffness_not_the_true_one():
    stiff_model = Config().with_values("model", k_env=5000.0)
    v = StabilityGate(stiff_model).check(*PAPER_OPTIMUM, cross_check=False)
    assert not v.accepted and "k_env 5000" in v.reason  # the optimum has GM 4.03 in k_env
    stiff_truth = Config().with_values("plant", k_env=5000.0, k_env_schedule=((1.0, 5000.0),))
    assert StabilityGate(stiff_truth).check(*PAPER_OPTIMUM, cross_check=False).accepted


def test_invalid_gains_are_rejected_not_raised(gate):
    for gains in [(math.nan, 1.0, 1.0), (1.0, -1.0, 1.0), (1.0, 1.0, math.inf), (0.0, 1.0, 1.0)]:
        v = gate.check(*gains)
        assert not v.accepted and "finite" in v.reason


# --- zero false accepts, and the certificate is a lower bound -------------------------------------


def test_the_box_corners(gate):
    for gains in CORNERS:
        v = gate.check(*gains)
        radius = _raw_radius(gate, gains)
        if v.accepted:
            assert radius < gate.rho < 1.0
            assert v.gain_margin <= v.pc_gain_margin and v.phase_margin_deg <= v.pc_phase_margin_deg
        if radius >= 1.0:
            assert not v.accepted


gains_in_box = st.tuples(
    st.floats(*BOX[0], allow_nan=False),
    st.floats(*BOX[1], allow_nan=False),
    st.floats(*BOX[2], allow_nan=False),
)


# a draw of the box every run; the slow tier sweeps 10,000 (tests/test_stability_sample.py)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(gains_in_box)
def test_no_false_accepts_in_the_pso_box(gate, gains):
    v = gate.check(*gains, cross_check=False)
    if v.accepted:
        assert _raw_radius(gate, gains) < gate.rho
        assert v.gamma <= 1.0 / Config().gate.min_modulus_margin
    elif _raw_radius(gate, gains) < gate.rho:  # a stable one is rejected for its margin (or no certificate)
        assert v.reason.startswith(("modulus margin", "no certificate")), v.reason


# each example also computes python-control's margins (~0.1 s): 20, a new draw every run
@pytest.mark.slow
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(gains_in_box)
def test_certified_margins_never_exceed_python_controls(gate, gains):
    v = gate.check(*gains, cross_check=True)
    if not math.isfinite(v.gamma):
        return
    assert v.modulus_margin <= v.pc_modulus_margin * (1 + 1e-6)
    assert v.gain_margin <= v.pc_gain_margin
    assert v.phase_margin_deg <= v.pc_phase_margin_deg


# --- the tuner's screen ---------------------------------------------------------------------------


def test_screen_is_a_boolean_mask_usable_by_the_tuner():
    from rtforce.tune import tune_offline

    config = Config().with_values("pso", particles=6, iterations=2)
    screen = make_gate_screen(config)
    mask = screen(np.array([PAPER_OPTIMUM, (0.01, 0.01, 1.0), (1.0, 1.0, math.nan)]))
    assert mask.dtype == bool and mask.tolist() == [True, False, False]
    seen = []

    def recording(positions):
        allowed = screen(positions)
        seen.append(allowed)
        return allowed

    result = tune_offline(build_system(config), seed=3, screen=recording)
    assert result.rejected == int(sum(np.count_nonzero(~m) for m in seen))


# --- the controller never imports cvxpy -----------------------------------------------------------


@pytest.mark.slow
def test_the_controller_side_never_imports_cvxpy():
    code = """
import importlib, importlib.util, sys
required = ["rtforce.laws", "rtforce.system", "rtforce.simulate", "rtforce.core.config",
            "rtforce.core.runtime", "rtforce.stability.model"]
optional = ["rtforce.control_loop", "rtforce.controller_node",
            "rtforce.controller_process", "rtforce.safety_monitor"]
for name in required + [m for m in optional if importlib.util.find_spec(m) is not None]:
    importlib.import_module(name)
    assert "cvxpy" not in sys.modules, f"importing {name} imported cvxpy"
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


# --- configuration --------------------------------------------------------------------------------


def test_the_gate_section_is_validated():
    config = parse_config({"gate": {"decay_rate": 0.2, "min_modulus_margin": 0.5}})
    assert config.gate.decay_rate == 0.2 and config.gate.min_modulus_margin == 0.5
    with pytest.raises(ConfigError, match=r"\[gate\] unknown key 'rho'"):
        parse_config({"gate": {"rho": 0.9999}})
    with pytest.raises(ConfigError, match=r"\[gate\] min_modulus_margin: must be <= 1.0"):
        parse_config({"gate": {"min_modulus_margin": 2.0}})
    with pytest.raises(ConfigError, match=r"\[gate\] solver"):
        parse_config({"gate": {"solver": "mosek"}})


# --- the CLI --------------------------------------------------------------------------------------


def test_cli_single_gains_exit_codes_and_json(capsys):
    assert main(["check-gains", "--gains", "0.01,0.1,9.263", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert list(payload)[: len(VERDICT_KEYS)] == list(VERDICT_KEYS)
    assert payload["accepted"] is True and payload["gamma"] == pytest.approx(3.3346, rel=1e-3)
    assert main(["check-gains", "--gains", "0.01,0.01,1"]) == 1
    text = capsys.readouterr().out
    assert "REJECTED" in text and "unstable" in text


def test_cli_batch_csv_and_json_lines(tmp_path, capsys):
    table = tmp_path / "gains.csv"
    table.write_text("mass, spring, damper, note\n0.01,0.1,9.263,paper\n0.01,0.01,1,unstable\n")
    assert main(["check-gains", "--csv", str(table), "--no-cross-check"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert [r["accepted"] for r in rows] == ["True", "False"]
    assert set(VERDICT_KEYS) <= set(rows[0]) and rows[1]["gamma"] == ""
    assert main(["check-gains", "--csv", str(table), "--json", "--no-cross-check"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [line["accepted"] for line in lines] == [True, False] and lines[0]["mass"] == 0.01


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "no such file"),
        ("m,k,b\n1,2,3\n", "needs columns mass,spring,damper"),
        ("", "needs columns mass,spring,damper"),
        ("mass,spring,damper\n1,abc,3\n", "line 2: spring is not a number"),
        ("mass,spring,damper\n1,2,-3\n", "line 2: damper must be finite and > 0"),
        ("mass,spring,damper\n1,2\n", "line 2: damper is not a number"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys, content, message):
    path = tmp_path / "gains.csv"
    if content is not None:
        path.write_text(content)
    assert main(["check-gains", "--csv", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and message in captured.err and captured.err.count("\n") == 1


def test_cli_bad_gains_and_config_exit_2(tmp_path, capsys):
    assert main(["check-gains", "--gains", "1,2"]) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[gate]\ndecay_rate = 0.5\n")
    assert main(["check-gains", "--gains", "0.01,0.1,9.263", "--config", str(bad)]) == 2
    assert "decay_rate" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ('mass,spring,damper\n0.01,0.1,9.263\n1,"2,3\n1,2,3\n', "line 3: unterminated quoted field"),
        ('mass,spring,damper\n"1"x,2,3\n', "line 2: malformed CSV"),
        ("mass,spring,damper\n1e308,1e308,1e308\n", "line 2: M = 1e+308 is outside [0.01, 20]"),
        ("mass,spring,damper\n0.01,0.1,9.263\n" + "1" * 70000 + "\n", "line 3: longer than 65,536"),
    ],
)
def test_cli_csv_is_parsed_strictly(tmp_path, capsys, content, message):
    path = tmp_path / "gains.csv"
    path.write_text(content)
    assert main(["check-gains", "--csv", str(path), "--no-cross-check"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and message in captured.err and captured.err.count("\n") == 1


def test_cli_csv_with_a_bom_is_read(tmp_path, capsys):
    path = tmp_path / "gains.csv"
    path.write_bytes(b"\xef\xbb\xbfmass,spring,damper\n0.01,0.1,9.263\n")
    assert main(["check-gains", "--csv", str(path), "--json", "--no-cross-check"]) == 0
    assert json.loads(capsys.readouterr().out)["accepted"] is True


def test_cli_csv_is_streamed_row_by_row(monkeypatch, capsys):
    """A bad row on stdin comes after the verdicts of the rows before it: nothing read ahead."""
    import sys

    lines = ["mass,spring,damper\n", "0.01,0.1,9.263\n", "0.01,0.1,9.263\n", "1,x,3\n"]
    monkeypatch.setattr(sys, "stdin", io.StringIO("".join(lines)))
    assert main(["check-gains", "--csv", "-", "--json", "--no-cross-check"]) == 2
    captured = capsys.readouterr()
    assert len(captured.out.splitlines()) == 2 and "<stdin> line 4: spring is not a number" in captured.err
