"""Drawing shared by every picture instrack makes: one colour per object id (the contact
sheets' instance maps, the pose-fit figures, the site and the Rerun recording all use
:func:`object_colour`), depth colouring, mask overlays and captions."""

from __future__ import annotations

import colorsys

import numpy as np

ALPHA = 0.5


def object_colour(object_id: int) -> list[int]:
    """A fixed RGB colour per object id (golden-ratio hues), the same on every page and frame."""
    h = (int(object_id) * 0.618033988749895) % 1.0
    return [int(round(255 * c)) for c in colorsys.hsv_to_rgb(h, 0.85, 1.0)]


def instance_colours(inst: np.ndarray) -> np.ndarray:
    """(H, W) ids -> (H, W, 3) uint8 RGB by :func:`object_colour`, black = 0 (background)."""
    ids, at = np.unique(inst, return_inverse=True)
    lut = np.array([[0, 0, 0] if i == 0 else object_colour(int(i)) for i in ids], np.uint8)
    return lut[at.reshape(inst.shape)]


def colour_depth(depth_m: np.ndarray, far_m: float = 8.0) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB (turbo colour map), black where 0 (invalid)."""
    import cv2

    d = np.clip(depth_m / far_m, 0, 1)
    img = cv2.applyColorMap((255 * d).astype(np.uint8), cv2.COLORMAP_TURBO)[:, :, ::-1]
    img[depth_m <= 0] = 0
    return img


def overlay(rgb: np.ndarray, mask: np.ndarray, colour, alpha: float = ALPHA) -> np.ndarray:
    """rgb (H, W, 3) uint8 with ``mask`` blended toward ``colour``; pixels off the mask
    unchanged."""
    out = rgb.copy()
    c = np.asarray(colour, np.float32)
    out[mask] = np.clip((1 - alpha) * rgb[mask].astype(np.float32) + alpha * c, 0, 255).astype(
        np.uint8)
    return out


def put_text(img, s, org, scale=0.4, colour=(255, 255, 255)):
    """``s`` in ``colour`` at ``org`` (the baseline's left end, as cv2.putText), outlined in
    black one pixel around its glyphs. The outline is the text's own coverage dilated, not
    the text drawn thicker: OpenCV advances thick glyphs further, so a thick outline ran past
    the text's end as a shadow of its last letters."""
    import cv2

    (w, h), base = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x0, y0 = org[0] - 2, org[1] - h - 2
    x1, y1 = org[0] + w + 3, org[1] + base + 3
    cx0, cy0 = max(x0, 0), max(y0, 0)
    cx1, cy1 = min(x1, img.shape[1]), min(y1, img.shape[0])
    if cx0 >= cx1 or cy0 >= cy1:
        return
    cover = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.putText(cover, s, (org[0] - x0, org[1] - y0), cv2.FONT_HERSHEY_SIMPLEX, scale, 255, 1,
                cv2.LINE_AA)
    ring = cv2.dilate(cover, np.ones((3, 3), np.uint8))
    sl = (slice(cy0 - y0, cy1 - y0), slice(cx0 - x0, cx1 - x0))
    a_text = (cover[sl].astype(np.float32) / 255)[..., None]
    a_ring = (ring[sl].astype(np.float32) / 255)[..., None]
    roi = img[cy0:cy1, cx0:cx1].astype(np.float32) * (1 - a_ring)
    roi = roi * (1 - a_text) + np.asarray(colour, np.float32) * a_text
    img[cy0:cy1, cx0:cx1] = np.round(roi).astype(np.uint8)
