"""Stage 1: pose-based frame subsampling that keeps the scene's coverage.

InsTrack keeps "only images with sufficiently distinct poses" (about 20% of the frames). The
rule here is ours, not the SPAR dataset's (which is not public):

* unusable frames go first, each with a reason: the source's ``is_bad`` flag, a missing image,
  an invalid pose (NaN, scale, a rotation that is not orthonormal), optionally blur;
* ``pose`` (default): greedy in source order; a frame is kept when, against EVERY frame kept so
  far, it moved more than ``translation_m`` OR turned more than ``rotation_deg`` (so a second
  lap over the same path adds nothing). ``target_keep`` finds one scale factor on both
  thresholds by bisection so the kept share of usable frames is within ``tolerance``;
* ``coverage``: greedy set cover over a low-resolution visibility pass (mesh faces each frame
  sees, from the Embree caster): keep the frame adding the most unseen area until the budget
  (``target_keep`` of the usable frames) is reached or the gain drops below ``min_gain``;
* ``uniform``: every n-th usable frame (the baseline).

Coverage of a kept set = area of mesh faces seen by at least one kept frame / area seen by any
usable frame.
"""

from __future__ import annotations

import math

import heapq
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import DataError
from ..runner import StageDef
from ..units import UnitRecord

SELECTION = UnitRecord("subsample.json", "subsample", indent=1)


@dataclass(frozen=True)
class SubsampleConfig:
    """Frame selection settings."""

    mode: Literal["pose", "coverage", "uniform"] = "pose"
    """selection rule (see the module docstring)"""
    translation_m: float = 0.25
    """pose mode: a frame this far (metres) from every kept frame is new"""
    rotation_deg: float = 20.0
    """pose mode: a frame turned this much (degrees) from every kept frame is new"""
    target_keep: float | None = 0.2
    """share of usable frames to keep (pose: by bisection on the thresholds; coverage and
    uniform: the budget); None = use the thresholds as given"""
    tolerance: float = 0.02
    """allowed distance of the kept share from ``target_keep``"""
    min_gain: float = 0.0005
    """coverage mode: stop when the next frame adds less than this share of the area"""
    visibility_max_side: int = 96
    """longer side (pixels) of the visibility pass used for coverage and its statistics"""
    blur_threshold: float | None = None
    """drop frames whose variance of the Laplacian is below this (None = off)"""


@dataclass(frozen=True)
class Selection:
    """Result of frame selection over N candidate frames.

    kept: (K,) int64 indices into the candidates, ascending (source order).
    thresholds: the translation (m) and rotation (deg) actually used (pose mode).
    """

    kept: np.ndarray
    thresholds: tuple | None


# ---------------------------------------------------------------------------------------------
# pure selection functions
def select_by_pose(poses: np.ndarray, translation_m: float, rotation_deg: float) -> np.ndarray:
    """poses: (N, 4, 4) camera-to-world -> kept indices (ascending).

    Frame i is kept when for every kept j: ``|t_i - t_j| > translation_m`` or
    ``angle(R_i, R_j) > rotation_deg``.
    """
    n = len(poses)
    if n == 0:
        return np.zeros(0, np.int64)
    t = poses[:, :3, 3]
    R = poses[:, :3, :3]
    kept = [0]
    kt = np.empty((n, 3))
    kR = np.empty((n, 3, 3))
    kt[0], kR[0] = t[0], R[0]
    cos_thr = math.cos(math.radians(rotation_deg))
    for i in range(1, n):
        k = len(kept)
        near = np.sum((kt[:k] - t[i]) ** 2, axis=1) <= translation_m ** 2
        if near.any():
            # cos(angle) = (trace(Rj^T Ri) - 1) / 2, only for the near ones
            q = kR[:k][near] * R[i]  # trace(R_k^T R_i), summed in a fixed order
            tr = q[:, 0].sum(axis=1) + q[:, 1].sum(axis=1) + q[:, 2].sum(axis=1)
            if np.any((tr - 1) / 2 >= cos_thr):
                continue
        kt[k], kR[k] = t[i], R[i]
        kept.append(i)
    return np.asarray(kept, np.int64)


def select_pose_target(poses, translation_m, rotation_deg, target, tolerance,
                       max_iter: int = 60) -> Selection:
    """Bisection on one scale factor s (thresholds x s) until the kept share is near target."""
    n = len(poses)
    best = None
    lo, hi = -8.0, 8.0  # log2 of the scale
    for _ in range(max_iter):
        mid = (lo + hi) / 2
        s = 2.0 ** mid
        kept = select_by_pose(poses, translation_m * s, rotation_deg * s)
        share = len(kept) / n
        if best is None or abs(share - target) < abs(best[0] - target):
            best = (share, kept, (translation_m * s, rotation_deg * s))
        if abs(share - target) <= tolerance:
            break
        if share > target:
            lo = mid  # too many kept: larger thresholds
        else:
            hi = mid
    return Selection(best[1], best[2])


def select_uniform(n: int, keep: float) -> np.ndarray:
    """Every n-th frame so that about ``keep`` of them stay."""
    if n == 0:
        return np.zeros(0, np.int64)
    count = max(1, int(round(n * keep)))
    return np.unique(np.floor(np.arange(count) * n / count).astype(np.int64))


def select_by_coverage(visible: list[np.ndarray], areas: np.ndarray, budget: int,
                       min_gain: float) -> np.ndarray:
    """Lazy greedy weighted set cover. visible: per frame, (m,) int face indices it sees."""
    covered = np.zeros(len(areas), bool)
    total = float(areas[_seen(visible, len(areas))].sum()) if visible else 0.0
    if total <= 0:
        return np.zeros(0, np.int64)
    heap = [(-float(areas[v].sum()), i) for i, v in enumerate(visible)]
    heapq.heapify(heap)
    kept = []
    while heap and len(kept) < budget:
        neg, i = heapq.heappop(heap)
        v = visible[i]
        gain = float(areas[v[~covered[v]]].sum())
        if heap and gain < -heap[0][0] - 1e-15:
            heapq.heappush(heap, (-gain, i))
            continue
        if gain < min_gain * total:
            break
        covered[v] = True
        kept.append(i)
    return np.asarray(sorted(kept), np.int64)


def coverage(visible: list[np.ndarray], kept: np.ndarray, areas: np.ndarray) -> float:
    """Area seen by the kept frames / area seen by all frames (1.0 when nothing is seen)."""
    if not visible:
        return 1.0
    total = float(areas[_seen(visible, len(areas))].sum())
    if total <= 0:
        return 1.0
    if len(kept) == 0:
        return 0.0
    return float(areas[_seen([visible[i] for i in kept], len(areas))].sum()) / total


def _seen(visible: list[np.ndarray], n_faces: int) -> np.ndarray:
    """(F,) bool: the faces some frame sees (a mask, not np.unique of the concatenation: the
    same faces in the same ascending order, so the same sums, without the sort)."""
    seen = np.zeros(n_faces, bool)
    for v in visible:
        seen[v] = True
    return seen


def select(poses: np.ndarray, visible: list[np.ndarray], areas: np.ndarray,
           cfg: SubsampleConfig) -> Selection:
    """Dispatch on ``cfg.mode`` over the usable frames."""
    n = len(poses)
    if n == 0:
        return Selection(np.zeros(0, np.int64), None)
    if cfg.mode == "pose":
        if cfg.target_keep is None:
            return Selection(select_by_pose(poses, cfg.translation_m, cfg.rotation_deg),
                             (cfg.translation_m, cfg.rotation_deg))
        return select_pose_target(poses, cfg.translation_m, cfg.rotation_deg, cfg.target_keep,
                                  cfg.tolerance)
    keep = cfg.target_keep if cfg.target_keep is not None else 0.2
    if cfg.mode == "uniform":
        return Selection(select_uniform(n, keep), None)
    if cfg.mode == "coverage":
        budget = max(1, int(round(n * keep)))
        return Selection(select_by_coverage(visible, areas, budget, cfg.min_gain), None)
    raise ValueError(f"unknown subsample mode {cfg.mode!r}")


# ---------------------------------------------------------------------------------------------
# inputs
def usable_frames(frames, blur_threshold: float | None = None, scene=None,
                  camera: str = "iphone"):
    """Split frames into usable ones and [(frame, reason)] dropped, in source order.

    Needs no pixels unless ``blur_threshold`` is set; then the candidates are decoded once
    through ``scene`` (an :class:`instrack.scene.Scene`)."""
    usable, dropped = [], []
    for f in frames:
        if f.is_bad:
            dropped.append((f, "is_bad flag"))
        elif f.image_problem:
            dropped.append((f, f.image_problem))
        elif f.pose_problem:
            dropped.append((f, f"invalid pose: {f.pose_problem}"))
        else:
            usable.append(f)
    if blur_threshold is None or not usable:
        return usable, dropped
    sharp = []
    for fd in scene.frame_data(usable, camera, masks=False, depth=False):
        if fd.rgb is None:
            dropped.append((fd.frame, fd.problem))
        elif blur_score(fd.rgb) < blur_threshold:
            dropped.append((fd.frame, f"blurry (variance of Laplacian < {blur_threshold})"))
        else:
            sharp.append(fd.frame)
    sharp.sort(key=lambda f: f.position)
    dropped.sort(key=lambda fr: fr[0].position)
    return sharp, dropped


def blur_score(img: np.ndarray) -> float:
    """Variance of the Laplacian of a BGR (or gray) image."""
    import cv2

    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return float(cv2.Laplacian(img, cv2.CV_64F).var())


def visibility_pass(caster, frames, max_side: int) -> list[np.ndarray]:
    """Per frame, the sorted unique face indices a low-resolution cast sees (the raster
    stage's cast: :func:`~instrack.raster.frame.rasterize`, whose face ids the fused kernel's
    equal).

    A 96x72 frame is one chunk (a single call of the kernel), so with a caster that takes
    concurrent calls (the packet kernel) the frames themselves are spread over its threads,
    each into arrays of its own (the fused frame's scratch
    buffers are the caster's, so it is not used here); each frame's result depends on that
    frame alone, so the output is the same for any thread count."""
    from concurrent.futures import ThreadPoolExecutor

    from ..raster.frame import camera_rays32, rasterize

    lookup = np.zeros(caster.n_faces + 1, np.uint16)
    cameras = [f.camera.scaled_to_max_side(max_side) for f in frames]
    for cam in dict.fromkeys(cameras):  # fill the per-camera ray cache before the threads
        camera_rays32(cam)

    def faces_seen(i: int) -> np.ndarray:
        face = rasterize(caster, cameras[i], frames[i].cam_to_world, lookup, 0.0, np.inf).face_id
        s = np.sort(face[face >= 0])  # np.unique's values, without its overhead (1 ms a frame)
        return s[np.concatenate(([True], s[1:] != s[:-1]))].astype(np.int32)

    threads = getattr(caster, "threads", 1) if caster.concurrent_calls else 1
    if threads <= 1 or len(frames) < 2:
        return [faces_seen(i) for i in range(len(frames))]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(faces_seen, range(len(frames)), chunksize=8))


# ---------------------------------------------------------------------------------------------
# the unit
def inputs(ctx) -> dict:
    return ctx.scene.input_files(ctx.run.camera)


def run(ctx, out_dir: Path) -> dict:
    from ..raster.casters import scene_caster

    cfg: SubsampleConfig = ctx.config
    frames = ctx.scene.frames(ctx.run.camera)
    usable, dropped = usable_frames(frames, cfg.blur_threshold, ctx.scene, ctx.run.camera)
    if not usable:
        from collections import Counter

        why = ", ".join(f"{n} x {r}" for r, n in Counter(r for _, r in dropped).most_common(3))
        src = ctx.scene.input_files(ctx.run.camera)
        path = src.get("poses") or src.get("colmap_images")
        raise DataError(f"no usable {ctx.run.camera} frame of {len(frames)} ({why})",
                        scene=ctx.scene_id, path=path)
    mesh = ctx.scene.mesh()
    caster = scene_caster(ctx.scene, ctx.run.caster)  # the run's one caster, shared with raster
    visible = visibility_pass(caster, usable, cfg.visibility_max_side)
    areas = mesh.face_areas()
    poses = np.stack([f.cam_to_world for f in usable])
    sel = select(poses, visible, areas, cfg)
    kept_set = set(sel.kept.tolist())
    reason = {"pose": "redundant pose", "coverage": "adds too little coverage",
              "uniform": "not on the uniform grid"}[cfg.mode]
    dropped += [(f, reason) for i, f in enumerate(usable) if i not in kept_set]
    dropped.sort(key=lambda fr: fr[0].position)
    stats = {
        "frames_in": len(frames), "usable": len(usable), "kept": len(sel.kept),
        "keep_ratio": round(len(sel.kept) / len(usable), 6),
        "keep_ratio_of_all": round(len(sel.kept) / len(frames), 6),
        "coverage": round(coverage(visible, sel.kept, areas), 6),
        "unusable": len(frames) - len(usable),
    }
    record = {
        "scene_id": ctx.scene_id, "camera": ctx.run.camera, "mode": cfg.mode,
        "thresholds": None if sel.thresholds is None else
        {"translation_m": round(sel.thresholds[0], 9), "rotation_deg": round(sel.thresholds[1], 9)},
        "kept": [{"frame_id": usable[i].frame_id, "position": usable[i].position}
                 for i in sel.kept],
        "dropped": [{"frame_id": f.frame_id, "position": f.position, "reason": r}
                    for f, r in dropped],
        "stats": stats,
    }
    SELECTION.write(out_dir, record)
    return stats


read_selection = SELECTION.read  # the unit's subsample.json


STAGE = StageDef("subsample", SubsampleConfig, (), run, inputs)
