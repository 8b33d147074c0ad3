"""The gate's throughput: swarm screening (candidates/s), certificates (per second, 1 vs 2 cores), and
the memory of a long verdict stream.

- screening: :class:`rtforce.stability.screen.SwarmScreen` on one stacked swarm (goal >= 10,000/s),
  beside the per-candidate gate (``StabilityGate.screen``: one certificate each) it replaces in tune;
- certificates: :func:`rtforce.stability.screen_parallel.verdict_stream` (what ``check-gains --csv
  --no-cross-check`` runs) on 1 process and on a pool of 2 (goal >= 100/s on 2 cores), pool start
  included;
- memory: the peak RSS of this process and its pool while verdicts stream from a lazy source of
  1e6 rows, after a first and a second block of verdicts: flat when memory is bounded.

    .venv/bin/python benchmarks/bench_screen.py [--candidates 20000] [--certificates 256]
"""

from __future__ import annotations

import argparse
import itertools
import os
import resource
import time

import numpy as np

from rtforce.core.config import Config
from rtforce.stability.screen import SwarmScreen

LOW = np.array([0.01, 0.01, 1.0])
HIGH = np.array([20.0, 20.0, 700.0])


def _candidates(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.exp(np.log(LOW) + np.log(HIGH / LOW) * rng.random((n, 3)))


def _rows(n: int):
    """A lazy stream of n rows (M, K, B, None): nothing is held but the current one."""
    rng = np.random.default_rng(7)
    for _ in range(n):
        yield (*np.exp(np.log(LOW) + np.log(HIGH / LOW) * rng.random(3)), None)


def _peak_rss_mb() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, children) / 1024.0


def _screening(n: int) -> tuple[float, float]:
    screen = SwarmScreen(Config())
    positions = _candidates(n)
    screen.screen(positions[:100])
    best = min(_timed(lambda: screen.screen(positions)) for _ in range(3))
    passed = float(np.mean(screen.screen(positions)))
    return n / best, passed


def _per_candidate_gate(n: int) -> float:
    from rtforce.stability.gate import StabilityGate

    gate = StabilityGate(Config())
    positions = _candidates(n, seed=1)
    gate.screen(positions[:2])
    return n / _timed(lambda: gate.screen(positions))


def _certificates(n: int, workers: int) -> tuple[float, float]:
    """(certificates/s over the whole stream, pool start included; /s after the first verdicts)."""
    from rtforce.stability.screen_parallel import CHUNK_ROWS, verdict_stream

    rows = [(*p, None) for p in _candidates(n, seed=2)]
    warm_after = min(n // 2, CHUNK_ROWS * workers)
    start = time.perf_counter()
    warm_at = start
    for count, _ in enumerate(verdict_stream(rows, Config(), cross_check=False, workers=workers), 1):
        if count == warm_after:
            warm_at = time.perf_counter()
    end = time.perf_counter()
    return n / (end - start), (n - warm_after) / (end - warm_at)


def _stream_memory(total: int, first: int, second: int) -> tuple[float, float]:
    from rtforce.stability.screen_parallel import verdict_stream

    stream = verdict_stream(_rows(total), Config(), cross_check=False, workers=2)
    sum(1 for _ in itertools.islice(stream, first))
    after_first = _peak_rss_mb()
    sum(1 for _ in itertools.islice(stream, second))
    after_second = _peak_rss_mb()
    stream.close()
    return after_first, after_second


def _timed(action) -> float:
    start = time.perf_counter()
    action()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", type=int, default=20000, help="swarm size to screen")
    parser.add_argument(
        "--certificates", type=int, default=512, help="certificates on 2 processes (half on 1)"
    )
    parser.add_argument("--stream-rows", type=int, default=1_000_000, help="rows of the lazy stream")
    parser.add_argument(
        "--stream-blocks", type=int, nargs=2, default=(512, 1024), metavar=("FIRST", "SECOND")
    )
    args = parser.parse_args()
    print(f"load average at start {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    rate, passed = _screening(args.candidates)
    print(
        f"screening: {rate:,.0f} candidates/s ({args.candidates} at once; {passed:.0%} pass); goal 10,000/s"
    )
    old = _per_candidate_gate(min(100, args.certificates))
    print(
        f"per-candidate gate (a certificate each): {old:,.0f} candidates/s; the screen: {rate / old:,.0f} x"
    )
    one, one_steady = _certificates(args.certificates // 2, workers=1)
    two, two_steady = _certificates(args.certificates, workers=2)
    print(
        f"certificates: {one_steady:,.0f}/s on 1 process, {two_steady:,.0f}/s on 2 after the pool's start: "
        f"{two_steady / one_steady:.2f} x; with the start: {one:,.0f}/s and {two:,.0f}/s "
        "(goal 100/s on 2 cores)"
    )
    first, second = args.stream_blocks
    after_first, after_second = _stream_memory(args.stream_rows, first, second)
    print(
        f"verdict stream of {args.stream_rows:,} lazy rows on 2 processes: peak RSS "
        f"{after_first:.0f} MB after {first} verdicts, {after_second:.0f} MB after {first + second} "
        "(largest process)"
    )
    hours = args.stream_rows / two_steady / 3600
    print(f"  the whole stream at {two_steady:,.0f}/s would take {hours:.1f} h")
    print(f"load average at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
