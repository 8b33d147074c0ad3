"""The certificate store: a verdict read back counts only when its matrices prove it again."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import rtforce.core.jit as jit
import rtforce.stability.store as store_module
from rtforce.core.config import Config
from rtforce.stability.screen import CertifiedGate
from rtforce.stability.store import STORE_VARIABLE, CertificateStore, code_digest
from rtforce.stability.verdicts import REVERIFIED_SOURCE, SOLVED_SOURCE, STORED_REJECTION_SOURCE

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 300
ACCEPTED = (13.315413539462954, 2.9120070192291188, 478.62234792501965)  # tune --offline --seed 1's
REFUSED = (1.0, 1.0, 30.0)  # solved, then refused: modulus margin 0.16 < 0.25
INTERVAL = (500.0, 2000.0)
TIMINGS = ("solve_ms", "check_ms")

# Certifies ACCEPTED (at k_env and over INTERVAL) and REFUSED in a fresh process; prints what it got.
PROBE = """
import json, sys
from rtforce.core.config import Config
from rtforce.stability.screen import CertifiedGate

gate = CertifiedGate(Config())
accepted = tuple(json.loads(sys.argv[1]))
refused = tuple(json.loads(sys.argv[2]))
lo, hi = json.loads(sys.argv[3])
verdicts = [gate.certify(accepted), gate.certify_interval(accepted, lo, hi), gate.certify(refused)]
print(json.dumps({
    "cvxpy": "cvxpy" in sys.modules,
    "solved": gate.solved,
    "sources": [v.certificate_source for v in verdicts],
    "verdicts": [v.to_json() for v in verdicts],
}))
"""


def _environment(cache: Path, **extra: str) -> dict[str, str]:
    env = {key: value for key, value in os.environ.items() if key not in (jit.CACHE_ENV, "XDG_CACHE_HOME")}
    return {**env, "PYTHONPATH": str(ROOT), "NUMBA_CACHE_DIR": str(cache), **extra}


def _probe(env: dict[str, str]) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", PROBE, json.dumps(ACCEPTED), json.dumps(REFUSED), json.dumps(INTERVAL)],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def _without_timings(verdict: dict) -> dict:
    return {key: value for key, value in verdict.items() if key not in TIMINGS}


def _entries(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.json"))


def _only_entry(folder: Path) -> Path:
    entries = _entries(folder)
    assert len(entries) == 1, entries
    return entries[0]


def _edit(path: Path, change) -> None:
    entry = json.loads(path.read_text())
    change(entry)
    path.write_text(json.dumps(entry))


@pytest.fixture
def store(tmp_path: Path) -> CertificateStore:
    return CertificateStore(tmp_path / "certificates")


@pytest.mark.slow
def test_a_fresh_process_reuses_stored_certificates_without_cvxpy(tmp_path):
    env = _environment(tmp_path / "cache")
    first = _probe(env)
    assert first["cvxpy"] and first["solved"] == 3
    assert first["sources"] == [SOLVED_SOURCE] * 3
    second = _probe(env)
    assert not second["cvxpy"], "a warm certificate imported cvxpy"
    assert second["solved"] == 0
    assert second["sources"] == [REVERIFIED_SOURCE, REVERIFIED_SOURCE, STORED_REJECTION_SOURCE]
    accepted, interval, refused = second["verdicts"]
    assert accepted["accepted"] and interval["accepted"] and not refused["accepted"]
    assert [_without_timings(v) for v in second["verdicts"]] == [
        _without_timings(v) for v in first["verdicts"]
    ]
    assert accepted["solve_ms"] == 0.0  # nothing was solved: the matrices were checked again
    folders = list((tmp_path / "cache" / "rtforce").glob("*/certificates"))
    assert len(folders) == 1 and len(_entries(folders[0])) == 3  # in the compile cache's folder


def test_the_cache_switched_off_means_no_store(tmp_path, monkeypatch):
    monkeypatch.delenv(STORE_VARIABLE, raising=False)
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv(jit.CACHE_ENV, "0")
    assert not CertificateStore.default().enabled
    for _ in range(2):
        gate = CertifiedGate(Config())
        assert gate.certify(ACCEPTED).certificate_source == SOLVED_SOURCE
        assert gate.solved == 1
    assert not (tmp_path / "cache").exists()


@pytest.mark.parametrize("value", ["0", "off"])
def test_the_store_variable_turns_the_store_off_or_names_its_folder(tmp_path, monkeypatch, value):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv(STORE_VARIABLE, value)
    assert not CertificateStore.default().enabled
    monkeypatch.setenv(STORE_VARIABLE, str(tmp_path / "campaign-store"))
    assert CertificateStore.default().folder == tmp_path / "campaign-store"
    gate = CertifiedGate(Config())
    assert gate.certify(ACCEPTED).certificate_source == SOLVED_SOURCE
    assert len(_entries(tmp_path / "campaign-store")) == 1
    assert not list((tmp_path / "cache").rglob("certificates"))  # the cache holds no certificate
    assert CertifiedGate(Config()).certify(ACCEPTED).certificate_source == REVERIFIED_SOURCE


def test_the_default_store_is_in_the_compile_cache_folder(tmp_path, monkeypatch):
    monkeypatch.delenv(STORE_VARIABLE, raising=False)
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv(jit.CACHE_ENV, raising=False)
    folder = CertificateStore.default().folder
    assert folder == jit.data_folder("certificates")
    assert folder.parent.parent == tmp_path / "cache" / "rtforce"


@pytest.mark.parametrize(
    "tamper",
    [
        pytest.param(lambda e: _scale_matrix(e, "p", -1.0), id="P negated"),
        pytest.param(lambda e: _set_matrix(e, "p", np.eye(7)), id="P = I"),
        pytest.param(lambda e: _scale_matrix(e, "p", 0.4 / _smallest_eigenvalue(e, "p")), id="P below I/2"),
        pytest.param(lambda e: _perturb_matrix(e, "p", 1e-2), id="P perturbed"),
        pytest.param(lambda e: e.update(matrices=[]), id="no matrices"),
        pytest.param(lambda e: e["matrices"][0].update(p=[[1.0]]), id="P of the wrong shape"),
        pytest.param(lambda e: e["verdict"].pop("reason"), id="a field missing"),
    ],
)
def test_a_tampered_certificate_is_not_accepted_but_solved_again(store, tamper):
    config = Config()
    solved = CertifiedGate(config, store=store).certify(ACCEPTED)
    path = _only_entry(store.folder)
    original = path.read_text()
    _edit(path, tamper)
    gate = CertifiedGate(config, store=store)
    verdict = gate.certify(ACCEPTED)
    assert gate.solved == 1 and gate.reverified == 0
    assert verdict.certificate_source == SOLVED_SOURCE
    assert _without_timings(verdict.to_json()) == _without_timings(solved.to_json())
    assert json.loads(path.read_text())["matrices"] == json.loads(original)["matrices"]  # rewritten
    again = CertifiedGate(config, store=store)
    assert again.certify(ACCEPTED).certificate_source == REVERIFIED_SOURCE and again.solved == 0


def test_a_stored_verdict_counts_for_the_bound_its_matrices_prove_not_for_the_stored_number(store):
    """A claimed gamma is only a claim: an entry that claims a better bound (1.0) is re-verified
    with the one its matrices prove, the solved one; a Q halved still proves a bound, a looser one,
    and that bound is the verdict's (a matrix that proves the LMIs is a proof, whoever changed it).
    So another machine's check of the same matrices counts for what it proves there."""
    config = Config()
    solved = CertifiedGate(config, store=store).certify(ACCEPTED)
    path = _only_entry(store.folder)
    original = path.read_text()
    _edit(path, lambda e: e["verdict"].update(gamma=1.0))
    gate = CertifiedGate(config, store=store)
    claimed = gate.certify(ACCEPTED)
    assert (claimed.certificate_source, gate.solved) == (REVERIFIED_SOURCE, 0)
    assert _without_timings(claimed.to_json()) == _without_timings(solved.to_json())
    path.write_text(original)
    _edit(path, lambda e: _scale_matrix(e, "q", 0.5))
    gate = CertifiedGate(config, store=store)
    halved = gate.certify(ACCEPTED)
    assert (halved.certificate_source, gate.solved, halved.accepted) == (REVERIFIED_SOURCE, 0, True)
    assert halved.gamma > solved.gamma  # the bound Q/2 proves, not the stored one
    assert halved.modulus_margin == pytest.approx(1.0 / halved.gamma)


def test_a_tampered_interval_piece_is_not_accepted_but_solved_again(store):
    config = Config()
    solved = CertifiedGate(config, store=store).certify_interval(ACCEPTED, *INTERVAL)
    path = _only_entry(store.folder)
    _edit(path, lambda e: _scale_matrix(e, "p", -1.0))
    gate = CertifiedGate(config, store=store)
    verdict = gate.certify_interval(ACCEPTED, *INTERVAL)
    assert gate.solved == 1 and verdict.certificate_source == SOLVED_SOURCE and verdict.accepted
    assert verdict.p_digest == solved.p_digest
    # pieces that do not cover the interval prove nothing about it
    _edit(path, lambda e: e["matrices"][0].update(k_hi=1500.0))
    gate = CertifiedGate(config, store=store)
    assert gate.certify_interval(ACCEPTED, *INTERVAL).certificate_source == SOLVED_SOURCE
    assert gate.solved == 1


def test_an_unreadable_entry_is_solved_and_rewritten(store):
    config = Config()
    CertifiedGate(config, store=store).certify(ACCEPTED)
    path = _only_entry(store.folder)
    path.write_text(path.read_text()[:100])  # a torn write (the store's own never leaves one)
    gate = CertifiedGate(config, store=store)
    assert gate.certify(ACCEPTED).accepted and gate.solved == 1
    assert CertifiedGate(config, store=store).certify(ACCEPTED).certificate_source == REVERIFIED_SOURCE


def test_a_stored_rejection_stays_a_rejection(store):
    config = Config()
    first = CertifiedGate(config, store=store)
    refused = first.certify(REFUSED)
    assert not refused.accepted and first.solved == 1
    gate = CertifiedGate(config, store=store)
    again = gate.certify(REFUSED)
    assert not again.accepted and again.certificate_source == STORED_REJECTION_SOURCE
    assert gate.solved == 0 and gate.stored_rejections == 1
    assert again.reason == refused.reason
    # a rejection edited into an acceptance is checked like any acceptance: its Q proves only
    # ||S||inf <= 6.2 against the 4 allowed, so it is solved again, and refused
    _edit(_only_entry(store.folder), lambda e: e["verdict"].update(accepted=True, reason="certified"))
    gate = CertifiedGate(config, store=store)
    verdict = gate.certify(REFUSED)
    assert not verdict.accepted and verdict.certificate_source == SOLVED_SOURCE and gate.solved == 1


@pytest.mark.parametrize(
    ("section", "values"),
    [
        ("gate", {"decay_rate": 0.05}),
        ("gate", {"min_modulus_margin": 0.2}),
        ("gate", {"lmi_margin": 2e-3}),
        ("pi", {"kp": 28.0}),
        ("model", {"k_env": 1200.0}),
        ("plant", {"model": "table1"}),
        ("loop", {"rate_hz": 500.0}),
    ],
)
def test_a_changed_configuration_value_misses(store, section, values):
    CertifiedGate(Config(), store=store).certify(ACCEPTED)
    changed = Config().with_values(section, **values)
    gate = CertifiedGate(changed, store=store)
    verdict = gate.certify(ACCEPTED)
    assert gate.solved == 1 and verdict.certificate_source == SOLVED_SOURCE
    assert len(_entries(store.folder)) == 2


def test_other_gains_or_another_interval_miss(store):
    config = Config()
    gate = CertifiedGate(config, store=store)
    gate.certify(ACCEPTED)
    gate.certify_interval(ACCEPTED, *INTERVAL)
    nearby = (ACCEPTED[0], ACCEPTED[1], float(np.nextafter(ACCEPTED[2], np.inf)))  # one ulp
    other = CertifiedGate(config, store=store)
    other.certify(nearby)
    other.certify_interval(ACCEPTED, INTERVAL[0], 2100.0)
    assert other.solved == 2 and other.reverified == 0
    assert len(_entries(store.folder)) == 4


def test_an_edit_of_the_certificate_code_misses(store, monkeypatch):
    CertifiedGate(Config(), store=store).certify(ACCEPTED)
    monkeypatch.setattr(store_module, "code_digest", lambda: "0" * 64)
    gate = CertifiedGate(Config(), store=store)
    assert gate.certify(ACCEPTED).certificate_source == SOLVED_SOURCE and gate.solved == 1


def test_the_code_digest_follows_the_source_of_every_certificate_module(tmp_path, monkeypatch):
    before = code_digest.__wrapped__()
    assert before == code_digest()
    real_origin = jit.module_origin
    copy = tmp_path / "lmi.py"
    copy.write_text(real_origin("rtforce.stability.lmi").read_text() + "\n# an edit\n")

    def edited(name: str) -> Path:
        return copy if name == "rtforce.stability.lmi" else real_origin(name)

    monkeypatch.setattr(jit, "module_origin", edited)
    assert code_digest.__wrapped__() != before
    assert {"rtforce.stability.gate", "rtforce.stability.lmi", "rtforce.stability.model"} <= set(
        store_module.CODE_MODULES
    )


def test_concurrent_writers_never_leave_a_torn_entry(store):
    key = {"kind": "probe"}
    verdict = CertifiedGate(Config(), store=CertificateStore(None)).certify(REFUSED)
    seen: list[object] = []

    def write_and_read() -> None:
        for _ in range(30):
            store.write(key, verdict, [])
            seen.append(store.read(key))

    threads = [threading.Thread(target=write_and_read) for _ in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert all(entry is not None and entry["key"] == key for entry in seen)
    assert [path.name for path in store.folder.iterdir()] == [store.path(key).name]  # no temporaries


def test_the_store_is_bounded(store, monkeypatch):
    monkeypatch.setattr(store_module, "MAX_ENTRIES", 6)
    monkeypatch.setattr(store_module, "_PRUNE_TO", 4)
    verdict = CertifiedGate(Config(), store=CertificateStore(None)).certify(REFUSED)
    for index in range(20):
        store.write({"kind": "probe", "index": index}, verdict, [])
        assert len(_entries(store.folder)) <= 6
    assert store.read({"kind": "probe", "index": 19}) is not None  # the newest are kept


def test_tune_says_where_its_certificate_came_from(store):
    from rtforce.system import build_system
    from rtforce.tune import score_repeated, tune_offline

    config = Config().with_values("pso", particles=8, iterations=3)
    system = build_system(config)
    payloads = []
    for _ in range(2):
        gate = CertifiedGate(config, store=store)
        result = tune_offline(system, seed=2, screen=gate.screen, certify=gate.certify)
        score_repeated(system, result, gate.certify)
        payloads.append(result.to_json())
    first, second = payloads
    assert first["certificate_source"] == SOLVED_SOURCE
    assert second["certificate_source"] == REVERIFIED_SOURCE
    assert second["best_repeated"]["certificate_source"] == REVERIFIED_SOURCE
    assert second["best"] == first["best"]
    assert _without_timings(second["certificate"]) == _without_timings(first["certificate"])


def _matrices(entry: dict, name: str) -> np.ndarray:
    return np.array(entry["matrices"][0][name])


def _set_matrix(entry: dict, name: str, value: np.ndarray) -> None:
    entry["matrices"][0][name] = value.tolist()


def _smallest_eigenvalue(entry: dict, name: str) -> float:
    return float(np.linalg.eigvalsh(_matrices(entry, name))[0])


def _scale_matrix(entry: dict, name: str, factor: float) -> None:
    _set_matrix(entry, name, factor * _matrices(entry, name))


def _perturb_matrix(entry: dict, name: str, relative: float) -> None:
    """Symmetric noise of ``relative`` x the largest entry: 1e-2 breaks the decay LMI of ACCEPTED's P
    (the decay margin is thin: modes at 0.99975 against rho 0.9999); 1e-3 would still prove it, and
    a matrix that proves the LMIs is a certificate, whoever changed it."""
    matrix = _matrices(entry, name)
    noise = np.random.default_rng(0).normal(size=matrix.shape)
    _set_matrix(entry, name, matrix + relative * np.max(np.abs(matrix)) * (noise + noise.T))


def test_the_gateways_recheck_solves_once_then_proves_the_stored_certificate(tmp_path, monkeypatch):
    from rtforce.certify import recheck

    monkeypatch.setenv(STORE_VARIABLE, str(tmp_path / "store"))
    first, second = recheck(Config(), ACCEPTED), recheck(Config(), ACCEPTED)
    assert (first["certificate_source"], second["certificate_source"]) == (SOLVED_SOURCE, REVERIFIED_SOURCE)
    assert _without_timings(first) == {**_without_timings(second), "certificate_source": SOLVED_SOURCE}
    assert first["accepted"] and first["gamma"] == second["gamma"]
    path = _only_entry(tmp_path / "store")
    _edit(path, lambda e: e["verdict"].update(gamma=1.0))  # a better gamma claimed: not believed
    claimed = recheck(Config(), ACCEPTED)
    assert (claimed["certificate_source"], claimed["gamma"]) == (REVERIFIED_SOURCE, first["gamma"])
    _edit(path, lambda e: _scale_matrix(e, "p", -1.0))  # P no longer positive: solved again
    assert recheck(Config(), ACCEPTED)["certificate_source"] == SOLVED_SOURCE


def test_the_gateways_in_process_recheck_proves_only_stored_accepted_matrices(tmp_path, monkeypatch):
    """recheck_stored answers only from the store (what the gateway runs in its own process): None
    before a solve, after an edit that breaks the matrices, and for a stored rejection."""
    from rtforce.certify import recheck, recheck_stored

    monkeypatch.setenv(STORE_VARIABLE, str(tmp_path / "store"))
    assert recheck_stored(Config(), ACCEPTED) is None  # nothing stored: a solve must decide
    solved = recheck(Config(), ACCEPTED)
    stored = recheck_stored(Config(), ACCEPTED)
    assert stored is not None and stored["certificate_source"] == REVERIFIED_SOURCE
    assert _without_timings(stored) == {**_without_timings(solved), "certificate_source": REVERIFIED_SOURCE}
    _edit(_only_entry(tmp_path / "store"), lambda e: _scale_matrix(e, "p", -1.0))  # P no longer positive
    assert recheck_stored(Config(), ACCEPTED) is None
    recheck(Config(), REFUSED)
    assert recheck_stored(Config(), REFUSED) is None  # a stored rejection: the one-shot solve decides
