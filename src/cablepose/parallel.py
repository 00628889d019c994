"""One process pool for independent work items: the CLI's ``--jobs`` and the experiments' Monte
Carlo loops.

A process pool, not threads: the GTSAM wheel holds the GIL, and most of the package's numpy code
is short calls where the GIL dominates. :func:`map_jobs` is the only entry point:

    outcomes = map_jobs(fn, items, jobs=2)          # one Outcome per item, in the items' order
    values = unwrap(outcomes)                        # the values, or JobsFailed naming every failure

Behaviour:

- ``jobs <= 1`` runs in this process, one item after the other, through the same per-item error
  capture, so ``jobs=1`` and ``jobs=N`` give the same outcomes (``fn`` must be deterministic in
  its item: seeds travel in the items, never in a global random state).
- Start method ``spawn`` by default: a worker never inherits a forked copy of a process that
  holds GTSAM, BLAS or numba state. Each worker runs :func:`_init_worker` once: one BLAS/OpenMP
  thread (the pool is the parallelism), SIGINT ignored (the parent handles Ctrl-C), and the
  ``warm`` modules imported. A worker lives for the whole run, so numba's on-disk caches
  (``cache=True``) are loaded once per worker, at its first item, never per item.
- Items travel in chunks (``chunksize``; by default about 4 chunks per worker, 1 item per chunk
  for short lists), biggest ``cost`` first when a cost is given (longest-processing-time first:
  the last worker to finish is not left with the biggest item), and come back in order.
- An exception in ``fn`` is caught in the worker and becomes that item's ``Outcome.error``; the
  other items go on (an item or a value that cannot be pickled fails its chunk the same way). A worker that dies (segfault, out of memory) breaks the pool: the pool is
  rebuilt for the unfinished items, and an item unfinished at two breaks is re-run alone, so only
  the item that kills a worker on its own is reported (``error`` "worker process died ...").
- Ctrl-C in the parent cancels what has not started, terminates the workers and re-raises
  ``KeyboardInterrupt``.
"""

from __future__ import annotations

import math
import os
import pickle
import signal
import time
import traceback as _tb
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

#: Environment variables set to "1" in the workers (unless already set): one BLAS/OpenMP thread
#: per worker process.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


@dataclass
class Outcome:
    """The result of one item: ``value`` when ``ok``, else ``error`` (one line) and the worker's
    ``traceback``; ``exception`` is the exception itself when it could be pickled back."""

    index: int
    value: Any = None
    error: str | None = None
    error_type: str | None = None
    traceback: str | None = None
    exception: BaseException | None = field(default=None, repr=False)
    seconds: float = 0.0
    pid: int = 0
    started: float = 0.0  # time.time() at the item's start (for timelines)
    cpu_seconds: float = 0.0  # CPU time of the item in its process

    @property
    def ok(self) -> bool:
        return self.error is None


class JobsFailed(RuntimeError):
    """Raised by :func:`unwrap` when items failed; ``outcomes`` holds every item's outcome."""

    def __init__(self, outcomes: Sequence[Outcome], labels: Sequence[str] | None = None):
        self.outcomes = list(outcomes)
        bad = [o for o in self.outcomes if not o.ok]
        names = [labels[o.index] if labels else f"item {o.index}" for o in bad]
        super().__init__(f"{len(bad)} of {len(self.outcomes)} items failed: "
                         + "; ".join(f"{n}: {o.error}" for n, o in zip(names, bad)))


def unwrap(outcomes: Sequence[Outcome], labels: Sequence[str] | None = None) -> list:
    """The values of ``outcomes`` in order; :class:`JobsFailed` (naming every failed item, after
    all of them ran) if any failed."""
    if any(not o.ok for o in outcomes):
        raise JobsFailed(outcomes, labels)
    return [o.value for o in outcomes]


def _call(fn: Callable, index: int, item: Any) -> Outcome:
    t0, started, c0 = time.perf_counter(), time.time(), time.process_time()
    try:
        value = fn(item)
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - reported per item
        out = Outcome(index, error=" ".join(str(exc).split()) or type(exc).__name__, error_type=type(exc).__name__,
                      traceback=_tb.format_exc(), seconds=time.perf_counter() - t0, pid=os.getpid(),
                      started=started, cpu_seconds=time.process_time() - c0)
        try:
            pickle.loads(pickle.dumps(exc))
            out.exception = exc
        except Exception:  # noqa: BLE001 - an exception that does not pickle travels as text
            pass
        return out
    return Outcome(index, value=value, seconds=time.perf_counter() - t0, pid=os.getpid(), started=started,
                   cpu_seconds=time.process_time() - c0)


def _call_chunk(fn: Callable, chunk: list[tuple[int, Any]]) -> list[Outcome]:
    return [_call(fn, i, item) for i, item in chunk]


def _init_worker(warm: tuple[str, ...], initializer: Callable | None, initargs: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    import importlib

    for name in warm:
        importlib.import_module(name)
    if initializer is not None:
        initializer(*initargs)


def default_chunksize(n_items: int, jobs: int) -> int:
    """About four chunks per worker (so the last ones balance), at least one item each."""
    return max(1, math.ceil(n_items / (4 * max(jobs, 1))))


def _progress_bar(progress, total: int):
    if not progress:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return None
    return tqdm(total=total, desc=progress if isinstance(progress, str) else None, mininterval=0.5)


def map_jobs(fn: Callable[[Any], Any], items: Iterable[Any], jobs: int = 1, *, chunksize: int | None = None,
             cost: Callable[[Any], float] | None = None, warm: Sequence[str] = (),
             initializer: Callable | None = None, initargs: tuple = (), progress: bool | str = False,
             on_result: Callable[[Outcome], None] | None = None, start_method: str = "spawn") -> list[Outcome]:
    """Apply ``fn`` to every item on ``jobs`` worker processes; one :class:`Outcome` per item, in
    the items' order, whatever the completion order.

    fn, items: a picklable module-level function of one argument and picklable items (``jobs > 1``).
    chunksize: items per task sent to a worker (default :func:`default_chunksize`).
    cost: optional item -> estimated cost; the biggest are sent first (results stay in order).
    warm: modules each worker imports once at start (e.g. the solvers, gtsam, pandas).
    initializer, initargs: called once per worker after ``warm`` (only with a pool: ``jobs > 1``).
    progress: a tqdm bar (a string is its label).
    on_result: called in this process with each outcome as it arrives (completion order), e.g.
        to print one line per log.
    start_method: multiprocessing start method of the workers (default spawn).
    """
    items = list(items)
    n = len(items)
    outcomes: list[Outcome | None] = [None] * n
    bar = _progress_bar(progress, n)

    def record(o: Outcome) -> None:
        outcomes[o.index] = o
        if bar is not None:
            bar.update(1)
        if on_result is not None:
            on_result(o)

    order = list(range(n))
    if cost is not None:
        costs = [cost(x) for x in items]
        order.sort(key=lambda i: -costs[i])
    try:
        if jobs <= 1 or n <= 1:
            for i in order:
                record(_call(fn, i, items[i]))
        else:
            _run_pool(fn, items, order, jobs, chunksize, warm, initializer, initargs, start_method, record)
    finally:
        if bar is not None:
            bar.close()
    return outcomes  # type: ignore[return-value]


def _make_pool(workers: int, warm, initializer, initargs, start_method):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context(start_method)
    saved = {k: os.environ.get(k) for k in THREAD_VARS}
    for k, v in saved.items():  # inherited by the workers at their start
        if v is None:
            os.environ[k] = "1"
    try:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                   initargs=(tuple(warm), initializer, tuple(initargs)))
        pool.submit(int)  # start the workers now, while the environment holds the thread limits
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
    return pool


def _workers(pool) -> list:
    """The pool's worker processes (a private attribute, but the only handle to them)."""
    return list((getattr(pool, "_processes", None) or {}).values())


def _terminate(pool, procs) -> None:
    """Stop a pool now: cancel what has not started and kill the workers (Ctrl-C, broken pool)."""
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(timeout=5)


def _run_pool(fn, items, order, jobs, chunksize, warm, initializer, initargs, start_method, record) -> None:
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    done: set[int] = set()
    strikes: dict[int, int] = {}
    remaining = list(order)
    size = chunksize or default_chunksize(len(items), jobs)
    while remaining:
        # an item unfinished at two pool breaks runs alone: if it breaks a pool on its own, it
        # is the one that kills workers
        for i in [i for i in remaining if strikes.get(i, 0) >= 2]:
            broken = _run_chunks(fn, items, [[i]], 1, warm, initializer, initargs, start_method, record, done,
                                 wait, FIRST_COMPLETED, BrokenProcessPool)
            if broken is not None:
                record(Outcome(i, error=f"worker process died ({broken})", error_type="BrokenProcessPool"))
                done.add(i)
        remaining = [i for i in remaining if i not in done]
        if not remaining:
            break
        chunks = [remaining[k:k + size] for k in range(0, len(remaining), size)]
        broken = _run_chunks(fn, items, chunks, min(jobs, len(chunks)), warm, initializer, initargs, start_method,
                             record, done, wait, FIRST_COMPLETED, BrokenProcessPool)
        remaining = [i for i in remaining if i not in done]
        if broken is not None:
            for i in remaining:
                strikes[i] = strikes.get(i, 0) + 1


def _run_chunks(fn, items, chunks, workers, warm, initializer, initargs, start_method, record, done, wait,
                FIRST_COMPLETED, BrokenProcessPool) -> str | None:
    """Run chunks of indices on a new pool; None, or a description of the break."""
    pool = _make_pool(workers, warm, initializer, initargs, start_method)
    procs = _workers(pool)
    try:
        chunk_of = {pool.submit(_call_chunk, fn, [(i, items[i]) for i in c]): c for c in chunks}
        pending = set(chunk_of)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                try:
                    outs = fut.result()
                except BrokenProcessPool as exc:
                    _terminate(pool, procs)
                    codes = sorted({p.exitcode for p in procs if p.exitcode not in (None, 0)})
                    return f"exit code {', '.join(map(str, codes))}" if codes else (str(exc) or "pool broken")
                except Exception as exc:  # noqa: BLE001 - e.g. an item or a result that does not pickle
                    text = " ".join(str(exc).split()) or type(exc).__name__
                    outs = [Outcome(i, error=text, error_type=type(exc).__name__) for i in chunk_of[fut]]
                for o in outs:
                    done.add(o.index)
                    record(o)
    except KeyboardInterrupt:
        _terminate(pool, procs)
        raise
    pool.shutdown(wait=True)
    return None


__all__ = ["Outcome", "JobsFailed", "map_jobs", "unwrap", "default_chunksize", "THREAD_VARS"]
