"""``instrack doctor``: what a ScanNet++-layout root holds, per scene, before a long run.

Per scene: which streams exist and in which form (iPhone RGB as video / extracted / both, the
LiDAR depth as depth.bin with its encoding or PNGs, anonymization masks, DSLR, iPhone colmap),
the frame counts of pose_intrinsic_imu.json and of the video, whether the annotation is there,
the mesh size, the release version the scene looks like (v1: rgb.mp4; v2: rgb.mkv) and an
estimate of what ``instrack run`` will cost. A scene that cannot run says why. Per root: each
scene's split (``splits/*.txt``), the split scenes not downloaded, the downloaded scenes in no
split, and the timestamp gaps of each ``rgb.mkv``.

The cost model is calibrated on this machine at the start of each doctor run, on the first
scene that can run: the time to read its mesh and build the caster (per face), the per-frame
cost of the subsampling visibility pass, the per-pixel cost of a kept frame through the
raster stage (cast, maps, encoding) and the per-pixel cost of decoding video frames. Each
scene's estimate is then ``mesh + frames_in * visibility + kept * raster + decoded * decode``,
with ``kept = target_keep * usable frames``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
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
    estimate_s: float | None = None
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
    n_jpg = len(list(p.iphone_rgb_dir.glob("*.jpg"))) if p.iphone_rgb_dir.is_dir() else 0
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
        missing = sum(1 for k in keys if not p.iphone_rgb(k).is_file())
        if missing:
            r.notes.append(
                f"rgb/ holds {len(keys) - missing} of {len(keys)} posed frames (the toolkit's "
                "COLMAP-only extraction writes the registered subset): " +
                (f"the other {missing} are decoded from {p.iphone_video.name}" if has_video
                 else f"the other {missing} have no image (dropped)"))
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
@dataclass(frozen=True)
class CostModel:
    """Seconds per unit of work on this machine (see the module docstring)."""

    mesh_per_face: float
    visibility_per_frame: float
    raster_per_pixel: float
    decode_per_pixel: float
    target_keep: float = field(default_factory=lambda: _default_keep())
    """the subsample stage's share of frames kept (the pipeline's ``[subsample] target_keep``:
    :func:`pipeline_keep`)"""

    def estimate(self, r: SceneReport) -> float | None:
        if not r.ok or not r.faces or not r.json_frames or not r.width:
            return None
        n_in = r.json_frames if r.video_frames is None else min(r.json_frames, r.video_frames)
        kept = max(1, round(self.target_keep * n_in))
        px = r.width * r.height
        decoded = n_in if r.rgb == "video" else 0
        return (self.mesh_per_face * r.faces + self.visibility_per_frame * n_in +
                self.raster_per_pixel * px * kept + self.decode_per_pixel * px * decoded)


def calibrate(root: Path, scene_id: str, n_frames: int = 4) -> CostModel:
    """Time the pieces of a run on one scene (a few frames each)."""
    import tempfile

    from .scannetpp import ScannetppScene
    from .stages.raster import RasterConfig, SceneRasterizer
    from .stages.subsample import SubsampleConfig, visibility_pass

    scene = ScannetppScene(Path(root), scene_id)
    t0 = time.perf_counter()
    mesh, anno = scene.mesh(), scene.annotation()
    frames = [f for f in scene.frames("iphone") if not f.pose_problem and not f.image_problem]
    if not frames:
        raise DataError("no usable frame to calibrate on", scene=scene_id)
    pick = frames[:: max(1, len(frames) // n_frames)][:n_frames]
    with tempfile.TemporaryDirectory() as tmp:
        r = SceneRasterizer(mesh, anno, RasterConfig(), Path(tmp), Path(root))
        t_mesh = time.perf_counter() - t0
        t1 = time.perf_counter()
        visibility_pass(r.caster, pick, SubsampleConfig().visibility_max_side)
        t_vis = (time.perf_counter() - t1) / len(pick)
        data = list(scene.frame_data(pick, "iphone"))
        t2 = time.perf_counter()
        for fd in data:
            if fd.rgb is not None:
                r.process(fd)
        r.close()
        t_raster = (time.perf_counter() - t2) / len(data)
    px = pick[0].camera.width * pick[0].camera.height
    t_decode = 0.0
    if pick[0].video is not None:
        from .streams import iter_video_frames

        t3 = time.perf_counter()
        n = sum(1 for _ in iter_video_frames(pick[0].video, range(min(30, len(frames))),
                                             scene_id))
        t_decode = (time.perf_counter() - t3) / max(1, n)
    return CostModel(t_mesh / max(1, mesh.n_faces), t_vis, t_raster / px, t_decode / px)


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


def cmd_doctor(a) -> int:
    from .scannetpp import list_scenes
    from .scannetpp.layout import check_root

    try:
        check_root(a.root)
    except DataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        keep = pipeline_keep(a.pipeline)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: pipeline: {exc}", file=sys.stderr)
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
    model = None
    if not a.no_estimate:
        for r in reports:
            if r.ok:
                try:
                    model = dataclasses.replace(calibrate(a.root, r.scene_id),
                                                target_keep=keep)
                    break
                except DataError as exc:
                    r.problems.append(str(exc))
    for r in reports:
        est = model.estimate(r) if model else None
        r.estimate_s = round(est, 2) if est else None
    _print_reports(reports)
    for line in split_lines(splits, downloaded):
        print(line)
    caster, isa = _print_machine()
    total = sum(r.estimate_s or 0 for r in reports)
    if model:
        print(f"estimated `instrack run` time on this machine: {total / 3600:.2f} h "
              f"({total:.0f} s) for {sum(r.ok for r in reports)} scenes")
    if a.json:
        have = set(downloaded)
        doc = {"scenes": [dict(asdict(r), ok=r.ok) for r in reports],
               "splits": {n: {"listed": len(sids), "not_downloaded":
                              [s for s in sids if s not in have]} for n, sids in splits.items()},
               "no_split": [s for s in downloaded if splits and s not in owner],
               "cost_model": asdict(model) if model else None, "estimate_total_s": total,
               "instruction_sets": isa, "bytes": _determinism(caster)}
        from .units import write_json_atomic

        write_json_atomic(a.json, doc)
    return 0 if all(r.ok for r in reports) else 1
