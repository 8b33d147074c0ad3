"""The interval gate: certificates for every k_env in [k_lo, k_hi], against dense sweeps of an
independent model (tests/stability_reference.py), its CLI and its certified gains files."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest

from rtforce.certify import certify, load_certified
from rtforce.cli.main import main
from rtforce.core.config import Config
from rtforce.core.errors import UsageError
from rtforce.stability import StabilityGate, certify_interval, k_env_envelope
from rtforce.stability.interval import DirectIntervalProblem, IntervalProblem
from rtforce.stability.interval_gate import check_interval_bounds
from rtforce.stability.model import affine_loop, balance, closed_loop, in_basis
from rtforce.stability.verdicts import INTERVAL_VERDICT_KEYS
from tests.stability_reference import draw_candidates, independent_loop, sweep_radius

PAPER_OPTIMUM = (0.01, 0.1, 9.263)
ENVELOPE = Config().model.k_env_range  # the default envelope (N/rad)
WELL_DAMPED = (20.0, 20.0, 700.0)  # stable up to k_env ~ 36,000 N/rad (NOTES.md)
SWEEP = 200


@pytest.fixture(scope="module")
def gate() -> StabilityGate:
    return StabilityGate(Config())


def _affine(gate: StabilityGate, gains):
    config = gate.config
    return affine_loop(
        gate.plant, kp=config.pi.kp, ki=config.pi.ki, mass=gains[0], spring=gains[1], damper=gains[2]
    )


def _ends(gate, gains, lo, hi):
    loop = _affine(gate, gains)
    basis = balance(loop.at(math.sqrt(lo * hi)))
    return loop, basis, (in_basis(loop.at(lo), basis), in_basis(loop.at(hi), basis))


# --- the model ------------------------------------------------------------------------------------


@pytest.mark.parametrize("k_env", [200.0, 1000.0, 3333.0, 5000.0])
def test_the_loop_is_affine_in_the_stiffness(gate, k_env):
    gains = (0.5, 3.0, 120.0)
    direct = closed_loop(
        gate.plant, kp=28.5, ki=7.0, k_env=k_env, mass=gains[0], spring=gains[1], damper=gains[2]
    )
    affine = _affine(gate, gains).at(k_env)
    assert np.array_equal(affine.a_open, direct.a_open)
    np.testing.assert_allclose(affine.a, direct.a, rtol=1e-13, atol=1e-13 * np.max(np.abs(direct.a)))
    np.testing.assert_allclose(affine.c, direct.c, rtol=1e-15)


@pytest.mark.parametrize(
    ("gains", "k_limit"),
    [
        (PAPER_OPTIMUM, 4000.0),
        ((0.01, 9.063, 8.123), 3500.0),
        ((1.0, 1.0, 50.0), 3200.0),
        (WELL_DAMPED, 36000.0),
    ],
)
def test_the_independent_model_agrees_and_finds_the_known_stiffness_limits(gate, gains, k_limit):
    """NOTES.md: the paper's optimum stays stable up to ~4,000 N/rad, (1, 1, 50) up to ~3,200 ..."""
    stiffnesses = np.geomspace(100.0, 60000.0, 300)
    reference = sweep_radius(independent_loop(*gains), stiffnesses)
    ours = np.array([_affine(gate, gains).at(k).spectral_radius() for k in stiffnesses])
    np.testing.assert_allclose(ours, reference, rtol=0, atol=1e-9)
    first_unstable = stiffnesses[np.argmax(reference >= 1.0)]
    assert 0.9 * k_limit < first_unstable < 1.1 * k_limit


# --- the certificate: one P for a segment --------------------------------------------------------


def test_one_common_p_holds_at_every_stiffness_between_the_ends(gate):
    """The proof of docs/stability.md section 11, checked on 200 stiffnesses of the interval: the
    vertex LMIs (in their Schur-complement form, affine in A) and the quadratic form at every k."""
    lo, hi = 200.0, 5000.0
    loop, basis, ends = _ends(gate, WELL_DAMPED, lo, hi)
    problem = DirectIntervalProblem(lmi_margin=1e-3, hinf_margin=1e-6)
    certificate = problem.solve(ends, gate.rho)
    assert certificate.decay and certificate.p is not None
    p, n = certificate.p, len(certificate.p)
    for k in np.linspace(lo, hi, SWEEP):
        a = in_basis(loop.at(k), basis).a
        assert np.linalg.eigvalsh(a.T @ p @ a - gate.rho**2 * p)[-1] <= -0.5e-3
        schur = np.block([[gate.rho**2 * p - 0.5e-3 * np.eye(n), a.T @ p], [p @ a, p]])
        assert np.linalg.eigvalsh((schur + schur.T) / 2.0)[0] >= -1e-9 * np.max(np.abs(schur))
    assert np.max(sweep_radius(independent_loop(*WELL_DAMPED), np.linspace(lo, hi, SWEEP))) < gate.rho


def test_the_quadratic_form_between_the_ends_is_below_their_average(gate):
    """(1-t) A0'PA0 + t A1'PA1 - A'PA = t (1-t) (A1-A0)'P(A1-A0) >= 0: the identity of the proof."""
    rng = np.random.default_rng(4)
    a0, a1 = rng.normal(size=(2, 7, 7))
    root = rng.normal(size=(7, 7))
    p = root @ root.T + np.eye(7)
    for t in np.linspace(0.0, 1.0, 11):
        a = (1 - t) * a0 + t * a1
        gap = (1 - t) * a0.T @ p @ a0 + t * a1.T @ p @ a1 - a.T @ p @ a
        np.testing.assert_allclose(gap, t * (1 - t) * (a1 - a0).T @ p @ (a1 - a0), atol=1e-9)


def test_the_direct_and_the_cvxpy_problems_agree(gate):
    cvxpy_problem = IntervalProblem(lmi_margin=1e-3, hinf_margin=1e-6, solvers=("CLARABEL",))
    direct = DirectIntervalProblem(lmi_margin=1e-3, hinf_margin=1e-6)
    for gains, lo, hi in [
        (WELL_DAMPED, 200.0, 5000.0),
        ((1.0, 1.0, 50.0), 400.0, 800.0),
        (PAPER_OPTIMUM, 200.0, 3000.0),
    ]:
        ends = _ends(gate, gains, lo, hi)[2]
        one, other = direct.solve(ends, gate.rho), cvxpy_problem.solve(ends, gate.rho)
        assert one.decay == other.decay, (gains, one, other)
        if one.decay:
            assert one.gamma == pytest.approx(other.gamma, rel=1e-4)


def test_the_certificate_alone_refuses_an_interval_with_an_unstable_part(gate):
    """(0.01, 0.1, 9.263) goes unstable near 4,070 N/rad: [3500, 4500] must get no common P."""
    assert np.max(sweep_radius(independent_loop(*PAPER_OPTIMUM), np.linspace(3500.0, 4500.0, SWEEP))) > 1.0
    ends = _ends(gate, PAPER_OPTIMUM, 3500.0, 4500.0)[2]
    assert not DirectIntervalProblem(lmi_margin=1e-3, hinf_margin=1e-6).solve(ends, gate.rho).decay


# --- the gate ------------------------------------------------------------------------------------


def test_a_well_damped_candidate_is_certified_over_the_whole_envelope(gate):
    verdict = certify_interval(WELL_DAMPED, *ENVELOPE, gate.config, gate=gate)
    assert verdict.accepted and verdict.status == "certified"
    assert (verdict.k_lo, verdict.k_hi) == ENVELOPE
    assert verdict.pieces == ((200.0, 5000.0),)
    assert verdict.p_digest.startswith("sha256:") and len(verdict.p_digest) == 71
    assert 1.0 < verdict.gamma <= 4.0 and verdict.solve_ms > 0
    again = gate.check_interval(*WELL_DAMPED, *ENVELOPE)
    assert again.p_digest == verdict.p_digest  # the digest names the matrix: same problem, same P


def test_the_papers_optimum_is_refused_beyond_its_stiffness_limit(gate):
    unstable = gate.check_interval(*PAPER_OPTIMUM, 3000.0, 5000.0)
    assert not unstable.accepted and unstable.status == "unstable" and "at k_env 5000" in unstable.reason
    margin = gate.check_interval(*PAPER_OPTIMUM, 1000.0, 3000.0)
    assert not margin.accepted and margin.status == "modulus_margin"  # |S| ~ 15 at 3000 N/rad


def test_a_lightly_damped_candidate_needs_pieces(gate):
    """No common quadratic Lyapunov function spans [900, 1100] for the paper's optimum (its
    lightly damped pair turns with k), so the interval is halved; each piece has its own P."""
    verdict = gate.check_interval(*PAPER_OPTIMUM, 900.0, 1100.0)
    assert verdict.accepted and len(verdict.pieces) > 1
    assert verdict.pieces[0][0] == 900.0 and verdict.pieces[-1][1] == 1100.0
    assert all(a[1] == b[0] for a, b in zip(verdict.pieces, verdict.pieces[1:], strict=False))
    single = gate.check_interval(*PAPER_OPTIMUM, 900.0, 1100.0, max_pieces=1)
    assert not single.accepted and single.status in ("no_certificate", "margin_not_certified")


@pytest.mark.slow
def test_no_false_accepts_over_a_hundred_random_candidates(gate):
    """The benchmark's goal on a compact sample (benchmarks/bench_interval_gate.py has the 1,000)."""
    gains, intervals = draw_candidates(100, seed=7, envelope=ENVELOPE)
    accepted = decaying = refused = 0
    for row, (lo, hi) in zip(gains, intervals, strict=True):
        verdict = gate.check_interval(*row, lo, hi)
        worst = np.max(sweep_radius(independent_loop(*row), np.linspace(lo, hi, SWEEP)))
        if verdict.accepted:
            accepted += 1
            assert worst < 1.0, (row, lo, hi, worst)  # a false accept
            assert worst < gate.rho
        if worst < gate.rho:
            decaying += 1
            refused += verdict.status in ("no_certificate", "margin_not_certified")
    assert accepted >= 60  # and not merely timid: most of the box is certified on most intervals
    assert refused <= 0.1 * decaying


# --- bad input, the envelope ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("lo", "hi", "message"),
    [
        (300.0, 300.0, "LO must be < HI"),
        (500.0, 300.0, "LO must be < HI"),
        (100.0, 1000.0, "outside the envelope [200, 5000]"),
        (1000.0, 6000.0, "outside the envelope [200, 5000]"),
        (math.nan, 1000.0, "must be finite"),
        (300.0, math.inf, "must be finite"),
    ],
)
def test_an_invalid_interval_is_a_usage_error(gate, lo, hi, message):
    with pytest.raises(UsageError, match=message.replace("[", r"\[").replace("]", r"\]")):
        gate.check_interval(*WELL_DAMPED, lo, hi)


def test_invalid_gains_are_a_refusal_not_an_exception(gate):
    for gains in [(math.nan, 1.0, 1.0), (0.0, 1.0, 1.0), (1e-300, 1.0, 1.0)]:
        verdict = gate.check_interval(*gains, 300.0, 400.0)
        assert not verdict.accepted and verdict.status == "invalid_gains"


def test_the_envelope_is_the_model_section():
    assert k_env_envelope(Config()) == (200.0, 5000.0)
    assert k_env_envelope(Config().with_values("model", k_env_range=(100.0, 9000.0))) == (100.0, 9000.0)
    assert check_interval_bounds(150, 8000, (100.0, 9000.0)) == (150.0, 8000.0)


# --- the CLI and the certified gains file --------------------------------------------------------


def test_cli_gains_with_an_interval_names_it(capsys):
    assert main(["check-gains", "--gains", "20,20,700", "--k-env-range", "200,5000", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert list(payload)[: len(INTERVAL_VERDICT_KEYS)] == list(INTERVAL_VERDICT_KEYS)
    assert payload["accepted"] is True and (payload["k_lo"], payload["k_hi"]) == (200.0, 5000.0)
    assert main(["check-gains", "--gains", "0.01,0.1,9.263", "--k-env-range", "3000,5000"]) == 1
    assert "REJECTED" in capsys.readouterr().out


def test_cli_csv_interval_columns_per_row(tmp_path, capsys):
    table = tmp_path / "gains.csv"
    table.write_text("mass,spring,damper,k_lo,k_hi\n20,20,700,200,5000\n0.01,0.1,9.263,3000,5000\n")
    assert main(["check-gains", "--csv", str(table)]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert [(r["accepted"], r["k_lo"], r["k_hi"]) for r in rows] == [
        ("True", "200.0", "5000.0"),
        ("False", "3000.0", "5000.0"),
    ]
    plain = tmp_path / "plain.csv"
    plain.write_text("mass,spring,damper\n20,20,700\n")
    assert main(["check-gains", "--csv", str(plain), "--k-env-range", "300,400", "--json"]) == 0
    line = json.loads(capsys.readouterr().out)
    assert line["accepted"] is True and (line["k_lo"], line["k_hi"]) == (300.0, 400.0)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("mass,spring,damper,k_lo\n1,1,50,300\n", "has column k_lo but not the other"),
        ("mass,spring,damper,k_lo,k_hi\n1,1,50,300,x\n", "line 2: k_hi is not a number"),
        ("mass,spring,damper,k_lo,k_hi\n1,1,50,400,300\n", "line 2: k_env interval: LO must be < HI"),
        ("mass,spring,damper,k_lo,k_hi\n1,1,50,100,300\n", "line 2: k_env interval [100, 300] is outside"),
    ],
)
def test_cli_csv_bad_intervals_are_one_line_and_exit_2(tmp_path, capsys, content, message):
    path = tmp_path / "gains.csv"
    path.write_text(content)
    assert main(["check-gains", "--csv", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and message in captured.err and captured.err.count("\n") == 1


def test_certify_writes_the_interval_and_the_file_says_what_it_covers(tmp_path, capsys):
    out = tmp_path / "gains.json"
    assert main(["certify", "--gains", "20,20,700", "--k-env-range", "200,5000", "--out", str(out)]) == 0
    assert "every k_env in [200, 5000]" in capsys.readouterr().out
    certified = load_certified(out)
    assert certified.interval == (200.0, 5000.0)
    assert certified.covers(3000.0) and not certified.covers(6000.0)
    assert certified.payload["certified_interval"]["p_digest"].startswith("sha256:")
    refused = tmp_path / "refused.json"
    assert (
        main(["certify", "--gains", "0.01,0.1,9.263", "--k-env-range", "3000,5000", "--out", str(refused)])
        == 1
    )
    assert not refused.exists() and "unstable" in capsys.readouterr().err


def test_a_forged_interval_certificate_is_refused(tmp_path):
    from rtforce.certify import _sha256

    accepted, payload = certify(Config(), WELL_DAMPED, k_env_range=(200.0, 400.0))
    assert accepted
    payload["certified_interval"]["accepted"] = False
    body = {key: value for key, value in payload.items() if key != "hash"}
    payload["hash"] = _sha256(body)  # consistent hashes, but the verdict inside is a refusal
    path = tmp_path / "forged.json"
    path.write_text(json.dumps(payload))
    with pytest.raises(UsageError, match="interval certificate is not an accepted verdict"):
        load_certified(path)
