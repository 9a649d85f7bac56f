"""A Ray executor: one Ray task per (stage, scene), behind the runner's Executor interface.

``ray.init()`` starts a local instance bound to the loopback interface when no address is
given, or attaches to a cluster (``address="auto"`` or ``HOST:PORT``). Each task declares its
CPUs (the stage's ``cpus``: 1 for every stage, the raster stage's two caster threads
included: two chains a core pair finish sooner than one) and its memory estimate (the
runner's, from the scene's mesh size); a task whose worker dies is retried by Ray
(``max_retries``), and what still fails comes back through the same summary and error
policy as the local executors. Outputs are byte-identical to the local executors: the per-scene
seeds and the marker protocol do not depend on where a unit runs.

Install with ``pip install 'instrack[ray]'``.
"""

from __future__ import annotations

import contextlib
import logging
import os

from .errors import require
from .executors import Executor

log = logging.getLogger(__name__)


@contextlib.contextmanager
def _loopback_kept(keep: bool):
    """Ray turns a bootstrap address of 127.0.0.1 into this machine's interface address before
    connecting (``resolve_ip_for_localhost``); for a loopback cluster (nodes started with
    ``--node-ip-address 127.0.0.1``, the same rewrite undone: ``tests/raynode.py``) the driver
    keeps the loopback address instead."""
    if not keep:
        yield
        return
    from ray._private import services

    saved = services.resolve_ip_for_localhost
    services.resolve_ip_for_localhost = lambda host: host
    try:
        yield
    finally:
        services.resolve_ip_for_localhost = saved


class RayExecutor(Executor):
    name = "ray"

    def __init__(self, workers: int = 2, address: str | None = None, retries: int = 2):
        self.ray = require("ray", "the Ray executor is an extra: pip install 'instrack[ray]'")
        self.cpus = workers if address is None else None  # a local instance has this many
        self._owns = False
        if not self.ray.is_initialized():
            kw = {"include_dashboard": False, "log_to_driver": False,
                  "ignore_reinit_error": True}
            if address is None:
                # a local instance on loopback only, sized to the workers asked for
                kw.update(num_cpus=workers, _node_ip_address="127.0.0.1")
                os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
            else:
                kw["address"] = address
                if address.split(":")[0] in ("127.0.0.1", "localhost"):
                    # a loopback cluster: the driver on loopback too (Ray would take the
                    # interface address and the nodes could not reach it)
                    kw["_node_ip_address"] = "127.0.0.1"
            # Ray puts the driver's working directory first on every worker's sys.path: run
            # from a source checkout, its instrack/ would shadow the package the driver runs
            # (without the built kernel). Workers see an empty directory instead; every path
            # a task carries is absolute. (A worker that still imports another instrack stops
            # the run: runner.worker_problem.)
            here = os.getcwd()
            os.chdir(self._neutral_dir())
            try:
                with _loopback_kept(kw.get("_node_ip_address") == "127.0.0.1"):
                    self.ray.init(**kw)
            finally:
                os.chdir(here)
            self._owns = True
        self._retries = retries
        self._remote = {}

    @staticmethod
    def _neutral_dir() -> str:
        import tempfile

        return tempfile.mkdtemp(prefix="instrack-ray-")

    def _remote_fn(self, fn):
        """``fn`` as a Ray remote function (made once per function)."""
        if fn not in self._remote:
            self._remote[fn] = self.ray.remote(max_retries=self._retries,
                                               retry_exceptions=False)(fn)
        return self._remote[fn]

    def _submit(self, remote, t, *args):
        """One task with its CPUs (capped at a local instance's) and memory reservation."""
        cpus = min(t.cpus, self.cpus) if self.cpus else t.cpus
        return remote.options(num_cpus=cpus, memory=t.memory(), name=t.name).remote(t, *args)

    def _results(self, refs: dict, on_failure):
        """Yield each ref's result as it finishes ({ref: what ``on_failure`` is told of})."""
        pending = list(refs)
        while pending:
            done, pending = self.ray.wait(pending, num_returns=1)
            try:
                yield self.ray.get(done[0])
            except Exception as exc:  # a worker died past its retries, or Ray itself failed
                first = str(exc).splitlines()[0] if str(exc) else ""
                yield on_failure(refs[done[0]], f"Ray task failed ({type(exc).__name__}: "
                                                f"{first})")

    def map(self, fn, tasks, on_failure):
        remote = self._remote_fn(fn)
        yield from self._results({self._submit(remote, t): t for t in tasks}, on_failure)

    def map_chains(self, chains, fn, on_failure):
        """Each unit its own Ray task with its own CPUs and memory, taking the previous
        unit's result as an argument: Ray starts it when that one is done, so scenes flow
        through their stages with no barrier and the scheduler packs 1- and 2-CPU units
        together. (The chain's units run in different worker processes: each opens the scene
        itself.)"""
        from .runner import run_after

        remote = self._remote_fn(run_after)
        last = {}
        for chain in chains:
            prev = None
            for t in chain.units():
                prev = self._submit(remote, t, prev)
            last[prev] = chain
        yield from self._results(last, on_failure)

    def close(self):
        if self._owns:
            self.ray.shutdown()
