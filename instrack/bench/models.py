"""Weight-free reference models for PIST. Each sees only the clip's RGB, the sensor depth, the
poses and intrinsics, and the prompt; never the ground-truth maps of other frames.

Reference-frame mask from the prompt:

* mask prompt: the mask itself;
* box prompt: OpenCV GrabCut initialised with the box (5 iterations);
* point prompt: GrabCut initialised from the clicks (each click and a small disk around it
  foreground, a rectangle around the clicks grown by half its size probable foreground,
  the rest background), keeping the components that hold a click;
* text prompt: ORACLE grounding: the target's ground-truth mask in the prompt's reference frame
  (the frame of the clip where the target is most visible). Text rows measure tracking, not
  language.

Trackers:

* ``copy``: the reference mask pasted into every frame (the floor);
* ``flow``: the mask warped frame to frame, outward from the reference in the order given, with
  OpenCV Farneback dense optical flow (appearance only, as 2D trackers work);
* ``lift``: the reference mask lifted to 3D with the sensor depth and pose, reprojected into
  every frame with a depth test against that frame's sensor depth, splats closed and holes
  filled (geometry as memory).

Sensor depth: the scene's iPhone depth PNGs (low resolution, upsampled bilinearly) when the
dataset root is given; otherwise a simulated sensor: the rendered depth block-averaged to the
iPhone depth resolution (2/15 of the image size), 1% multiplicative Gaussian noise (seeded per
frame), then upsampled bilinearly. The depth each model predicts is that upsampled sensor depth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..masks import decode_rle
from ..seeds import derive_rng

MODELS = ("copy", "flow", "lift")


# ---------------------------------------------------------------------------------------------
# sensor depth
def sensor_depth(sample, k: int, dataset_root: Path | None, seed: int = 0,
                 lidar: dict | None = None) -> np.ndarray:
    """(H, W) float32 metres, 0 = invalid, at the frame's image size.

    iPhone frames with the dataset root at hand: the scene's LiDAR depth (``lidar``, frame id
    -> uint16 mm, read by :func:`sample_depths`; depth.bin or depth/*.png), upsampled. Else a
    stand-in: the ground truth averaged down to the LiDAR's resolution with 1% noise."""
    import cv2

    fr = sample.meta["frames"][k]
    w, h = fr["width"], fr["height"]
    if lidar is None and dataset_root is not None and sample.meta["camera"] == "iphone":
        lidar = _lidar(sample, dataset_root)
    if lidar and fr["frame_id"] in lidar:
        return _upsample(lidar[fr["frame_id"]].astype(np.float32) / 1000.0, w, h)
    gt = sample.depth_m[k]
    dw, dh = max(4, round(w * 2 / 15)), max(3, round(h * 2 / 15))
    valid = (gt > 0).astype(np.float32)
    s = cv2.resize(gt, (dw, dh), interpolation=cv2.INTER_AREA)
    c = cv2.resize(valid, (dw, dh), interpolation=cv2.INTER_AREA)
    low = np.where(c > 0.5, s / np.maximum(c, 1e-6), 0).astype(np.float32)
    rng = derive_rng(seed, sample.key, k, "sensor-noise")
    low *= (1 + 0.01 * rng.standard_normal(low.shape)).astype(np.float32)
    return _upsample(low, w, h)


def _lidar(sample, dataset_root) -> dict:
    from ..scannetpp import ScenePaths, read_lidar_depth

    paths = ScenePaths(Path(dataset_root), sample.meta["scene_id"])
    return read_lidar_depth(paths, [f["frame_id"] for f in sample.meta["frames"]])


def _upsample(d: np.ndarray, w: int, h: int) -> np.ndarray:
    import cv2

    valid = (d > 0).astype(np.float32)
    up = cv2.resize(d, (w, h), interpolation=cv2.INTER_LINEAR)
    cv = cv2.resize(valid, (w, h), interpolation=cv2.INTER_LINEAR)
    return np.where(cv > 0.99, up / np.maximum(cv, 1e-6), 0).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# reference masks
def grabcut_box(rgb: np.ndarray, box) -> np.ndarray:
    import cv2

    x0, y0, x1, y1 = box
    h, w = rgb.shape[:2]
    if x1 - x0 < 2 or y1 - y0 < 2:
        m = np.zeros((h, w), bool)
        m[y0:y1 + 1, x0:x1 + 1] = True
        return m
    cv2.setRNGSeed(0)
    mask = np.zeros((h, w), np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(np.ascontiguousarray(rgb[:, :, ::-1]), mask,
                    (int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1)), bgd, fgd, 5,
                    cv2.GC_INIT_WITH_RECT)
    except cv2.error:  # the box leaves no background to learn from: the box itself
        return _box_mask(box, h, w)
    out = (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)
    return out if out.any() else _box_mask(box, h, w)


def _box_mask(box, h, w):
    m = np.zeros((h, w), bool)
    m[box[1]:box[3] + 1, box[0]:box[2] + 1] = True
    return m


def grabcut_points(rgb: np.ndarray, points) -> np.ndarray:
    import cv2

    h, w = rgb.shape[:2]
    pts = np.array([[int(x), int(y)] for x, y in points])
    x0, y0 = pts.min(0)
    x1, y1 = pts.max(0)
    gx, gy = max(4, (x1 - x0) // 2), max(4, (y1 - y0) // 2)
    mask = np.full((h, w), cv2.GC_BGD, np.uint8)
    mask[max(0, y0 - gy):min(h, y1 + gy + 1), max(0, x0 - gx):min(w, x1 + gx + 1)] = cv2.GC_PR_BGD
    r = max(2, int(0.15 * max(x1 - x0, y1 - y0)))
    for x, y in pts:
        cv2.circle(mask, (int(x), int(y)), r, int(cv2.GC_PR_FGD), -1)
    for x, y in pts:
        mask[max(0, y - 1):y + 2, max(0, x - 1):x + 2] = cv2.GC_FGD
    cv2.setRNGSeed(0)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(np.ascontiguousarray(rgb[:, :, ::-1]), mask, None, bgd, fgd, 5,
                    cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        pass  # degenerate colour models: keep the initial labelling
    fg = ((mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)).astype(np.uint8)
    n, lab = cv2.connectedComponents(fg, connectivity=8)
    keep = {int(lab[y, x]) for x, y in pts} - {0}
    return np.isin(lab, list(keep)) if keep else fg.astype(bool)


def reference_mask(item, rgb_ref: np.ndarray) -> np.ndarray:
    p = item.prompt
    if p["type"] == "mask":
        return decode_rle(p["mask"])
    if p["type"] == "box":
        return grabcut_box(rgb_ref, p["box"])
    if p["type"] == "point":
        return grabcut_points(rgb_ref, p["points"] + [p["centre_point"]])
    return item.gt_masks[p["ref_frame"]]  # text: oracle grounding of the reference view


# ---------------------------------------------------------------------------------------------
# trackers
def track_copy(ref_mask, ref, n, **_):
    return [ref_mask.copy() for _ in range(n)]


def _gray(rgb):
    import cv2

    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def track_flow(ref_mask, ref, n, rgbs, order, **_):
    """Warp along ``order`` (frame indices as the model sees them) outward from ``ref``."""
    import cv2

    pos = order.index(ref)
    out = {ref: ref_mask}
    h, w = ref_mask.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    for direction in (1, -1):
        prev = ref
        k = pos + direction
        while 0 <= k < n:
            cur = order[k]
            flow = cv2.calcOpticalFlowFarneback(_gray(rgbs[cur]), _gray(rgbs[prev]), None,
                                                0.5, 3, 15, 3, 5, 1.2, 0)
            warped = cv2.remap(out[prev].astype(np.float32), gx + flow[..., 0],
                               gy + flow[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            out[cur] = warped > 0.5
            prev = cur
            k += direction
    return [out[k] for k in range(n)]


def frame_camera(fr: dict):
    """The shard frame's camera (K and distortion) as a :class:`instrack.camera.Camera`."""
    from ..camera import Camera

    K = np.asarray(fr["K"])
    model, dist = fr["distortion"]["model"], list(fr["distortion"]["params"])
    params = (K[0, 0], K[1, 1], K[0, 2], K[1, 2], *dist)
    if model == "SIMPLE_PINHOLE":
        model = "PINHOLE"
    return Camera(model, fr["width"], fr["height"], params[:4] if model == "PINHOLE" else params)


def track_lift(ref_mask, ref, n, depths, frames, **_):
    """Lift with the frames' own camera models (fisheye frames stay fisheye)."""
    import cv2

    cam = frame_camera(frames[ref])
    ys, xs = np.nonzero(ref_mask & (depths[ref] > 0))
    if ys.size == 0:
        return [np.zeros_like(ref_mask) for _ in range(n)]
    z = depths[ref][ys, xs].astype(np.float64)
    d = cam.unproject(np.stack([xs + 0.5, ys + 0.5], 1))
    pc = d / d[:, 2:3] * z[:, None]  # depth is camera z
    T = np.asarray(frames[ref]["cam_to_world"])
    pw = pc @ T[:3, :3].T + T[:3, 3]
    out = []
    h, w = ref_mask.shape
    for k in range(n):
        if k == ref:
            out.append(ref_mask.copy())
            continue
        ck = frame_camera(frames[k])
        w2c = np.linalg.inv(np.asarray(frames[k]["cam_to_world"]))
        p = pw @ w2c[:3, :3].T + w2c[:3, 3]
        p = p[p[:, 2] > 0.05]
        uv = ck.project(p)
        good = np.all(np.isfinite(uv), axis=1)
        iu, iv = np.floor(uv[good, 0]).astype(int), np.floor(uv[good, 1]).astype(int)
        zz = p[good, 2]
        inside = (iu >= 0) & (iv >= 0) & (iu < w) & (iv < h)
        iu, iv, zz = iu[inside], iv[inside], zz[inside]
        dk = depths[k][iv, iu]
        vis = (dk <= 0) | (zz <= dk * 1.05 + 0.05)  # depth test; holes in the sensor pass
        m = np.zeros((h, w), np.uint8)
        m[iv[vis], iu[vis]] = 1
        # splats: close the gaps between reprojected pixels, then fill holes
        ratio = float(np.median(z) / max(np.median(zz), 1e-6)) if zz.size else 1.0
        r = int(np.clip(np.ceil(1.5 / max(ratio, 1e-3)), 1, 7))
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(
            cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
        out.append(_fill_holes(m.astype(bool)))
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


def sample_depths(sample, dataset_root=None, seed: int = 0) -> list:
    """The sensor depth of every frame of a sample (shared by all of its prompts)."""
    lidar = (_lidar(sample, dataset_root) if dataset_root is not None and
             sample.meta["camera"] == "iphone" else None)
    return [sensor_depth(sample, k, dataset_root, seed, lidar) for k in range(sample.n_frames)]


def predict(model: str, item, dataset_root=None, shuffle_seed: int | None = None, seed: int = 0,
            depths: list | None = None):
    """Masks per frame (clip order) and the depth per frame the model outputs. ``depths``: the
    sample's sensor depths when the caller already has them (:func:`sample_depths`)."""
    sample = item.sample
    n = sample.n_frames
    order = list(range(n))
    if shuffle_seed is not None:
        rng = derive_rng(shuffle_seed, sample.key, "shuffle")
        rng.shuffle(order)
    if depths is None:
        depths = sample_depths(sample, dataset_root, seed)
    ref = item.prompt["ref_frame"]
    ref_mask = reference_mask(item, sample.rgb[ref])
    masks = TRACKERS[model](ref_mask, ref, n, rgbs=sample.rgb, order=order, depths=depths,
                            frames=sample.meta["frames"])
    return masks, depths
