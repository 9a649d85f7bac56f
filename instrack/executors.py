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
from typing import Callable, Iterable

log = logging.getLogger(__name__)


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
