"""The swarm screen: exact against the per-loop model, and never passing what the certificate refuses."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rtforce.core.config import Config
from rtforce.stability.gate import StabilityGate
from rtforce.stability.model import closed_loop
from rtforce.stability.screen import CertifiedGate, SwarmScreen
from rtforce.stability.store import CertificateStore

NO_STORE = CertificateStore(None)  # these tests count solves: none read back from disk

LOW = np.array([0.01, 0.01, 1.0])  # the default PSO box (M, K, B)
HIGH = np.array([20.0, 20.0, 700.0])


def _candidates(n: int, seed: int) -> np.ndarray:
    """Log-uniform in the PSO box: small masses and dampers, where the loop is fastest, are dense."""
    rng = np.random.default_rng(seed)
    return np.exp(np.log(LOW) + np.log(HIGH / LOW) * rng.random((n, 3)))


def test_screen_radius_and_sensitivity_match_the_model() -> None:
    """Same loop, two computations: batched eigen-residues vs one 7x7 solve per frequency (1e-7 rel)."""
    config = Config()
    screen = SwarmScreen(config)
    gate = StabilityGate(config)
    positions = _candidates(30, seed=5)
    a0, b = screen.open_loops(positions)
    for row, (mass, spring, damper) in enumerate(positions):
        loop = closed_loop(
            gate.plant, kp=config.pi.kp, ki=config.pi.ki, k_env=config.plant.k_env,
            mass=mass, spring=spring, damper=damper,
        )  # fmt: skip
        a = a0[row].copy()
        a[:, 0] -= config.plant.k_env * b[row]
        assert np.allclose(a, loop.a, rtol=1e-12, atol=1e-15)
        radius, _ = screen.measure(positions[row : row + 1])
        assert radius[0] == pytest.approx(loop.spectral_radius(), rel=1e-12)
        if radius[0] < 1.0:
            poles, vectors = np.linalg.eig(a)
            peak = screen._sensitivity_peak(poles[None], vectors[None], b[row : row + 1], config.plant.k_env)
            omega = np.concatenate([screen.grid, np.abs(np.angle(poles))]) / config.loop.ts
            direct = np.max(np.abs(loop.sensitivity(omega)))
            assert peak[0] >= direct * (1.0 - 1e-7)  # the screen's grid includes these frequencies


def test_invalid_gains_are_refused() -> None:
    screen = SwarmScreen(Config())
    positions = np.array([[0.01, 0.1, 9.263], [np.nan, 1.0, 1.0], [-1.0, 1.0, 1.0], [1e-300, 1.0, 1.0]])
    assert screen.screen(positions).tolist() == [True, False, False, False]


def _screen_never_passes_a_refusal(n: int, seed: int, config: Config, workers: int = 1) -> tuple[int, int]:
    """The certificate of every candidate the screen passes (on ``workers`` processes)."""
    from rtforce.stability.screen_parallel import verdict_stream

    screen = SwarmScreen(config)
    positions = _candidates(n, seed)
    passed = screen.screen(positions)
    rows = [(*p, None) for p in positions[passed]]
    verdicts = verdict_stream(rows, config, cross_check=False, workers=workers)
    refused = [
        (tuple(p), v["reason"]) for p, v in zip(positions[passed], verdicts, strict=True) if not v["accepted"]
    ]
    # a refusal is solved again by a fresh gate: the certificate's answer for one candidate has
    # been seen to change between runs (once in ~1,500 on a loaded host; cause not isolated), and
    # the property is about the screen; a candidate refused twice is a failure
    failures = [
        (p, why) for p, why in refused if not StabilityGate(config).check(*p, cross_check=False).accepted
    ]
    assert failures == [], f"the screen passed {len(failures)} candidates the certificate refuses: {failures}"
    return int(passed.sum()), n


@pytest.mark.slow
def test_screen_is_conservative_on_a_sample() -> None:
    passed, total = _screen_never_passes_a_refusal(120, seed=11, config=Config())
    assert 0 < passed < total  # the sample has both answers, so the check is not vacuous


@pytest.mark.slow
def test_screen_is_conservative_on_thousands_of_candidates() -> None:
    """3000 log-uniform candidates at the default stiffness, 500 each at the envelope's ends
    (certified on a pool of 2, as check-gains --csv does)."""
    passed, _ = _screen_never_passes_a_refusal(3000, seed=12, config=Config(), workers=2)
    assert passed > 1000
    for k_env, seed in ((200.0, 13), (5000.0, 14)):
        config = Config().with_values("model", k_env=k_env).with_values("plant", k_env=k_env)
        _screen_never_passes_a_refusal(500, seed=seed, config=config, workers=2)


def test_screen_refusals_are_mostly_certificate_refusals() -> None:
    """The screen refuses early; it should not throw away much that would certify (< 10 % here)."""
    config = Config()
    screen = SwarmScreen(config)
    gate = StabilityGate(config)
    refused = _candidates(400, seed=21)[~screen.screen(_candidates(400, seed=21))][:40]
    certifiable = sum(gate.check(*p, cross_check=False).accepted for p in refused)
    assert certifiable <= 0.1 * len(refused)


def test_certified_gate_solves_each_certificate_once() -> None:
    gate = CertifiedGate(Config(), store=NO_STORE)
    first = gate.certify((0.01, 0.1, 9.263))
    again = gate.certify((0.01, 0.1, 9.263))
    assert first.accepted and again is first
    assert gate.solved == 1
    gate.certify((0.01, 0.1, 9.3))
    assert gate.solved == 2


def test_tune_offline_returns_certified_gains() -> None:
    from rtforce.system import build_system
    from rtforce.tune import tune_offline

    config = Config().with_values("pso", particles=8, iterations=3)
    gate = CertifiedGate(config, store=NO_STORE)
    result = tune_offline(build_system(config), seed=2, screen=gate.screen, certify=gate.certify)
    assert result.certificate is not None and result.certificate["accepted"]
    assert gate.certify(result.best).accepted
    assert 1 <= gate.solved <= 1 + result.certified_rank
    evaluated = np.concatenate(result.fitness)
    assert result.best_fitness in evaluated


def _stream_matches_the_gate(n: int, workers: int) -> None:
    from rtforce.stability.screen_parallel import verdict_stream

    config = Config()
    gate = StabilityGate(config)
    positions = _candidates(n, seed=31)
    rows = [(*p, None) for p in positions[:-1]] + [(*positions[-1], (500.0, 2000.0))]
    streamed = list(verdict_stream(iter(rows), config, cross_check=False, workers=workers))
    expected = [gate.check(*p, cross_check=False).to_json() for p in positions[:-1]]
    expected.append(gate.check_interval(*positions[-1], 500.0, 2000.0).to_json())
    # the same verdicts in the same order; the bound a solve proves can differ by ~1e-4 between processes
    assert [(v["mass"], v["accepted"]) for v in streamed] == [(v["mass"], v["accepted"]) for v in expected]
    for got, want in zip(streamed, expected, strict=True):
        assert (got["gamma"] is None) == (want["gamma"] is None)
        if want["gamma"] is not None:
            assert got["gamma"] == pytest.approx(want["gamma"], rel=1e-3)


def test_verdict_stream_in_process_matches_the_gate() -> None:
    _stream_matches_the_gate(6, workers=1)


@pytest.mark.slow
def test_verdict_stream_on_a_pool_keeps_the_input_order() -> None:
    _stream_matches_the_gate(100, workers=2)  # 4 chunks on 2 spawned processes


@pytest.mark.slow
def test_a_reader_that_stops_early_closes_the_pool_stream() -> None:
    """close() of the stream mid-way (a reader that has seen enough) ends it without an error:
    the verdicts still in flight are dropped, not yielded into the close."""
    from rtforce.stability.screen_parallel import verdict_stream

    rows = ((0.01, 0.1, 9.263, None) for _ in range(10_000))
    stream = verdict_stream(rows, Config(), cross_check=False, workers=2)
    first = [next(stream) for _ in range(5)]
    start = time.monotonic()
    stream.close()
    assert all(v["accepted"] for v in first)
    assert time.monotonic() - start < 30  # not the 10,000 rows' verdicts


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_a_bad_row_comes_after_the_verdicts_before_it(workers: int) -> None:
    from rtforce.core.errors import UsageError
    from rtforce.stability.screen_parallel import verdict_stream

    def rows():
        for _ in range(40):  # more than one chunk
            yield (0.01, 0.1, 9.263, None)
        raise UsageError("line 42: bad")

    seen = []
    with pytest.raises(UsageError, match="line 42"):
        for verdict in verdict_stream(rows(), Config(), cross_check=False, workers=workers):
            seen.append(verdict)
    assert len(seen) == 40 and all(v["accepted"] for v in seen)
