"""Square windows of a frame, the network inputs made in them, and masks pasted back.

The learned model (:mod:`instrack.bench.learned`) never sees a whole frame at a fixed small
size: it sees a square window around what it is asked about (the prompt's box, the clicks'
neighbourhood, the lifted mask in a tracked frame) resampled to ``side`` x ``side`` pixels, so
an object fills the crop whether the frame is 192 or 1920 pixels wide, and its mask keeps its
edges when pasted back at full resolution.

A window is ``(x0, y0, s)``: frame pixels ``[x0, x0 + s) x [y0, y0 + s)``, integers, possibly
reaching outside the frame (that part of the crop is zero, depth invalid).

The channels every crop has (:func:`frame_channels`): RGB / 255, the sensor depth as
``log(d / d0)`` (``d0`` the depth of what the window is about, so the network sees depth
edges, not the room's scale) clipped to +-1 and 0 where invalid, and the depth-valid mask.
"""

from __future__ import annotations

import numpy as np

DEPTH_SCALE = 4.0
"""log-depth ratio multiplier: a depth 25% behind d0 reads about +0.9"""


class one_cv2_thread:
    """OpenCV on one thread inside the block: its parallel area resize splits a row's sums by
    the threads' partition of the image, so on several threads a loaded machine makes other
    crops (seen: the same training crops twice, one byte apart). The crops are made in it."""

    def __enter__(self):
        import cv2

        self.threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        return self

    def __exit__(self, *exc):
        import cv2

        cv2.setNumThreads(self.threads)
        return False


def window_around(box, grow: float, shape, min_side: int = 12, shift=(0.0, 0.0)):
    """The square window centred on ``box`` (inclusive x0, y0, x1, y1 in pixels) whose side is
    the box's longer side times ``grow`` (at least ``min_side``), moved by ``shift`` (a
    fraction of the side)."""
    x0, y0, x1, y1 = (float(v) for v in box)
    s = max(min_side, int(round(max(x1 - x0 + 1, y1 - y0 + 1) * grow)))
    cx = (x0 + x1 + 1) / 2 + shift[0] * s
    cy = (y0 + y1 + 1) / 2 + shift[1] * s
    return int(round(cx - s / 2)), int(round(cy - s / 2)), s


def whole_frame(shape):
    """The square window holding the whole frame (centred; the shorter side padded)."""
    h, w = shape[:2]
    s = max(h, w)
    return (w - s) // 2, (h - s) // 2, s


def crop(img: np.ndarray, win, side: int, nearest: bool = False) -> np.ndarray:
    """``img`` (H, W[, C]) in the window, resampled to side x side (area averaging when
    shrinking, bilinear when growing; nearest for masks and depth), zero outside the frame."""
    import cv2

    x0, y0, s = win
    h, w = img.shape[:2]
    cx0, cy0, cx1, cy1 = max(0, x0), max(0, y0), min(w, x0 + s), min(h, y0 + s)
    out_shape = (side, side) + img.shape[2:]
    if cx1 <= cx0 or cy1 <= cy0:
        return np.zeros(out_shape, img.dtype)
    canvas = np.zeros((s, s) + img.shape[2:], img.dtype)
    canvas[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0] = img[cy0:cy1, cx0:cx1]
    if nearest:
        interp = cv2.INTER_NEAREST
    else:
        interp = cv2.INTER_AREA if s > side else cv2.INTER_LINEAR
    out = cv2.resize(canvas, (side, side), interpolation=interp)
    return out.reshape(out_shape)


def inside(win, shape, side: int) -> np.ndarray:
    """(side, side) bool: the crop's pixels that lie inside the frame."""
    return crop(np.ones(shape[:2], np.uint8), win, side, nearest=True).astype(bool)


def depth_ref(depth: np.ndarray, where: np.ndarray) -> float:
    """The median valid depth under ``where`` (bool, frame-sized), else of the whole frame,
    else 1 m."""
    d = depth[where & (depth > 0)]
    if d.size == 0:
        d = depth[depth > 0]
    return float(np.median(d)) if d.size else 1.0


def frame_channels(rgb: np.ndarray, depth: np.ndarray, win, side: int, d0: float) -> np.ndarray:
    """(5, side, side) float32: RGB / 255, log depth ratio to d0 (x DEPTH_SCALE, clipped to
    +-1; 0 where invalid), depth valid."""
    c = np.empty((5, side, side), np.float32)
    c[:3] = crop(rgb, win, side).transpose(2, 0, 1) / np.float32(255)
    d = crop(depth.astype(np.float32), win, side, nearest=True)
    valid = d > 0
    rel = np.zeros_like(d)
    rel[valid] = np.clip(np.log(d[valid] / max(d0, 1e-3)) * DEPTH_SCALE, -1, 1)
    c[3], c[4] = rel, valid
    return c


def click_map(points, win, side: int) -> np.ndarray:
    """(side, side) float32: a Gaussian bump (sigma side / 32) at each click, max 1."""
    x0, y0, s = win
    yy, xx = np.mgrid[0:side, 0:side].astype(np.float32) + 0.5
    out = np.zeros((side, side), np.float32)
    sig2 = 2 * (side / 32.0) ** 2
    for x, y in points:
        u = (float(x) + 0.5 - x0) * side / s
        v = (float(y) + 0.5 - y0) * side / s
        np.maximum(out, np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / sig2), out=out)
    return out


def box_map(box, win, side: int) -> np.ndarray:
    """(side, side) float32: 1 inside the (inclusive) box."""
    x0, y0, s = win
    out = np.zeros((side, side), np.float32)
    a = int(np.floor((box[0] - x0) * side / s))
    b = int(np.floor((box[1] - y0) * side / s))
    c = int(np.ceil((box[2] + 1 - x0) * side / s))
    d = int(np.ceil((box[3] + 1 - y0) * side / s))
    out[max(0, b):max(0, min(side, d)), max(0, a):max(0, min(side, c))] = 1
    return out


def paste(prob: np.ndarray, win, shape, threshold: float = 0.5):
    """The crop's probabilities (side, side) resampled into the frame: (mask of the window's
    in-frame part, its top-left y, x), or None when the window misses the frame."""
    import cv2

    x0, y0, s = win
    h, w = shape[:2]
    cx0, cy0, cx1, cy1 = max(0, x0), max(0, y0), min(w, x0 + s), min(h, y0 + s)
    if cx1 <= cx0 or cy1 <= cy0:
        return None
    side = prob.shape[0]
    # the in-frame part of the window, sampled from the crop at that part's pixel centres
    sc = side / s
    xs = (np.arange(cx0, cx1, dtype=np.float32) - x0 + 0.5) * sc - 0.5
    ys = (np.arange(cy0, cy1, dtype=np.float32) - y0 + 0.5) * sc - 0.5
    mx, my = np.meshgrid(xs, ys)
    up = cv2.remap(prob.astype(np.float32), mx, my, cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REPLICATE)
    return up > threshold, cy0, cx0


def colour_model(rgb: np.ndarray, mask: np.ndarray, bins: int = 8) -> np.ndarray:
    """(bins^3,) float32: P(object | colour) from the reference frame, the mask's colours
    against those of a ring around it as wide as a third of its size (Laplace-smoothed, each
    side normalised by its pixel count)."""
    import cv2

    r = max(2, int(np.sqrt(max(1, np.count_nonzero(mask))) / 3))
    # only the mask's box grown by the ring's width: nothing beyond it is in the mask or the
    # ring, so the counts are the whole frame's (the dilation's cost grows with the kernel
    # times the pixels: a whole 1920x1440 frame took 1.4 s a mask)
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows):
        y0, y1 = max(0, rows[0] - r), min(mask.shape[0], rows[-1] + r + 1)
        x0, x1 = max(0, cols[0] - r), min(mask.shape[1], cols[-1] + r + 1)
        rgb, mask = rgb[y0:y1, x0:x1], mask[y0:y1, x0:x1]
    q = (rgb.astype(np.int32) * bins // 256)
    idx = (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    ring = cv2.dilate(mask.astype(np.uint8), k).astype(bool) & ~mask
    n = bins ** 3
    fg = np.bincount(idx[mask], minlength=n).astype(np.float64)
    bg = np.bincount(idx[ring], minlength=n).astype(np.float64)
    fg = (fg + 0.5) / (fg.sum() + 0.5 * n)
    bg = (bg + 0.5) / (bg.sum() + 0.5 * n)
    return (fg / (fg + bg)).astype(np.float32)


def colour_map(rgb_crop_chw: np.ndarray, model: np.ndarray, bins: int = 8) -> np.ndarray:
    """(side, side) float32: the colour model back-projected onto a crop's RGB channels."""
    q = np.clip((rgb_crop_chw * 255).astype(np.int32) * bins // 256, 0, bins - 1)
    return model[(q[0] * bins + q[1]) * bins + q[2]]


def crop_part(part: np.ndarray, py0: int, px0: int, win, side: int) -> np.ndarray:
    """(side, side) float32: a bool mask given as a part of the frame (its top-left at frame
    pixel ``(py0, px0)``; zero elsewhere) resampled into the window (area averaging when
    shrinking), without a frame-sized canvas."""
    import cv2

    x0, y0, s = win
    ph, pw = part.shape
    ax0, ay0 = max(x0, px0), max(y0, py0)
    ax1, ay1 = min(x0 + s, px0 + pw), min(y0 + s, py0 + ph)
    canvas = np.zeros((s, s), np.float32)
    if ax1 > ax0 and ay1 > ay0:
        canvas[ay0 - y0:ay1 - y0, ax0 - x0:ax1 - x0] = part[ay0 - py0:ay1 - py0,
                                                            ax0 - px0:ax1 - px0]
    interp = cv2.INTER_AREA if s > side else cv2.INTER_LINEAR
    return cv2.resize(canvas, (side, side), interpolation=interp)
