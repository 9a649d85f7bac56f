"""Running the benchmark: every sample of a split predicted (the models not predicted yet) and
scored, in worker processes, and the per-model summary with bootstrap intervals over scenes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data import InsTrack, manifest_sha, resolve_split
from ..errors import DataError
from .metrics import DepthAccumulator, aggregate, bootstrap_intervals, by_spread, spread_parts
from .predictions import (existing_prediction, load_prediction_rles, start_or_resume,
                          write_depths, write_prediction_rles)


# ---------------------------------------------------------------------------------------------
# predicting and scoring, sample by sample (in worker processes with --workers)
@dataclass(frozen=True)
class Job:
    """What to do with each sample: the models to run (their predictions written to and read
    back from ``dirs``), the predictions directories to score."""

    compute: tuple = ()
    """((name, model spec), ...): the models to predict with (a built-in's name or
    ``package.module:Name``, :func:`instrack.bench.trackers.tracker_class`)"""
    dirs: tuple = ()
    """((name, directory), ...): every directory scored; computed models' are written first"""
    seed: int = 0
    shuffle: bool = False
    include_reference: bool = False
    allow_missing: bool = False
    options: tuple = ()
    """((key, value), ...): the trackers' options (``checkpoint``, ``device``, ...)"""
    samples: int | None = None
    """only the split's first N samples (a smoke run; None: all)"""
    types: tuple | None = None
    """only prompts of these types (e.g. a tracker without language: point, box, mask)"""
    write_depth: bool = False
    """write the computed models' depth PNGs (scored in memory either way, with the values
    the PNGs would hold)"""


def _predict_sample(sample, job: Job, work, items, dirs) -> dict:
    from .trackers import make_tracker, predict_sample

    trackers = {m: make_tracker(spec, dict(job.options)) for m, spec in job.compute}
    preds = {m: {} for m in trackers}
    todo = []
    for it in items:
        pid = it.prompt["prompt_id"]
        missing = []
        for m in trackers:
            r = existing_prediction(dirs[m], it)  # resume: a stopped run keeps what it wrote
            if r is None:
                missing.append(m)
            else:
                preds[m][pid] = r
        if missing:
            todo.append((it, missing))
    for (it, models), out in zip(todo, predict_sample(todo, work, trackers)):
        for m in models:
            write_prediction_rles(dirs[m], it, out[m])
            preds[m][it.prompt["prompt_id"]] = out[m]
    depth = [m for m, t in trackers.items() if t.predicts_depth]
    if job.write_depth:
        encoded: dict = {}
        for m in depth:  # every reference model predicts the sensor depth: encoded once
            write_depths(dirs[m], sample, work.depths, encoded)
    return preds, depth


def _depth_parts(pred_dir: Path, sample, cache: dict) -> list:
    """Per frame with a depth prediction, its (abs rel sum, delta hits, pixels); predictions
    with the same bytes are decoded and scored once."""
    import hashlib

    from ..codecs import decode_png_map

    parts = []
    for k in range(sample.n_frames):
        p = Path(pred_dir) / "depth" / f"{sample.key}.f{k:03d}.png"
        if not p.is_file():
            continue
        data = p.read_bytes()
        key = (k, hashlib.sha256(data).digest())
        if key not in cache:
            try:
                d = decode_png_map(data, np.uint16)
            except ValueError:
                d = None
            if d is None or d.shape != sample.depth_mm[k].shape:
                raise DataError("depth prediction is unreadable, not 16-bit or of the wrong "
                                "size", path=p)
            cache[key] = DepthAccumulator.parts_mm(d, sample.depth_mm[k])
        parts.append(cache[key])
    return parts


def _computed_depth_parts(work, cache: dict) -> list:
    """The depth parts of the sensor depth the computed models predict, from memory: the
    uint16 mm values a depth PNG would hold."""
    from ..codecs import depth_to_mm

    parts = []
    for k, d in enumerate(work.depths):
        key = ("memory", k, id(d))
        if key not in cache:
            cache[key] = DepthAccumulator.parts_mm(depth_to_mm(d), work.sample.depth_mm[k])
        parts.append(cache[key])
    return parts


def process_sample(sample, job: Job) -> dict:
    """Predict (``job.compute``) what is not predicted yet, then score every directory."""
    from ..data import PromptItem
    from .depth import sample_depths, sensor_source
    from .engine import SampleWork, frame_order

    dirs = {name: Path(d) for name, d in job.dirs}
    work = SampleWork(sample, lambda: sample_depths(sample, job.seed),
                      frame_order(sample, job.seed, job.shuffle))
    items = [PromptItem(sample, p) for p in sample.meta["prompts"]
             if job.types is None or p["type"] in job.types]
    preds, depth_models = _predict_sample(sample, job, work, items, dirs)
    results, depth_cache = {}, {}
    for name, d in dirs.items():
        results[name] = _score_directory(d, preds.get(name), items, work, job)
        if name in depth_models:
            results[name]["depth"] = _computed_depth_parts(work, depth_cache)
        elif name not in preds:
            results[name]["depth"] = _depth_parts(d, sample, depth_cache)
    return {"key": sample.key, "prompts": len(items), "results": results,
            "sensor": sensor_source(sample)}


def _score_directory(d: Path, preds: dict | None, items: list, work, job: Job) -> dict:
    """One directory's rows for one sample (``preds``: the RLEs computed in this run, else
    they are read from ``d``), the prompts it has no prediction for, the one-frame clips."""
    from .engine import score_rles

    rows, missing, skipped = [], [], 0
    scene = work.sample.meta["scene_id"]
    for it in items:
        pid = it.prompt["prompt_id"]
        r = preds[pid] if preds is not None else load_prediction_rles(d, it)
        if r is None:
            if not job.allow_missing:
                raise DataError(f"no prediction for prompt {pid} (--allow-missing scores "
                                "it 0)", path=d / "masks")
            missing.append(pid)
            rows.append({"type": it.prompt["type"], "s_miou": 0.0, "s_sr": 0.0, "scene": scene,
                         "prompt_id": pid, "sample": work.sample.key, "frame_iou": None,
                         "all_miou": 0.0, "all_sr": 0.0})
            continue
        sc = score_rles(r, work, it.prompt, job.include_reference)
        if sc is None:
            skipped += 1
            continue
        rows.append({"ref_iou": reference_iou(r, work, it.prompt), "type": it.prompt["type"],
                     "s_miou": sc.s_miou, "s_sr": sc.s_sr, "scene": scene, "prompt_id": pid,
                     "sample": work.sample.key,
                     "frame_iou": {str(k): v for k, v in sc.frame_iou.items()},
                     "absent": sc.absent, "false_positives": sc.false_positives,
                     "slivers": sc.slivers, "all_miou": sc.all_miou, "all_sr": sc.all_sr,
                     "spread": spread_parts(work.sample, it.prompt["ref_frame"], sc.frame_iou)})
    return {"rows": rows, "missing": missing, "skipped": skipped, "depth": []}


def reference_iou(preds: list, work, prompt: dict) -> float | None:
    """The IoU of a prediction's reference-frame mask with the ground truth there (over the
    valid pixels): how well the model turned the prompt into the object. None when the
    target has no pixel there."""
    from ..masks import rle_area, rle_intersect

    k = int(prompt["ref_frame"])
    g, ga = work.truth(k, prompt["object_ids"])
    if not ga:
        return None
    p = preds[k]
    v = work.valid_rle(k)
    if v is not None:
        p = rle_intersect(p, v)
    pa = rle_area(p)
    inter = rle_area(rle_intersect(p, g)) if pa else 0
    return inter / (pa + ga - inter)


def reference_ious(rows: list) -> dict:
    """Per prompt type, the mean reference-frame IoU (percent) and its prompt count."""
    out = {}
    for t in ("text", "point", "box", "mask"):
        v = [r["ref_iou"] for r in rows if r["type"] == t and r.get("ref_iou") is not None]
        out[t] = {"iou": 100 * float(np.mean(v)) if v else None, "n": len(v)}
    return out


def run_samples(dataset: Path, split: str, job: Job, workers: int = 1, progress=None) -> list:
    """:func:`process_sample` over the split's samples, in ``workers`` processes; the results
    in sample order (so any worker count gives the same scores)."""
    from functools import partial

    from ..executors import pool_map

    import itertools

    samples = itertools.islice(InsTrack(dataset, split).samples(), job.samples)
    done = {}
    for i, result in pool_map(partial(process_sample, job=job), samples, workers):
        done[i] = result
        if progress:
            progress(result["prompts"])
    return [done[i] for i in sorted(done)]


def summarize(results: list, name: str, split: str, include_reference: bool) -> dict:
    """The table row of one predictions directory: groups, prompt types, 95% bootstrap
    intervals over scenes, depth."""
    rows = [r for res in results for r in res["results"][name]["rows"]]
    depth = DepthAccumulator()
    for res in results:
        for part in res["results"][name]["depth"]:
            depth.add_parts(*part)
    out = aggregate(rows)
    out["intervals"] = bootstrap_intervals(rows)
    out["by_spread"] = by_spread(rows)
    out["reference_iou"] = reference_ious(rows)
    out["depth"] = depth.result()
    out["missing"] = sum(len(res["results"][name]["missing"]) for res in results)
    out["unscored_empty_samples"] = sum(res["results"][name]["skipped"] for res in results)
    out["scenes"] = len({r["scene"] for r in rows})
    from collections import Counter

    sources = Counter(res["sensor"] for res in results)  # samples by where their depth came from
    out["sensor_depth"] = dict(sorted(sources.items()))
    out["split"] = split
    out["include_reference"] = include_reference
    return out


def score(dataset: Path, split: str, pred_dir: Path, include_reference: bool = False,
          allow_missing: bool = False, workers: int = 1, *, samples: int | None = None,
          types: tuple | None = None, per_prompt: Path | None = None) -> dict:
    """Score a predictions directory on a split (its first ``samples`` only, when given);
    returns the aggregate table row. ``per_prompt``: also write every prompt's scores there
    (:func:`prompt_rows`)."""
    split = resolve_split(dataset, split)
    job = Job(dirs=(("pred", str(pred_dir)),), include_reference=include_reference,
              allow_missing=allow_missing, samples=samples,
              types=tuple(types) if types else None)
    results = run_samples(dataset, split, job, workers)
    row = summarize(results, "pred", split, include_reference)
    if samples is not None:
        row["first_samples"] = samples
    if per_prompt is not None:
        from ..units import write_atomic

        doc = {"split": split, "predictions": str(pred_dir), "prompts": prompt_rows(results)}
        write_atomic(Path(per_prompt), (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode())
    return row


def prompt_rows(results: list, name: str = "pred") -> list[dict]:
    """Every scored prompt of one directory: prompt_id, sample, type, s_miou and s_sr in
    [0, 1], frame_iou {frame index: IoU} (None for a prompt without a prediction), in sample
    order: the numbers the summary is made of."""
    keep = ("prompt_id", "sample", "type", "s_miou", "s_sr", "frame_iou", "absent",
            "false_positives", "slivers", "all_miou", "all_sr")
    return [{k: r.get(k) for k in keep} for res in results for r in res["results"][name]["rows"]]


def run_models(pred_dirs: dict, dataset: Path, split: str, *, shuffle: bool = False,
               seed: int = 0, workers: int = 1, include_reference: bool = False, progress=None,
               checkpoint=None, write_depth: bool = False, specs: dict | None = None,
               options: dict | None = None, samples: int | None = None,
               types: tuple | None = None) -> dict:
    """Run the models ``{name: predictions directory}`` (resuming a stopped run with the same
    settings) and score them: {name: table row}. ``specs``: {name: model spec} where a name
    is not itself the spec (``package.module:Name`` trackers); ``options``: the trackers'
    options (``checkpoint`` may be given on its own). Everything is read from the dataset
    directory: the sensor depth is the shards' own."""
    from .trackers import make_tracker

    split = resolve_split(dataset, split)
    specs = {m: (specs or {}).get(m, m) for m in pred_dirs}
    options = {**(options or {}), **({"checkpoint": str(checkpoint)} if checkpoint else {})}
    manifest = manifest_sha(dataset, split)
    records = {}
    for m, d in pred_dirs.items():
        t = make_tracker(specs[m], options)  # a tracker that cannot be made stops here
        t.check_split(dataset, split)  # a trained model on its own training scenes stops here
        record = t.run_record()
        records[m] = dict(record)
        start_or_resume(d, {"model": m if specs[m] == m else specs[m],
                            "model_version": t.version, "split": split, "seed": seed,
                            "shuffle": shuffle, "manifest_sha256": manifest,
                            "checkpoint_sha256": record.pop("checkpoint_sha256", None),
                            **record})
    job = Job(compute=tuple(specs.items()),
              dirs=tuple((m, str(d)) for m, d in pred_dirs.items()), seed=seed,
              shuffle=shuffle, include_reference=include_reference,
              options=tuple(sorted(options.items())), write_depth=write_depth,
              samples=samples, types=tuple(types) if types else None)
    results = run_samples(dataset, split, job, workers, progress)
    out = {m: summarize(results, m, split, include_reference) for m in pred_dirs}
    for m, rec in records.items():
        if rec:
            out[m]["model_record"] = rec  # the checkpoint and what it was trained on
    if samples is not None:
        for row in out.values():
            row["first_samples"] = samples  # a subset: said in the results and the report
    return out
