"""Gate verdicts for a stream of gain sets on every core, in bounded memory, in input order.

:func:`verdict_stream` reads rows lazily, sends them in chunks to a pool of spawned processes
(each builds its own :class:`~rtforce.stability.gate.StabilityGate` once), and yields each row's
verdict (``to_json()``) in the order of the input. At most ``2 * workers`` chunks are in flight, so
memory does not grow with the number of rows (docs/performance.md gives the peak for 1e6 rows).
"""

from __future__ import annotations

import contextlib
import itertools
import multiprocessing
import os
from collections import deque
from collections.abc import Iterable, Iterator

from rtforce.core.config import Config

__all__ = ["CHUNK_ROWS", "single_threaded_children", "verdict_stream"]

CHUNK_ROWS = 32  # rows per task: ~0.2-1 s of certificates, so the pool's overhead stays < 1 %

Row = tuple[float, float, float, "tuple[float, float] | None"]

_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

_worker_gate = None  # the StabilityGate of a pool worker
_worker_cross_check = True


@contextlib.contextmanager
def single_threaded_children() -> Iterator[None]:
    """Processes started inside inherit one BLAS/OpenMP thread each: one process per core, and
    7x7 algebra gains nothing from threads, so more would only oversubscribe the cores."""
    saved = {name: os.environ.get(name) for name in _THREAD_VARIABLES}
    os.environ.update(dict.fromkeys(_THREAD_VARIABLES, "1"))
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _start_worker(config: Config, cross_check: bool) -> None:
    global _worker_gate, _worker_cross_check
    from rtforce.stability.gate import StabilityGate

    _worker_gate, _worker_cross_check = StabilityGate(config), cross_check
    _worker_gate.problem  # noqa: B018 - cvxpy imported and the problem compiled at the pool's start


def _verdicts(gate, rows: list[Row], cross_check: bool) -> list[dict]:
    out = []
    for mass, spring, damper, interval in rows:
        if interval is not None:
            out.append(gate.check_interval(mass, spring, damper, *interval).to_json())
        else:
            out.append(gate.check(mass, spring, damper, cross_check=cross_check).to_json())
    return out


def _worker_chunk(rows: list[Row]) -> list[dict]:
    return _verdicts(_worker_gate, rows, _worker_cross_check)


def verdict_stream(
    rows: Iterable[Row], config: Config, *, cross_check: bool = True, workers: int | None = None
) -> Iterator[dict]:
    """Each row's verdict, in order. ``rows``: (M, K, B, (k_lo, k_hi) or None), already checked.

    ``workers`` processes (default: every core); 1, or a stream that fits in one chunk, is
    answered in this process without a pool. An error raised by ``rows`` (a bad row) comes after
    the verdicts of the rows before it.
    """
    workers = workers or os.cpu_count() or 1
    chunks = _chunks(iter(rows), CHUNK_ROWS)
    first = next(chunks, None)
    if first is None:
        return
    from rtforce.stability.gate import StabilityGate

    try:
        second = next(chunks, None) if workers > 1 else None
    except Exception:  # the source raised after the first chunk: answer it here, then the error
        yield from _verdicts(StabilityGate(config), first, cross_check)
        raise
    if second is None:
        gate = StabilityGate(config)
        for chunk in itertools.chain([first], chunks):
            yield from _verdicts(gate, chunk, cross_check)
        return
    context = multiprocessing.get_context("spawn")
    with single_threaded_children():
        pool = context.Pool(workers, initializer=_start_worker, initargs=(config, cross_check))
    with pool:
        pending: deque = deque()
        try:
            for chunk in itertools.chain([first, second], chunks):
                pending.append(pool.apply_async(_worker_chunk, (chunk,)))
                if len(pending) >= 2 * workers:
                    yield from pending.popleft().get()
        except GeneratorExit:  # the reader stopped (close()): nothing more is wanted of the pool
            pending.clear()
            raise
        finally:  # also when the source raised: the rows before the bad one keep their verdicts
            while pending:
                yield from pending.popleft().get()


def _chunks(rows: Iterator[Row], size: int) -> Iterator[list[Row]]:
    """Lists of ``size`` rows; when the source raises (a bad row), the rows read before it come
    out first as a last, shorter chunk, then the error."""
    chunk: list[Row] = []
    try:
        for row in rows:
            chunk.append(row)
            if len(chunk) == size:
                yield chunk
                chunk = []
    except Exception:
        if chunk:
            yield chunk
        raise
    if chunk:
        yield chunk
