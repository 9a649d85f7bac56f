"""The ``instrack`` command line: ``synth``, ``run`` and each stage alone."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

log = logging.getLogger("instrack")


def _csv(s: str) -> list[str]:
    return [x for x in s.split(",") if x]


def add_run_options(p: argparse.ArgumentParser, stage: str | None = None) -> None:
    d = "(default: %(default)s)"
    p.add_argument("--scannetpp", required=True, type=Path, metavar="ROOT",
                   help="ScanNet++ dataset root (holds data/ and splits/)")
    p.add_argument("--out", required=True, type=Path, help="output root")
    p.add_argument("--split", action="append", default=None, metavar="NAME",
                   help="split file(s) to take scenes from, repeatable (default: nvs_sem_train "
                        "and nvs_sem_val; all scenes under data/ if there are no split files)")
    p.add_argument("--split-file", action="append", default=[], metavar="NAME=PATH",
                   help="override the file of split NAME")
    p.add_argument("--scenes", type=_csv, default=None, metavar="ID,...",
                   help="only these scene ids (default: every scene of the splits)")
    p.add_argument("--camera", choices=["iphone", "dslr"], default="iphone",
                   help=f"frame stream {d}")
    if stage is None:
        p.add_argument("--stages", type=_csv, default=None, metavar="NAME,...",
                       help="stages to run, per-scene ones and 'shards' (default: the "
                            "pipeline's list, then its final steps)")
    p.add_argument("--pipeline", default="default",
                   help=f"pipeline name in pipelines/ or a .toml path {d}")
    p.add_argument("--l3dd", action="append", default=[], type=Path, metavar="FILE",
                   help="L3DD json file(s) for text prompts, repeatable")
    p.add_argument("--surprise3d", action="append", default=[], type=Path, metavar="FILE",
                   help="SURPRISE3D json file(s) for text prompts, repeatable")
    p.add_argument("--workers", type=int, default=1, help=f"parallel scene workers {d}")
    p.add_argument("--executor", choices=["auto", "serial", "local", "ray"], default="auto",
                   help=f"auto = serial for 1 worker, a local process pool otherwise {d}")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster address (auto | HOST:PORT); default: start a local one")
    p.add_argument("--seed", type=int, default=0, help=f"global seed {d}")
    p.add_argument("--on-error", choices=["stop", "skip"], default="skip",
                   help=f"stop at the first failed scene, or record it and go on {d}")
    p.add_argument("--force", action="store_true", help="redo units that are complete")
    p.add_argument("--overlap", choices=["smallest", "last", "first"], default="smallest",
                   help=f"which segGroup owns a vertex in several {d}")
    p.add_argument("--face-policy", choices=["majority", "first_vertex"], default="majority",
                   help=f"face -> object rule {d}")
    p.add_argument("--pose-source", choices=["aligned", "colmap"], default="aligned",
                   help="iPhone poses: aligned_pose of pose_intrinsic_imu.json, or iphone/colmap "
                        f"(the toolkit's own; unregistered frames are dropped) {d}")
    p.add_argument("--rgb-source", choices=["auto", "video", "extracted"], default="auto",
                   help="iPhone RGB: decoded from rgb.mkv / rgb.mp4, or extracted rgb/*.jpg; "
                        f"auto = extracted frames when rgb/ holds JPEGs, else the video {d}")
    g = p.add_argument_group("stage settings (override the pipeline file)")
    g.add_argument("--mode", choices=["pose", "coverage", "uniform"], default=None,
                   help="subsample: selection rule (pipeline default: pose)")
    g.add_argument("--target-keep", type=float, default=None,
                   help="subsample: share of usable frames to keep (pipeline default: 0.2)")
    g.add_argument("--max-side", type=int, default=None,
                   help="raster: longer side of the maps in pixels (default: source size)")
    g.add_argument("--image-scale", type=float, default=None,
                   help="raster: scale of the maps relative to the source (alternative to "
                        "--max-side)")
    g.add_argument("--undistort", action="store_true", default=None,
                   help="raster: rasterize into the undistorted pinhole camera")
    g.add_argument("--backend", choices=["auto", "embree", "embree-packets", "open3d"],
                   default=None,
                   help="raster: ray caster (default: auto = embree-packets, the compiled "
                        "16-ray packet kernel, when it was built, else embree = embreex)")
    g.add_argument("--min-fit", type=float, default=None, metavar="F",
                   help="raster: drop iPhone frames whose pose fit (share of pixels where "
                        "rendered and LiDAR depth agree within max(5 cm, 5%%)) is below F "
                        "(default: measure and report only)")
    g.add_argument("--prompt-scope", choices=["scene", "clip"], default=None,
                   help="scene: one reference frame per object, five one-click point prompts, "
                        "a box and a mask (the paper's counts; the pipeline's default); clip: "
                        "a reference frame per (object, clip), one 5-click point prompt")
    g.add_argument("--with-pix2face", action="store_true", default=False,
                   help="shards: add fNNN.p2f.zrle members (int32 pixel-to-face, P2F1 runs + zlib)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    ap = argparse.ArgumentParser(prog="instrack", description="Regenerate the InsTrack dataset "
                                 "from scenes in the ScanNet++ layout.")
    ap.add_argument("--version", action="version", version=f"instrack {__version__}")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = ap.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="write synthetic scenes in the ScanNet++ layout")
    d = "(default: %(default)s)"
    s.add_argument("root", type=Path, help="dataset root to write")
    s.add_argument("--scenes", type=int, default=4, help=f"number of scenes {d}")
    s.add_argument("--seed", type=int, default=0, help=f"seed {d}")
    s.add_argument("--faces", type=int, default=20000, help=f"target faces per mesh {d}")
    s.add_argument("--frames", type=int, default=240, help=f"iPhone frames per scene {d}")
    s.add_argument("--image-stride", type=int, default=1,
                   help=f"write an RGB image for every k-th frame only {d}")
    s.add_argument("--width", type=int, default=192, help=f"iPhone image width, px {d}")
    s.add_argument("--height", type=int, default=144, help=f"iPhone image height, px {d}")
    s.add_argument("--objects", type=int, default=10, help=f"furniture per scene {d}")
    s.add_argument("--dslr-frames", type=int, default=24, help=f"DSLR images per scene {d}")
    s.add_argument("--laps", type=int, default=2, help=f"loops the iPhone walks {d}")
    s.add_argument("--offset-m", type=lambda t: tuple(float(x) for x in t.split(",")),
                   default=(0.0, 0.0, 0.0), help="translate scenes by X,Y,Z metres")
    s.add_argument("--extracted", action="store_true",
                   help="write the iPhone stream as extracted frames (rgb/*.jpg, depth/*.png, "
                        "rgb_masks/*.png) instead of the release form (rgb.mkv, depth.bin, "
                        "rgb_mask.mkv)")
    s.add_argument("--depth-encoding", choices=["lz4-u16", "deflate-f32", "deflate-f32-frames"],
                   default="lz4-u16", help=f"depth.bin encoding (release form) {d}")
    s.add_argument("--workers", type=int, default=1, help=f"scenes written in parallel {d}")
    s.add_argument("--stamp-frames", action="store_true",
                   help="draw each iPhone frame's number into its pixels (12-bit block code)")
    s.add_argument("--spec", type=Path, default=None,
                   help="JSON spec of scene ids, splits, object ids and labels")
    s.add_argument("--l3dd", type=Path, default=None, metavar="FILE",
                   help="take scene ids, object ids and labels from an L3DD file (the first "
                        "--scenes of its scenes; a quarter go to nvs_sem_val)")
    s.set_defaults(func=cmd_synth)

    r = sub.add_parser("run", help="run the pipeline's stages over scenes", epilog=EXIT_CODES,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_options(r)
    r.set_defaults(func=cmd_run, only_stage=None)
    from .stages import STAGES

    for name in STAGES:
        sp = sub.add_parser(name, help=f"run the {name} stage alone", epilog=EXIT_CODES,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
        add_run_options(sp, stage=name)
        sp.set_defaults(func=cmd_run, only_stage=name)
    v = sub.add_parser("verify", help="check every shard's size and sha256 against the manifest")
    v.add_argument("--dataset", type=Path, required=True, help="output root of a run")
    v.add_argument("--split", action="append", default=None,
                   help="split(s) to check (default: every manifest under shards/)")
    v.add_argument("--deep", action="store_true",
                   help="also decode every member of every sample and count the samples")
    v.set_defaults(func=cmd_verify)
    _add_extra_commands(sub)
    return ap


def deep_check(dataset: Path, split: str) -> list[str]:
    """Decode every member of every sample (and count samples against the manifest)."""
    from .data import InsTrack
    from .errors import DataError

    try:
        for s in InsTrack(dataset, split).samples():
            s.decode_all()
    except DataError as exc:
        return [str(exc)]
    return []


def cmd_verify(a) -> int:
    from .errors import DataError
    from .shards import verify_split

    splits = a.split or sorted(p.stem for p in (a.dataset / "shards").glob("*.json"))
    bad = 0
    for sp in splits:
        try:
            problems = verify_split(a.dataset, sp)
            if a.deep and not problems:
                problems = deep_check(a.dataset, sp)
        except DataError as exc:
            problems = [str(exc)]
        for p in problems:
            print(f"{sp}: {p}", file=sys.stderr)
        bad += bool(problems)
        if not problems:
            print(f"{sp}: ok")
    return 1 if bad or not splits else 0


def _add_extra_commands(sub) -> None:
    """Commands that live in their own modules (bench, show)."""
    for mod in EXTRA_COMMANDS:
        import importlib

        importlib.import_module(mod).add_commands(sub)


#: modules with an ``add_commands(subparsers)`` function
EXTRA_COMMANDS: list[str] = ["instrack.bench.cli", "instrack.show", "instrack.check",
                             "instrack.doctor"]


def cmd_synth(a) -> int:
    from .synth import SynthConfig, load_spec, synthesize

    cfg = SynthConfig(faces=a.faces, frames=a.frames, image_stride=a.image_stride,
                      width=a.width, height=a.height, n_objects=a.objects,
                      dslr_frames=a.dslr_frames, laps=a.laps, offset_m=a.offset_m,
                      release_form=not a.extracted, depth_encoding=a.depth_encoding,
                      stamp_frames=a.stamp_frames)
    spec = load_spec(a.spec) if a.spec else None
    if a.l3dd:
        from .l3ddspec import spec_from_l3dd

        spec = spec_from_l3dd(a.l3dd)[: a.scenes]
        n_val = max(1, len(spec) // 4) if len(spec) > 1 else 0
        for k, sc in enumerate(spec):
            sc["split"] = "nvs_sem_val" if k < n_val else "nvs_sem_train"
    bar = _bar(len(spec) if spec else a.scenes, "synth")
    out = synthesize(a.root, a.scenes, a.seed, cfg, spec,
                     progress=lambda k, n, sid: bar.update(1), workers=a.workers)
    bar.close()
    faces = sum(s["faces"] for s in out)
    print(f"wrote {len(out)} synthetic scenes ({faces} faces) to {a.root}")
    return 0


def _bar(total, desc, disable=False):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=disable, file=sys.stderr, leave=False)


def resolve_scenes(a) -> tuple[list[str], dict]:
    """Scene ids to run and {split name: [scene ids]}. A scene in two splits is an error."""
    from .errors import DataError
    from .scannetpp import ScenePaths, list_scenes, read_split, split_path

    overrides = dict(x.split("=", 1) for x in a.split_file)
    names = a.split or ["nvs_sem_train", "nvs_sem_val"]
    splits = {}
    for n in names:
        p = overrides.get(n)
        if p is None and not split_path(a.scannetpp, n).is_file():
            if a.split:  # asked for explicitly
                raise DataError(f"split {n!r} not found", path=split_path(a.scannetpp, n))
            continue
        splits[n] = read_split(a.scannetpp, n, p)
    owner = {}
    for n, ids in splits.items():
        for s in ids:
            if s in owner:
                raise DataError(f"scene {s} is in both split {owner[s]!r} and {n!r}")
            owner[s] = n
    if not splits:
        ids = list_scenes(a.scannetpp)
        splits = {"all": ids}
    scene_ids = [s for ids in splits.values() for s in ids]
    if a.scenes:
        unknown = [s for s in a.scenes if s not in scene_ids and
                   not ScenePaths(a.scannetpp, s).scene_dir.is_dir()]
        if unknown:
            raise DataError(f"unknown scene ids {unknown}",
                            path=ScenePaths(a.scannetpp, unknown[0]).scene_dir.parent)
        scene_ids = list(a.scenes)
        chosen = set(scene_ids)
        splits = {n: [s for s in ids if s in chosen] for n, ids in splits.items()}
        listed = {s for ids in splits.values() for s in ids}
        extra = [s for s in scene_ids if s not in listed]
        if extra:  # asked for by id but in no split file: their own split, never dropped
            splits["unsplit"] = extra
    return scene_ids, splits


def configure(a):
    """Pipeline + command-line overrides -> (Pipeline, RunContext)."""
    import dataclasses

    from .pipeline import load_pipeline, override
    from .runner import RunContext
    from .scannetpp import ScannetppSource

    pl = load_pipeline(a.pipeline)
    cfgs = dict(pl.configs)
    from .stages import STAGES

    from .final import FINAL_STEPS

    for name in STAGES:
        cfgs.setdefault(name, STAGES[name].config_cls())
    for name, (cls, _) in FINAL_STEPS.items():
        cfgs.setdefault(name, cls())
    cfgs["subsample"] = override(cfgs["subsample"], mode=a.mode, target_keep=a.target_keep)
    cfgs["raster"] = override(cfgs["raster"], max_side=a.max_side, undistort=a.undistort,
                              backend=a.backend, image_scale=a.image_scale, min_fit=a.min_fit)
    if "prompts" in cfgs:
        cfgs["prompts"] = override(cfgs["prompts"], scope=getattr(a, "prompt_scope", None))
    if "text" in cfgs and (a.l3dd or a.surprise3d):
        cfgs["text"] = dataclasses.replace(
            cfgs["text"], l3dd=tuple(str(p.resolve()) for p in a.l3dd),
            surprise3d=tuple(str(p.resolve()) for p in a.surprise3d))
    if "shards" in cfgs and a.with_pix2face:
        cfgs["shards"] = dataclasses.replace(cfgs["shards"], with_pix2face=True)
    source = ScannetppSource(str(a.scannetpp.resolve()), a.overlap, a.face_policy,
                             a.pose_source, a.rgb_source)
    run = RunContext(source, str(a.out.resolve()), a.camera, a.seed, cfgs,
                     after_unit=getattr(a, "after_unit", None))
    return pl, run


#: exit codes of ``instrack run`` (and each stage alone)
EXIT_CODES = """exit status:
  0  every scene was done (or already complete) and packed
  1  some scenes were skipped (listed on stderr, in run_report.json and the dataset card)
  2  the run could not start or had to stop: bad arguments or run-level inputs (split,
     pipeline or text source files), OUT not a writable directory, another run holding OUT's
     lock, disk full, permission denied, read-only file system"""


def check_out_dir(out: Path) -> None:
    """OUT (and OUT/shards) must be writable directories: EnvironmentProblem if not."""
    from .errors import EnvironmentProblem, environment_problem

    for p in (out, out / "shards"):
        if p.exists() and not p.is_dir():
            raise EnvironmentProblem("exists and is not a directory", p)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise environment_problem(exc, out) or EnvironmentProblem(str(exc), out)


def validate_run_inputs(run) -> None:
    """Run-level inputs, before any scene is touched: every text source file must parse as a
    list of records (DataError naming the file otherwise)."""
    from .errors import DataError
    from .textsources import read_source

    text = run.configs.get("text")
    for src in ("l3dd", "surprise3d"):
        for f in getattr(text, src, ()) if text is not None else ():
            p = Path(f)
            if not p.is_file():
                raise DataError(f"{src} file not found", path=p)
            try:
                read_source(src, p)
            except (ValueError, OSError) as exc:
                raise DataError(f"not a usable {src} file: {exc}", path=p)


def cmd_run(a) -> int:
    from .final import FINAL_STEPS
    from .runner import RunLock
    from .stages import STAGES

    scene_ids, splits = resolve_scenes(a)  # a DataError reaches main(): exit 2
    try:
        pl, run = configure(a)
    except (ValueError, FileNotFoundError, TypeError) as exc:
        print(f"error: pipeline: {exc}", file=sys.stderr)
        return 2
    if a.only_stage:
        names, finals = [a.only_stage], []
    elif a.stages:
        names = [n for n in a.stages if n not in FINAL_STEPS]
        finals = [n for n in a.stages if n in FINAL_STEPS]
    else:
        names, finals = list(pl.stages), list(pl.final)
    unknown = [n for n in names if n not in STAGES]
    if unknown:
        print(f"error: unknown stages {unknown} (known: {list(STAGES) + list(FINAL_STEPS)})",
              file=sys.stderr)
        return 2
    validate_run_inputs(run)  # a DataError reaches main(): exit 2, nothing written
    check_out_dir(a.out)  # an EnvironmentProblem reaches main(): exit 2
    with RunLock(a.out):
        return _run_locked(a, run, [STAGES[n] for n in names], names, finals, splits,
                           scene_ids, pl)


def _run_locked(a, run, stages, names, finals, splits, scene_ids, pl) -> int:
    from .executors import make_executor
    from .runner import StopRun, run_stages
    from .units import write_json_atomic

    try:
        ex = make_executor(a.executor, a.workers, **({"address": a.ray_address}
                                                      if a.executor == "ray" else {}))
    except ImportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    bars = {}

    def progress(stage, k, n, res):
        if a.quiet:
            return
        if res is None:
            bars[stage] = _bar(n, stage)
            return
        bars[stage].update(1)
        bars[stage].set_postfix_str(f"{res.scene_id} {res.status}")
        if k == n:
            bars[stage].close()

    status = 0
    try:
        summary = run_stages(stages, run, scene_ids, ex, a.force, a.on_error, progress)
    except StopRun as stop:
        summary = stop.summary
        print(f"error: {stop.result.reason}", file=sys.stderr)
        status = 2 if stop.environment else 1
    finally:
        ex.close()
    write_json_atomic(a.out / "run_report.json", summary.to_json())
    print(summary.table(names))
    if status == 0 and finals:
        from .final import run_final

        from .stages import STAGES

        status = run_final(finals, run, splits, summary, a, [STAGES[n] for n in pl.stages])
    failed = summary.failed_scenes()
    if status in (0, 1) and failed:
        print(f"{len(failed)} scene(s) skipped: {', '.join(sorted(failed))} (reasons above and "
              f"in {a.out / 'run_report.json'})", file=sys.stderr)
        status = 1
    return status


def main(argv: list[str] | None = None, after_unit=None) -> int:
    """The command line; ``after_unit``: the runner's fault-injection hook (tests only; see
    :class:`instrack.runner.RunContext`)."""
    ap = build_parser()
    a = ap.parse_args(argv)
    a.after_unit = after_unit
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    from .errors import DataError, EnvironmentProblem, environment_problem

    try:
        return a.func(a)
    except DataError as exc:  # bad input: one line naming scene and file, exit 2
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except EnvironmentProblem as exc:  # the machine, not the data
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # disk full or permissions outside a unit (shards, reports)
        env = environment_problem(exc)
        if env is None:
            raise
        print(f"error: {env}", file=sys.stderr)
        return 2


def entrypoint() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entrypoint()
