"""Promptable Instance Spatial Tracking metrics (the G2TAM paper's S-mIoU and S-SR).

Conventions, pinned down and tested (``tests/test_bench.py``):

* A frame of a prompt's sample is, for its target (the union of the prompt's objects):
  *present* when the target holds at least the frame's ``visible_min_px`` pixels (the raster
  stage's visibility threshold, recorded per frame in the shards), *absent* when it holds none,
  and a *sliver* in between (too small for anyone to segment at IoU > 0.5: neither right nor
  wrong, not scored, counted).
* The headline: per prompt, frame IoU = |P & G| / |P | G| over the valid pixels on its present
  frames; S-mIoU = their mean; S-SR = 1 if EVERY present frame's IoU > 0.5 (the paper's
  formula, the strict form of DAVIS recall). The reference (prompted) frame is not scored, as
  DAVIS and SA-V skip the prompted frame (``include_reference=True`` scores it). A prompt with
  no present frame left is not in the headline (counted). An empty prediction scores 0.
* Beside it, never folded in: absence, per group the share of absent frames where the model
  predicted a target (its false-positive rate); the all-frames figure under the earlier rule
  (every frame, the reference included, an absent target with an empty prediction scoring 1,
  SA-V's convention), labelled so, so earlier numbers compare; and the share of prompts whose
  S-mIoU > 0.5 (labelled: a looser reading of S-SR; the paper's S-SR exceeds its S-mIoU in all
  seven rows, which the strict formula rarely gives, so its S-SR is probably a per-prompt
  threshold of this kind).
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

from dataclasses import dataclass, field

import numpy as np

from ..masks import iou

frame_iou = iou  # IoU over the valid pixels, both empty = 1 (the all-frames rule's frame score)


@dataclass
class PromptScore:
    """One prompt's scores (fractions, not percent). ``s_miou`` / ``s_sr``: the headline over
    present frames (None when no present frame is scored); ``frame_iou``: {frame index: IoU}
    of those frames; ``absent`` / ``false_positives``: absent frames scored and those with a
    non-empty prediction; ``slivers``: frames ignored; ``all_miou`` / ``all_sr``: every frame
    under the earlier rule."""

    s_miou: float | None
    s_sr: float | None
    frame_iou: dict = field(default_factory=dict)
    absent: int = 0
    false_positives: int = 0
    slivers: int = 0
    all_miou: float = 0.0
    all_sr: float = 0.0


def frame_kind(k: int, target_px: int, min_px: int, ref_frame: int,
               include_reference: bool = False) -> str:
    """How frame ``k`` of a prompt's sample is scored: "reference" (not scored unless
    included), "present" (at least ``min_px`` target pixels, at least 1), "absent" (none) or
    "sliver" (in between: ignored)."""
    if k == ref_frame and not include_reference:
        return "reference"
    if target_px >= max(1, int(min_px)):
        return "present"
    return "absent" if target_px == 0 else "sliver"


def score_parts(parts: list, min_px: list, ref_frame: int,
                include_reference: bool = False) -> PromptScore | None:
    """The one definition of the conventions above. ``parts``: per frame of the sample
    ``(target area, prediction area, intersection)`` over the valid pixels; ``min_px``: per
    frame the visibility threshold. None for a sample without frames."""
    if not parts:
        return None
    all_ious, ious = [], {}
    absent = false_pos = slivers = 0
    for k, (ga, pa, inter) in enumerate(parts):
        iou_k = (1.0 if pa == 0 else 0.0) if ga == 0 else inter / (pa + ga - inter)
        all_ious.append(iou_k)
        kind = frame_kind(k, ga, min_px[k], ref_frame, include_reference)
        if kind == "present":
            ious[k] = iou_k
        elif kind == "absent":
            absent += 1
            false_pos += pa > 0
        elif kind == "sliver":
            slivers += 1
    vals = list(ious.values())
    return PromptScore(float(np.mean(vals)) if vals else None,
                       float(all(i > 0.5 for i in vals)) if vals else None, ious, absent,
                       int(false_pos), slivers, float(np.mean(all_ious)),
                       float(all(i > 0.5 for i in all_ious)))


def prompt_scores(preds: list, gts: list, ref_frame: int, include_reference: bool = False,
                  valid: list | None = None, min_px: list | None = None) -> PromptScore | None:
    """:func:`score_parts` of (H, W) bool masks: ``preds`` and ``gts`` per frame, ``valid``
    per frame the pixels that count (anonymized ones do not), ``min_px`` per frame the
    visibility threshold (default 1: any target pixel makes it present)."""
    if len(preds) != len(gts):
        raise ValueError(f"{len(preds)} predicted frames for {len(gts)} ground-truth frames")
    valid = valid if valid is not None else [None] * len(gts)
    parts = []
    for p, g, v in zip(preds, gts, valid):
        p, g = np.asarray(p, bool), np.asarray(g, bool)
        if v is not None:
            p, g = p & v, g & v
        parts.append((int(g.sum()), int(p.sum()), int((p & g).sum())))
    return score_parts(parts, min_px if min_px is not None else [1] * len(gts), ref_frame,
                       include_reference)


GROUPS = {"text": ("text",), "visual": ("point", "box"), "mask": ("mask",),
          "overall": ("text", "point", "box"), "point": ("point",), "box": ("box",)}


def _mean(xs):
    return 100 * float(np.mean(xs)) if xs else None


def aggregate(rows: list[dict]) -> dict:
    """rows: per prompt {"type", "s_miou", "s_sr", "all_miou", "all_sr", "absent",
    "false_positives", "slivers"} (fractions; s_miou None without a present frame) ->
    {group: {...}} in percent. Per group: the headline ``s_miou`` / ``s_sr`` over the prompts
    with a present frame (``n`` of them; ``unscored``: the others), ``sr_miou50`` (share of
    those prompts with S-mIoU > 0.5), ``false_positive_rate`` over the absent frames
    (``absent_frames``), ``sliver_frames``, and ``all_frames`` (the earlier rule's S-mIoU /
    S-SR over every prompt)."""
    out = {}
    for g, types in GROUPS.items():
        sel = [r for r in rows if r["type"] in types]
        head = [r for r in sel if r["s_miou"] is not None]
        absent = sum(r.get("absent", 0) for r in sel)
        fp = sum(r.get("false_positives", 0) for r in sel)
        out[g] = {"s_miou": _mean([r["s_miou"] for r in head]),
                  "s_sr": _mean([r["s_sr"] for r in head]),
                  "n": len(head), "unscored": len(sel) - len(head),
                  "sr_miou50": _mean([float(r["s_miou"] > 0.5) for r in head]),
                  "absent_frames": absent, "false_positive_rate": 100 * fp / absent
                  if absent else None,
                  "sliver_frames": sum(r.get("slivers", 0) for r in sel),
                  "present_frames": sum(len(r.get("frame_iou") or ()) for r in head),
                  "all_frames": {"s_miou": _mean([r["all_miou"] for r in sel if "all_miou" in r]),
                                 "s_sr": _mean([r["all_sr"] for r in sel if "all_sr" in r]),
                                 "n": len(sel)}}
    return out


#: the spread buckets: degrees between the reference frame's viewing direction and a frame's
SPREAD_BUCKETS = (("<30", 0.0, 30.0), ("30-90", 30.0, 90.0), (">90", 90.0, 180.1))


def spread_parts(sample, ref: int, ious: dict) -> dict:
    """One prompt's frame IoUs by spread bucket: {bucket: [sum of IoU / n, frames / n]} with n
    the prompt's scored frames, so that over prompts the parts add up to S-mIoU
    (:func:`by_spread`). A frame's bucket: the angle between its viewing direction and the
    reference frame's (from the sample's poses)."""
    from ..geometry import view_angles, view_geometry

    if not ious:
        return {}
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
        sel = [r for r in rows if r["type"] in types and r.get("spread")]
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
        sel = [r for r in rows if r["type"] in types and r["s_miou"] is not None]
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
