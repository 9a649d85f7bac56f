"""The sensor depth the reference models see.

The shards' own (``fNNN.lidar.png``: the iPhone LiDAR at 256x192, upsampled bilinearly over its
valid samples), read from nothing but the dataset directory. Synthetic LiDAR is nearly exact, so
the pack step adds a real sensor's faults to it (:func:`instrack.lidar.lidar_faults`:
distance-dependent noise, holes on dark and thin surfaces, a small depth-to-RGB pose jitter;
``[shards] lidar_faults``) and geometry alone is no oracle. A stream without sensor depth (DSLR)
gets a stand-in, reported as ``simulated`` in the results: the rendered depth block-averaged to
2/15 of the image size with 1% multiplicative noise (seeded per frame), no faults. The depth
each reference model predicts is that upsampled sensor depth.
"""

from __future__ import annotations

import numpy as np

from ..seeds import derive_rng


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
    return upsample_depth(low, w, h)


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


def upsample_depth(d: np.ndarray, w: int, h: int) -> np.ndarray:
    import cv2

    valid = (d > 0).astype(np.float32)
    up = cv2.resize(d, (w, h), interpolation=cv2.INTER_LINEAR)
    cv = cv2.resize(valid, (w, h), interpolation=cv2.INTER_LINEAR)
    keep = cv > 0.99
    np.divide(up, cv, out=up, where=keep)  # bilinear over the valid samples only
    up[~keep] = 0
    return up


def sample_depths(sample, seed: int = 0) -> list:
    """The sensor depth of every frame of a sample (shared by all of its prompts)."""
    return [sensor_depth(sample, k, seed) for k in range(sample.n_frames)]
