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
from pathlib import Path

import numpy as np

from ..data import InsTrack
from ..errors import DataError
from ..masks import decode_rle, encode_rle
from .metrics import DepthAccumulator, aggregate, prompt_scores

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


def resolve_split(root: Path, split: str) -> str:
    """``val`` / ``train`` also name the ScanNet++ split files' manifests."""
    shards = Path(root) / "shards"
    if (shards / f"{split}.json").is_file():
        return split
    alias = {"val": "nvs_sem_val", "train": "nvs_sem_train"}.get(split)
    if alias and (shards / f"{alias}.json").is_file():
        return alias
    raise DataError(f"no split {split!r} in the dataset", path=shards)


def write_prediction(pred_dir: Path, item, masks, depths=None) -> None:
    pred_dir = Path(pred_dir)
    (pred_dir / "masks").mkdir(parents=True, exist_ok=True)
    doc = {"prompt_id": item.prompt["prompt_id"], "sample": item.sample.key,
           "masks": [encode_rle(m) for m in masks]}
    _write_atomic(pred_dir / "masks" / f"{item.prompt['prompt_id']}.json",
                  json.dumps(doc, sort_keys=True).encode())
    if depths is not None:
        import cv2

        from ..streams import depth_to_mm

        (pred_dir / "depth").mkdir(exist_ok=True)
        for k, d in enumerate(depths):
            p = pred_dir / "depth" / f"{item.sample.key}.f{k:03d}.png"
            if not p.exists():
                mm = depth_to_mm(d)
                ok, buf = cv2.imencode(".png", mm)
                _write_atomic(p, buf.tobytes())


def _write_atomic(path: Path, data: bytes) -> None:
    """A killed run never leaves a half-written prediction that reads as complete."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def load_prediction(pred_dir: Path, item) -> list | None:
    """The predicted masks of one prompt, or None when the file is missing.

    Malformed files, wrong frame counts, wrong sizes and bad RLE raise DataError naming the
    file."""
    from jsonschema import ValidationError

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
    out = []
    for k, (rle, fr) in enumerate(zip(doc["masks"], item.sample.meta["frames"])):
        if list(rle["size"]) != [fr["height"], fr["width"]]:
            raise DataError(f"frame {k}: mask is {rle['size'][1]}x{rle['size'][0]}, the frame "
                            f"is {fr['width']}x{fr['height']}", path=p)
        try:
            out.append(decode_rle(rle))
        except ValueError as exc:
            raise DataError(f"frame {k}: malformed RLE ({exc})", path=p)
    return out


def score(dataset: Path, split: str, pred_dir: Path, exclude_reference: bool = False,
          allow_missing: bool = False) -> dict:
    """Score a predictions directory on a split; returns the aggregate table row."""
    import cv2

    split = resolve_split(dataset, split)
    rows, missing, skipped = [], [], 0
    depth = DepthAccumulator()
    seen_samples = set()
    for item in InsTrack(dataset, split).prompts():
        preds = load_prediction(pred_dir, item)
        if preds is None:
            if not allow_missing:
                raise DataError(f"no prediction for prompt {item.prompt['prompt_id']} "
                                "(--allow-missing scores it 0)", path=Path(pred_dir) / "masks")
            missing.append(item.prompt["prompt_id"])
            rows.append({"type": item.prompt["type"], "s_miou": 0.0, "s_sr": 0.0})
            continue
        sc = prompt_scores(preds, item.gt_masks, item.prompt["ref_frame"], exclude_reference,
                           item.sample.valid)
        if sc is None:
            skipped += 1
            continue
        rows.append({"type": item.prompt["type"], "s_miou": sc[0], "s_sr": sc[1]})
        key = item.sample.key
        if key not in seen_samples:
            seen_samples.add(key)
            for k in range(item.sample.n_frames):
                p = Path(pred_dir) / "depth" / f"{key}.f{k:03d}.png"
                if p.is_file():
                    d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                    if d is None or d.shape != item.sample.depth_m[k].shape:
                        raise DataError("depth prediction is unreadable or of the wrong size",
                                        path=p)
                    depth.add(d.astype(np.float32) / 1000.0, item.sample.depth_m[k])
    out = aggregate(rows)
    out["depth"] = depth.result()
    out["missing"] = len(missing)
    out["unscored_one_frame_clips"] = skipped
    out["split"] = split
    out["exclude_reference"] = exclude_reference
    return out


RUN_FILE = "run.json"


def _manifest_sha(dataset: Path, split: str) -> str:
    import hashlib

    return hashlib.sha256((Path(dataset) / "shards" / f"{split}.json").read_bytes()).hexdigest()


def _start_or_resume(pred_dir: Path, params: dict) -> None:
    """Keep the predictions of a stopped run with the same model, split, seed and shards;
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


def _already_predicted(pred_dir: Path, item) -> bool:
    try:
        return load_prediction(pred_dir, item) is not None
    except DataError:
        return False


def run_model(model: str, dataset: Path, split: str, pred_dir: Path, dataset_root=None,
              shuffle: bool = False, seed: int = 0, progress=None) -> None:
    from .models import predict, sample_depths

    split = resolve_split(dataset, split)
    _start_or_resume(pred_dir, {"model": model, "split": split, "seed": seed,
                                "shuffle": shuffle, "manifest_sha256": _manifest_sha(dataset,
                                                                                     split),
                                "dataset_root": str(dataset_root) if dataset_root else None})
    key, depths = None, None
    for k, item in enumerate(InsTrack(dataset, split).prompts()):
        if _already_predicted(pred_dir, item):  # resume: a stopped run keeps what it wrote
            if progress:
                progress(k)
            continue
        if item.sample.key != key:  # prompts come sample by sample: one depth pass each
            key, depths = item.sample.key, sample_depths(item.sample, dataset_root, seed)
        masks, depths = predict(model, item, dataset_root, seed if shuffle else None, seed,
                                depths)
        write_prediction(pred_dir, item, masks, depths)
        if progress:
            progress(k)


def fmt(x, nd=1):
    return "-" if x is None else f"{x:.{nd}f}"


def report_markdown(results: dict, title: str) -> str:
    lines = [f"# {title}", "",
             "| model | Text S-mIoU | Text S-SR | Visual S-mIoU | Visual S-SR | Overall S-mIoU "
             "| Overall S-SR | Mask S-mIoU | Abs Rel | delta<1.03 | prompts (T/V/M) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(
            f"| {name} | {fmt(r['text']['s_miou'])} | {fmt(r['text']['s_sr'])} | "
            f"{fmt(r['visual']['s_miou'])} | {fmt(r['visual']['s_sr'])} | "
            f"{fmt(r['overall']['s_miou'])} | {fmt(r['overall']['s_sr'])} | "
            f"{fmt(r['mask']['s_miou'])} | {fmt(r['depth']['abs_rel'], 2)} | "
            f"{fmt(r['depth']['delta_1_03'], 2)} | "
            f"{r['text']['n']}/{r['visual']['n']}/{r['mask']['n']} |")
    lines += ["", "Published rows, measured on REAL ScanNet++ by the G2TAM paper (not comparable "
              "to a synthetic split):", "",
              "| model | Text | Visual | Overall | depth (Abs Rel / delta<1.03) |",
              "|---|---|---|---|---|"]
    for name, r in PAPER_ROWS.items():
        cell = lambda k: " / ".join(str(v) for v in r[k]) if k in r else "-"  # noqa: E731
        lines.append(f"| {name} | {cell('text')} | {cell('visual')} | {cell('overall')} | "
                     f"{cell('depth')} |")
    lines += ["", "S-mIoU / S-SR in percent over prompts; Visual = point + box prompts; Overall "
              "= text + point + box; Mask prompts on their own. Text rows of the reference "
              "models use oracle grounding of the reference view. The reference frame counts "
              "unless --exclude-reference."]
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
