"""``instrack doctor``: what a ScanNet++-layout root holds, per scene, before a long run.

Per scene: which streams exist and in which form (iPhone RGB as video / extracted / both, the
LiDAR depth as depth.bin with its encoding or PNGs, anonymization masks, DSLR, iPhone colmap),
the frame counts of pose_intrinsic_imu.json and of the video, whether the annotation is there,
the mesh size, the release version the scene looks like (v1: rgb.mp4; v2: rgb.mkv) and an
estimate of what ``instrack run`` will cost. A scene that cannot run says why. Per root: each
scene's split (``splits/*.txt``), the split scenes not downloaded, the downloaded scenes in no
split, and the timestamp gaps of each ``rgb.mkv``.

The estimate (``instrack.cost``): each scene's work counted from its files (the frames the run
will really read and keep, the video frames it decodes, faces, pixels), times seconds per unit
of work fitted on this machine by running the pipeline on calibration scenes of the root's own
size class (``--cost-model FILE`` reuses a model an earlier ``--json`` wrote). ``--report OUT``
puts a finished run's units beside the estimate, per stage; ``--plan`` sizes a whole release
from its split lists.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

from . import docs_ref
from .errors import DataError

log = logging.getLogger(__name__)


@dataclass
class SceneReport:
    """What one scene holds. ``problems``: reasons it cannot run (empty = it can)."""

    scene_id: str
    split: str = "-"
    release: str = "?"
    rgb: str = "none"
    video_frames: int | None = None
    video_codec: str | None = None
    video_gaps: list = field(default_factory=list)
    """timestamp gaps of rgb.mkv: [decode index before the gap, missing time slots]"""
    json_frames: int | None = None
    depth: str = "none"
    depth_frames: int | None = None
    masks: str = "none"
    dslr_images: int = 0
    iphone_colmap: bool = False
    annotation: bool = False
    objects: int | None = None
    faces: int | None = None
    width: int | None = None
    height: int | None = None
    frames_in: int | None = None
    """posed frames the run will read (a JPEG in rgb/, or a video frame before its end)"""
    decoded: int | None = None
    """video frames the raster stage will decode (0 when rgb/ holds every frame it reads)"""
    estimate_s: float | None = None
    stage_estimate_s: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    problems: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def problem(self, msg: str, path) -> None:
        self.problems.append(f"{msg} ({path})")


def inspect_scene(root: Path, scene_id: str) -> SceneReport:
    """Look at one scene's files (headers, counts; no full decode but depth.bin's stream)."""
    from .scannetpp import ScenePaths

    p = ScenePaths(Path(root), scene_id)
    r = SceneReport(scene_id)
    if not p.scene_dir.is_dir():
        r.problem("scene directory not found", p.scene_dir)
        return r
    _inspect_scans(p, r)
    keys = _inspect_poses(p, r)
    _inspect_rgb(p, r, keys)
    _inspect_depth(p, r)
    r.masks = ("rgb_masks/*.png" if p.iphone_mask_dir.is_dir() else
               p.iphone_mask_video.name if p.iphone_mask_video.is_file() else "none")
    if p.dslr_images_dir.is_dir():
        r.dslr_images = len(list(p.dslr_images_dir.iterdir()))
    r.iphone_colmap = (p.iphone_colmap / "images.txt").is_file()
    return r


def _inspect_scans(p, r: SceneReport) -> None:
    from .ply import ply_header_counts

    try:
        counts = ply_header_counts(p.mesh, r.scene_id) if p.mesh.is_file() else None
        if counts is None:
            r.problem("mesh not found", p.mesh)
        else:
            r.faces = counts.get("face")
    except DataError as exc:
        r.problem(exc.detail, p.mesh)
    if not p.segments.is_file():
        r.problem("segments.json not found", p.segments)
    r.annotation = p.segments_anno.is_file()
    if not r.annotation:
        r.problem("no segments_anno.json (a test scene, or an incomplete download)",
                  p.segments_anno)
        return
    try:
        doc = json.loads(p.segments_anno.read_text())
        r.objects = len(doc.get("segGroups", []))
        if not r.objects:
            r.notes.append("segments_anno.json has no segGroups")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as exc:
        r.problem(f"segments_anno.json is not valid JSON ({exc})", p.segments_anno)


def _inspect_poses(p, r: SceneReport) -> list:
    if not p.iphone_poses.is_file():
        r.problem("pose_intrinsic_imu.json not found", p.iphone_poses)
        return []
    try:
        keys = list(json.loads(p.iphone_poses.read_text()))
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError) as exc:
        r.problem(f"pose_intrinsic_imu.json is not valid JSON ({exc})", p.iphone_poses)
        return []
    r.json_frames = len(keys)
    return keys


def _inspect_rgb(p, r: SceneReport, keys: list) -> None:
    from . import streams
    from .scannetpp.frames import first_image_size, frame_number

    has_video = p.iphone_video.is_file()
    jpgs = {q.stem for q in p.iphone_rgb_dir.glob("*.jpg")} if p.iphone_rgb_dir.is_dir() else set()
    n_jpg = len(jpgs)
    r.rgb = {(True, True): "both", (True, False): "video", (False, True): "extracted",
             (False, False): "none"}[(has_video, n_jpg > 0)]
    r.release = ("v1 (rgb.mp4)" if p.iphone_video.suffix == ".mp4" and has_video else
                 "v2 (rgb.mkv)" if has_video else "extracted only" if n_jpg else "?")
    if has_video:
        try:
            info = streams.video_info(p.iphone_video, r.scene_id)
            r.video_frames, r.video_codec = info.frames, info.codec
            r.width, r.height = info.width, info.height
            r.video_gaps = [list(g) for g in info.gaps]
            if info.gaps:
                where = ", ".join(f"{k} slot(s) after frame {a}" for a, k in info.gaps[:5])
                r.notes.append(
                    f"{p.iphone_video.name} has {len(info.gaps)} timestamp gap(s) ({where}"
                    f"{', ...' if len(info.gaps) > 5 else ''}): frame_%06d names a different "
                    "frame by decode index and by time slot; compare the rgb_ncc of "
                    "--frame-numbering decode and time in frames.json ("
                    f"{docs_ref('scannetpp', 'timestamp-gaps-what-to-do')})")
        except DataError as exc:
            r.problem(exc.detail, p.iphone_video)
    elif n_jpg:
        size = first_image_size(sorted(p.iphone_rgb_dir.glob("*.jpg"))[:3])
        if size:
            r.width, r.height = size
    else:
        r.problem("no iPhone RGB: neither rgb.mkv / rgb.mp4 nor rgb/*.jpg", p.iphone_dir)
    if n_jpg and keys:
        missing = sum(1 for k in keys if k not in jpgs)
        if missing:
            r.notes.append(
                f"rgb/ holds {len(keys) - missing} of {len(keys)} posed frames (the toolkit's "
                "COLMAP-only extraction writes the registered subset): " +
                (f"the other {missing} are decoded from {p.iphone_video.name}" if has_video
                 else f"the other {missing} have no image (dropped)"))
    if keys:
        from .cost import count_work

        w = count_work(keys, jpgs, r.video_frames if has_video else None, 0, 0, 0, 0.0)
        r.frames_in, r.decoded = w.frames_in, w.decoded
    if r.video_frames is not None and keys:
        last = max((frame_number(k) or 0) for k in keys)
        past = sum(1 for k in keys if (frame_number(k) or 0) >= r.video_frames)
        if past:
            r.notes.append(f"{past} posed frames past the end of the video (dropped)")
        if r.video_frames > last + 1:
            r.notes.append(f"{r.video_frames - last - 1} video frames without a pose (ignored)")


def _inspect_depth(p, r: SceneReport) -> None:
    from . import streams
    from .scannetpp.pixels import depth_form

    form = depth_form(p)
    if form == "bin":
        try:
            enc, n = streams.count_depth_bin(p.iphone_depth_bin, r.scene_id)
            r.depth, r.depth_frames = f"depth.bin ({enc})", n
        except DataError as exc:
            r.problem(exc.detail, p.iphone_depth_bin)
            r.depth = "depth.bin (broken)"
    elif form == "png":
        r.depth = "depth/*.png"
        r.depth_frames = len(list(p.iphone_depth_dir.glob("*.png")))
    else:
        r.notes.append("no LiDAR depth: no pose fit")


# ---------------------------------------------------------------------------------------------
# cost
def work_counter(root: Path, target_keep: float):
    """``scene_id -> Work`` (None when it cannot run) for the scenes under ``root``."""
    return lambda sid: scene_work(inspect_scene(Path(root), sid), target_keep)


def scene_work(r: SceneReport, target_keep: float):
    """The scene's :class:`~instrack.cost.Work` for a run keeping ``target_keep`` of the frames
    it reads; None when the scene cannot run or its counts are unknown."""
    from .cost import Work

    if not r.ok or not r.faces or not r.frames_in or not r.width:
        return None
    kept = max(1, round(target_keep * r.frames_in))
    return Work(r.faces, r.json_frames or 0, r.frames_in, kept, r.decoded or 0, r.width,
                r.height)


# ---------------------------------------------------------------------------------------------
# the command
def add_commands(sub) -> None:
    c = sub.add_parser("doctor", help="what each scene of a root holds, whether it can run, "
                                      "and what a run will cost")
    c.add_argument("root", type=Path, help="ScanNet++ dataset root (holds data/)")
    c.add_argument("--scenes", default=None, help="comma-separated ids (default: all)")
    c.add_argument("--json", type=Path, default=None, metavar="FILE",
                   help="also write the reports as JSON")
    c.add_argument("--no-estimate", action="store_true",
                   help="skip the calibration and the cost estimate")
    c.add_argument("--pipeline", type=Path, default=None,
                   help="the pipeline file the run will use (its subsample keep ratio sizes "
                        "the estimate; default: the built-in pipeline)")
    c.add_argument("--cost-model", type=Path, default=None, metavar="FILE",
                   help="reuse the cost model of an earlier `doctor --json FILE` (no "
                        "calibration)")
    c.add_argument("--calibration-dir", type=Path, default=None, metavar="DIR",
                   help="write the calibration scenes and runs here and keep them (default: a "
                        "temporary directory)")
    c.add_argument("--calibration-repeats", type=int, default=3, metavar="N",
                   help="runs of each calibration scene, the median kept (default: "
                        "%(default)s)")
    c.add_argument("--recalibrate", action="store_true",
                   help="calibrate again even when this machine's model for the size class "
                        "is cached (~/.cache/instrack)")
    c.add_argument("--report", type=Path, default=None, metavar="OUT",
                   help="put a finished run's units (OUT/run_report.json) beside the estimate, "
                        "per stage")
    c.add_argument("--plan", action="store_true",
                   help="size the whole release of ROOT's split lists (--splits): machine-hours "
                        "here, the wall time on 1 machine, --plan-workers workers and a Ray "
                        "cluster of --nodes x --cores, the output's size")
    c.add_argument("--splits", type=Path, default=None, metavar="DIR",
                   help="the split lists for --plan (default: ROOT/splits)")
    c.add_argument("--plan-workers", type=int, default=8,
                   help="the one-machine pool the plan sizes (default: %(default)s)")
    c.add_argument("--nodes", type=int, default=4,
                   help="Ray nodes the plan sizes (default: %(default)s)")
    c.add_argument("--cores", type=int, default=8,
                   help="cores per Ray node (default: %(default)s)")
    c.set_defaults(func=cmd_doctor)


def _print_reports(reports) -> None:
    cols = ["scene", "split", "release", "rgb", "video", "gaps", "json", "depth", "masks",
            "dslr", "colmap", "objects", "faces", "est. s", "status"]
    rows = [[r.scene_id, r.split, r.release, r.rgb, _cell(r.video_frames),
             str(len(r.video_gaps)) if r.video_frames is not None else "-", _cell(r.json_frames),
             r.depth, r.masks, str(r.dslr_images), "yes" if r.iphone_colmap else "no",
             _cell(r.objects), _cell(r.faces), _cell(r.estimate_s),
             "ok" if r.ok else "CANNOT RUN"] for r in reports]
    widths = [max(len(c), *(len(row[k]) for row in rows)) for k, c in enumerate(cols)]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths)))
    for row in rows:
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)))
    for r in reports:
        for msg in r.problems:
            print(f"{r.scene_id}: cannot run: {msg}")
        for msg in r.notes:
            print(f"{r.scene_id}: note: {msg}")


def _cell(v) -> str:
    return "-" if v is None else str(v)


def split_membership(root: Path) -> dict[str, list[str]]:
    """Every ``splits/*.txt`` of the root: split name -> scene ids (as written)."""
    from .scannetpp import read_split

    d = Path(root) / "splits"
    return {f.stem: read_split(root, f.stem, f) for f in sorted(d.glob("*.txt"))} \
        if d.is_dir() else {}


def split_lines(splits: dict, downloaded: list[str]) -> list[str]:
    """What the split files say of this download: per split how many of its scenes are here
    (and which are not, up to 10), and the downloaded scenes in no split."""
    have, out = set(downloaded), []
    for name, ids in splits.items():
        missing = [s for s in ids if s not in have]
        line = f"split {name}: {len(ids) - len(missing)} of {len(ids)} scenes downloaded"
        if missing:
            line += (f"; not downloaded: {', '.join(missing[:10])}"
                     f"{f' and {len(missing) - 10} more' if len(missing) > 10 else ''}")
        out.append(line)
    listed = {s for ids in splits.values() for s in ids}
    nosplit = [s for s in downloaded if s not in listed]
    if splits and nosplit:
        out.append(f"in no split file: {len(nosplit)} downloaded scene(s): "
                   f"{', '.join(nosplit[:10])}{' ...' if len(nosplit) > 10 else ''}")
    return out


def _default_keep() -> float:
    from .stages.subsample import SubsampleConfig

    return SubsampleConfig().target_keep


def pipeline_keep(path: Path | None) -> float:
    """The share of usable frames the pipeline's subsample stage keeps (``target_keep``; its
    default when the pipeline leaves it unset)."""
    from .pipeline import load_pipeline
    from .stages.subsample import SubsampleConfig

    cfg = (load_pipeline(str(path) if path else "default").configs.get("subsample")
           or SubsampleConfig())
    return _default_keep() if cfg.target_keep is None else cfg.target_keep


def _determinism(caster: str) -> list[str]:
    from .raster.machine import determinism_lines

    return determinism_lines(caster)


def _print_machine():
    """Print what the run would use here (the caster, the instruction sets, the encoders);
    (the caster, the instruction sets)."""
    from .raster.casters import caster_note, resolve_backend
    from .raster.machine import determinism_lines, isa_report

    caster = resolve_backend("auto")
    print(f"{caster_note(caster, where=True)} (what `instrack run` uses with --backend auto)")
    isa = isa_report()
    print(f"instruction sets: this CPU {', '.join(isa['cpu']) or 'unknown'}; the packet kernel "
          f"pinned to {isa['embree_packets']}; embreex (--backend embree) runs {isa['embreex']}")
    for line in determinism_lines(caster):
        print(line)
    return caster, isa


def _cores() -> int:
    import os

    return os.cpu_count() or 1


def _cost_model(a, reports, keep: float):
    """The model to estimate with, and where it came from: --cost-model's file, or a
    calibration at the size class of the root's largest scene (frames, then mesh)."""
    from .plan import load_model

    if a.cost_model:
        return dataclasses.replace(load_model(a.cost_model), target_keep=keep), \
            str(a.cost_model)
    ok = [r for r in reports if r.ok and r.width and r.faces]
    big = max(ok, key=lambda r: (r.width * r.height, r.faces))
    video = bool(big.decoded)
    return _calibrated(a, (big.width, big.height, big.faces, video), keep), \
        f"calibrated here at {big.width}x{big.height}, {big.faces:,} faces, " \
        f"{'the release form' if video else 'extracted'}"


def model_cache_path(size: tuple):
    """Where this machine's model for a size class is kept: ``$XDG_CACHE_HOME/instrack`` (or
    ``~/.cache/instrack``), named by the package version, the CPU, the core count and the
    class."""
    import hashlib
    import os
    import platform

    from . import __version__
    from .cost import machine_name

    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "instrack"
    key = json.dumps([__version__, platform.processor(), machine_name(), list(size)])
    return base / f"cost-model-{hashlib.sha256(key.encode()).hexdigest()[:16]}.json"


def _calibrated(a, size: tuple, keep: float):
    """The model of ``size``'s class on this machine: the cached one unless --recalibrate,
    else a calibration (then cached)."""
    from .cost import CostModel
    from .units import write_json_atomic

    cache = model_cache_path(size)
    if cache.is_file() and not a.recalibrate and not a.calibration_dir:
        try:
            model = CostModel.from_json(json.loads(cache.read_text()))
            print(f"cost model: this machine's, calibrated earlier ({cache}; --recalibrate "
                  "measures again)", file=sys.stderr)
            return dataclasses.replace(model, target_keep=keep)
        except (OSError, ValueError, TypeError):
            pass  # unreadable: calibrate again
    model = _calibrate(a, size, keep)
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(cache, model.to_json())
    except OSError:
        pass  # a read-only home: no cache, the estimate stands
    return model


def _calibrate(a, size: tuple, keep: float):
    import tempfile

    from .cost import calibrate

    def say(msg):
        print(msg, file=sys.stderr, flush=True)

    def work_of(root, sid):
        return work_counter(root, keep)(sid)

    if a.calibration_dir:
        return calibrate(a.calibration_dir, size, keep, work_of, progress=say,
                         repeats=a.calibration_repeats)
    with tempfile.TemporaryDirectory(prefix="instrack-calibration-") as tmp:
        return calibrate(Path(tmp), size, keep, work_of, progress=say,
                         repeats=a.calibration_repeats)


def cmd_doctor(a) -> int:
    from .scannetpp import list_scenes
    from .scannetpp.layout import check_root

    try:
        keep = pipeline_keep(a.pipeline)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: pipeline: {exc}", file=sys.stderr)
        return 2
    try:
        if a.plan:
            return _cmd_plan(a, keep)
        check_root(a.root)
        if a.report:
            from .plan import print_report

            return print_report(a.report, a.cost_model,
                                lambda sid, keep: work_counter(a.root, keep)(sid))
    except DataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    splits = split_membership(a.root)
    downloaded = list_scenes(a.root)
    ids = a.scenes.split(",") if a.scenes else downloaded
    if not ids:
        print(f"error: no scenes under {Path(a.root) / 'data'}", file=sys.stderr)
        return 2
    owner = {s: n for n, sids in splits.items() for s in sids}
    reports = [inspect_scene(a.root, s) for s in ids]
    for r in reports:
        r.split = owner.get(r.scene_id, "none" if splits else "-")
    model, source = None, None
    if not a.no_estimate and any(r.ok for r in reports):
        try:
            model, source = _cost_model(a, reports, keep)
        except DataError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    for r in reports:
        w = scene_work(r, keep) if model else None
        if w is not None:
            r.stage_estimate_s = {k: round(v, 2) for k, v in model.stage_seconds(w).items()}
            r.estimate_s = round(model.estimate(w), 2)
    _print_reports(reports)
    for line in split_lines(splits, downloaded):
        print(line)
    caster, isa = _print_machine()
    total = sum(r.estimate_s or 0 for r in reports)
    if model:
        print(f"estimated `instrack run` time on this machine: {total / 3600:.2f} h "
              f"({total:.0f} s) for {sum(r.ok for r in reports)} scenes, each alone on "
              f"{_cores()} cores, the shard step not included (cost model: {source})")
    if a.json:
        have = set(downloaded)
        where = {"splits": {n: {"listed": len(sids), "not_downloaded":
                                [s for s in sids if s not in have]} for n, sids in splits.items()},
                 "no_split": [s for s in downloaded if splits and s not in owner]}
        _write_json(a.json, reports, where, model, total, (isa, caster))
    return 0 if all(r.ok for r in reports) else 1


def _write_json(path, reports, where: dict, model, total: float, machine: tuple) -> None:
    """doctor --json: the scenes, ``where`` (the splits' coverage), the cost model, the
    machine (instruction sets, caster)."""
    from .units import write_json_atomic

    isa, caster = machine
    doc = {"scenes": [dict(asdict(r), ok=r.ok) for r in reports], **where,
           "cost_model": model.to_json() if model else None, "estimate_total_s": total,
           "instruction_sets": isa, "bytes": _determinism(caster)}
    write_json_atomic(path, doc)


def _cmd_plan(a, keep: float) -> int:
    """``doctor --plan``: the release of the split lists sized on this machine."""
    from .cost import TYPICAL_SIZE
    from .plan import load_model, make_plan, print_plan, release_works
    from .scannetpp.layout import read_split

    splits_dir = a.splits or Path(a.root) / "splits"
    lists = sorted(splits_dir.glob("nvs_sem_*.txt")) if splits_dir.is_dir() else []
    if not lists:
        raise DataError("no nvs_sem_*.txt split lists (give --splits DIR)", path=splits_dir)
    split_ids = {f.stem: read_split(a.root, f.stem, f) for f in lists}
    works, measured = release_works(a.root, split_ids, keep, work_counter(a.root, keep))
    if a.cost_model:
        model = dataclasses.replace(load_model(a.cost_model), target_keep=keep)
        source = str(a.cost_model)
    else:
        big = max(works.values(), key=lambda w: (w.pixels, w.faces))
        size = (big.width, big.height, big.faces, bool(big.decoded)) if measured else tuple(
            TYPICAL_SIZE[k] for k in ("width", "height", "faces")) + (True,)
        model = _calibrated(a, size, keep)
        source = f"calibrated here at {size[0]}x{size[1]}, {size[2]:,} faces"
    cores = _cores()
    machines = {f"this machine ({cores} cores, --workers {cores})": (1, cores),
                f"one machine of {a.plan_workers} cores (--workers {a.plan_workers})":
                    (1, a.plan_workers),
                f"Ray, {a.nodes} nodes x {a.cores} cores": (a.nodes, a.cores)}
    p = make_plan(works, measured, model, machines)
    print_plan(p, split_ids, source)
    here = p.machines[next(iter(machines))][2]
    print(f"machine-hours on this machine: {here / 3600:.1f}")
    if a.json:
        from .units import write_json_atomic

        write_json_atomic(a.json, {"plan": {
            "scenes": p.scenes, "measured": p.measured, "kept_frames": p.kept_frames,
            "chain_seconds": p.chain_seconds, "pack_seconds": p.pack_s,
            "machines": [{"label": k, "nodes": v[0], "cores": v[1], "wall_s": v[2],
                          "idle": v[3]} for k, v in p.machines.items()],
            "units_bytes": p.units_bytes, "shards_bytes": p.shards_bytes},
            "cost_model": model.to_json()})
    return 0
