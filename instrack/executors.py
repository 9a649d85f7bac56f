"""Executors: run picklable tasks with a module-level function, yield results as they finish.

They know nothing of stages, scenes or datasets: a task only has to offer ``name`` (for logs
and Ray task names), ``cpus`` (cores it keeps busy) and ``memory()`` (bytes to reserve); what
a failure becomes is the caller's ``on_failure(task, reason)``. The runner
(:mod:`instrack.runner`) makes the tasks; :mod:`instrack.ray_executor` adds a Ray executor
behind the same interface (and imports this module, never the other way round; the command
line picks one: :func:`instrack.cli.make_executor`).
"""

from __future__ import annotations

import logging
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterable, Iterator

log = logging.getLogger(__name__)


#: thread-count variables a pool's workers get set to 1 (the processes are the parallelism)
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _single_threaded(initializer) -> None:
    import cv2

    cv2.setNumThreads(1)
    if initializer is not None:
        initializer()


def pool_map(fn: Callable, items: Iterable, workers: int, *, in_flight: int = 2,
             initializer: Callable | None = None,
             single_thread: bool = True) -> Iterator[tuple[int, object]]:
    """``(index, fn(item))`` for every item, in completion order, from ``workers`` spawned
    processes; ``items`` is consumed lazily, at most ``in_flight`` per worker submitted at once
    (a bound on memory: items and results of a few hundred MB each); serial in this process
    when ``workers <= 1``. ``single_thread``: workers run OpenCV and BLAS on one thread (the
    processes are the parallelism); off where the bytes written must not depend on the worker
    count (BLAS's threaded sums round differently: ``synth``). An exception in ``fn`` is
    raised here, with its fields. The one bounded pool for jobs outside the runner
    (``synth``, ``bench run``)."""
    if workers <= 1:
        for i, item in enumerate(items):
            yield i, fn(item)
        return
    import multiprocessing as mp
    import os
    from concurrent.futures import FIRST_COMPLETED, wait
    from functools import partial

    saved = {k: os.environ.get(k) for k in THREAD_VARS}
    if single_thread:
        os.environ.update({k: "1" for k in THREAD_VARS})  # inherited by the spawned workers
    init = partial(_single_threaded, initializer) if single_thread else initializer
    try:
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                 initializer=init) as pool:
            pending: dict = {}
            for i, item in enumerate(items):
                pending[pool.submit(fn, item)] = i
                while len(pending) >= in_flight * workers:
                    yield from _finished(pending, wait, FIRST_COMPLETED)
            while pending:
                yield from _finished(pending, wait, FIRST_COMPLETED)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _finished(pending: dict, wait, first) -> Iterator[tuple[int, object]]:
    done, _ = wait(list(pending), return_when=first)
    for f in done:
        yield pending.pop(f), f.result()


class Executor:
    """Runs ``fn(task)`` for every task; yields the results in completion order."""

    name = "base"

    def map(self, fn: Callable, tasks: list, on_failure: Callable) -> Iterable:
        raise NotImplementedError

    def map_chains(self, chains: list, fn: Callable, on_failure: Callable) -> Iterable:
        """Run chains of dependent tasks (``chain.units()``, in order) with ``fn(chain)``
        returning the list of its units' results; yields those lists as chains finish. Here:
        one task per chain (its units in one worker, one after the other); an executor that
        can chain tasks itself (Ray) overrides this."""
        yield from self.map(fn, chains, on_failure)

    def close(self) -> None:
        pass


class SerialExecutor(Executor):
    name = "serial"

    def map(self, fn, tasks, on_failure):
        for t in tasks:
            yield fn(t)


class LocalPoolExecutor(Executor):
    """A local process pool (spawned workers: no state inherited from the parent).

    When a worker dies (killed, out of memory) the pool breaks and every task still running
    or queued fails with it; those tasks are retried ``retries`` times on a fresh pool, and a
    task that breaks the pool again is reported through ``on_failure``.
    """

    name = "local"

    def __init__(self, workers: int, retries: int = 1):
        self.workers, self.retries = workers, retries
        self._pool = self._new_pool()

    def _new_pool(self):
        import multiprocessing as mp

        return ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))

    def _round(self, fn, todo, on_failure, broken):
        """One pass over ``todo``; tasks whose worker died go to ``broken``."""
        futures = {self._pool.submit(fn, t): t for t in todo}
        for fut in as_completed(futures):
            try:
                yield fut.result()
            except BrokenProcessPool:
                broken.append(futures[fut])
            except Exception as exc:
                yield on_failure(futures[fut], f"{type(exc).__name__}: {exc}")

    def map(self, fn, tasks, on_failure):
        todo, attempt = list(tasks), 0
        while todo:
            broken: list = []
            yield from self._round(fn, todo, on_failure, broken)
            if not broken:
                return
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            attempt += 1
            if attempt > self.retries:
                for t in broken:
                    yield on_failure(t, f"worker died {attempt} times")
                return
            log.warning("a worker died; retrying %d task(s) on a fresh pool", len(broken))
            todo = sorted(broken, key=lambda t: t.name)

    def close(self):
        self._pool.shutdown(wait=True, cancel_futures=True)
