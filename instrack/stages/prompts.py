"""Stage 3: samples (clips) and visual prompts (mask, 5 points + centre point, box) per object.

* A *clip* is up to ``clip_frames`` consecutive kept frames (the raster stage's order, which
  is source order); clips start every ``clip_stride`` frames (overlapping when the stride is
  shorter), and the last clip ends on the last kept frame.
* An object is *visible* in a frame with at least ``min_visible_share`` of the image's pixels;
  *candidates* are visible in at least ``min_frames`` kept frames. Up to ``max_objects`` are
  chosen at random with the scene's seed (labels in ``exclude_labels`` never).
* A chosen object gets prompts in each clip where it is visible in at least
  ``min(min_frames, clip length)`` frames: a reference frame drawn among those, its mask there
  (mask prompt, COCO RLE), ``n_points`` distinct pixels drawn uniformly inside the mask eroded
  by ``erosion_px`` (point prompt; the un-eroded mask when erosion leaves too few pixels,
  flagged ``erosion_fallback``) plus the distance-transform centre, and the tight inclusive xyxy
  box (box prompt; it spans every part of a split mask). A reference mask with fewer than
  ``min_mask_px`` pixels skips the (object, clip), counted.
* Every draw is seeded by (seed, scene, object, clip): one scene's inputs change no other
  scene's prompts, and one object's clip changes no other clip.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import masks
from ..errors import DataError

PROMPTS_FILE = "prompts.json"


@dataclass(frozen=True)
class PromptsConfig:
    """Clip and visual prompt settings."""

    clip_frames: int = 24
    """kept frames per clip"""
    clip_stride: int = 24
    """kept frames between clip starts (< clip_frames: clips overlap)"""
    min_visible_share: float = 0.001
    """an object is visible in a frame with at least this share of the image's pixels"""
    min_frames: int = 5
    """frames an object must be visible in (scene-wide to be a candidate; per clip, capped at
    the clip's length, to be prompted there)"""
    max_objects: int = 20
    """objects chosen per scene"""
    exclude_labels: tuple = ()
    """labels never chosen (exact match, case-insensitive)"""
    n_points: int = 5
    """clicks per point prompt"""
    erosion_px: int = 2
    """erosion before drawing the clicks (keeps them off the mask's edge)"""
    min_mask_px: int = 5
    """reference masks smaller than this skip the (object, clip)"""


def make_clips(n_frames: int, clip_frames: int, stride: int) -> list[tuple[int, int]]:
    """[start, end) frame ranges covering all n frames."""
    if n_frames <= 0:
        return []
    if n_frames <= clip_frames:
        return [(0, n_frames)]
    starts = list(range(0, n_frames - clip_frames + 1, max(1, stride)))
    if starts[-1] + clip_frames < n_frames:
        starts.append(n_frames - clip_frames)
    return [(s, s + clip_frames) for s in starts]


def visible_frames(frames_doc: dict, cfg: PromptsConfig) -> dict[int, list[int]]:
    """object id -> sorted indices of the frames where it is visible."""
    out: dict[int, list[int]] = {}
    for k, fr in enumerate(frames_doc["frames"]):
        cam = fr["camera"]
        thr = cfg.min_visible_share * cam["width"] * cam["height"]
        for v in fr["visibility"]:
            if v["pixels"] >= max(1.0, thr):
                out.setdefault(int(v["object_id"]), []).append(k)
    return out


def choose_objects(frames_doc: dict, cfg: PromptsConfig, rng: np.random.Generator):
    """(candidates, chosen): object ids visible in >= min_frames frames, and up to
    max_objects of them drawn at random (both sorted)."""
    labels = {o["object_id"]: o["label"] for o in frames_doc["objects"]}
    excluded = {x.lower() for x in cfg.exclude_labels}
    vis = visible_frames(frames_doc, cfg)
    cands = sorted(oid for oid, fr in vis.items()
                   if len(fr) >= cfg.min_frames and labels.get(oid, "").lower() not in excluded)
    if len(cands) <= cfg.max_objects:
        return cands, cands
    pick = rng.choice(len(cands), size=cfg.max_objects, replace=False)
    return cands, sorted(cands[i] for i in pick)


def visual_prompt(mask: np.ndarray, cfg: PromptsConfig, rng: np.random.Generator,
                  valid: np.ndarray | None = None) -> dict:
    """Points, centre, box, RLE and flags for one reference mask (>= min_mask_px pixels).

    valid: (H, W) bool usable pixels; clicks and the centre point never fall on an invalid
    (anonymized) pixel. The caller makes sure ``mask & valid`` has ``n_points`` pixels."""
    clickable = mask if valid is None else mask & valid
    eroded = masks.erode(mask, cfg.erosion_px) & clickable
    fallback = int(np.count_nonzero(eroded)) < cfg.n_points
    source = clickable if fallback else eroded
    h, w = mask.shape
    box = masks.tight_box(mask)
    return {
        "points": masks.sample_points(source, cfg.n_points, rng),
        "centre_point": masks.centre_point(clickable),
        "box": box,
        "mask": masks.encode_rle(mask),
        "area_px": int(np.count_nonzero(mask)),
        "erosion_fallback": bool(fallback),
        "touches_border": bool(box[0] == 0 or box[1] == 0 or box[2] == w - 1 or box[3] == h - 1),
        "components": masks.components(mask),
    }


def build_prompts(scene_id: str, frames_doc: dict, load_instance, cfg: PromptsConfig,
                  rng_for, load_valid=None) -> dict:
    """The stage's pure core. ``load_instance(frame_index) -> (H, W) uint16``;
    ``rng_for(*keys) -> Generator`` (seeded by scene, object, clip); ``load_valid(frame_index)
    -> (H, W) bool`` usable pixels (None: all)."""
    frames = frames_doc["frames"]
    clips = make_clips(len(frames), cfg.clip_frames, cfg.clip_stride)
    cands, chosen = choose_objects(frames_doc, cfg, rng_for("choose-objects"))
    vis = visible_frames(frames_doc, cfg)
    labels = {o["object_id"]: o["label"] for o in frames_doc["objects"]}
    prompts, counts = [], {"too_small": 0, "erosion_fallback": 0, "pairs": 0}
    cache: dict[int, np.ndarray] = {}
    for c, (a, b) in enumerate(clips):
        need = min(cfg.min_frames, b - a)
        for oid in chosen:
            fr = [k for k in vis.get(oid, []) if a <= k < b]
            if len(fr) < need:
                continue
            rng = rng_for("object", oid, "clip", c)
            ref = int(fr[int(rng.integers(len(fr)))])
            if ref not in cache:
                cache = {ref: (load_instance(ref), load_valid(ref) if load_valid else None)}
            inst, valid = cache[ref]
            mask = inst == oid
            usable = mask if valid is None else mask & valid
            if np.count_nonzero(mask) < cfg.min_mask_px or \
                    np.count_nonzero(usable) < cfg.n_points:
                counts["too_small"] += 1
                continue
            vp = visual_prompt(mask, cfg, rng, valid)
            counts["pairs"] += 1
            counts["erosion_fallback"] += vp["erosion_fallback"]
            base = {"clip": c, "object_ids": [oid], "ref_frame": ref - a,
                    "ref_frame_id": frames[ref]["frame_id"], "label": labels.get(oid, ""),
                    "touches_border": vp["touches_border"], "components": vp["components"],
                    "area_px": vp["area_px"]}
            pid = f"{scene_id}_{c:04d}_o{oid}"
            prompts.append(dict(base, prompt_id=f"{pid}_point", type="point",
                                points=vp["points"], centre_point=vp["centre_point"],
                                erosion_fallback=vp["erosion_fallback"]))
            prompts.append(dict(base, prompt_id=f"{pid}_box", type="box", box=vp["box"]))
            prompts.append(dict(base, prompt_id=f"{pid}_mask", type="mask", mask=vp["mask"]))
    clip_docs = []
    for c, (a, b) in enumerate(clips):
        objs = {}
        for k in range(a, b):
            for v in frames[k]["visibility"]:
                objs.setdefault(int(v["object_id"]), [0] * (b - a))[k - a] = int(v["pixels"])
        clip_docs.append({"clip": c, "frame_ids": [frames[k]["frame_id"] for k in range(a, b)],
                          "objects": {str(o): px for o, px in sorted(objs.items())}})
    n_type = {t: sum(p["type"] == t for p in prompts) for t in ("point", "box", "mask")}
    stats = {"kept_frames": len(frames), "clips": len(clips), "candidates": len(cands),
             "chosen": len(chosen),
             "prompted_objects": len({p["object_ids"][0] for p in prompts}),
             "point_prompts": n_type["point"], "box_prompts": n_type["box"],
             "mask_prompts": n_type["mask"], "skipped_too_small": counts["too_small"],
             "erosion_fallbacks": counts["erosion_fallback"]}
    return {"scene_id": scene_id, "config": {"clip_frames": cfg.clip_frames,
                                             "clip_stride": cfg.clip_stride},
            "candidates": cands, "chosen": chosen, "clips": clip_docs, "prompts": prompts,
            "stats": stats}


# ---------------------------------------------------------------------------------------------
# the unit
def inputs(ctx) -> dict:
    return {}


def run(ctx, out_dir: Path) -> dict:
    from .raster import read_frames_doc, read_png16

    raster_dir = ctx.upstream("raster")
    doc = read_frames_doc(raster_dir)

    def load_instance(k: int) -> np.ndarray:
        fid = doc["frames"][k]["frame_id"]
        p = raster_dir / "maps" / f"{fid}.inst.png"
        img = read_png16(p)
        if img.dtype != np.uint16 or img.ndim != 2:
            raise DataError(f"instance map is {img.dtype} {img.shape}, expected 2-D uint16",
                            scene=ctx.scene_id, path=p)
        return img

    def load_valid(k: int) -> np.ndarray:
        p = raster_dir / "maps" / f"{doc['frames'][k]['frame_id']}.valid.png"
        return read_png16(p) >= 128

    rec = build_prompts(ctx.scene_id, doc, load_instance, ctx.config, ctx.rng, load_valid)
    (out_dir / PROMPTS_FILE).write_text(json.dumps(rec, sort_keys=True) + "\n")
    return rec["stats"]


def read_prompts(unit_dir: Path) -> dict:
    return json.loads((Path(unit_dir) / PROMPTS_FILE).read_text())
