"""The weight-free reference trackers. Each sees only the clip's RGB, the sensor depth
(:mod:`.depth`), the poses and intrinsics, and the reference mask (:mod:`.prompting`); never
the ground-truth maps of other frames.

* ``copy``: the reference mask pasted into every frame (the floor);
* ``flow``: the mask warped frame to frame, outward from the reference in the order given, with
  OpenCV Farneback dense optical flow computed at 400 px (``FLOW_SIDE``) and upsampled
  (appearance only, as 2D trackers work);
* ``lift``: the reference mask lifted to 3D with the sensor depth and pose, reprojected into
  every frame with a depth test against that frame's sensor depth, splats closed and holes
  filled (geometry as memory).

These functions are the plain, per-prompt definitions; :mod:`.engine` runs the same models
over a whole sample at once (shared decodes and flow fields) and is tested against them.
"""

from __future__ import annotations

import numpy as np

VERSION = 7
"""bumped when a model's predictions change (a resumed run redoes older predictions)"""


# ---------------------------------------------------------------------------------------------
# trackers (full frames: the reference path; instrack/bench/engine.py has the crop forms)
def track_copy(ref_mask, ref, n, **_):
    return [ref_mask.copy() for _ in range(n)]


FLOW_SIDE = 400
"""Farneback runs on the frames scaled so that their longer side is at most this; the flow is
upsampled bilinearly to the frame and the binary mask warped at full resolution"""


def flow_gray(rgb: np.ndarray) -> np.ndarray:
    """The frame as the flow sees it: grey, scaled to FLOW_SIDE."""
    import cv2

    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    h, w = g.shape
    s = min(1.0, FLOW_SIDE / max(h, w))
    if s >= 1:
        return g
    return cv2.resize(g, (max(1, round(w * s)), max(1, round(h * s))),
                      interpolation=cv2.INTER_AREA)


def farneback(cur_gray: np.ndarray, prev_gray: np.ndarray) -> np.ndarray:
    """Low-resolution flow from ``cur`` to ``prev`` (where each pixel of cur comes from)."""
    import cv2

    return cv2.calcOpticalFlowFarneback(cur_gray, prev_gray, None, 0.5, 3, 15, 3, 5, 1.2, 0)


def flow_maps(flow: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """Source coordinates (map_x, map_y), float32 (H, W), of every frame pixel: the pixel plus
    the low-resolution flow upsampled bilinearly (``cv2.resize``: the frame pixel x samples the
    flow at ``(x + 0.5) * fw / w - 0.5``, clamped at the border) and scaled to the frame. Made
    once per frame pair and shared by every prompt of the sample."""
    import cv2

    h, w = shape
    fh, fw = flow.shape[:2]
    f = cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)
    mx = np.divide(f[..., 0], np.float32(fw / w))
    mx += np.arange(w, dtype=np.float32)[None, :]
    my = np.divide(f[..., 1], np.float32(fh / h))
    my += np.arange(h, dtype=np.float32)[:, None]
    return mx, my


def warp(prev: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """The frame mask ``prev`` (uint8, 255 = in; the whole frame, or a frame-sized canvas
    holding it) sampled at the maps' coordinates: bilinear on 8 bits (OpenCV's fixed-point
    remap, per pixel, so any window of the maps gives that window's pixels), > 127."""
    import cv2

    return cv2.remap(prev, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0) > 127


def track_flow(ref_mask, ref, n, rgbs, order, **_):
    """Warp along ``order`` (frame indices as the model sees them) outward from ``ref``."""
    pos = order.index(ref)
    out = {ref: ref_mask}
    grays = {}
    for direction in (1, -1):
        prev = ref
        k = pos + direction
        while 0 <= k < n:
            cur = order[k]
            for j in (cur, prev):
                if j not in grays:
                    grays[j] = flow_gray(rgbs[j])
            mx, my = flow_maps(farneback(grays[cur], grays[prev]), ref_mask.shape)
            out[cur] = warp(out[prev].astype(np.uint8) * 255, mx, my)
            prev = cur
            k += direction
    return [out[k] for k in range(n)]


def frame_camera(fr: dict):
    """The shard frame's camera as a :class:`instrack.camera.Camera`."""
    from ..camera import Camera

    return Camera.from_json(fr["camera"])


def lift_world(ref_mask, ref, depths, frames):
    """(world points as a (3, N) array of x, y, z rows, their median depth in the reference
    camera) of the mask's pixels with sensor depth, or None when there are none."""
    cam = frame_camera(frames[ref])
    ys, xs = np.nonzero(ref_mask & (depths[ref] > 0))
    if ys.size == 0:
        return None
    z = depths[ref][ys, xs].astype(np.float64)
    d = cam.unproject(np.stack([xs + 0.5, ys + 0.5], 1))
    pc = d / d[:, 2:3] * z[:, None]  # depth is camera z
    T = np.asarray(frames[ref]["cam_to_world"])
    return np.ascontiguousarray((pc @ T[:3, :3].T + T[:3, 3]).T), float(np.median(z))


def lift_project(pw, z_median: float, frame: dict, depth: np.ndarray):
    """(rows, cols, splat radius) of the lifted points (``pw``: (3, N) world x, y, z rows)
    that pass the depth test in a frame. Every step works on whole coordinate rows (no (N, 3)
    row gathers): this is the ``lift`` model's hot loop, once per prompt and frame."""
    h, w = depth.shape
    ck = frame_camera(frame)
    w2c = np.linalg.inv(np.asarray(frame["cam_to_world"]))
    p = w2c[:3, :3] @ pw
    p += w2c[:3, 3:4]
    front = p[2] > 0.05
    if front.all():  # the usual case: every point in front, no gather
        x, y, z = p
    else:
        x, y, z = p[0][front], p[1][front], p[2][front]
    if ck.model in ("PINHOLE", "SIMPLE_PINHOLE"):  # project_xyz's values, in place (z > 0)
        u, v = np.divide(x, z, out=x), np.divide(y, z, out=y)
        u *= ck.fx
        u += ck.cx
        v *= ck.fy
        v += ck.cy
    else:
        u, v = ck.project_xyz(x, y, z)
    u, v = np.floor(u, out=u), np.floor(v, out=v)  # NaN stays NaN and fails every test below
    inside = (u >= 0) & (v >= 0) & (u < w) & (v < h)
    iu, iv = u[inside].astype(np.intp), v[inside].astype(np.intp)
    zz = z[inside]
    dk = depth[iv, iu]
    vis = (dk <= 0) | (zz <= dk * 1.05 + 0.05)  # depth test; holes in the sensor pass
    ratio = float(z_median / max(np.median(zz), 1e-6)) if zz.size else 1.0
    r = int(np.clip(np.ceil(1.5 / max(ratio, 1e-3)), 1, 7))
    return iv[vis], iu[vis], r


def splat(iv, iu, r, m: np.ndarray, off=(0, 0)) -> np.ndarray:
    """The reprojected pixels into ``m`` (zeros; its top-left is frame pixel ``off``), the
    gaps between them closed with a disk of radius r, then holes filled."""
    import cv2

    m[iv - off[0], iu - off[1]] = 1
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(
        cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    return _fill_holes(m.astype(bool))


def track_lift(ref_mask, ref, n, depths, frames, **_):
    """Lift with the frames' own camera models (fisheye frames stay fisheye)."""
    lifted = lift_world(ref_mask, ref, depths, frames)
    out = []
    for k in range(n):
        if k == ref:
            out.append(ref_mask.copy())
            continue
        if lifted is None:  # no sensor depth under the reference mask: nothing to lift
            out.append(np.zeros_like(ref_mask))
            continue
        iv, iu, r = lift_project(*lifted, frames[k], depths[k])
        out.append(splat(iv, iu, r, np.zeros(ref_mask.shape, np.uint8)))
    return out


def lift_frames(ref_mask, ref: int, depths: list, frames: list):
    """Per frame of the clip, the ``lift`` reprojection of the reference mask as ``(crop,
    y0, x0)`` (a bool crop of the frame and its top-left), None where nothing reprojects; the
    reference frame's entry is the reference mask itself. Exactly the masks of
    :func:`track_lift`, on crops: the crop is the reprojected points' box grown by 2r + 1 (r
    the splat radius): the closing's dilation reaches r, so every pixel within r of the crop's
    edge is background both in the crop and in the full frame, and so is its erosion;
    background touching the crop's edge is connected to the frame's outside either way, so the
    hole filling agrees too. (:func:`instrack.bench.engine.lift_rles` and the learned model's
    tracking step both start from it.)"""
    shape = ref_mask.shape
    lifted = lift_world(ref_mask, ref, depths, frames)
    out = []
    for k in range(len(frames)):
        if k == ref:
            out.append((ref_mask, 0, 0))
            continue
        if lifted is None:
            out.append(None)
            continue
        iv, iu, r = lift_project(*lifted, frames[k], depths[k])
        if iv.size == 0:
            out.append(None)
            continue
        g = 2 * r + 1
        y0, y1 = max(0, int(iv.min()) - g), min(shape[0], int(iv.max()) + g + 1)
        x0, x1 = max(0, int(iu.min()) - g), min(shape[1], int(iu.max()) + g + 1)
        m = splat(iv, iu, r, np.zeros((y1 - y0, x1 - x0), np.uint8), (y0, x0))
        out.append((m, y0, x0) if m.any() else None)
    return out


def _fill_holes(m: np.ndarray) -> np.ndarray:
    import cv2

    h, w = m.shape
    flood = np.pad(m.astype(np.uint8), 1)
    ff = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(flood, ff, (0, 0), 1)
    holes = flood[1:-1, 1:-1] == 0
    return m | holes
