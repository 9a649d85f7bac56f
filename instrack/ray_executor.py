"""A Ray executor: one Ray task per (stage, scene), behind the runner's Executor interface.

``ray.init()`` starts a local instance bound to the loopback interface when no address is
given, or attaches to a cluster (``address="auto"`` or ``HOST:PORT``). Each task declares its
stage's CPUs (raster: 2, it casts on 2 threads; the rest: 1) and a memory estimate from the
scene's mesh size; a task whose worker dies is retried by Ray (``max_retries``), and what
still fails comes back through the same summary and error
policy as the local executors. Outputs are byte-identical to the local executors: the per-scene
seeds and the marker protocol do not depend on where a unit runs.

Install with ``pip install 'instrack[ray]'``.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from .errors import require
from .runner import Executor, UnitResult, _run_unit_task
from .scannetpp import ScenePaths

log = logging.getLogger(__name__)

#: memory a unit needs beyond its mesh (interpreter, libraries, one frame's buffers)
BASE_MEMORY = 600 * 1024 ** 2
#: bytes of working memory per byte of binary PLY (vertices, faces, BVH, annotation maps)
MESH_FACTOR = 14


def task_memory(run, scene_id: str) -> int:
    """Memory (bytes) to reserve for one unit of ``scene_id``."""
    try:
        size = ScenePaths(Path(run.dataset_root), scene_id).mesh.stat().st_size
    except OSError:
        size = 0
    return BASE_MEMORY + MESH_FACTOR * size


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
            self.ray.init(**kw)
            self._owns = True
        self._task = self.ray.remote(max_retries=retries, retry_exceptions=False)(_run_unit_task)

    def map(self, tasks):
        ray = self.ray
        refs = {}
        for t in tasks:
            stage, run, scene_id, _force = t
            cpus = min(stage.cpus, self.cpus) if self.cpus else stage.cpus
            ref = self._task.options(num_cpus=cpus, memory=task_memory(run, scene_id),
                                     name=f"{stage.name}:{scene_id}").remote(t)
            refs[ref] = t
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            stage, _run, scene_id, _ = refs[done[0]]
            try:
                yield ray.get(done[0])
            except Exception as exc:  # worker died past its retries, or Ray itself failed
                yield UnitResult(stage.name, scene_id, "failed",
                                 f"scene {scene_id}: Ray task failed ({type(exc).__name__}: "
                                 f"{str(exc).splitlines()[0] if str(exc) else ''})")

    def close(self):
        if self._owns:
            self.ray.shutdown()
