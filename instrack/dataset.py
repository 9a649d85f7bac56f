"""From complete scene units to shard samples, statistics and the dataset card."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from . import __version__
from .camera import Camera
from .runner import RunContext
from .units import read_marker, sha256_path, write_atomic
from .shards import ShardsConfig, write_split
from .stages import prompts, raster, subsample, text
from .stages.text import REASONS
from .textsources import SOURCES

log = logging.getLogger(__name__)

#: the G2TAM paper's InsTrack figures (docs/paper-counts.md); ``l3dd``: records of the L3DD
#: ScanNet++ file for those scenes (the validation file holds 3,774; train's is not public)
PAPER = {"train": {"scenes": 856, "text": 99666, "visual": 77007, "point": 64213, "box": 12794,
                   "l3dd": None},
         "val": {"scenes": 50, "text": 3784, "visual": 2018, "point": 1270, "box": 748,
                 "l3dd": 3774}}


def _ratio(a, b, nd=2):
    return "-" if not b or a is None else f"{a / b:.{nd}f}"


def prompt_ratios(st: dict) -> dict:
    """The counts the paper's figures imply, for one split's statistics."""
    j = st["join"]
    return {"boxes_per_scene": _ratio(st["box"], st["scenes"], 1),
            "points_per_box": _ratio(st["point"], st["box"]),
            "text_per_scene": _ratio(st["text"], st["scenes"], 1),
            "text_joined": (f"{100 * j['joined'] / j['read']:.1f}%" if j["read"] else "-")}


def _ratio_lines(stats: dict) -> list[str]:
    lines = ["## Prompts against the paper", "",
             "| split | boxes per scene | points per box | text prompts per scene | text records "
             "joined | paper: boxes / points per box / text per scene / text joined |",
             "|---|---|---|---|---|---|"]
    for sp, st in stats.items():
        if "scenes" not in st:
            continue
        r = prompt_ratios(st)
        pk = PAPER.get(paper_key(sp) or "")
        ref = "-"
        if pk:
            joined = (f"{100 * pk['text'] / pk['l3dd']:.1f}% of L3DD" if pk["l3dd"] else "-")
            ref = (f"{pk['box'] / pk['scenes']:.1f} / {pk['point'] / pk['box']:.2f} / "
                   f"{pk['text'] / pk['scenes']:.1f} / {joined}")
        lines.append(f"| {sp} | {r['boxes_per_scene']} | {r['points_per_box']} | "
                     f"{r['text_per_scene']} | {r['text_joined']} | {ref} |")
    lines += ["", "A point prompt is one click (the paper's N_p = 1): the scene scope gives each "
              "object five, and one box. The paper's validation split has 1.70 points per box "
              "(1,270 / 748) against 5.02 in train; text joined: records joined / records read "
              "for the split's scenes (the reasons for the rest are in the join report below).",
              ""]
    return lines


#: the units the packer reads (it also requires the pipeline's other stages to be complete)
PACKED_STAGES = ("subsample", "raster", "prompts", "text")


def scene_units(run: RunContext, scene_id: str) -> dict | None:
    """{stage: unit dir} when the scene's units have markers (see :func:`why_not_packable`
    for whether they are current)."""
    dirs = {s: run.unit_dir(s, scene_id) for s in PACKED_STAGES}
    if any(read_marker(d) is None for d in dirs.values()):
        return None
    return dirs


def why_not_packable(run: RunContext, scene_id: str, stages, failed: dict) -> str | None:
    """None when every unit of the scene is complete for THIS run's inputs and config and the
    scene did not fail in this run; else the reason it is left out of the shards."""
    if scene_id in failed:
        return failed[scene_id]
    from .runner import unit_status

    for st in stages:
        why = unit_status(st, run, scene_id)
        if why is not None:
            return why
    if scene_units(run, scene_id) is None:
        return "not complete"
    return changed_source_image(run, scene_id)


def changed_source_image(run: RunContext, scene_id: str) -> str | None:
    """Why a source image the raster stage decoded would not be packed as decoded (changed or
    gone since; the unit's input listing sees names and sizes only), or None."""
    unit = run.unit_dir("raster", scene_id)
    doc = raster.read_frames_doc(unit)
    for f in doc["frames"]:
        if not f.get("rgb_sha256"):  # re-encoded by the stage: in the unit, checked there
            continue
        p = raster.rgb_file(unit, f, run.dataset_root)
        try:
            same = sha256_path(p) == f["rgb_sha256"]
        except OSError:
            same = False
        if not same:
            return (f"scene {scene_id}: {p}: image changed since the raster stage decoded it: "
                    "rerun with --force")
    return None


def _frame_json(fr: dict) -> dict:
    """A shard frame: the raster record's camera as it is (:meth:`Camera.to_json` form)."""
    return {"frame_id": fr["frame_id"], "position": fr["position"],
            "camera": Camera.from_json(fr["camera"]).to_json(),
            "cam_to_world": fr["cam_to_world"], "pose_fit": fr.get("pose_fit"),
            "lidar": bool(fr.get("lidar"))}


def _prompt_json(p: dict) -> dict:
    out = {"prompt_id": p["prompt_id"], "type": p["type"], "object_ids": p["object_ids"],
           "ref_frame": p["ref_frame"]}
    if p["type"] == "text":
        out.update(text=p["text"], source=p["source"], category=p["category"],
                   anchor_ids=p["anchor_ids"], source_key=p["source_key"])
        for k in ("visible_frames", "visible_px"):
            if k in p:
                out[k] = p[k]
    else:
        out.update(source="instrack", category=p["type"], label=p["label"],
                   touches_border=p["touches_border"], components=p["components"])
        for k in ("points", "centre_point", "box", "mask", "erosion_fallback"):
            if k in p:
                out[k] = p[k]
    return out


def read_scene_records(run: RunContext, scene_id: str, text_doc: dict | None = None) -> dict:
    """The records the packer reads of a complete scene, each read once: {stage: record}."""
    return {"subsample": subsample.read_selection(run.unit_dir("subsample", scene_id)),
            "raster": raster.read_frames_doc(run.unit_dir("raster", scene_id)),
            "prompts": prompts.read_prompts(run.unit_dir("prompts", scene_id)),
            "text": text_doc if text_doc is not None else text.read_text(
                run.unit_dir("text", scene_id))}


def scene_samples(run: RunContext, scene_id: str, split: str, cfg: ShardsConfig,
                  provenance: dict, records: dict):
    """Yield ``(key, members)`` per clip of a complete scene (``records``: its
    :func:`read_scene_records`)."""
    unit = run.unit_dir("raster", scene_id)
    frames_doc, prompts_doc = records["raster"], records["prompts"]
    labels = {o["object_id"]: o["label"] for o in frames_doc["objects"]}
    by_id = {f["frame_id"]: f for f in frames_doc["frames"]}
    by_clip: dict = {}
    for p in sorted(prompts_doc["prompts"] + records["text"]["prompts"],
                    key=lambda p: p["prompt_id"]):
        by_clip.setdefault(p["clip"], []).append(_prompt_json(p))
    wanted = [m for m in raster.MAP_FILES if m not in raster.OPTIONAL_MAPS and
              (m != "p2f.zrle" or cfg.with_pix2face)]
    root = Path(run.dataset_root)
    faults = cfg.faults_for(root)
    source = frames_doc["sources"]["depth"]
    sensor = {"source": source, "faults": bool(faults and source)}
    for clip in prompts_doc["clips"]:
        c = clip["clip"]
        key = f"{scene_id}_{c:04d}"
        frames = [by_id[f] for f in clip["frame_ids"]]
        meta = {
            "key": key, "scene_id": scene_id, "split": split, "camera": run.camera,
            "clip": c, "frames": [_frame_json(f) for f in frames], "sensor_depth": sensor,
            "objects": [{"object_id": int(o), "label": labels.get(int(o), ""),
                         "visible_px": px} for o, px in clip["objects"].items()],
            "prompts": by_clip.get(c, []),
            "provenance": provenance,
        }
        members = {"json": json.dumps(meta, sort_keys=True).encode()}
        for i, f in enumerate(frames):
            # the source image is checked unchanged by changed_source_image; the maps are the
            # raster unit's bytes as they are
            members[f"f{i:03d}.jpg"] = raster.rgb_file(unit, f, root).read_bytes()
            for m in wanted:
                members[f"f{i:03d}.{m}"] = raster.map_path(unit, f["frame_id"], m).read_bytes()
            if f.get("lidar"):
                members[f"f{i:03d}.lidar.png"] = _lidar_member(unit, f, members[f"f{i:03d}.jpg"],
                                                              faults, run.seed, key, i)
        yield key, members


def _lidar_member(unit: Path, fr: dict, jpg: bytes, faults: bool, seed: int, key: str,
                  k: int) -> bytes:
    """The frame's sensor depth as packed: the raster unit's lidar.png, with the simulated
    faults when the run asks for them (seeded by seed, sample key and frame)."""
    png = raster.map_path(unit, fr["frame_id"], "lidar.png").read_bytes()
    if not faults:
        return png
    from .lidar import faulted_png
    from .seeds import derive_rng

    return faulted_png(png, jpg, derive_rng(seed, key, k, "lidar-faults"))


def provenance_for(run: RunContext, scene_ids: list[str], stages=PACKED_STAGES) -> dict:
    """What made the shards: package version, seed, each stage's config hash (as its markers
    record it), the text sources' licenses, the reader policies."""
    from .runner import config_hash

    hashes = ({st: config_hash(run.configs.get(st)) for st in dict.fromkeys(
        (*stages, *PACKED_STAGES))} if scene_ids else {})
    used = [k for k in SOURCES if (k == "l3dd" and run.configs["text"].l3dd) or
            (k == "surprise3d" and run.configs["text"].surprise3d)]
    return {"package_version": __version__, "seed": run.seed, "config_hash": hashes,
            "source_licenses": {k: SOURCES[k]["license"] for k in used},
            "policies": run.policies()}


def build_splits(run: RunContext, splits: dict, cfg: ShardsConfig, summary,
                 progress=None, stages=()) -> dict:
    """Write every split's shards; returns per-split statistics (and what was skipped).

    ``progress(split, n_done, n_total)`` is called as scenes are packed."""
    from .stages.text import split_report

    stats = {}
    text_docs = {}
    failed = summary.failed_scenes()
    if not stages:
        from .stages import STAGES

        stages = [STAGES[s] for s in PACKED_STAGES]
    for sp, ids in splits.items():
        why = {s: why_not_packable(run, s, stages, failed) for s in sorted(ids)}
        complete = [s for s, w in why.items() if w is None]
        for s in complete:
            text_docs[s] = text.read_text(run.unit_dir("text", s))
        prov = provenance_for(run, complete, [st.name for st in stages])
        per_scene = {}  # scene -> its records' statistics, taken while the scene is packed

        def samples():
            for k, s in enumerate(complete):
                records = read_scene_records(run, s, text_docs[s])
                per_scene[s] = (records["subsample"]["stats"], records["prompts"]["stats"],
                                pose_fit_summary(records["raster"]),
                                sum("group_id" in o for o in records["raster"]["objects"]))
                yield from scene_samples(run, s, sp, cfg, prov, records)
                if progress:
                    progress(sp, k + 1, len(complete))

        manifest = write_split(Path(run.out_root), sp, samples(), cfg)
        st = {"scenes": len(complete),
              "scenes_listed": getattr(summary, "listed", {}).get(sp, len(ids)),
              "not_downloaded": list(getattr(summary, "not_downloaded", {}).get(sp, [])),
              "skipped": {s: why[s] for s in sorted(ids) if s not in complete},
              "samples": manifest["nsamples"], "shards": len(manifest["shardlist"]),
              "frames_in": 0, "frames_kept": 0, "objects": 0, "point": 0, "box": 0, "mask": 0,
              "text": 0, "subsample": {}, "pose_fit": {}, "id_mismatches": {}}
        for s in complete:
            sub, pr, st["pose_fit"][s], mismatched = per_scene[s]
            if mismatched:
                st["id_mismatches"][s] = mismatched
            st["subsample"][s] = {k: sub[k] for k in ("frames_in", "usable", "kept",
                                                      "keep_ratio", "coverage")}
            st["frames_in"] += sub["frames_in"]
            st["frames_kept"] += sub["kept"]
            st["objects"] += pr["prompted_objects"]
            st["point"] += pr["point_prompts"]
            st["box"] += pr["box_prompts"]
            st["mask"] += pr["mask_prompts"]
            st["text"] += text_docs[s]["report"]["joined"]
        stats[sp] = st
    joins = split_report(run.configs["text"], splits, text_docs)
    for sp in stats:
        stats[sp]["join"] = joins[sp]
    stats["(not in the run)"] = {"join": joins["(not in the run)"]}
    return stats


#: the dataset card's "Reading the shards" section (the README has the same, with recipes)
READING_THE_SHARDS = [
    "| member | decodes to | note |", "|---|---|---|",
    "| `json` | dict | frames (camera, cam_to_world, pose_fit), objects, prompts, "
    "provenance |",
    "| `fNNN.jpg` | (H, W, 3) uint8 RGB | |",
    "| `fNNN.inst.png` | (H, W) **uint16** object id, 0 = background | 16-bit PNG |",
    "| `fNNN.depth.png` | (H, W) **uint16** mm, 0 = invalid | 16-bit PNG |",
    "| `fNNN.valid.png` | (H, W) uint8, 255 = usable, 0 = anonymized | |",
    "| `fNNN.lidar.png` (frames with `lidar: true`) | (192, 256) **uint16** mm sensor depth, "
    "0 = invalid | 16-bit PNG; `Sample.lidar_mm` / `lidar_m` |",
    "| `fNNN.p2f.zrle` (`--with-pix2face`) | (H, W) int32 face id, -1 = none | P2F1 runs + zlib |",
    "",
    "Object ids go above 255: stock 8-bit image decoders (webdataset's `\"rgb8\"`, `\"pil\"`, "
    "`\"l\"`, `\"torch\"`) silently corrupt `inst.png` and `depth.png`. Use "
    "`instrack.data.InsTrack`, or put `instrack.data.wds_decoders()` before the stock spec: "
    "`WebDataset(urls).decode(*wds_decoders(), \"rgb8\")`; `np.array(PIL.Image.open(...))`, "
    "wids and Hugging Face `datasets` images decode the 16-bit maps right (its webdataset "
    "builder needs every clip of a split to have the same length; otherwise build it with "
    "`Dataset.from_generator` over `InsTrack`, as the instrack README shows); "
    "`instrack.data.decode_p2f(bytes)` reads pixel-to-face members.",
]

#: a frame whose pose fit is below this is listed as poorly fitting in the card
FIT_FLAG = 0.9


def pose_fit_summary(doc: dict) -> dict:
    """Per scene: how the kept frames' poses fit the mesh (from the raster unit's frames.json).

    ``frames``: kept frames with a fit; ``median`` / ``min`` agreement; ``below``: frames under
    :data:`FIT_FLAG`; ``dropped``: frames ``--min-fit`` dropped; ``depth``: the depth source
    (None: no depth stream, e.g. DSLR)."""
    fits = [f["pose_fit"] for f in doc["frames"] if f.get("pose_fit")]
    agree = [x["agree"] for x in fits if x["agree"] is not None]
    med_abs = [x["median_abs_m"] for x in fits if x["median_abs_m"] is not None]
    dropped = sum(1 for d in doc.get("dropped", []) if d["reason"].startswith("pose fit"))
    return {"depth": doc.get("sources", {}).get("depth"), "frames": len(agree),
            "median": round(float(np.median(agree)), 4) if agree else None,
            "min": round(float(np.min(agree)), 4) if agree else None,
            "below": sum(a < FIT_FLAG for a in agree), "dropped": dropped,
            "median_abs_m": round(float(np.median(med_abs)), 4) if med_abs else None,
            "agree": [round(a, 4) for a in agree]}


def paper_key(split: str) -> str | None:
    return {"nvs_sem_train": "train", "nvs_sem_val": "val", "train": "train",
            "val": "val"}.get(split)


def render_card(run: RunContext, stats: dict, plots: dict | None = None,
                base: Path | None = None) -> str:
    """The dataset card (Markdown) as a pure function of the run and its statistics: what was
    built from what, config, licenses, statistics; ``plots``: {section title: [image paths]},
    linked relative to ``base`` (the card's folder)."""
    lines = [*_statistics_lines(run, stats), *_ratio_lines(stats), *_subsample_lines(stats),
             *_pose_fit_lines(run, stats), *_join_lines(stats), *_tail_lines(run, stats)]
    for title, paths in (plots or {}).items():
        lines += ["", f"## {title}", "", *(f"![{Path(p).stem}]({_rel(p, base)})" for p in paths)]
    return "\n".join(lines) + "\n"


def _rel(p, base) -> Path:
    p = Path(p).resolve()
    return p.relative_to(base.resolve()) if base and p.is_relative_to(base.resolve()) else p


def write_card(run: RunContext, stats: dict, path: Path, plots: dict | None = None) -> str:
    """Render the card once and write it atomically (never a half-written card)."""
    text = render_card(run, stats, plots, Path(path).parent)
    write_atomic(path, text)
    return text


def statistics_table(stats: dict) -> str:
    """The card's statistics table, from the statistics record (printed after a run)."""
    return "\n".join(_table_rows(stats))


def _table_rows(stats) -> list[str]:
    lines = ["| split | scenes | frames in | kept | clips | objects | point | box | mask | text |"
             " paper: scenes / text / point / box |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for sp, st in stats.items():
        if "scenes" not in st:
            continue
        pk = PAPER.get(paper_key(sp) or "", {})
        ref = (f"{pk['scenes']} / {pk['text']} / {pk['point']} / {pk['box']}" if pk else "-")
        scenes = str(st["scenes"])
        if st.get("not_downloaded"):
            scenes += f" (partial: {st['scenes_listed'] - len(st['not_downloaded'])} of " \
                      f"{st['scenes_listed']} downloaded)"
        lines.append(f"| {sp} | {scenes} | {st['frames_in']} | {st['frames_kept']} | "
                     f"{st['samples']} | {st['objects']} | {st['point']} | {st['box']} | "
                     f"{st['mask']} | {st['text']} | {ref} |")
    return lines


def _statistics_lines(run, stats) -> list[str]:
    lines = ["# InsTrack (regenerated with instrack)", "",
             f"Built by instrack {__version__} from the ScanNet++-layout root "
             f"`{run.dataset_root}` ({run.camera} stream), seed {run.seed}.", "",
             "## Statistics", "", *_table_rows(stats)]
    faults = run.configs["shards"].faults_for(run.dataset_root)
    lines += ["", "Sensor depth: " + (
        "none: the DSLR stream has no depth sensor (no `fNNN.lidar.png`; nothing simulated in "
        "the shards)" if run.camera == "dslr" else
        "`fNNN.lidar.png`, each frame's LiDAR at 256x192 as read from depth.bin or depth/*.png "
        "(the toolkit's conversion)" + (
            "; this root was written by `instrack synth`, whose LiDAR is exact, so the pack "
            "step added simulated sensor faults (`instrack.lidar.lidar_faults`, seeded by seed, "
            "sample and frame; `[shards] lidar_faults`)" if faults else "; as recorded, no "
            "simulated faults") + ". The benchmark and training read it from the shards alone.")]
    mism = {s: n for st in stats.values() for s, n in st.get("id_mismatches", {}).items()}
    lines += ["", f"segGroups whose id differs from their objectId: {sum(mism.values())} (in "
              f"{len(mism)} scenes). Maps, prompts and text name the objectId, as the ScanNet++ "
              "toolkit paints it; frames.json keeps the id as `group_id`."]
    return lines + ["", "The paper's figures were measured on real ScanNet++ (856 train / 50 "
                    "val scenes); a synthetic run only shows the pipeline works.", ""]


def _subsample_lines(stats) -> list[str]:
    lines = ["## Frame subsampling", "",
             "| split | scene | frames in | usable | kept | keep ratio (of usable) | coverage |",
             "|---|---|---|---|---|---|---|"]
    for sp, st in stats.items():
        for sid, sub in sorted(st.get("subsample", {}).items()):
            lines.append(f"| {sp} | {sid} | {sub['frames_in']} | {sub['usable']} | "
                         f"{sub['kept']} | {sub['keep_ratio']:.3f} | {sub['coverage']:.4f} |")
    return lines + ["", "Coverage: area of mesh faces seen by the kept frames / area seen by all "
                    "usable frames (low-resolution visibility pass).", ""]


def _pose_fit_lines(run, stats) -> list[str]:
    lines = ["## Pose fit", "",
             "Per kept iPhone frame, the mesh's depth rendered at the LiDAR's 256x192 against "
             "the LiDAR depth: the share of pixels valid in both that agree within max(5 cm, "
             f"5%). Frames below {FIT_FLAG} are counted; `--min-fit F` drops frames below F.",
             "",
             "| split | scene | depth | frames | median fit | min fit | "
             f"< {FIT_FLAG} | dropped | median abs. diff (m) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for sp, st in stats.items():
        for sid, pf in sorted(st.get("pose_fit", {}).items()):
            if not pf["depth"]:
                lines.append(f"| {sp} | {sid} | none: no depth stream ({run.camera}), "
                             "no fit | - | - | - | - | - | - |")
                continue
            lines.append(f"| {sp} | {sid} | {pf['depth']} | {pf['frames']} | {pf['median']} | "
                         f"{pf['min']} | {pf['below']} | {pf['dropped']} | "
                         f"{pf['median_abs_m']} |")
    return lines + [""]


def _join_lines(stats) -> list[str]:
    lines = ["## Text join report", "",
             "| split | read | joined | " + " | ".join(REASONS) + " |",
             "|---|---|---|" + "---|" * len(REASONS)]
    for sp, st in stats.items():
        j = st["join"]
        lines.append(f"| {sp} | {j['read']} | {j['joined']} | " +
                     " | ".join(str(j["rejected"][k]) for k in REASONS) + " |")
    return lines


def _tail_lines(run, stats) -> list[str]:
    skipped = {s: why for st in stats.values() for s, why in st.get("skipped", {}).items()}
    lines = ["", "## Skipped scenes", ""]
    lines += [f"- `{s}`: {why}" for s, why in sorted(skipped.items())] or ["none"]
    missing = {sp: st["not_downloaded"] for sp, st in stats.items() if st.get("not_downloaded")}
    lines += ["", "## Not downloaded", ""]
    lines += [f"- {sp}: {len(ids)} of {stats[sp]['scenes_listed']} scenes of the split file "
              f"have no folder under data/: " + ", ".join(f"`{s}`" for s in ids[:20]) +
              (f" and {len(ids) - 20} more (all in run_report.json and stats.json)"
               if len(ids) > 20 else "")
              for sp, ids in missing.items()] or ["none: every scene of the splits was there"]
    lines += ["", "## Configuration", "", "```json",
              json.dumps({k: _asdict(v) for k, v in sorted(run.configs.items())}, indent=1,
                         sort_keys=True), "```", "",
              "## Licenses", "",
              "- ScanNet++ data: the ScanNet++ Terms of Use apply to everything derived from it."]
    lines += [f"- {v['name']}: {v['license']}" for v in SOURCES.values()]
    return lines + ["", "## Files", "",
                    "- `shards/<split>/instrack-<split>-NNNNNN.tar`: WebDataset shards, one "
                    "sample per clip (`<scene>_<clip>`), members below",
                    "- `shards/<split>.json`: wids manifest (url, nsamples, filesize, sha256)",
                    "- `stats.json`: these tables as data", "",
                    "## Reading the shards", "", *READING_THE_SHARDS, ""]


def _asdict(cfg):
    import dataclasses

    return dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else cfg
