"""The dataset card: what the run built from what, its statistics, configuration, licenses
and how to read it, as a :class:`~instrack.pack.doc.Doc` built from the typed statistics alone
(:func:`card_doc`, a pure function of ``stats.json``): the card's Markdown and the site's
statistics page are its two renderings, and nothing reads the Markdown back."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import docs_ref
from ..stages.text import NOT_IN_RUN, REASONS
from ..textsources import SOURCES
from ..units import write_atomic
from .doc import Doc
from .stats import RunStats, SplitStats

#: the G2TAM paper's InsTrack figures (docs/paper-counts.md); ``l3dd``: records of the L3DD
#: ScanNet++ file for those scenes (the validation file holds 3,774; train's is not public)
PAPER = {"train": {"scenes": 856, "text": 99666, "visual": 77007, "point": 64213, "box": 12794,
                   "l3dd": None},
         "val": {"scenes": 50, "text": 3784, "visual": 2018, "point": 1270, "box": 748,
                 "l3dd": 3774}}


def _ratio(a, b, nd=2):
    return "-" if not b or a is None else f"{a / b:.{nd}f}"


def prompt_ratios(st: SplitStats) -> dict:
    """The counts the paper's figures imply, for one split's statistics."""
    j = st.join
    return {"boxes_per_scene": _ratio(st.box, st.scenes, 1),
            "points_per_box": _ratio(st.point, st.box),
            "text_per_scene": _ratio(st.text, st.scenes, 1),
            "text_joined": (f"{100 * j['joined'] / j['read']:.1f}%" if j["read"] else "-")}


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
    """``train`` / ``val`` for the paper's splits (by either name), else None."""
    from ..data import SPLIT_ALIASES

    short = {full: short for short, full in SPLIT_ALIASES.items()}
    return split if split in SPLIT_ALIASES else short.get(split)


def run_record(run) -> dict:
    """What the card says of the run itself (RunStats.run, in stats.json): the root, the
    camera, the seed, how the bytes were made, the sensor-depth policy, the configuration."""
    import dataclasses

    from .. import __version__
    from ..raster.casters import caster_note
    from ..raster.machine import determinism_lines

    return {"version": __version__, "dataset_root": str(run.dataset_root),
            "camera": run.camera, "seed": run.seed, "caster": caster_note(run.caster),
            "determinism": list(determinism_lines(run.caster)),
            "lidar_faults": run.configs["shards"].faults_for(run.source),
            "frames_policy": run.configs["prompts"].frames,
            "configs": {k: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
                        for k, v in sorted(run.configs.items())}}


def card_doc(stats: RunStats, plots: dict | None = None) -> Doc:
    """The dataset card as blocks, from the statistics alone; ``plots``: {section title:
    [image paths, relative to the card]}."""
    d = Doc()
    for section in (_statistics, _ratios, _subsample, _spread, _targets, _pose_fit, _joins,
                    _skipped, _configuration, _reading):
        section(d, stats)
    for title, paths in (plots or {}).items():
        d.h(2, title)
        for p in paths:
            d.img(Path(p).stem, str(p))
    return d


def render_card(stats: RunStats, plots: dict | None = None, base: Path | None = None) -> str:
    """The card's Markdown; ``plots``: {section title: [image paths]}, linked relative to
    ``base`` (the card's folder)."""
    rel = {t: [_rel(p, base) for p in ps] for t, ps in (plots or {}).items()}
    return card_doc(stats, rel).markdown()


def _rel(p, base) -> Path:
    p = Path(p).resolve()
    return p.relative_to(base.resolve()) if base and p.is_relative_to(base.resolve()) else p


def write_card(stats: RunStats, path: Path, plots: dict | None = None, header: str = "") -> str:
    """Render the card once and write it atomically (never a half-written card), after
    ``header`` (the dataset repository's YAML front matter)."""
    text = header + render_card(stats, plots, Path(path).parent)
    write_atomic(path, text)
    return text


def statistics_table(stats: RunStats) -> str:
    """The card's statistics table, from the statistics record (printed after a run)."""
    return Doc(blocks=[_table_block(stats)]).markdown().rstrip("\n")


def _table_block(stats) -> tuple:
    rows = []
    for sp, st in stats:
        pk = PAPER.get(paper_key(sp) or "", {})
        ref = (f"{pk['scenes']} / {pk['text']} / {pk['point']} / {pk['box']}" if pk else "-")
        scenes = str(st.scenes)
        if st.not_downloaded:
            scenes += f" (partial: {st.downloaded} of {st.scenes_listed} downloaded)"
        rows.append([sp, scenes, st.frames_in, st.frames_kept, st.samples, st.objects, st.point,
                     st.box, st.mask, st.text, ref])
    return Doc().table(["split", "scenes", "frames in", "kept", "clips", "objects", "point",
                        "box", "mask", "text", "paper: scenes / text / point / box"],
                       rows).blocks[0]


def _statistics(d: Doc, stats: RunStats) -> None:
    r = stats.run
    d.h(1, "InsTrack (regenerated with instrack)")
    d.p(f"Built by instrack {r['version']} from the ScanNet++-layout root "
        f"`{r['dataset_root']}` ({r['camera']} stream), seed {r['seed']}.")
    d.h(2, "Statistics")
    d.blocks.append(_table_block(stats))
    d.p("Sensor depth: " + (
        "none: the DSLR stream has no depth sensor (no `fNNN.lidar.png`; nothing simulated in "
        "the shards)" if r["camera"] == "dslr" else
        "`fNNN.lidar.png`, each frame's LiDAR at 256x192 as read from depth.bin or depth/*.png "
        "(the toolkit's conversion)" + (
            "; this root was written by `instrack synth`, whose LiDAR is exact, so the pack "
            "step added simulated sensor faults (`instrack.lidar.lidar_faults`, seeded by "
            "sample and frame, the same for every seed; `[shards] lidar_faults`)"
            if r["lidar_faults"] else "; as recorded, no simulated faults")
        + ". The benchmark and training read it from the shards alone."))
    note = r["caster"]
    d.p(note[0].upper() + note[1:] + ". What makes the bytes: " + "; ".join(r["determinism"])
        + ".")
    mism = {s: n for _, st in stats for s, n in st.id_mismatches.items()}
    d.p(f"segGroups whose id differs from their objectId: {sum(mism.values())} (in "
        f"{len(mism)} scenes). Maps, prompts and text name the objectId, as the ScanNet++ "
        "toolkit paints it; frames.json keeps the id as `group_id`.")
    d.p("The paper's figures were measured on real ScanNet++ (856 train / 50 val scenes); a "
        "synthetic run only shows the pipeline works.")


def _ratios(d: Doc, stats: RunStats) -> None:
    rows = []
    for sp, st in stats:
        r = prompt_ratios(st)
        pk = PAPER.get(paper_key(sp) or "")
        ref = "-"
        if pk:
            joined = (f"{100 * pk['text'] / pk['l3dd']:.1f}% of L3DD" if pk["l3dd"] else "-")
            ref = (f"{pk['box'] / pk['scenes']:.1f} / {pk['point'] / pk['box']:.2f} / "
                   f"{pk['text'] / pk['scenes']:.1f} / {joined}")
        rows.append([sp, r["boxes_per_scene"], r["points_per_box"], r["text_per_scene"],
                     r["text_joined"], ref])
    d.h(2, "Prompts against the paper")
    d.table(["split", "boxes per scene", "points per box", "text prompts per scene",
             "text records joined",
             "paper: boxes / points per box / text per scene / text joined"], rows)
    d.p("A point prompt is one click (the paper's N_p = 1): the scene scope gives each object "
        "five, and one box. The paper's validation split has 1.70 points per box (1,270 / 748) "
        "against 5.02 in train; text joined: records joined / records read for the split's "
        "scenes (the reasons for the rest are in the join report below).")


def _quantiles(q: dict) -> str:
    return f"{q['p10']:.0f} / {q['median']:.0f} / {q['p90']:.0f}"


def _hist(counts: list) -> str:
    return " ".join(map(str, counts))


def _spread(d: Doc, stats: RunStats) -> None:
    """The samples' viewpoint spread under every sample-composition policy."""
    used = stats.run["frames_policy"]
    d.h(2, "Viewpoint spread of the samples")
    d.p("Per sample, the largest angle between two of its frames' viewing directions and the "
        "largest distance between two camera centres; for the policy this run used "
        f"(`[prompts] frames = \"{used}\"`) and for the others, drawn from the same kept "
        "frames (the targets policy only when the run used it: it draws reference masks). "
        "Histogram: samples per 15-degree bin, 0 to 180. The policies: "
        f"`{docs_ref('pipeline', 'which-frames-a-sample-holds')}` in instrack's documentation.")
    d.table(["split", "policy", "samples", "angle p10 / median / p90 (deg)",
             "baseline median (m)", "angle histogram"],
            [[sp, policy + (" (this run)" if policy == used else ""), sm["samples"],
              _quantiles(sm["angle_deg"]), f"{sm['baseline_m_median']:.2f}",
              _hist(sm["angle_hist"])]
             for sp, st in stats for policy, sm in st.spread.items() if sm.get("samples")])


def _targets(d: Doc, stats: RunStats) -> None:
    d.p("Per prompt, what its sample holds of its target (`[prompts] frames = \"targets\"` "
        "builds each sample for the objects it prompts): the widest angle between two frames "
        "where the target is present (the target's own view spread), and the share of the "
        "(prompt, frame) pairs where the target is absent (no pixel; scored as false positives, "
        "not in the headline) or a sliver (below the visibility threshold: ignored). Histogram: "
        "prompts per 15-degree bin. The benchmark's rule: "
        f"`{docs_ref('benchmark', 'the-headline-measures-tracking-not-absence')}`.")
    d.table(["split", "prompts", "target spread p10 / median / p90 (deg)", "absent share",
             "sliver frames", "spread histogram"],
            [[f"{sp} ({group})", t["prompts"], _quantiles(t["spread_deg"]),
              f"{100 * t['absent_share']:.1f}%", t["frames_sliver"], _hist(t["spread_hist"])]
             for sp, st in stats for group, t in st.targets.items() if t.get("prompts")])
    reasons = [[sp, why, n] for sp, st in stats for why, n in st.not_prompted.items() if n]
    if reasons:
        d.p("Objects visible in a kept frame that got no prompt, by reason (`[prompts] "
            "objects` chooses among the instance classes: no wall, floor or ceiling):")
        d.table(["split", "reason", "objects"], reasons)


def _subsample(d: Doc, stats: RunStats) -> None:
    d.h(2, "Frame subsampling")
    d.table(["split", "scene", "frames in", "usable", "kept", "keep ratio (of usable)",
             "coverage"],
            [[sp, sid, sub["frames_in"], sub["usable"], sub["kept"], f"{sub['keep_ratio']:.3f}",
              f"{sub['coverage']:.4f}"]
             for sp, st in stats for sid, sub in sorted(st.subsample.items())])
    d.p("Coverage: area of mesh faces seen by the kept frames / area seen by all usable frames "
        "(low-resolution visibility pass).")


def _pose_fit(d: Doc, stats: RunStats) -> None:
    rows = []
    for sp, st in stats:
        for sid, pf in sorted(st.pose_fit.items()):
            if not pf["depth"]:
                rows.append([sp, sid, f"none: no depth stream ({stats.run['camera']}), no fit",
                             "-", "-", "-", "-", "-", "-"])
                continue
            rows.append([sp, sid, pf["depth"], pf["frames"], pf["median"], pf["min"],
                         pf["below"], pf["dropped"], pf["median_abs_m"]])
    d.h(2, "Pose fit")
    d.p("Per kept iPhone frame, the mesh's depth rendered at the LiDAR's 256x192 against the "
        "LiDAR depth: the share of pixels valid in both that agree within max(5 cm, 5%). Frames "
        f"below {FIT_FLAG} are counted; `--min-fit F` drops frames below F.")
    d.table(["split", "scene", "depth", "frames", "median fit", "min fit", f"< {FIT_FLAG}",
             "dropped", "median abs. diff (m)"], rows)


def _joins(d: Doc, stats: RunStats) -> None:
    d.h(2, "Text join report")
    d.table(["split", "read", "joined", *REASONS],
            [[sp, j["read"], j["joined"], *(j["rejected"][k] for k in REASONS)]
             for sp, j in [*((sp, st.join) for sp, st in stats),
                           (NOT_IN_RUN, stats.join_outside)]])


def _skipped(d: Doc, stats: RunStats) -> None:
    d.h(2, "Skipped scenes")
    d.ul([f"`{s}`: {why}" for s, why in sorted(stats.scenes_skipped().items())])
    d.h(2, "Not downloaded")
    missing = {sp: st.not_downloaded for sp, st in stats if st.not_downloaded}
    if not missing:
        d.p("none: every scene of the splits was there")
        return
    d.ul([f"{sp}: {len(ids)} of {stats.splits[sp].scenes_listed} scenes of the split file "
          "have no folder under data/: " + ", ".join(f"`{s}`" for s in ids[:20]) +
          (f" and {len(ids) - 20} more (all in run_report.json and stats.json)"
           if len(ids) > 20 else "")
          for sp, ids in missing.items()])


def _configuration(d: Doc, stats: RunStats) -> None:
    d.h(2, "Configuration")
    d.code("json", json.dumps(stats.run["configs"], indent=1, sort_keys=True))
    d.h(2, "Licenses")
    d.ul(["ScanNet++ data: the ScanNet++ Terms of Use apply to everything derived from it.",
          *(f"{v['name']}: {v['license']}" for v in SOURCES.values())])
    d.h(2, "Files")
    d.ul(["`shards/<split>/instrack-<split>-NNNNNN.tar`: WebDataset shards, one sample per clip "
          "(`<scene>_<clip>`), members below",
          "`shards/<split>.json`: wids manifest (url, nsamples, filesize, sha256)",
          "`stats.json`: these tables as data",
          "`croissant.json`: Croissant metadata (every tar with its sha256, a record set per "
          "split and per frame member)"])

def _reading(d: Doc, stats: RunStats) -> None:
    """The card's "Reading the shards" section (docs/formats.md has the same table,
    docs/loading.md the recipes)."""
    d.h(2, "Reading the shards")
    d.table(["member", "decodes to", "note"], [
        ["`json`", "dict", "frames (camera, cam_to_world, pose_fit), objects, prompts, "
         "provenance"],
        ["`fNNN.jpg`", "(H, W, 3) uint8 RGB", ""],
        ["`fNNN.inst.png`", "(H, W) **uint16** object id, 0 = background", "16-bit PNG"],
        ["`fNNN.depth.png`", "(H, W) **uint16** mm, 0 = invalid", "16-bit PNG"],
        ["`fNNN.valid.png`", "(H, W) uint8, 255 = usable, 0 = anonymized", ""],
        ["`fNNN.lidar.png` (frames with `lidar: true`)",
         "(192, 256) **uint16** mm sensor depth, 0 = invalid",
         "16-bit PNG; `Sample.lidar_mm` / `lidar_m`"],
        ["`fNNN.p2f.zrle` (`--with-pix2face`)", "(H, W) int32 face id, -1 = none",
         "P2F1 runs + zlib"]])
    d.p("Object ids go above 255: stock 8-bit image decoders (webdataset's `\"rgb8\"`, "
        "`\"pil\"`, `\"l\"`, `\"torch\"`) silently corrupt `inst.png` and `depth.png`. Use "
        "`instrack.data.InsTrack`, or put `instrack.data.wds_decoders()` before the stock spec: "
        "`WebDataset(urls).decode(*wds_decoders(), \"rgb8\")`; `np.array(PIL.Image.open(...))`, "
        "wids and Hugging Face `datasets` images decode the 16-bit maps right; "
        "`instrack.data.decode_p2f(bytes)` reads pixel-to-face members.")
    d.p("This directory is a dataset repository: `datasets.load_dataset(\"<this directory>\")` "
        "reads the header above (every shard of each split, the features: clips of any length "
        "load, a sample's frames past its length are None), and `croissant.json` (MLCommons "
        "Croissant 1.0) describes the same files for `mlcroissant` (set `CROISSANT_CACHE` per "
        "dataset: it caches extracted shards by their relative URL). `instrack verify --dataset "
        "<this directory>` checks the shards, the header and croissant.json.")
