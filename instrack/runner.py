"""The stage runner: units, completion markers, atomic writes, error policy, executors.

A *unit* is one (stage, scene). Its output directory ``OUT/scenes/<scene_id>/<stage>/`` is
complete only when its marker ``_SUCCESS.json`` exists; the marker is written last, inside a
temporary directory that is then renamed into place, so a killed run never leaves a directory
that reads as complete. The marker records the stage, scene, package version, config (and its
hash), seed, sha256 of every input (raw files and upstream markers) and of every output.

A unit whose marker matches the current config, seed and inputs is skipped; ``force`` redoes it.
Stages never see any of this: they get a :class:`UnitContext` and a directory to write into.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
import signal
import time
import traceback
import uuid
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Literal

from . import __version__
from .errors import DataError, EnvironmentProblem, environment_problem
from .scannetpp import Scene
from .seeds import derive_rng

log = logging.getLogger(__name__)

MARKER = "_SUCCESS.json"
ErrorPolicy = Literal["stop", "skip"]


# ---------------------------------------------------------------------------------------------
# checksums and atomic files
_HASH_CACHE: dict = {}


def sha256_file(path: Path) -> str:
    """sha256 hex of a file, cached by (path, size, mtime) within a process."""
    path = Path(path)
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _HASH_CACHE:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 22), b""):
                h.update(chunk)
        _HASH_CACHE[key] = h.hexdigest()
    return _HASH_CACHE[key]


#: inputs larger than this are fingerprinted, not hashed whole (an rgb.mkv is several GB)
FINGERPRINT_BYTES = 64 << 20


def input_checksum(path: Path) -> str:
    """sha256 of an input file; for files over :data:`FINGERPRINT_BYTES` (the iPhone videos
    and depth.bin) ``fp:`` + sha256 of its size and its first and last 4 MiB: a re-encoded or
    replaced video changes both ends, and a rerun over 900 scenes does not read terabytes."""
    path = Path(path)
    size = path.stat().st_size
    if size <= FINGERPRINT_BYTES:
        return sha256_file(path)
    h = hashlib.sha256(str(size).encode())
    with open(path, "rb") as f:
        h.update(f.read(4 << 20))
        f.seek(size - (4 << 20))
        h.update(f.read(4 << 20))
    return "fp:" + h.hexdigest()


def sha256_listing(directory: Path) -> str:
    """sha256 of a directory's (name, size) listing: which images exist, not their pixels
    (hashing thousands of JPEGs per scene would cost more than the stage)."""
    h = hashlib.sha256()
    with os.scandir(directory) as it:
        for e in sorted(it, key=lambda e: e.name):
            if e.is_file():
                h.update(f"{e.name}\0{e.stat().st_size}\n".encode())
    return h.hexdigest()


def config_hash(config) -> str:
    """Hash of a config's fields, less those named in its ``hash_exclude`` (file paths, whose
    contents count through the input checksums instead, so outputs do not depend on where
    the inputs happen to live)."""
    d = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else config
    for k in getattr(config, "hash_exclude", ()):
        d.pop(k, None)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def write_json_atomic(path: Path, obj) -> None:
    """Write JSON (sorted keys, stable bytes) via a temp file and rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    tmp.write_text(json.dumps(obj, sort_keys=True, indent=1, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(o):
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def read_marker(unit_dir: Path) -> dict | None:
    m = Path(unit_dir) / MARKER
    if not m.is_file():
        return None
    try:
        return json.loads(m.read_text())
    except json.JSONDecodeError:
        return None


# ---------------------------------------------------------------------------------------------
# contexts
@dataclass(frozen=True)
class RunContext:
    """Everything a worker needs to run any unit (picklable)."""

    dataset_root: str
    out_root: str
    camera: str = "iphone"
    seed: int = 0
    configs: dict = field(default_factory=dict)
    """stage name -> frozen config dataclass"""
    overlap: str = "smallest"
    face_policy: str = "majority"
    pose_source: str = "aligned"
    """iPhone poses: ``aligned`` (pose_intrinsic_imu.json) or ``colmap`` (iphone/colmap)"""
    rgb_source: str = "auto"
    """iPhone RGB: ``auto``, ``video`` (rgb.mkv / rgb.mp4) or ``extracted`` (rgb/*.jpg)"""

    def policies(self) -> dict:
        """The reader policies every marker records (a change redoes the units)."""
        return {"overlap": self.overlap, "face": self.face_policy, "pose_source": self.pose_source,
                "rgb_source": self.rgb_source}

    def scene(self, scene_id: str) -> Scene:
        return Scene(Path(self.dataset_root), scene_id, self.overlap, self.face_policy,
                     self.pose_source, self.rgb_source)

    def unit_dir(self, stage: str, scene_id: str) -> Path:
        return Path(self.out_root) / "scenes" / scene_id / stage


@dataclass
class UnitContext:
    """What a stage's unit function sees."""

    run: RunContext
    scene: Scene
    stage: str
    config: object
    rng_seed: int

    @property
    def scene_id(self) -> str:
        return self.scene.scene_id

    def rng(self, *keys):
        """Seeded by (global seed, scene, stage, keys): independent of run order and workers."""
        return derive_rng(self.rng_seed, self.scene_id, self.stage, *keys)

    def upstream(self, stage: str) -> Path:
        """The complete output directory of an upstream stage for this scene."""
        d = self.run.unit_dir(stage, self.scene_id)
        if read_marker(d) is None:
            raise DataError(f"upstream stage {stage!r} has no complete output", scene=self.scene_id,
                            path=d)
        return d


@dataclass(frozen=True)
class StageDef:
    """A per-scene stage as the runner knows it.

    run: ``(ctx, out_dir) -> stats dict``; loads inputs through ``ctx``, calls the stage's pure
    function, writes into ``out_dir`` (a fresh temporary directory).
    inputs: ``(ctx) -> {name: path}`` raw files the unit reads (for the marker's checksums).
    """

    name: str
    config_cls: type
    depends: tuple
    run: Callable
    inputs: Callable
    cpus: int = 1
    """cores one unit keeps busy (the raster stage casts on 2 threads); cluster executors
    reserve this many"""


@dataclass(frozen=True)
class UnitResult:
    stage: str
    scene_id: str
    status: Literal["done", "complete", "failed", "blocked", "environment"]
    """``environment``: the machine failed (disk full, permissions): the run stops"""
    reason: str = ""
    seconds: float = 0.0
    stats: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# one unit
def unit_inputs(stage: StageDef, run: RunContext, scene_id: str) -> dict:
    ctx = UnitContext(run, run.scene(scene_id), stage.name, run.configs.get(stage.name), run.seed)
    sums = {}
    for name, p in sorted(stage.inputs(ctx).items()):
        p = Path(p)
        if p.is_dir():
            sums[name] = sha256_listing(p)
        elif not p.is_file():
            raise DataError("input file not found", scene=scene_id, path=p)
        else:
            sums[name] = input_checksum(p)
    for dep in stage.depends:
        m = run.unit_dir(dep, scene_id) / MARKER
        if not m.is_file():
            raise DataError(f"upstream stage {dep!r} is not complete", scene=scene_id,
                            path=m.parent)
        sums[f"stage:{dep}"] = sha256_file(m)
    return sums


def expected_marker(stage: StageDef, run: RunContext, scene_id: str) -> dict:
    """What a complete, current marker of this unit must record (raises DataError when an
    input is missing)."""
    cfg = run.configs.get(stage.name)
    return {"config_hash": config_hash(cfg), "seed": run.seed,
            "inputs": unit_inputs(stage, run, scene_id), "package_version": __version__,
            "camera": run.camera, "policies": run.policies()}


def unit_status(stage: StageDef, run: RunContext, scene_id: str) -> str | None:
    """None when the unit is complete for this run's inputs and config, else why not."""
    old = read_marker(run.unit_dir(stage.name, scene_id))
    if old is None:
        return f"{stage.name} is not complete"
    try:
        expect = expected_marker(stage, run, scene_id)
    except DataError as exc:
        return f"{stage.name}: {exc}"
    stale = sorted(k for k, v in expect.items() if old.get(k) != v)
    if stale:
        return (f"{stage.name} output is stale (its {', '.join(stale)} changed since it was "
                "made): rerun the stages")
    return None


def run_unit(stage: StageDef, run: RunContext, scene_id: str, force: bool = False) -> UnitResult:
    """Run one unit unless complete; never raises for bad input (returns a failed result)."""
    t0 = time.perf_counter()
    final = run.unit_dir(stage.name, scene_id)
    cfg = run.configs.get(stage.name)
    try:
        expect = expected_marker(stage, run, scene_id)
        old = read_marker(final)
        if not force and old is not None and all(old.get(k) == v for k, v in expect.items()):
            return UnitResult(stage.name, scene_id, "complete", stats=old.get("stats", {}))
        final.parent.mkdir(parents=True, exist_ok=True)
        _clean_stale(final)
        tmp = final.parent / f".{stage.name}.tmp-{uuid.uuid4().hex}"
        tmp.mkdir()
        try:
            ctx = UnitContext(run, run.scene(scene_id), stage.name, cfg, run.seed)
            stats = stage.run(ctx, tmp) or {}
            _fault_point(stage.name, scene_id)
            outputs = {str(p.relative_to(tmp)): sha256_file(p)
                       for p in sorted(tmp.rglob("*")) if p.is_file()}
            marker = dict(expect, stage=stage.name, scene_id=scene_id,
                          config=dataclasses.asdict(cfg) if cfg is not None else None,
                          outputs=outputs, stats=stats)
            write_json_atomic(tmp / MARKER, marker)
            if final.exists():
                trash = final.parent / f".{stage.name}.trash-{uuid.uuid4().hex}"
                os.replace(final, trash)
                shutil.rmtree(trash, ignore_errors=True)
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return UnitResult(stage.name, scene_id, "done", seconds=time.perf_counter() - t0,
                          stats=stats)
    except DataError as exc:
        return UnitResult(stage.name, scene_id, "failed", str(exc), time.perf_counter() - t0)
    except EnvironmentProblem as exc:
        return UnitResult(stage.name, scene_id, "environment", str(exc),
                          time.perf_counter() - t0)
    except OSError as exc:
        env = environment_problem(exc, final)
        if env is not None:
            return UnitResult(stage.name, scene_id, "environment", str(env),
                              time.perf_counter() - t0)
        log.debug("unit %s/%s crashed:\n%s", stage.name, scene_id, traceback.format_exc())
        return UnitResult(stage.name, scene_id, "failed",
                          f"scene {scene_id}: {type(exc).__name__}: {exc}",
                          time.perf_counter() - t0)
    except Exception as exc:  # a bug or an unexpected library error: report, keep the batch
        log.debug("unit %s/%s crashed:\n%s", stage.name, scene_id, traceback.format_exc())
        return UnitResult(stage.name, scene_id, "failed",
                          f"scene {scene_id}: {type(exc).__name__}: {exc}",
                          time.perf_counter() - t0)


def _fault_point(stage: str, scene_id: str) -> None:
    """Test hook for worker deaths: ``INSTRACK_KILL_ONCE=<stage>:<scene>:<flag file>`` kills
    the running process with SIGKILL the first time that unit gets here (outputs written into
    its temporary directory, marker not yet), creating the flag file so a retry goes through."""
    spec = os.environ.get("INSTRACK_KILL_ONCE")
    if not spec:
        return
    st, sid, flag = spec.split(":", 2)
    if st == stage and sid == scene_id and not os.path.exists(flag):
        Path(flag).write_text("killed\n")
        os.kill(os.getpid(), signal.SIGKILL)


def _clean_stale(final: Path) -> None:
    """Remove leftovers of killed runs (temp and trash dirs) and a final dir without marker."""
    for p in final.parent.glob(f".{final.name}.*-*"):
        shutil.rmtree(p, ignore_errors=True)
    if final.exists() and read_marker(final) is None:
        shutil.rmtree(final)


def _run_unit_task(args):
    stage, run, scene_id, force = args
    return run_unit(stage, run, scene_id, force)


# ---------------------------------------------------------------------------------------------
# executors
class Executor:
    """Runs unit tasks; yields results in completion order."""

    name = "base"

    def map(self, tasks: list) -> Iterable[UnitResult]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class SerialExecutor(Executor):
    name = "serial"

    def map(self, tasks):
        for t in tasks:
            yield _run_unit_task(t)


class LocalPoolExecutor(Executor):
    """A local process pool (spawned workers: no state inherited from the parent).

    When a worker dies (killed, out of memory) the pool breaks and every unit still running
    or queued fails with it; those units are retried once on a fresh pool, and a unit that
    breaks the pool again is reported failed.
    """

    name = "local"

    def __init__(self, workers: int, retries: int = 1):
        self.workers, self.retries = workers, retries
        self._pool = self._new_pool()

    def _new_pool(self):
        import multiprocessing as mp

        return ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))

    def map(self, tasks):
        from concurrent.futures.process import BrokenProcessPool

        todo, attempt = list(tasks), 0
        while todo:
            futures = {self._pool.submit(_run_unit_task, t): t for t in todo}
            broken = []
            for fut in as_completed(futures):
                stage, _run, scene_id, _ = futures[fut]
                try:
                    yield fut.result()
                except BrokenProcessPool:
                    broken.append(futures[fut])
                except Exception as exc:
                    yield UnitResult(stage.name, scene_id, "failed",
                                     f"scene {scene_id}: {type(exc).__name__}: {exc}")
            if not broken:
                return
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            attempt += 1
            if attempt > self.retries:
                for stage, _run, scene_id, _ in broken:
                    yield UnitResult(stage.name, scene_id, "failed",
                                     f"scene {scene_id}: worker died {attempt} times")
                return
            log.warning("a worker died; retrying %d unit(s) on a fresh pool", len(broken))
            todo = sorted(broken, key=lambda t: t[2])

    def close(self):
        self._pool.shutdown(wait=True, cancel_futures=True)


def make_executor(kind: str = "auto", workers: int = 1, **kw) -> Executor:
    if kind == "ray":
        from .ray_executor import RayExecutor

        return RayExecutor(workers=workers, **kw)
    if kind == "serial" or (kind == "auto" and workers <= 1):
        return SerialExecutor()
    if kind in ("local", "auto"):
        return LocalPoolExecutor(workers)
    raise ValueError(f"unknown executor {kind!r} (serial, local, ray)")


# ---------------------------------------------------------------------------------------------
# a batch
@dataclass
class Summary:
    """Outcome of a batch: per stage, scenes done / already complete / failed (with reasons)."""

    results: list = field(default_factory=list)

    def add(self, r: UnitResult) -> None:
        self.results.append(r)

    def by_status(self, status: str, stage: str | None = None) -> list[UnitResult]:
        return sorted((r for r in self.results if r.status == status and
                       (stage is None or r.stage == stage)), key=lambda r: (r.stage, r.scene_id))

    def failed_scenes(self) -> dict:
        """scene id -> first failure reason (over all stages)."""
        out = {}
        for r in sorted(self.results, key=lambda r: r.scene_id):
            if r.status in ("failed", "blocked") and r.scene_id not in out:
                out[r.scene_id] = f"{r.stage}: {r.reason}"
        return out

    def table(self, stages: list[str]) -> str:
        lines = ["stage       done  complete  failed  blocked"]
        for s in stages:
            n = {k: len(self.by_status(k, s)) for k in ("done", "complete", "failed", "blocked")}
            lines.append(f"{s:<10} {n['done']:>5} {n['complete']:>9} {n['failed']:>7} "
                         f"{n['blocked']:>8}")
        for sid, why in self.failed_scenes().items():
            lines.append(f"skipped {sid}: {why}")
        return "\n".join(lines)

    def stopped(self) -> str | None:
        """Why the run stopped on an environment problem (disk full, permissions), or None."""
        env = [r for r in self.results if r.status == "environment"]
        return env[0].reason if env else None

    def to_json(self) -> dict:
        return {"results": [dataclasses.asdict(r) for r in
                            sorted(self.results, key=lambda r: (r.stage, r.scene_id))],
                "failed": self.failed_scenes(), "stopped": self.stopped()}


class StopRun(Exception):
    """Raised under ``on_error='stop'`` after the first failed unit, and always after a unit
    that met an environment problem (``environment`` is then True)."""

    def __init__(self, result: UnitResult, summary: Summary):
        self.result, self.summary = result, summary
        self.environment = result.status == "environment"
        super().__init__(result.reason)


def run_stages(stages: list[StageDef], run: RunContext, scene_ids: list[str],
               executor: Executor, force: bool = False, on_error: ErrorPolicy = "skip",
               progress: Callable | None = None) -> Summary:
    """Run ``stages`` in order (stage-major) over ``scene_ids``.

    A scene that fails a stage is ``blocked`` for the stages after it. ``progress(stage, n_done,
    n_total, result)`` is called when a stage starts (``n_done = 0``, ``result = None``) and
    after each unit.
    """
    summary = Summary()
    alive = list(scene_ids)
    for stage in stages:
        tasks = [(stage, run, s, force) for s in alive]
        failed = set()
        if progress:
            progress(stage.name, 0, len(tasks), None)
        for k, res in enumerate(executor.map(tasks), 1):
            summary.add(res)
            if progress:
                progress(stage.name, k, len(tasks), res)
            if res.status == "environment":
                raise StopRun(res, summary)
            if res.status == "failed":
                failed.add(res.scene_id)
                log.warning("%s failed: %s", stage.name, res.reason)
                if on_error == "stop":
                    raise StopRun(res, summary)
        for s in failed:
            for later in stages[stages.index(stage) + 1:]:
                summary.add(UnitResult(later.name, s, "blocked", f"{stage.name} failed"))
        alive = [s for s in alive if s not in failed]
    return summary


# ---------------------------------------------------------------------------------------------
# one run per output directory
class RunLock:
    """An exclusive lock on an output directory (``OUT/.instrack.lock``, ``flock``), held for
    a whole run: a second run on the same OUT stops at once, naming the first one's pid, and
    never deletes the first one's temporary directories. The lock goes with the process, so
    a killed run leaves nothing to clean up."""

    NAME = ".instrack.lock"

    def __init__(self, out_root: Path):
        self.path = Path(out_root) / self.NAME
        self._fh = None

    def __enter__(self):
        import fcntl

        fh = open(self.path, "a+")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            fh.close()
            raise EnvironmentProblem(f"another instrack run holds this output directory "
                                     f"(pid {holder}); wait for it or use another --out",
                                     self.path)
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        self._fh = fh
        return self

    def __exit__(self, *exc):
        if self._fh is not None:
            self._fh.close()
            self._fh = None
