"""Weight-free reference models for PIST. Each sees only the clip's RGB, the sensor depth, the
poses and intrinsics, and the prompt; never the ground-truth maps of other frames.

Reference-frame mask from the prompt:

* mask prompt: the mask itself;
* box prompt: OpenCV GrabCut initialised with the box (5 iterations), on a crop around the box
  scaled to at most 128 px (``GRABCUT_SIDE``);
* point prompt: GrabCut from the clicks (one click for a scene-scope point prompt; the clicks
  and the centre point of a clip-scope one) as from a box around them: a window around the
  clicks probable foreground, each click definite foreground, a ring beyond the window
  background, on a crop at most 128 px; the components that hold a click;
* text prompt: ORACLE grounding: the target's ground-truth mask in the prompt's reference frame
  (the frame of the clip where the target is most visible). Text rows measure tracking, not
  language.

Trackers:

* ``copy``: the reference mask pasted into every frame (the floor);
* ``flow``: the mask warped frame to frame, outward from the reference in the order given, with
  OpenCV Farneback dense optical flow computed at 400 px (``FLOW_SIDE``) and upsampled
  (appearance only, as 2D trackers work);
* ``lift``: the reference mask lifted to 3D with the sensor depth and pose, reprojected into
  every frame with a depth test against that frame's sensor depth, splats closed and holes
  filled (geometry as memory).

Sensor depth: the shards' own (``fNNN.lidar.png``: the iPhone LiDAR at 256x192, upsampled
bilinearly), read from nothing but the dataset directory. Synthetic LiDAR is nearly exact, so
the pack step adds a real sensor's faults to it (:func:`instrack.lidar.lidar_faults`:
distance-dependent noise, holes on dark and thin surfaces, a small depth-to-RGB pose jitter;
``[shards] lidar_faults``) and geometry alone is no oracle. A stream without sensor depth (DSLR)
gets a stand-in, reported as ``simulated`` in the results: the rendered depth block-averaged to
2/15 of the image size with 1% multiplicative noise (seeded per frame), no faults. The depth
each model predicts is that upsampled sensor depth.
"""

from __future__ import annotations

import numpy as np

from ..masks import decode_rle
from ..seeds import derive_rng

MODELS = ("copy", "flow", "lift", "learned")
VERSION = 7
"""bumped when a model's predictions change (a resumed run redoes older predictions)"""


# ---------------------------------------------------------------------------------------------
# sensor depth
def sensor_depth(sample, k: int, seed: int = 0) -> np.ndarray:
    """(H, W) float32 metres, 0 = invalid, at the frame's image size: the shards' own sensor
    depth (``fNNN.lidar.png``, upsampled bilinearly over its valid samples), with whatever
    faults the pack step recorded in ``sensor_depth``. A frame without one (a DSLR stream)
    gets a stand-in, said so by :func:`sensor_source`: the rendered depth averaged down to the
    LiDAR's resolution with 1% noise (seeded per frame), no sensor faults: close to exact, so
    geometry is near an oracle there (the report says which samples saw it)."""
    import cv2

    fr = sample.meta["frames"][k]
    w, h = fr["camera"]["width"], fr["camera"]["height"]
    low = sample.lidar_m[k]
    if low is None:
        gt = sample.depth_m[k]
        dw, dh = max(4, round(w * 2 / 15)), max(3, round(h * 2 / 15))
        valid = (gt > 0).astype(np.float32)
        s = cv2.resize(gt, (dw, dh), interpolation=cv2.INTER_AREA)
        c = cv2.resize(valid, (dw, dh), interpolation=cv2.INTER_AREA)
        low = np.where(c > 0.5, s / np.maximum(c, 1e-6), 0).astype(np.float32)
        rng = derive_rng(seed, sample.key, k, "sensor-noise")
        low *= (1 + 0.01 * rng.standard_normal(low.shape)).astype(np.float32)
    return _upsample(low, w, h)


def sensor_source(sample) -> str:
    """What the models' sensor depth is for this sample: ``lidar`` (the shards' sensor depth),
    ``lidar+faults`` (with the pack step's simulated faults), ``simulated`` (none in the
    shards: the stand-in of :func:`sensor_depth`) or ``mixed``."""
    have = [fr.get("lidar", False) for fr in sample.meta["frames"]]
    if not any(have):
        return "simulated"
    if not all(have):
        return "mixed"
    return "lidar+faults" if sample.meta.get("sensor_depth", {}).get("faults") else "lidar"


def _upsample(d: np.ndarray, w: int, h: int) -> np.ndarray:
    import cv2

    valid = (d > 0).astype(np.float32)
    up = cv2.resize(d, (w, h), interpolation=cv2.INTER_LINEAR)
    cv = cv2.resize(valid, (w, h), interpolation=cv2.INTER_LINEAR)
    keep = cv > 0.99
    np.divide(up, cv, out=up, where=keep)  # bilinear over the valid samples only
    up[~keep] = 0
    return up


# ---------------------------------------------------------------------------------------------
# reference masks: GrabCut on a crop around the prompt, at a bounded resolution
GRABCUT_SIDE = 128
"""GrabCut runs on a crop around the prompt scaled so that its longer side is at most this"""


def _grabcut_crop(rgb, window, labels, rect=None, scale_points=()):
    """GrabCut on ``rgb[window]`` scaled to at most GRABCUT_SIDE: ``labels`` (crop-sized
    GC_* uint8, or None with ``rect`` in crop pixels); returns the crop-sized foreground."""
    import cv2

    x0, y0, x1, y1 = window
    crop = np.ascontiguousarray(rgb[y0:y1, x0:x1, ::-1])
    ch, cw = crop.shape[:2]
    s = min(1.0, GRABCUT_SIDE / max(ch, cw))
    size = (max(1, round(cw * s)), max(1, round(ch * s)))
    small = cv2.resize(crop, size, interpolation=cv2.INTER_AREA) if s < 1 else crop
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)
    if labels is None:
        mask = np.zeros(small.shape[:2], np.uint8)
        r = [int(rect[0] * s), int(rect[1] * s), max(1, round(rect[2] * s)),
             max(1, round(rect[3] * s))]
        cv2.grabCut(small, mask, tuple(r), bgd, fgd, 5, cv2.GC_INIT_WITH_RECT)
    else:
        mask = (cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST) if s < 1
                else labels.copy())
        for x, y in scale_points:  # a click survives the scaling
            mask[min(size[1] - 1, int(y * s)), min(size[0] - 1, int(x * s))] = cv2.GC_FGD
        try:
            cv2.grabCut(small, mask, None, bgd, fgd, 5, cv2.GC_INIT_WITH_MASK)
        except cv2.error:
            pass  # degenerate colour models: keep the initial labelling
    fg = ((mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)).astype(np.uint8)
    return cv2.resize(fg, (cw, ch), interpolation=cv2.INTER_NEAREST).astype(bool)


def _window(x0, y0, x1, y1, margin, w, h):
    return max(0, x0 - margin), max(0, y0 - margin), min(w, x1 + margin + 1), \
        min(h, y1 + margin + 1)


def grabcut_box(rgb: np.ndarray, box) -> np.ndarray:
    """The box's foreground: GrabCut initialised with the box, on the box grown by a quarter
    of its size (at least 8 px) for the background model."""
    import cv2

    x0, y0, x1, y1 = (int(v) for v in box)
    h, w = rgb.shape[:2]
    if x1 - x0 < 2 or y1 - y0 < 2:
        return _box_mask(box, h, w)
    win = _window(x0, y0, x1, y1, max(8, (max(x1 - x0, y1 - y0) + 1) // 4), w, h)
    try:
        fg = _grabcut_crop(rgb, win, None, rect=(x0 - win[0], y0 - win[1], x1 - x0 + 1,
                                                 y1 - y0 + 1))
    except cv2.error:  # the box leaves no background to learn from: the box itself
        return _box_mask(box, h, w)
    out = np.zeros((h, w), bool)
    out[win[1]:win[3], win[0]:win[2]] = fg
    out &= _box_mask(box, h, w)
    return out if out.any() else _box_mask(box, h, w)


def _box_mask(box, h, w):
    m = np.zeros((h, w), bool)
    m[box[1]:box[3] + 1, box[0]:box[2] + 1] = True
    return m


def _grabcut_window(rgb, pts, grow: int):
    """One GrabCut from clicks with a window grown by ``grow`` px: (foreground, whether it
    touches the window's edge)."""
    import cv2

    h, w = rgb.shape[:2]
    x0, y0 = pts.min(0)
    x1, y1 = pts.max(0)
    inner = _window(x0, y0, x1, y1, grow, w, h)
    win = _window(inner[0], inner[1], inner[2] - 1, inner[3] - 1, max(8, grow // 2), w, h)
    labels = np.full((win[3] - win[1], win[2] - win[0]), cv2.GC_BGD, np.uint8)
    iy0, iy1, ix0, ix1 = inner[1] - win[1], inner[3] - win[1], inner[0] - win[0], \
        inner[2] - win[0]
    labels[iy0:iy1, ix0:ix1] = cv2.GC_PR_FGD
    r = max(1, min(h, w) // 100)
    local = pts - np.array([win[0], win[1]])
    for x, y in local:
        cv2.circle(labels, (int(x), int(y)), r, int(cv2.GC_FGD), -1)
    fg = _grabcut_crop(rgb, win, labels, scale_points=local).astype(np.uint8)
    n, lab = cv2.connectedComponents(fg, connectivity=8)
    keep = {int(lab[y, x]) for x, y in local} - {0}
    m = np.isin(lab, list(keep)) if keep else fg.astype(bool)
    edge = np.zeros(m.shape, bool)
    edge[iy0:iy1, ix0:ix1] = True
    edge[iy0 + 1:iy1 - 1, ix0 + 1:ix1 - 1] = False
    touches = bool((m & edge).any()) and (inner[0] > 0 or inner[1] > 0 or inner[2] < w or
                                           inner[3] < h)
    out = np.zeros((h, w), bool)
    out[win[1]:win[3], win[0]:win[2]] = m
    return out, touches


POINT_WINDOW = 10
"""a click's GrabCut window reaches this fraction of the image's shorter side around it"""


def grabcut_points(rgb: np.ndarray, points) -> np.ndarray:
    """Foreground from clicks, GrabCut as from a box around them: a window around the clicks
    (grown by half their extent, at least 1 / POINT_WINDOW of the image's shorter side)
    probable foreground, each click and a small disk around it definite foreground, a ring
    around the window background; the components holding a click."""
    h, w = rgb.shape[:2]
    pts = np.array([[min(w - 1, int(x)), min(h - 1, int(y))] for x, y in points])
    ext = int(max(np.ptp(pts[:, 0]), np.ptp(pts[:, 1])))
    return _grabcut_window(rgb, pts, max(ext // 2, min(h, w) // POINT_WINDOW, 4))[0]


def reference_mask(item, rgb_ref: np.ndarray) -> np.ndarray:
    """The prompt's mask in its reference frame, as the reference models see it."""
    p = item.prompt
    if p["type"] == "mask":
        return decode_rle(p["mask"])
    if p["type"] == "box":
        return grabcut_box(rgb_ref, p["box"])
    if p["type"] == "point":
        return grabcut_points(rgb_ref, p["points"] + ([p["centre_point"]]
                                                      if "centre_point" in p else []))
    # text: oracle grounding of the reference view (that frame's ground truth alone)
    ids = np.asarray(p["object_ids"], dtype=np.uint16)
    return np.isin(item.sample.instance[p["ref_frame"]], ids)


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


def _fill_holes(m: np.ndarray) -> np.ndarray:
    import cv2

    h, w = m.shape
    flood = np.pad(m.astype(np.uint8), 1)
    ff = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(flood, ff, (0, 0), 1)
    holes = flood[1:-1, 1:-1] == 0
    return m | holes


TRACKERS = {"copy": track_copy, "flow": track_flow, "lift": track_lift}


def sample_depths(sample, seed: int = 0) -> list:
    """The sensor depth of every frame of a sample (shared by all of its prompts)."""
    return [sensor_depth(sample, k, seed) for k in range(sample.n_frames)]
