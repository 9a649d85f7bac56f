"""The slow reference path of the benchmark: each model and prompt computed on its own, on
full frames, and scored by decoding every mask, as the reference models were first written.

It is kept to check the fast path (:mod:`instrack.bench.engine`) against: the tests and
``benchmarks/bench.py`` run both on the same prompts and compare every prediction and score.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data import InsTrack
from ..seeds import derive_rng
from .depth import sample_depths
from .metrics import DepthAccumulator, aggregate, prompt_scores
from .prompting import reference_mask
from .trackers import BUILTIN


def predict(model: str, item, seed: int = 0, shuffle: bool = False):
    """Masks per frame (clip order) and the depth per frame, from scratch: the sensor depth
    read, the reference mask made and the model run for this prompt alone."""
    sample = item.sample
    n = sample.n_frames
    order = list(range(n))
    if shuffle:
        derive_rng(seed, sample.key, "shuffle").shuffle(order)
    depths = sample_depths(sample, seed)
    ref = item.prompt["ref_frame"]
    ref_mask = reference_mask(item, sample.rgb[ref])
    track = BUILTIN[model]().reference()
    masks = track(ref_mask, ref, n, rgbs=sample.rgb, order=order, depths=depths,
                  frames=sample.meta["frames"])
    return masks, depths


def score(dataset: Path, split: str, predictions: dict, include_reference: bool = False) -> dict:
    """{prompt id: masks} scored by decoding: the aggregate rows and the depth of the
    predictions' own depths ({prompt id: (masks, depths)})."""
    rows = []
    depth = DepthAccumulator()
    seen = set()
    for item in InsTrack(dataset, split).prompts():
        pid = item.prompt["prompt_id"]
        if pid not in predictions:
            continue
        masks, depths = predictions[pid]
        from .engine import frame_thresholds

        sc = prompt_scores(masks, item.gt_masks, item.prompt["ref_frame"], include_reference,
                           item.sample.valid, frame_thresholds(item.sample))
        if sc is not None:
            rows.append({"type": item.prompt["type"], "s_miou": sc.s_miou, "s_sr": sc.s_sr,
                         "scene": item.sample.meta["scene_id"], "absent": sc.absent,
                         "false_positives": sc.false_positives, "slivers": sc.slivers,
                         "all_miou": sc.all_miou, "all_sr": sc.all_sr,
                         "frame_iou": sc.frame_iou})
        if item.sample.key not in seen and depths is not None:
            seen.add(item.sample.key)
            from ..codecs import decode_png_map, depth_to_mm, encode_png

            for k, d in enumerate(depths):  # as written to and read back from a PNG
                mm = decode_png_map(encode_png(depth_to_mm(d)), np.uint16)
                depth.add_parts(*depth.parts_mm(mm, item.sample.depth_mm[k]))
    out = aggregate(rows)
    out["depth"] = depth.result()
    return out
