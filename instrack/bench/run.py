"""Predictions on disk, scoring them, running the reference models, and the report.

Predictions directory (``schemas/prediction.schema.json``)::

    DIR/masks/<prompt_id>.json   {"prompt_id", "sample", "masks": [COCO RLE per clip frame]}
    DIR/depth/<key>.fNNN.png     optional predicted depth, uint16 millimetres, 0 = none

Any model run elsewhere (SAM 2, G2TAM) is scored by writing this layout and calling
``instrack bench score``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data import InsTrack, manifest_sha, resolve_split
from ..errors import DataError
from ..masks import decode_rle
from ..units import write_atomic
from .metrics import DepthAccumulator, aggregate, bootstrap_intervals

log = logging.getLogger(__name__)

#: the G2TAM paper's Table 1 (S-mIoU / S-SR, %) and depth (Abs Rel %, delta < 1.03 %),
#: measured on real ScanNet++, for reference beside ours
PAPER_ROWS = {
    "SAM2 (paper)": {"visual": (47.6, 53.1)},
    "Cutie-base (paper)": {"visual": (42.7, 51.9)},
    "ReferDINO (paper)": {"text": (41.7, 48.2)},
    "ReferFormer (paper)": {"text": (37.6, 43.7)},
    "Pi3 (paper)": {"depth": (2.54, 86.72)},
    "G2TAM (paper)": {"overall": (74.3, 80.1), "depth": (2.51, 86.91)},
}


def write_prediction_rles(pred_dir: Path, item, rles: list) -> None:
    pred_dir = Path(pred_dir)
    (pred_dir / "masks").mkdir(parents=True, exist_ok=True)
    doc = {"prompt_id": item.prompt["prompt_id"], "sample": item.sample.key, "masks": rles}
    _write_atomic(pred_dir / "masks" / f"{item.prompt['prompt_id']}.json",
                  json.dumps(doc, sort_keys=True).encode())


def depth_png(depth: np.ndarray) -> bytes:
    """A predicted depth as written: uint16 mm PNG (the maps' codec)."""
    from ..codecs import depth_to_mm, encode_png

    return encode_png(depth_to_mm(depth), 1)


def write_depths(pred_dir: Path, sample, depths, encoded: dict | None = None) -> None:
    """The sample's predicted depth per frame (uint16 mm PNG), unless already written.
    ``encoded``: {id(depth array): bytes} shared by the models that predict the same depth."""
    (Path(pred_dir) / "depth").mkdir(parents=True, exist_ok=True)
    encoded = {} if encoded is None else encoded
    for k, d in enumerate(depths):
        p = Path(pred_dir) / "depth" / f"{sample.key}.f{k:03d}.png"
        if not p.exists():
            if id(d) not in encoded:
                encoded[id(d)] = depth_png(d)
            _write_atomic(p, encoded[id(d)])


_write_atomic = write_atomic  # a killed run never leaves a half-written prediction


def load_prediction_rles(pred_dir: Path, item) -> list | None:
    """The predicted masks of one prompt as checked COCO RLEs (not decoded), or None when the
    file is missing.

    Malformed files, wrong frame counts, wrong sizes and bad RLE raise DataError naming the
    file."""
    from jsonschema import ValidationError

    from ..masks import check_rle_counts
    from ..schemas import validate

    pid = item.prompt["prompt_id"]
    p = Path(pred_dir) / "masks" / f"{pid}.json"
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_bytes().decode("utf-8"))
        validate("prediction", doc)
    except UnicodeDecodeError as exc:
        raise DataError(f"prediction is not UTF-8 text ({exc.reason} at byte {exc.start})",
                        path=p)
    except (json.JSONDecodeError, ValidationError) as exc:
        raise DataError(f"prediction is malformed ({getattr(exc, 'message', exc)})", path=p)
    if doc["prompt_id"] != pid:
        raise DataError(f"prediction names prompt {doc['prompt_id']!r}", path=p)
    n = item.sample.n_frames
    if len(doc["masks"]) != n:
        raise DataError(f"{len(doc['masks'])} masks for a clip of {n} frames", path=p)
    for k, (rle, fr) in enumerate(zip(doc["masks"], item.sample.meta["frames"])):
        w, h = fr["camera"]["width"], fr["camera"]["height"]
        if list(rle["size"]) != [h, w]:
            raise DataError(f"frame {k}: mask is {rle['size'][1]}x{rle['size'][0]}, the frame "
                            f"is {w}x{h}", path=p)
        counts = rle["counts"]
        if isinstance(counts, list):
            rle = doc["masks"][k] = _compressed(rle)
            counts = rle["counts"]
        try:
            check_rle_counts(counts.encode("utf-8"), rle["size"])
        except ValueError as exc:
            raise DataError(f"frame {k}: malformed RLE ({exc})", path=p)
    return doc["masks"]


def _compressed(rle: dict) -> dict:
    from ..masks import compress_counts

    h, w = rle["size"]
    return compress_counts(rle["counts"], h, w)


def load_prediction(pred_dir: Path, item) -> list | None:
    """The predicted masks of one prompt ((H, W) bool per frame), or None when missing."""
    rles = load_prediction_rles(pred_dir, item)
    return None if rles is None else [decode_rle(r) for r in rles]


# ---------------------------------------------------------------------------------------------
# predicting and scoring, sample by sample (in worker processes with --workers)
@dataclass(frozen=True)
class Job:
    """What to do with each sample: the models to run (their predictions written to and read
    back from ``dirs``), the predictions directories to score."""

    compute: tuple = ()
    dirs: tuple = ()
    """((name, directory), ...): every directory scored; computed models' are written first"""
    seed: int = 0
    shuffle: bool = False
    exclude_reference: bool = False
    allow_missing: bool = False
    checkpoint: str | None = None
    """the learned model's checkpoint"""
    write_depth: bool = False
    """write the computed models' depth PNGs (scored in memory either way, with the values
    the PNGs would hold)"""


def _existing(pred_dir, item):
    try:
        return load_prediction_rles(pred_dir, item)
    except DataError:  # half-written by a stopped run, or foreign: computed again
        return None


def _predict_sample(sample, job: Job, work, items, dirs) -> dict:
    from .engine import predict_sample

    preds = {m: {} for m in job.compute}
    todo = []
    for it in items:
        pid = it.prompt["prompt_id"]
        missing = []
        for m in job.compute:
            r = _existing(dirs[m], it)  # resume: a stopped run keeps what it wrote
            if r is None:
                missing.append(m)
            else:
                preds[m][pid] = r
        if missing:
            todo.append((it, missing))
    for (it, models), out in zip(todo, predict_sample(todo, work)):
        for m in models:
            write_prediction_rles(dirs[m], it, out[m])
            preds[m][it.prompt["prompt_id"]] = out[m]
    if job.write_depth:
        encoded: dict = {}
        for m in job.compute:  # every reference model predicts the sensor depth: encoded once
            write_depths(dirs[m], sample, work.depths, encoded)
    return preds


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
    from .engine import SampleWork, frame_order, score_rles
    from .models import sample_depths, sensor_source

    dirs = {name: Path(d) for name, d in job.dirs}
    work = SampleWork(sample, lambda: sample_depths(sample, job.seed),
                      frame_order(sample, job.seed, job.shuffle))
    work.checkpoint = job.checkpoint
    items = [PromptItem(sample, p) for p in sample.meta["prompts"]]
    preds = _predict_sample(sample, job, work, items, dirs)
    results, depth_cache = {}, {}
    for name, d in dirs.items():
        rows, missing, skipped = [], [], 0
        for it in items:
            pid = it.prompt["prompt_id"]
            r = preds[name][pid] if name in preds else load_prediction_rles(d, it)
            if r is None:
                if not job.allow_missing:
                    raise DataError(f"no prediction for prompt {pid} (--allow-missing scores "
                                    "it 0)", path=d / "masks")
                missing.append(pid)
                rows.append({"type": it.prompt["type"], "s_miou": 0.0, "s_sr": 0.0,
                             "scene": sample.meta["scene_id"]})
                continue
            sc = score_rles(r, work, it.prompt, job.exclude_reference)
            if sc is None:
                skipped += 1
                continue
            rows.append({"type": it.prompt["type"], "s_miou": sc[0], "s_sr": sc[1],
                         "scene": sample.meta["scene_id"]})
        depth = (_computed_depth_parts(work, depth_cache) if name in preds
                 else _depth_parts(d, sample, depth_cache))
        results[name] = {"rows": rows, "missing": missing, "skipped": skipped, "depth": depth}
    return {"key": sample.key, "prompts": len(items), "results": results,
            "sensor": sensor_source(sample)}


_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _init_worker() -> None:
    import cv2

    cv2.setNumThreads(1)  # the processes are the parallelism


def run_samples(dataset: Path, split: str, job: Job, workers: int = 1, progress=None) -> list:
    """:func:`process_sample` over the split's samples, in ``workers`` processes; the results
    in sample order (so any worker count gives the same scores)."""
    samples = InsTrack(dataset, split).samples()
    if workers <= 1:
        out = []
        for s in samples:
            out.append(process_sample(s, job))
            if progress:
                progress(out[-1]["prompts"])
        return out
    import multiprocessing as mp
    import os
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    done, pending = {}, {}
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})  # the workers' BLAS: one thread each
    try:
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                 initializer=_init_worker) as pool:
            for i, s in enumerate(samples):  # at most 2 samples per worker in flight (memory)
                pending[pool.submit(process_sample, s, job)] = i
                while len(pending) >= 2 * workers:
                    _collect(pending, done, progress, wait, FIRST_COMPLETED)
            while pending:
                _collect(pending, done, progress, wait, FIRST_COMPLETED)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return [done[i] for i in sorted(done)]


def _collect(pending, done, progress, wait, first) -> None:
    finished, _ = wait(list(pending), return_when=first)
    for f in finished:
        i = pending.pop(f)
        done[i] = f.result()  # a DataError in a worker surfaces here, with its fields
        if progress:
            progress(done[i]["prompts"])


def summarize(results: list, name: str, split: str, exclude_reference: bool) -> dict:
    """The table row of one predictions directory: groups, prompt types, 95% bootstrap
    intervals over scenes, depth."""
    rows = [r for res in results for r in res["results"][name]["rows"]]
    depth = DepthAccumulator()
    for res in results:
        for part in res["results"][name]["depth"]:
            depth.add_parts(*part)
    out = aggregate(rows)
    out["intervals"] = bootstrap_intervals(rows)
    out["depth"] = depth.result()
    out["missing"] = sum(len(res["results"][name]["missing"]) for res in results)
    out["unscored_one_frame_clips"] = sum(res["results"][name]["skipped"] for res in results)
    out["scenes"] = len({r["scene"] for r in rows})
    from collections import Counter

    sources = Counter(res["sensor"] for res in results)  # samples by where their depth came from
    out["sensor_depth"] = dict(sorted(sources.items()))
    out["split"] = split
    out["exclude_reference"] = exclude_reference
    return out


def score(dataset: Path, split: str, pred_dir: Path, exclude_reference: bool = False,
          allow_missing: bool = False, workers: int = 1) -> dict:
    """Score a predictions directory on a split; returns the aggregate table row."""
    split = resolve_split(dataset, split)
    job = Job(dirs=(("pred", str(pred_dir)),), exclude_reference=exclude_reference,
              allow_missing=allow_missing)
    return summarize(run_samples(dataset, split, job, workers), "pred", split,
                     exclude_reference)


RUN_FILE = "run.json"


def _start_or_resume(pred_dir: Path, params: dict) -> None:
    """Keep the predictions of a stopped run with the same model, split, seed and shuffling;
    clear them otherwise (so nothing from another configuration is scored)."""
    import shutil

    pred_dir = Path(pred_dir)
    run_file = pred_dir / RUN_FILE
    old = None
    if run_file.is_file():
        try:
            old = json.loads(run_file.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            old = None
    if old != params:
        for sub in ("masks", "depth"):
            shutil.rmtree(pred_dir / sub, ignore_errors=True)
    pred_dir.mkdir(parents=True, exist_ok=True)
    _write_atomic(run_file, (json.dumps(params, sort_keys=True, indent=1) + "\n").encode())


def run_models(pred_dirs: dict, dataset: Path, split: str, *, shuffle: bool = False,
               seed: int = 0, workers: int = 1, exclude_reference: bool = False, progress=None,
               checkpoint=None, write_depth: bool = False) -> dict:
    """Run the reference models ``{model: predictions directory}`` (resuming a stopped run
    with the same settings) and score them: {model: table row}. Everything is read from the
    dataset directory: the sensor depth is the shards' own."""
    from .models import VERSION

    split = resolve_split(dataset, split)
    from ..units import sha256_path

    ck = sha256_path(checkpoint) if checkpoint else None
    for m, d in pred_dirs.items():
        _start_or_resume(d, {"model": m, "model_version": VERSION, "split": split,
                             "seed": seed, "shuffle": shuffle,
                             "manifest_sha256": manifest_sha(dataset, split),
                             "checkpoint_sha256": ck if m == "learned" else None})
    job = Job(compute=tuple(pred_dirs), dirs=tuple((m, str(d)) for m, d in pred_dirs.items()),
              seed=seed, shuffle=shuffle, exclude_reference=exclude_reference,
              checkpoint=str(checkpoint) if checkpoint else None, write_depth=write_depth)
    results = run_samples(dataset, split, job, workers, progress)
    return {m: summarize(results, m, split, exclude_reference) for m in pred_dirs}


def run_model(model: str, dataset: Path, split: str, pred_dir: Path, *,
              shuffle: bool = False, seed: int = 0, progress=None, workers: int = 1) -> dict:
    """One model into ``pred_dir`` (see :func:`run_models`); its table row."""
    return run_models({model: Path(pred_dir)}, dataset, split, shuffle=shuffle, seed=seed,
                      workers=workers,
                      progress=progress)[model]


def fmt(x, nd=1):
    return "-" if x is None else f"{x:.{nd}f}"


def _cell(r: dict, g: str) -> str:
    """``S-mIoU [lo, hi] / S-SR [lo, hi]`` of one group, or -."""
    x = r[g]
    if x["s_miou"] is None:
        return "-"
    ci = (r.get("intervals") or {}).get(g)
    if not ci:
        return f"{fmt(x['s_miou'])} / {fmt(x['s_sr'])}"
    return (f"{fmt(x['s_miou'])} [{fmt(ci['s_miou'][0])}, {fmt(ci['s_miou'][1])}] / "
            f"{fmt(x['s_sr'])} [{fmt(ci['s_sr'][0])}, {fmt(ci['s_sr'][1])}]")


def report_markdown(results: dict, title: str) -> str:
    groups = ("text", "visual", "overall", "point", "box", "mask")
    lines = [f"# {title}", "",
             "| model | " + " | ".join(f"{g.capitalize()} S-mIoU / S-SR" for g in groups) +
             " | Abs Rel | delta<1.03 | prompts (T/P/B/M) | scenes |",
             "|---|" + "---|" * (len(groups) + 4)]
    for name, r in results.items():
        lines.append(
            f"| {name} | " + " | ".join(_cell(r, g) for g in groups) +
            f" | {fmt(r['depth']['abs_rel'], 2)} | {fmt(r['depth']['delta_1_03'], 2)} | "
            f"{r['text']['n']}/{r['point']['n']}/{r['box']['n']}/{r['mask']['n']} | "
            f"{r.get('scenes', '-')} |")
    lines += ["", "Published rows, measured on REAL ScanNet++ by the G2TAM paper (not comparable "
              "to a synthetic split):", "",
              "| model | Text | Visual | Overall | depth (Abs Rel / delta<1.03) |",
              "|---|---|---|---|---|"]
    for name, r in PAPER_ROWS.items():
        cell = lambda k: " / ".join(str(v) for v in r[k]) if k in r else "-"  # noqa: E731
        lines.append(f"| {name} | {cell('text')} | {cell('visual')} | {cell('overall')} | "
                     f"{cell('depth')} |")
    lines += ["", "S-mIoU / S-SR in percent over prompts, [95% bootstrap interval over scenes]; "
              "Visual = point + box prompts; Overall = text + point + box (means over prompts: "
              "weighted by prompt count, as the paper's); Point, Box and Mask alone. Text rows "
              "of the reference models use oracle grounding of the reference view. The "
              "reference frame counts unless --exclude-reference. With one scene the interval "
              "has zero width: there is nothing to resample."]
    sources = next((r.get("sensor_depth") for r in results.values() if r.get("sensor_depth")),
                   None)
    if sources:
        lines += ["", "Sensor depth the models saw (samples): " + ", ".join(
            f"{k} {v}" for k, v in sources.items()) + " (lidar: the shards' fNNN.lidar.png; "
            "+faults: simulated faults added when the shards were packed; simulated: the "
            "shards carry no sensor depth, a stand-in from the rendered depth)."]
    return "\n".join(lines) + "\n"


def report_chart(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = ["text", "visual", "overall", "mask"]
    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=110)
    width = 0.8 / max(1, len(results))
    for i, (name, r) in enumerate(results.items()):
        vals = [r[g]["s_miou"] or 0 for g in groups]
        ax.bar(np.arange(len(groups)) + i * width, vals, width, label=name)
    ax.set_xticks(np.arange(len(groups)) + width * (len(results) - 1) / 2)
    ax.set_xticklabels([g.capitalize() for g in groups])
    ax.set_ylabel("S-mIoU (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.set_title("PIST on the synthetic validation split")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
