"""The reference-frame mask a tracker starts from, made from the prompt.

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
"""

from __future__ import annotations

import numpy as np

from ..masks import decode_rle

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
