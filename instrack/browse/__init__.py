"""``instrack browse``: a static site to look at a split as a person would.

    SITE/index.html            every sample: sortable, filterable, paged
    SITE/sample.html?key=K     one sample: frames, ground-truth overlay per object, prompts,
                               text, pose fit, predictions beside the truth
    SITE/stats.html            the dataset card's tables and the statistics plots
    SITE/assets/               the page script and style (plain JavaScript, no library)
    SITE/data/index.js         the index rows; data/s/<key>.js one sample's records
    SITE/img/<key>/fNNN.jpg    frames sized for the web; fNNN.t.jpg thumbnails

Everything is a file: the pages load their data as scripts (``window.INSTRACK_*``), which
browsers allow from ``file://`` where they refuse ``fetch``, so ``index.html`` opens from disk
as well as from any static server. Overlays are drawn in the page from run lengths of the
instance map at the web size; predictions are scored by the benchmark's own code
(:func:`instrack.bench.run.run_samples`), so the IoUs shown are those ``bench score`` computes.
"""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data import InsTrack, resolve_split
from ..errors import DataError
from ..draw import object_colour
from ..units import swap_in, temp_dir, write_atomic

ASSETS = Path(__file__).with_name("assets")


@dataclass(frozen=True)
class SiteConfig:
    image_side: int = 640
    """longer side (pixels) of the frames the sample page shows"""
    thumb_side: int = 192
    """longer side of the thumbnails"""
    jpeg_quality: int = 85
    """JPEG quality of the frames and thumbnails (0-100)"""
    workers: int = 1
    """processes predictions are scored in"""


def label_runs(labels: np.ndarray) -> list[int]:
    """Row-major run lengths of a label map, flat ``[value, length, value, length, ...]``."""
    flat = labels.reshape(-1)
    if flat.size == 0:
        return []
    starts = np.concatenate([[0], np.flatnonzero(flat[1:] != flat[:-1]) + 1])
    lengths = np.diff(np.concatenate([starts, [flat.size]]))
    return np.stack([flat[starts].astype(np.int64), lengths], axis=1).reshape(-1).tolist()


def web_size(h: int, w: int, side: int) -> tuple[int, int]:
    s = min(1.0, side / max(h, w))
    return max(1, int(round(h * s))), max(1, int(round(w * s)))


def _resize(img: np.ndarray, hw: tuple[int, int], nearest: bool) -> np.ndarray:
    import cv2

    if img.shape[:2] == hw:
        return img
    return cv2.resize(img, (hw[1], hw[0]),
                      interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def encode_jpeg(img_rgb: np.ndarray, quality: int) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", img_rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def mask_outline(mask: np.ndarray, scale: float) -> list[list[float]]:
    """The outer contours of a mask as polygons [x0, y0, x1, y1, ...] in web pixels."""
    import cv2

    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = []
    for c in cs:
        c = cv2.approxPolyDP(c, 1.0, True).reshape(-1, 2).astype(np.float64)
        out.append([round(float(v), 1) for v in ((c + 0.5) * scale).reshape(-1)])
    return out


def _prompt_record(p: dict, scale: float, angles: np.ndarray) -> dict:
    from ..masks import decode_rle

    rec = {k: p[k] for k in ("prompt_id", "type", "object_ids", "ref_frame", "source",
                             "category") if k in p}
    for k in ("label", "text", "source_key", "anchor_ids"):
        if k in p:
            rec[k] = p[k]
    if "points" in p:
        rec["points"] = [[round(x * scale, 1), round(y * scale, 1)] for x, y in p["points"]]
    if "centre_point" in p:
        x, y = p["centre_point"]
        rec["centre_point"] = [round(x * scale, 1), round(y * scale, 1)]
    if "box" in p:
        x0, y0, x1, y1 = p["box"]
        rec["box"] = [round(x0 * scale, 1), round(y0 * scale, 1), round((x1 + 1) * scale, 1),
                      round((y1 + 1) * scale, 1)]
    if p.get("mask") is not None:
        rec["mask_outline"] = mask_outline(decode_rle(p["mask"]), scale)
    rec["angles"] = [int(round(float(a))) for a in angles]
    return rec


def sample_record(sample, cfg: SiteConfig, img_dir: Path, predictions: dict) -> dict:
    """One sample page's data; writes its frames and thumbnails under ``img_dir``."""
    from ..geometry import view_angles, view_geometry

    meta = sample.meta
    img_dir.mkdir(parents=True, exist_ok=True)
    frames = []
    h0, w0 = sample.rgb[0].shape[:2]
    scale = web_size(h0, w0, cfg.image_side)[1] / w0
    for i, fr in enumerate(meta["frames"]):
        rgb = sample.rgb[i]
        h, w = web_size(*rgb.shape[:2], cfg.image_side)
        web = _resize(rgb, (h, w), False)
        (img_dir / f"f{i:03d}.jpg").write_bytes(encode_jpeg(web, cfg.jpeg_quality))
        thumb = _resize(web, web_size(h, w, cfg.thumb_side), False)  # from the web frame
        (img_dir / f"f{i:03d}.t.jpg").write_bytes(encode_jpeg(thumb, cfg.jpeg_quality))
        inst = _resize(sample.instance[i], (h, w), True)
        frames.append({"frame_id": fr["frame_id"], "position": fr.get("position"),
                       "width": w, "height": h, "full_width": int(rgb.shape[1]),
                       "full_height": int(rgb.shape[0]), "pose_fit": fr.get("pose_fit"),
                       "runs": label_runs(inst)})
    dirs, _ = view_geometry(meta["frames"])
    objects = [{"object_id": o["object_id"], "label": o["label"], "visible_px": o["visible_px"],
                "colour": object_colour(o["object_id"])}
               for o in sorted(meta["objects"], key=lambda o: o["object_id"])]
    prompts = [_prompt_record(p, scale, view_angles(dirs, dirs[p["ref_frame"]]))
               for p in meta["prompts"]]
    from ..bench.metrics import frame_kind

    px = {o["object_id"]: o["visible_px"] for o in meta["objects"]}
    for p, rec in zip(meta["prompts"], prompts):  # which frames the benchmark scores
        target = [sum(px.get(t, [0] * len(frames))[k] for t in p["object_ids"])
                  for k in range(len(frames))]
        rec["scored"] = [frame_kind(k, target[k], fr.get("visible_min_px", 1), p["ref_frame"])
                         for k, fr in enumerate(meta["frames"])]
    return {"key": sample.key, "scene_id": meta["scene_id"], "clip": meta.get("clip"),
            "split": meta.get("split"), "camera": meta.get("camera"),
            "spread": meta.get("spread"), "frames": frames, "objects": objects,
            "prompts": prompts, "predictions": predictions}


def prediction_records(sample, hw_of, names_dirs: dict, scores: dict) -> dict:
    """{model: {prompt_id: {s_miou, s_sr, frame_iou, masks: [binary runs per frame]}}}."""
    from ..bench.predictions import load_prediction_rles
    from ..data import PromptItem
    from ..masks import decode_rle

    out = {}
    for name, d in names_dirs.items():
        per = {}
        for p in sample.meta["prompts"]:
            rles = load_prediction_rles(d, PromptItem(sample, p))
            sc = scores.get(name, {}).get(p["prompt_id"])
            if rles is None or sc is None:
                continue
            masks = [label_runs(_resize(decode_rle(r).astype(np.uint8), hw_of(k), True))
                     for k, r in enumerate(rles)]
            per[p["prompt_id"]] = {"s_miou": sc["s_miou"], "s_sr": sc["s_sr"],
                                   "frame_iou": sc["frame_iou"], "masks": masks}
        out[name] = per
    return out


def model_names(pred_dirs: list[Path]) -> dict:
    """{name: directory}: the name ``run.json`` records (``bench run``), else the directory's;
    two directories of one name are told apart by a suffix."""
    out = {}
    for d in pred_dirs:
        d = Path(d)
        if not (d / "masks").is_dir():
            raise DataError("not a predictions directory (no masks/)", path=d)
        name = d.name
        run = d / "run.json"
        if run.is_file():
            name = json.loads(run.read_text()).get("model") or name
        base, k = name, 2
        while name in out:
            name, k = f"{base}-{k}", k + 1
        out[name] = d
    return out


def score_predictions(dataset: Path, split: str, names_dirs: dict, workers: int) -> dict:
    """{model: {prompt_id: row}} from the benchmark's own scoring (``bench score``'s rows)."""
    from ..bench.run import Job, prompt_rows, run_samples

    if not names_dirs:
        return {}
    job = Job(dirs=tuple((n, str(d)) for n, d in names_dirs.items()), allow_missing=True)
    results = run_samples(dataset, split, job, workers)
    return {n: {r["prompt_id"]: r for r in prompt_rows(results, n) if r["frame_iou"] is not None}
            for n in names_dirs}


def index_row(sample, predictions: dict) -> dict:
    meta = sample.meta
    types = {t: 0 for t in ("point", "box", "mask", "text")}
    for p in meta["prompts"]:
        types[p["type"]] = types.get(p["type"], 0) + 1
    fits = [f["pose_fit"]["agree"] for f in meta["frames"]
            if f.get("pose_fit") and f["pose_fit"].get("agree") is not None]
    miou = {}
    for name, per in predictions.items():
        vals = [v["s_miou"] for v in per.values() if v["s_miou"] is not None]
        miou[name] = round(100 * float(np.mean(vals)), 1) if vals else None
    return {"key": sample.key, "scene": meta["scene_id"], "clip": meta.get("clip"),
            "frames": sample.n_frames, "objects": len(meta["objects"]),
            "labels": sorted({o["label"] for o in meta["objects"]}),
            "types": types, "text": types["text"],
            "sources": sorted({p["source"] for p in meta["prompts"] if p["type"] == "text"}),
            "worst_fit": round(min(fits), 4) if fits else None, "miou": miou}


def _write_js(path: Path, var: str, doc) -> int:
    data = f"window.{var} = {json.dumps(doc, separators=(',', ':'), sort_keys=True)};\n".encode()
    write_atomic(path, data)
    return len(data)


def _dataset_arg(value):
    from ..cli import dataset_arg

    return dataset_arg(value)


def build_site(dataset: Path, split: str, out: Path, pred_dirs: list[Path] = (),
               cfg: SiteConfig = SiteConfig(), progress=None) -> dict:
    """Write the site; returns {samples, prompts, bytes, models}. The site is built in a
    sibling temporary directory and moved into place, so ``out`` is never half-written."""
    from ..remote import is_url

    dataset, out = (dataset if is_url(dataset) else Path(dataset)), Path(out)
    split = resolve_split(dataset, split)
    names_dirs = model_names(pred_dirs)
    scores = score_predictions(dataset, split, names_dirs, cfg.workers)
    tmp = temp_dir(out)
    try:
        rows = _write_site(tmp, dataset, split, names_dirs, scores, cfg, progress)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    size = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file())
    swap_in(tmp, out)
    return {"samples": len(rows), "prompts": sum(sum(r["types"].values()) for r in rows),
            "bytes": size, "models": list(names_dirs), "split": split}


def _write_site(tmp: Path, dataset: Path, split: str, names_dirs: dict, scores: dict,
                cfg: SiteConfig, progress) -> list[dict]:
    """The site's files under ``tmp``; returns the index rows."""
    (tmp / "data" / "s").mkdir(parents=True)
    shutil.copytree(ASSETS, tmp / "assets", ignore=shutil.ignore_patterns("*.html"))
    for page in ("index.html", "sample.html"):
        shutil.copy2(ASSETS / page, tmp / page)
    rows = []
    for sample in InsTrack(dataset, split).samples():
        def hw_of(k, s=sample):
            return web_size(*s.rgb[k].shape[:2], cfg.image_side)

        preds = prediction_records(sample, hw_of, names_dirs, scores)
        rec = sample_record(sample, cfg, tmp / "img" / sample.key, preds)
        _write_js(tmp / "data" / "s" / f"{sample.key}.js", "INSTRACK_SAMPLE", rec)
        rows.append(index_row(sample, preds))
        if progress:
            progress(1)
    _write_js(tmp / "data" / "index.js", "INSTRACK_INDEX",
              {"split": split, "dataset": str(dataset), "models": list(names_dirs),
               "samples": rows})
    from .stats import write_stats_page

    write_stats_page(dataset, tmp)
    return rows


# ---------------------------------------------------------------------------------------------
# the command line
def add_commands(sub) -> None:
    d = "(default: %(default)s)"
    s = sub.add_parser("browse", help="a static site to page through a split (open index.html)")
    s.add_argument("--dataset", type=_dataset_arg, required=True,
                   help="output root of instrack run, or its URL (http(s)://, s3://, ...)")
    s.add_argument("--split", default="val", help=f"split (val = nvs_sem_val) {d}")
    s.add_argument("--out", type=Path, required=True, help="the site's directory")
    s.add_argument("--predictions", type=Path, nargs="*", default=[], metavar="DIR",
                   help="predictions directories (bench run's DIR/<model>) shown and scored")
    from ..options import add_dataclass_options

    add_dataclass_options(s.add_argument_group("site"), "site", SiteConfig)
    s.set_defaults(func=cmd_browse)


def cmd_browse(a) -> int:
    from ..progress import progress

    from ..options import dataclass_overrides

    cfg = SiteConfig(**dataclass_overrides(a, "site"))
    n = len(InsTrack(a.dataset, resolve_split(a.dataset, a.split)))
    model_names(a.predictions)  # a wrong directory is said before any work starts
    bar = progress(total=n, desc="browse", unit="sample")
    try:
        r = build_site(a.dataset, a.split, a.out, a.predictions, cfg, progress=bar.update)
    finally:
        bar.close()
    print(f"site: {a.out / 'index.html'} ({r['samples']} samples, {r['prompts']} prompts, "
          f"{r['bytes'] / 1e6:.1f} MB; models: {', '.join(r['models']) or 'none'})")
    print(f"open it from disk, or serve it: python -m http.server -d {a.out}", file=sys.stderr)
    return 0
