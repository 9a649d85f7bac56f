"""The predictions directory: the on-disk contract between any tracker and the scorer
(``schemas/prediction.schema.json``)::

    DIR/masks/<prompt_id>.json   {"prompt_id", "sample", "masks": [COCO RLE per clip frame]}
    DIR/depth/<key>.fNNN.png     optional predicted depth, uint16 millimetres, 0 = none
    DIR/run.json                 what made it (model, version, dataset manifest): resume guard

Writing (atomic per file), reading and validating a prediction, and resuming a stopped run.
Any model run elsewhere is scored by writing this layout and calling ``instrack bench score``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..masks import decode_rle
from ..units import write_atomic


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


def existing_prediction(pred_dir, item):
    try:
        return load_prediction_rles(pred_dir, item)
    except DataError:  # half-written by a stopped run, or foreign: computed again
        return None


RUN_FILE = "run.json"


def start_or_resume(pred_dir: Path, params: dict) -> None:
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
