"""What a run will cost: the work a scene holds, a cost model fitted on this machine by running
the pipeline itself, and the arithmetic of a plan for a whole release.

**The work of a scene** (:class:`Work`), counted from what is on disk without running anything
(``instrack doctor``): the mesh's faces; the posed frames; the frames the run will read (posed
frames with an image: a JPEG in ``rgb/``, or a frame of the video before its end, by decode
index); the frames the subsample stage keeps (its ``target_keep`` share of those); the video
frames decoded (the raster stage decodes ``rgb.mkv`` and ``rgb_mask.mkv`` up to the last kept
frame; none when ``rgb/`` holds every frame); the pixels of a frame.

**The model** (:class:`CostModel`): each stage's seconds are a sum of those counts times
seconds per unit (:data:`TERMS`: the scene itself, faces for the mesh read and the BVH, frames
read and posed for the subsampling, kept frames and their pixels for the cast, the maps and
their encoding, decoded pixels for the videos). The coefficients are fitted, by non-negative
least squares per stage, to the units' seconds of real ``instrack run``\\ s on calibration
scenes written for the purpose (:func:`calibration_spec`): small ones that separate the fixed
and the per-frame costs, and two of the size class being planned (the root's largest frames and
mesh, or the release's 1920x1440 and 2M faces), so that the per-pixel and per-face costs are
measured where they are used, not extrapolated from a small scene. Each calibration scene is
run alone (``--workers 1``), as a scene is timed alone.

**What it leaves out**: the shard step and the card (the split's, after the units; measured
apart in the calibration: :attr:`CostModel.pack_per_kept_pixel`), the text sources' size, a machine
busy with other work, and frames the run drops for reasons only their contents show (NaN poses,
unreadable JPEGs, ``--min-fit``).
"""

from __future__ import annotations

import dataclasses
import heapq
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: per stage, the work terms its seconds are a sum of (see :func:`features`)
TERMS = {
    "subsample": ("scene", "faces", "frames_in", "frames_posed"),
    "raster": ("scene", "faces", "kept", "kept_pixels", "decoded_pixels"),
    "prompts": ("scene", "kept", "kept_pixels"),
    "text": ("scene", "kept"),
}

#: the release's typical scene, for scenes of a split list that are not downloaded: the iPhone's
#: 1920x1440, a mesh of 2M faces (ScanNet++ meshes are ~2M), and the frame count drawn from the
#: real L3DD validation file's 50 scenes (:data:`TYPICAL_FRAMES`)
TYPICAL_SIZE = {"width": 1920, "height": 1440, "faces": 2_000_000}

#: per scene of the real L3DD validation file, one more than the last frame its records use
#: (3,361 to 26,011 frames, median 8,056): a lower bound of each scene's video length, the
#: only per-scene lengths public; ``tests/test_cost.py`` recounts them from the file
TYPICAL_FRAMES = (3361, 3631, 4531, 4921, 5281, 5371, 5431, 5461, 5491, 5491, 6061, 6121, 6151,
                  6211, 6571, 6571, 6751, 7021, 7201, 7201, 7231, 7561, 7591, 7621, 7891, 8221,
                  8221, 8251, 8341, 8551, 8581, 8671, 8881, 9211, 9691, 9811, 10321, 10471, 10531,
                  10891, 11131, 11191, 11251, 11791, 11821, 12511, 12841, 14221, 15151, 26011)

#: the work one chain does in a second when two chains share two cores, against one alone on
#: both (``benchmarks/cluster.py``: 32.5 s alone, 54.0 s each for two at once on this 2-core VM)
SHARED_RATE = 0.60


@dataclass(frozen=True)
class Work:
    """The work of one scene, in the units its stages' seconds scale with."""

    faces: int
    frames_posed: int
    """entries of pose_intrinsic_imu.json"""
    frames_in: int
    """posed frames the run reads: with a JPEG in rgb/ or a video frame before the video's end"""
    kept: int
    """frames the subsample stage keeps: round(target_keep x frames_in), at least 1"""
    decoded: int
    """video frames the raster stage decodes (up to the last kept one; 0 when rgb/ holds all)"""
    width: int
    height: int

    @property
    def pixels(self) -> int:
        return self.width * self.height


def features(w: Work) -> dict[str, float]:
    """The work terms of :data:`TERMS`, for one scene."""
    return {"scene": 1.0, "faces": float(w.faces), "frames_in": float(w.frames_in),
            "frames_posed": float(w.frames_posed), "kept": float(w.kept),
            "kept_pixels": float(w.kept) * w.pixels, "decoded_pixels": float(w.decoded) * w.pixels}


def count_work(frame_ids: list[str], jpgs: set[str], video_frames: int | None, faces: int,
               width: int, height: int, target_keep: float) -> Work:
    """A scene's :class:`Work` from its posed frame ids (pose_intrinsic_imu.json order), the
    frame ids that have a JPEG in rgb/ and the video's decoded frame count (None: no video).
    Frame numbers are decode indices (``--frame-numbering decode``, the default)."""
    from .scannetpp.frames import frame_number

    from_video, n_in = [], 0
    for fid in frame_ids:
        if fid in jpgs:
            n_in += 1
            continue
        n = frame_number(fid)
        if video_frames is not None and n is not None and n < video_frames:
            n_in += 1
            from_video.append(n)
    kept = max(1, round(target_keep * n_in)) if n_in else 0
    # decoding runs to the last kept frame taken from the video: about its last usable frame
    decoded = (max(from_video) + 1) if from_video else 0
    return Work(faces, len(frame_ids), n_in, kept, decoded, width, height)


@dataclass(frozen=True)
class CostModel:
    """Seconds per unit of work per stage, fitted on this machine (module docstring)."""

    coef: dict
    """stage -> {term: seconds per unit}"""
    target_keep: float
    pack_per_kept_pixel: float = 0.0
    """seconds the shard step (in the driver, after the units) spends per kept frame's pixel"""
    pack_fixed: float = 0.0
    """seconds a run spends outside its units once (process start, imports, the card)"""
    bytes_per_kept_pixel: dict = field(default_factory=dict)
    """{"units": ..., "shards": ...}: output bytes per kept frame's pixel"""
    calibration: list = field(default_factory=list)
    """what it was fitted on: per calibration scene its work and each stage's seconds"""
    machine: str = ""

    def stage_seconds(self, w: Work) -> dict[str, float]:
        f = features(w)
        return {st: sum(c * f[t] for t, c in terms.items()) for st, terms in self.coef.items()}

    def estimate(self, w: Work) -> float:
        return sum(self.stage_seconds(w).values())

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "CostModel":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def fit(samples: list[tuple[Work, dict]], target_keep: float) -> dict:
    """Per stage, non-negative least squares of its measured seconds on its work terms.
    ``samples``: (work, {stage: seconds}) of the calibration runs. Each row is weighted by
    1 / its seconds, so the fit is in relative error (a 2 s scene counts as much as a 60 s
    one)."""
    from scipy.optimize import nnls

    coef = {}
    for stage, terms in TERMS.items():
        rows = [(features(w), s[stage]) for w, s in samples if stage in s]
        if not rows:
            continue
        A = np.array([[f[t] for t in terms] for f, _ in rows], np.float64)
        y = np.array([s for _, s in rows], np.float64)
        wgt = 1.0 / np.maximum(y, 1e-3)
        scale = np.maximum(np.abs(A).max(axis=0), 1e-12)  # columns of one magnitude
        x, _ = nnls(A / scale * wgt[:, None], y * wgt)
        coef[stage] = {t: float(v / s) for t, v, s in zip(terms, x, scale)}
    return coef


# ---------------------------------------------------------------------------------------------
# calibration
def calibration_spec(width: int, height: int, faces: int, release_form: bool = True
                     ) -> list[dict]:
    """The calibration scenes: four small ones at 192x144 and 20k faces (extracted, the video
    form, a subset extraction, fewer frames) and two of the class being planned (``width`` x
    ``height``, ``faces``, in the form of the root's largest scene: the release form, or
    extracted), with 60 and 240 frames, so the raster stage's cost per kept frame at that size
    (a video frame decoded and encoded as JPEG, or a JPEG read), in the steady state its
    threads reach after a few frames, is told from its cost per scene (the mesh's faces mapped
    to objects). Their colour is rendered at a quarter of the size and resized up, and their
    video encoded with x264's assembly (``SynthConfig.render_scale``, ``fast_video``): a full
    1920x1440 synthetic frame takes 2.5 s to make here, these a tenth of that."""
    small = {"width": 192, "height": 144, "faces": 20000}
    big = {"width": width, "height": height}
    return [
        dict(small, scene_id="ca11b0000a", frames=240, release_form=False),
        dict(small, scene_id="ca11b0000b", frames=240, release_form=True),
        dict(small, scene_id="ca11b0000c", frames=1200, image_stride=10, release_form=False),
        dict(small, scene_id="ca11b0000d", frames=80, release_form=False),
        dict(big, scene_id="ca11b0000e", frames=60, faces=faces, release_form=release_form),
        dict(big, scene_id="ca11b0000f", frames=240, faces=faces, release_form=release_form),
    ]


def calibrate(work_dir: Path, size: tuple, target_keep: float, work_of,
              progress=print, repeats: int = 3) -> CostModel:
    """Write the calibration scenes into ``work_dir``, run each alone with ``instrack run
    --workers 1 --scenes ID``, and fit the model to the units' seconds. ``work_of(root,
    scene_id)``: a scene's :class:`Work` as doctor counts it. ``size``: (width, height, faces,
    release_form) of the class being planned; ``repeats``: runs of each scene, each stage's
    median kept (a 2-core VM's speed wanders by a third, and one run of a few seconds is at
    its mercy)."""
    from .synth import SynthConfig, synthesize

    work_dir = Path(work_dir)
    root = work_dir / "scannetpp"
    width, height, faces, release_form = size
    spec = [dict(s, split="nvs_sem_train", n_objects=8) for s in calibration_spec(
        width, height, faces, release_form)]
    t0 = time.perf_counter()
    progress(f"calibrating on this machine: writing {len(spec)} synthetic scenes (two of "
             f"{width}x{height}, {faces:,} faces) ...")
    synthesize(root, spec=spec, cfg=SynthConfig(dslr_frames=0, render_scale=4, fast_video=True),
               seed=11, workers=1)
    samples, pack, sizes = [], [], []
    for s in spec:
        sid = s["scene_id"]
        progress(f"calibrating: instrack run --scenes {sid} ({s['width']}x{s['height']}, "
                 f"{s['frames']} frames, {s['faces']:,} faces), {repeats} time(s) ...")
        runs = [_timed_run(root, work_dir / f"out-{sid}-{k}", sid) for k in range(repeats)]
        secs = {st: float(np.median([r[0][st] for r in runs])) for st in runs[0][0]}
        w = work_of(root, sid)
        samples.append((w, secs))
        pack.append((w, float(np.median([r[1] for r in runs]))))
        out = work_dir / f"out-{sid}-0"
        sizes.append((w, _du(out / "scenes"), _du(out / "shards")))
    from scipy.optimize import nnls

    coef = fit(samples, target_keep)
    # the run's time outside its units: once a run, and per kept pixel (the shard step)
    A = np.array([[1.0, w.kept * w.pixels] for w, _ in pack])
    y = np.array([s for _, s in pack])
    scale = A.max(axis=0)
    (p0, p1), _ = nnls(A / scale / y[:, None], np.ones(len(y)))
    kp = sum(w.kept * w.pixels for w, _, _ in sizes[-2:])
    model = CostModel(
        coef, target_keep, pack_per_kept_pixel=float(p1 / scale[1]),
        pack_fixed=float(p0 / scale[0]),
        bytes_per_kept_pixel={"units": sum(u for _, u, _ in sizes[-2:]) / kp,
                              "shards": sum(s for _, _, s in sizes[-2:]) / kp},
        calibration=[{"work": dataclasses.asdict(w), "seconds": s} for w, s in samples],
        machine=machine_name())
    progress(f"calibrated in {time.perf_counter() - t0:.0f} s")
    return model


def _timed_run(root: Path, out: Path, sid: str) -> tuple[dict, float]:
    """({stage: seconds}, the run's seconds outside its units) of ``instrack run --scenes
    sid --workers 1`` in a fresh process (a scene run alone)."""
    import subprocess
    import sys

    t = time.perf_counter()
    code = subprocess.run([sys.executable, "-m", "instrack.cli", "run", "--scannetpp",
                           str(root), "--out", str(out), "--scenes", sid, "--workers", "1",
                           "--quiet", "--allow-partial"], capture_output=True,
                          text=True).returncode
    wall = time.perf_counter() - t
    rep = json.loads((out / "run_report.json").read_text()) if code == 0 else {"results": []}
    secs = {r["stage"]: r["seconds"] for r in rep["results"]
            if r["scene_id"] == sid and r["status"] == "done"}
    if code != 0 or not secs:
        raise RuntimeError(f"the calibration run of {sid} failed (exit {code})")
    return secs, max(0.0, wall - sum(secs.values()))


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def machine_name() -> str:
    import os
    import platform

    from .raster.machine import isa_report

    cpu = ", ".join(isa_report()["cpu"]) or "unknown ISA"
    return f"{platform.machine()} {os.cpu_count()} cores ({cpu})"


# ---------------------------------------------------------------------------------------------
# a plan
def schedule_chains(alone: list[float], nodes: int, cores: int,
                    shared_rate: float = SHARED_RATE) -> tuple[float, float]:
    """(makespan in seconds, idle share) of the runner's scheduling: scene-major chains, longest
    first, one chain per core (each stage reserves one CPU), on ``nodes`` nodes of ``cores``.
    ``alone``: each scene's seconds running alone on two cores (what the model estimates). A
    node's k chains each get c = min(2, cores / k) cores and progress at ``shared_rate`` +
    (1 - shared_rate) * (c - 1) of their alone speed, so the last chains of a node speed up as
    their neighbours finish; the idle share counts the core-seconds no caster thread uses."""
    order = sorted(alone, reverse=True)
    node_of: list[int] = []
    rem: list[float] = []
    k = np.zeros(nodes, np.int64)
    q = 0

    def fill():
        nonlocal q
        while q < len(order):
            n = int(np.argmin(k))
            if k[n] >= cores:
                return
            node_of.append(n)
            rem.append(order[q])
            k[n] += 1
            q += 1

    fill()
    t = busy = 0.0
    while rem:
        nod, r = np.asarray(node_of), np.asarray(rem)
        c = np.minimum(2.0, cores / np.maximum(k, 1))
        rate = (shared_rate + (1.0 - shared_rate) * (c - 1.0))[nod]
        dt = float(np.min(r / rate))
        busy += float(np.minimum(cores, 2 * k).sum()) * dt
        t += dt
        r = r - rate * dt
        left = r > 1e-9 * max(1.0, float(np.max(r + rate * dt)))
        for n in nod[~left]:
            k[n] -= 1
        node_of = [n for n, keep in zip(node_of, left) if keep]
        rem = [float(x) for x, keep in zip(r, left) if keep]
        fill()
    return t, max(0.0, 1.0 - busy / (nodes * cores * t)) if t else 0.0


def typical_frames(scene_id: str) -> int:
    """The frame count given a scene of a split list that is not downloaded: a value of
    :data:`TYPICAL_FRAMES` chosen by the scene id's hash (deterministic; over many scenes the
    L3DD distribution, its long tail included)."""
    import hashlib

    h = int(hashlib.sha256(scene_id.encode()).hexdigest()[:8], 16)
    return TYPICAL_FRAMES[h % len(TYPICAL_FRAMES)]


def longest_first(costs: list[float], slots: int) -> float:
    """Makespan of longest-first list scheduling on ``slots`` (a check for :func:`schedule_chains`
    at ``shared_rate`` 1: chains that do not slow each other)."""
    heap = [0.0] * max(1, min(slots, len(costs)))
    for c in sorted(costs, reverse=True):
        heapq.heappush(heap, heapq.heappop(heap) + c)
    return max(heap)
