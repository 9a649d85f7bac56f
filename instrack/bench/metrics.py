"""Promptable Instance Spatial Tracking metrics (the G2TAM paper's S-mIoU and S-SR).

Conventions, pinned down and tested:

* Per prompt over the clip's N frames: frame IoU = |P & G| / |P | G|; a frame where the target
  is absent (G empty) scores 1 if the prediction is empty too, else 0 (SA-V's convention).
* S-mIoU = mean of the frame IoUs; S-SR = 1 if EVERY frame's IoU > 0.5, else 0 (the strict
  form of DAVIS recall).
* The reference (prompted) frame counts, as the paper's formula covers all N views;
  ``exclude_reference=True`` drops it (the semi-supervised protocol). A one-frame clip with the
  reference excluded has no frame to score and is left out, counted.
* Aggregates, each with its prompt count: Text (text prompts), Visual (point and box), Mask
  (mask prompts, reported on its own), Overall (mean over all text, point and box prompts),
  and Point and Box alone. Means are over prompts (every prompt weighs the same, so groups are
  weighted by prompt count as the paper's are), reported in percent, each with a 95%
  bootstrap interval over scenes (:func:`bootstrap_intervals`).
* Depth: per frame, the prediction is scaled by median(gt) / median(pred) over valid pixels
  (gt > 0 and pred > 0); Abs Rel = mean |s*pred - gt| / gt and delta < 1.03 = share of pixels
  with max(s*pred/gt, gt/(s*pred)) < 1.03, both averaged over all valid pixels of the split.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..masks import iou

frame_iou = iou  # the per-frame score: IoU over the valid pixels, both empty = 1


def prompt_scores(preds: list, gts: list, ref_frame: int, exclude_reference: bool = False,
                  valid: list | None = None):
    """(S-mIoU in [0, 1], S-SR in {0, 1}, frame IoUs) for one prompt, or None when no frame
    is left to score. ``valid``: per frame, the pixels that count (anonymized ones do not)."""
    if len(preds) != len(gts):
        raise ValueError(f"{len(preds)} predicted frames for {len(gts)} ground-truth frames")
    valid = valid if valid is not None else [None] * len(gts)
    ious = [frame_iou(p, g, v) for k, (p, g, v) in enumerate(zip(preds, gts, valid))
            if not (exclude_reference and k == ref_frame)]
    if not ious:
        return None
    return float(np.mean(ious)), float(all(i > 0.5 for i in ious)), ious


GROUPS = {"text": ("text",), "visual": ("point", "box"), "mask": ("mask",),
          "overall": ("text", "point", "box"), "point": ("point",), "box": ("box",)}


def aggregate(rows: list[dict]) -> dict:
    """rows: {"type", "s_miou", "s_sr"} per prompt -> {group: {s_miou, s_sr, n}} in percent.
    Groups: the paper's Text / Visual / Overall (means over their prompts, so weighted by
    prompt count as the paper's are), Mask, and each prompt type alone."""
    out = {}
    for g, types in GROUPS.items():
        sel = [r for r in rows if r["type"] in types]
        out[g] = {"s_miou": 100 * float(np.mean([r["s_miou"] for r in sel])) if sel else None,
                  "s_sr": 100 * float(np.mean([r["s_sr"] for r in sel])) if sel else None,
                  "n": len(sel)}
    return out


#: the spread buckets: degrees between the reference frame's viewing direction and a frame's
SPREAD_BUCKETS = (("<30", 0.0, 30.0), ("30-90", 30.0, 90.0), (">90", 90.0, 180.1))


def spread_parts(sample, ref: int, ious: dict) -> dict:
    """One prompt's frame IoUs by spread bucket: {bucket: [sum of IoU / n, frames / n]} with n
    the prompt's scored frames, so that over prompts the parts add up to S-mIoU
    (:func:`by_spread`). A frame's bucket: the angle between its viewing direction and the
    reference frame's (from the sample's poses)."""
    from ..geometry import view_angles, view_geometry

    frames = sample.meta["frames"]
    d, _ = view_geometry([frames[k] for k in ious])
    angle = view_angles(d, view_geometry([frames[ref]])[0][0])
    n = len(ious)
    out = {}
    for name, lo, hi in SPREAD_BUCKETS:
        sel = [iou for iou, a in zip(ious.values(), angle) if lo <= a < hi]
        if sel:
            out[name] = [float(np.sum(sel)) / n, len(sel) / n]
    return out


def by_spread(rows: list[dict]) -> dict:
    """Per group and spread bucket: S-mIoU over the bucket's frames (each prompt's frames
    weighted 1 / its frame count, as S-mIoU weights them) in percent, and the bucket's share of
    the group's weight. For each group the shares add up to 1 and sum(share * S-mIoU) is the
    group's S-mIoU."""
    out = {}
    for g, types in GROUPS.items():
        sel = [r for r in rows if r["type"] in types and "spread" in r]
        if not sel:
            continue
        out[g] = {}
        for name, _, _ in SPREAD_BUCKETS:
            num = sum(r["spread"].get(name, (0.0, 0.0))[0] for r in sel)
            w = sum(r["spread"].get(name, (0.0, 0.0))[1] for r in sel)
            out[g][name] = {"s_miou": 100 * num / w if w else None, "share": w / len(sel)}
    return out


def bootstrap_intervals(rows: list[dict], n_boot: int = 1000, seed: int = 0) -> dict:
    """95% percentile bootstrap intervals over scenes: {group: {"s_miou": [lo, hi], "s_sr":
    [lo, hi], "scenes": n}} in percent. Each replicate draws the scenes with replacement and
    pools their prompts (a scene drawn twice counts twice). One scene gives a zero-width
    interval: there is nothing to resample."""
    rng = np.random.default_rng(seed)
    scenes = sorted({r["scene"] for r in rows})
    out = {}
    for g, types in GROUPS.items():
        sel = [r for r in rows if r["type"] in types]
        if not sel:
            out[g] = None
            continue
        idx = {s: i for i, s in enumerate(scenes)}
        n = np.zeros(len(scenes))
        sums = np.zeros((2, len(scenes)))
        for r in sel:
            i = idx[r["scene"]]
            n[i] += 1
            sums[0, i] += r["s_miou"]
            sums[1, i] += r["s_sr"]
        draws = rng.integers(0, len(scenes), size=(n_boot, len(scenes)))
        counts = np.stack([np.bincount(d, minlength=len(scenes)) for d in draws])
        tot = counts @ n
        ok = tot > 0
        est = (counts @ sums.T)[ok] / tot[ok, None]
        lo, hi = np.percentile(100 * est, [2.5, 97.5], axis=0)
        out[g] = {"s_miou": [float(lo[0]), float(hi[0])], "s_sr": [float(lo[1]), float(hi[1])],
                  "scenes": len({r["scene"] for r in sel})}
    return out


def _median_u16(v: np.ndarray) -> float:
    """np.median of unsigned integers, from their histogram."""
    c = np.cumsum(np.bincount(v))
    n = int(c[-1])
    lo = int(np.searchsorted(c, (n - 1) // 2, side="right"))
    hi = int(np.searchsorted(c, n // 2, side="right"))
    return (lo + hi) / 2


@dataclass
class DepthAccumulator:
    """Pixel-weighted Abs Rel and delta < 1.03 after per-frame median scaling."""

    abs_rel_sum: float = 0.0
    delta_hits: int = 0
    pixels: int = 0
    threshold: float = 1.03

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        self.add_parts(*self.parts(pred, gt, self.threshold))

    @staticmethod
    def parts(pred: np.ndarray, gt: np.ndarray, threshold: float = 1.03) -> tuple:
        """One frame's (abs rel sum, delta hits, valid pixels)."""
        valid = (gt > 0) & (pred > 0) & np.isfinite(pred)
        n = int(np.count_nonzero(valid))
        if not n:
            return 0.0, 0, 0
        g = gt[valid].astype(np.float64)
        p = pred[valid].astype(np.float64)
        p *= np.median(g) / np.median(p)
        r = p / g  # |s p - g| / g = |r - 1|
        hits = int(np.count_nonzero(np.maximum(r, 1 / r) < threshold))
        r -= 1
        return float(np.abs(r, out=r).sum()), hits, n

    @staticmethod
    def parts_mm(pred_mm: np.ndarray, gt_mm: np.ndarray, threshold: float = 1.03) -> tuple:
        """:meth:`parts` of uint16 millimetre images (the on-disk form), faster: exact
        medians from histograms, the ratio in float32 (summed in float64)."""
        valid = (gt_mm > 0) & (pred_mm > 0)
        n = int(np.count_nonzero(valid))
        if not n:
            return 0.0, 0, 0
        g, q = gt_mm[valid], pred_mm[valid]
        r = q.astype(np.float32)
        r *= np.float32(_median_u16(g) / _median_u16(q))
        r /= g
        hits = int(np.count_nonzero((r < threshold) & (r > 1 / threshold)))
        r -= 1
        return float(np.abs(r, out=r).sum(dtype=np.float64)), hits, n

    def add_parts(self, abs_rel_sum: float, hits: int, pixels: int) -> None:
        self.abs_rel_sum += abs_rel_sum
        self.delta_hits += hits
        self.pixels += pixels

    def result(self) -> dict:
        if not self.pixels:
            return {"abs_rel": None, "delta_1_03": None, "pixels": 0}
        return {"abs_rel": 100 * self.abs_rel_sum / self.pixels,
                "delta_1_03": 100 * self.delta_hits / self.pixels, "pixels": self.pixels}
