"""The ``instrack`` command line: ``synth``, ``run`` and each stage alone."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from .options import add_dataclass_options, csv_list, dataclass_overrides

log = logging.getLogger("instrack")




def add_run_options(p: argparse.ArgumentParser, stage: str | None = None) -> None:
    """The options of ``instrack run`` (and of each stage alone): what to run on, how to run
    it, the reader's policies and every stage setting (generated from the config classes)."""
    from .pack import FINAL_STEPS
    from .scannetpp import ScannetppSource
    from .stages import STAGES

    _add_scene_options(p, stage)
    _add_execution_options(p)
    add_dataclass_options(p.add_argument_group("reader policies (ScanNet++)"), "source",
                          ScannetppSource, skip=("root",))
    g = p.add_argument_group(
        "stage settings (each overrides the pipeline file's value; shown: the built-in default)")
    taken: set = set()  # a field name an earlier stage has: this stage's option is prefixed
    for name, st in {**STAGES, **FINAL_STEPS}.items():
        fields = {f.name for f in dataclasses.fields(st.config_cls)}
        add_dataclass_options(g, name, st.config_cls, shared=fields & taken, label=name)
        taken |= fields
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_scene_options(p, stage) -> None:
    d = "(default: %(default)s)"
    p.add_argument("--scannetpp", required=True, type=Path, metavar="ROOT",
                   help="ScanNet++ dataset root (holds data/ and splits/)")
    p.add_argument("--out", required=True, type=Path, help="output root")
    p.add_argument("--split", action="append", default=None, metavar="NAME",
                   help="split file(s) to take scenes from, repeatable (default: nvs_sem_train "
                        "and nvs_sem_val; all scenes under data/ if there are no split files)")
    p.add_argument("--split-file", action="append", default=[], metavar="NAME=PATH",
                   help="override the file of split NAME")
    p.add_argument("--scenes", type=csv_list, default=None, metavar="ID,...",
                   help="only these scene ids (default: every scene of the splits)")
    p.add_argument("--camera", choices=["iphone", "dslr"], default="iphone",
                   help=f"frame stream {d}")
    if stage is None:
        p.add_argument("--stages", type=csv_list, default=None, metavar="NAME,...",
                       help="stages to run, per-scene ones and 'shards' (default: the "
                            "pipeline's list, then its final steps)")
    p.add_argument("--pipeline", default="default",
                   help=f"pipeline name in pipelines/ or a .toml path {d}")
    p.add_argument("--l3dd", action="append", default=[], type=Path, metavar="FILE",
                   help="L3DD json file(s) for text prompts, repeatable")
    p.add_argument("--surprise3d", action="append", default=[], type=Path, metavar="FILE",
                   help="SURPRISE3D json file(s) for text prompts, repeatable")


def _add_execution_options(p) -> None:
    d = "(default: %(default)s)"
    p.add_argument("--workers", type=int, default=1, help=f"parallel scene workers {d}")
    p.add_argument("--executor", choices=["auto", "serial", "local", "ray"], default="auto",
                   help=f"auto = serial for 1 worker, a local process pool otherwise {d}")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster address (auto | HOST:PORT); default: start a local one")
    p.add_argument("--seed", type=int, default=0, help=f"global seed {d}")
    p.add_argument("--on-error", choices=["stop", "skip"], default="skip",
                   help=f"stop at the first failed scene, or record it and go on {d}")
    p.add_argument("--force", action="store_true", help="redo units that are complete")
    p.add_argument("--schedule", choices=["scene", "stage"], default="scene",
                   help="scene: each scene runs its stages as one chain, no scene waits for "
                   "another (its mesh read and its BVH built once); stage: every scene's stage "
                   "before the next stage starts (the order of earlier releases: for comparing, "
                   "and to see a whole stage's failures before the next runs); same bytes either "
                   "way "
                   f"{d}")
    p.add_argument("--allow-partial", action="store_true",
                   help="a split whose scenes are not all downloaded is a clean run (exit 0, "
                        "not 3); the card still says how many are missing")
    p.add_argument("--cost-model", type=Path, default=None, metavar="FILE",
                   help="an `instrack doctor --json` file: run_report.json then records each "
                        "unit's estimated seconds beside its measured ones, and the summary "
                        "prints the ratio per stage")


#: the command line's one registry: modules whose ``add_commands(subparsers)`` adds their
#: commands (this module: synth, run, one command per stage, verify)
COMMANDS = ("instrack.cli", "instrack.bench.cli", "instrack.show", "instrack.check",
            "instrack.doctor", "instrack.browse")


def build_parser() -> argparse.ArgumentParser:
    import importlib

    from . import __version__

    from . import docs_ref

    ap = argparse.ArgumentParser(
        prog="instrack", description="Regenerate the InsTrack dataset from scenes in the "
        "ScanNet++ layout.", formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"every command: instrack COMMAND --help\ndocumentation: {docs_ref('index')} in "
        "instrack's source; `make docs` builds it as a site (site/index.html)")
    ap.add_argument("--version", action="version", version=f"instrack {__version__}")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = ap.add_subparsers(dest="command", required=True)
    for mod in COMMANDS:
        importlib.import_module(mod).add_commands(sub)
    return ap


def add_commands(sub) -> None:
    _add_synth(sub)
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
    v.add_argument("--dataset", type=dataset_arg, required=True,
                   help="output root of a run: a directory, or its URL (http(s)://, s3://, any "
                        "fsspec URL)")
    v.add_argument("--split", action="append", default=None,
                   help="split(s) to check (default: every manifest under shards/)")
    v.add_argument("--deep", action="store_true",
                   help="also decode every member of every sample and count the samples")
    v.set_defaults(func=cmd_verify)


def _add_synth(sub) -> None:
    from .synth import SynthConfig

    s = sub.add_parser("synth", help="write synthetic scenes in the ScanNet++ layout")
    d = "(default: %(default)s)"
    s.add_argument("root", type=Path, help="dataset root to write")
    s.add_argument("--scenes", type=int, default=4, help=f"number of scenes {d}")
    s.add_argument("--seed", type=int, default=0, help=f"seed {d}")
    s.add_argument("--workers", type=int, default=1, help=f"scenes written in parallel {d}")
    s.add_argument("--spec", type=Path, default=None,
                   help="JSON spec of scene ids, splits, object ids and labels")
    s.add_argument("--l3dd", type=Path, default=None, metavar="FILE",
                   help="take scene ids, object ids and labels from an L3DD file (the first "
                        "--scenes of its scenes; a quarter go to nvs_sem_val)")
    g = s.add_argument_group("scene settings (SynthConfig)")
    g.add_argument("--extracted", dest="cfg:synth:release_form", action="store_false",
                   default=None, help="the same as --no-release-form")
    add_dataclass_options(g, "synth", SynthConfig)
    s.set_defaults(func=cmd_synth)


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


def dataset_arg(value: str):
    """A ``--dataset`` value: a URL as given, else a Path."""
    from .remote import is_url

    return value if is_url(value) else Path(value)


def cmd_verify(a) -> int:
    from .errors import DataError
    from .shards import verify_split

    from .pack.publish import dataset_splits

    splits = a.split or dataset_splits(a.dataset)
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
    from .pack.publish import check_publication

    problems = check_publication(a.dataset) if splits else []
    for p in problems:
        print(f"dataset repository: {p}", file=sys.stderr)
    if splits and not problems:
        print("dataset repository: ok (the card's header and croissant.json name every shard "
              "with its sha256)")
    return 1 if bad or problems or not splits else 0


def cmd_synth(a) -> int:
    from .synth import SynthConfig, assign_splits, load_spec, synthesize

    cfg = SynthConfig(**dataclass_overrides(a, "synth"))
    spec = load_spec(a.spec) if a.spec else None
    if a.l3dd:
        from .l3ddspec import spec_from_l3dd

        spec = spec_from_l3dd(a.l3dd)[: a.scenes]
        for sc, assigned in zip(spec, assign_splits([sc["scene_id"] for sc in spec])):
            sc["split"] = assigned["split"]
    bar = _bar(len(spec) if spec else a.scenes, "synth")
    out = synthesize(a.root, a.scenes, a.seed, cfg, spec,
                     progress=lambda k, n, sid: bar.update(1), workers=a.workers)
    bar.close()
    faces = sum(s["faces"] for s in out)
    print(f"wrote {len(out)} synthetic scenes ({faces} faces) to {a.root}")
    return 0


def _bar(total, desc, disable=False):
    from .progress import progress

    return progress(total=total, desc=desc, unit="scene", disable=disable)


def resolve_scenes(a):
    """The :class:`~instrack.scannetpp.Selection` the options name: the scene ids to run,
    {split name: [downloaded scene ids]}, what the splits list and what is not downloaded. A
    wrong root or an empty selection raises DataError (exit 2, nothing written)."""
    from .scannetpp import resolve_selection

    bad = [x for x in a.split_file if "=" not in x or not x.split("=", 1)[1]]
    if bad:
        from .errors import DataError

        raise DataError(f"--split-file takes NAME=PATH, got {bad[0]!r}")
    overrides = dict(x.split("=", 1) for x in a.split_file)
    return resolve_selection(a.scannetpp, a.split, overrides, a.scenes)


def report_not_downloaded(sel, root: Path) -> None:
    """ONE line for the split scenes absent from ``data/`` (a partial download)."""
    if not sel.missing_count:
        return
    parts = ", ".join(f"{n}: {len(sel.splits[n])} of {len(sel.listed[n])} downloaded"
                      for n in sel.listed if n in sel.not_downloaded)
    print(f"partial download: {sel.missing_count} scene(s) of the selected splits are not "
          f"under {Path(root) / 'data'} ({parts}); running the {len(sel.scene_ids)} that are "
          "(listed in run_report.json and the dataset card)", file=sys.stderr)


def configure(a, after_unit=None):
    """Pipeline + command-line overrides -> (Pipeline, RunContext); ``after_unit``: the
    runner's fault-injection hook (tests only)."""
    from .pack import FINAL_STEPS
    from .pipeline import load_pipeline
    from .runner import RunContext, resolve_configs
    from .scannetpp import ScannetppSource
    from .stages import STAGES

    pl = load_pipeline(a.pipeline)
    cfgs = dict(pl.configs)
    for name, step in {**STAGES, **FINAL_STEPS}.items():
        cfg = cfgs.get(name) or step.config_cls()
        cfgs[name] = dataclasses.replace(cfg, **dataclass_overrides(a, name))
    if "text" in cfgs and (a.l3dd or a.surprise3d):
        cfgs["text"] = dataclasses.replace(
            cfgs["text"], l3dd=tuple(str(p.resolve()) for p in a.l3dd),
            surprise3d=tuple(str(p.resolve()) for p in a.surprise3d))
    cfgs, stage_policies = resolve_configs(STAGES, cfgs)  # the caster, once, here
    source = ScannetppSource(str(a.scannetpp.resolve()), **dataclass_overrides(a, "source"))
    run = RunContext(source, str(a.out.resolve()), a.camera, a.seed, cfgs,
                     after_unit=after_unit, stage_policies=stage_policies)
    return pl, run


#: exit codes of ``instrack run`` (and each stage alone)
EXIT_CODES = """exit status:
  0  every scene was done (or already complete) and packed
  1  some scenes were skipped (listed on stderr, in run_report.json and the dataset card)
  2  the run could not start or had to stop, and nothing was written: bad arguments or
     run-level inputs (a --scannetpp root that does not exist or has no data/, a selection
     with no downloaded scene, split, pipeline or text source files), OUT not a writable
     directory, another run holding OUT's lock, disk full, permission denied, read-only file
     system
  3  every downloaded scene was done and packed, but the selected splits list scenes that are
     not under ROOT/data/ (a partial download: one line on stderr, the list in
     run_report.json, the splits marked partial in the card); --allow-partial makes this 0"""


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


def cmd_run(a, after_unit=None) -> int:
    from .pack import FINAL_STEPS
    from .stages import STAGES
    from .units import RunLock

    sel = resolve_scenes(a)  # a DataError reaches main(): exit 2
    report_not_downloaded(sel, a.scannetpp)
    try:
        # the caster resolved here, once; an EnvironmentProblem reaches main(): exit 2
        pl, run = configure(a, after_unit)
    except (ValueError, FileNotFoundError) as exc:  # the pipeline file's problems, named
        print(f"error: pipeline: {exc}", file=sys.stderr)
        return 2
    if run.caster == "embree":
        from .raster.casters import caster_note

        print(f"note: {caster_note(run.caster)}", file=sys.stderr)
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
    if getattr(a, "cost_model", None):
        from .plan import load_model

        load_model(a.cost_model)  # a DataError reaches main(): exit 2, nothing written
    check_out_dir(a.out)  # an EnvironmentProblem reaches main(): exit 2
    with RunLock(a.out):
        return _run_locked(a, run, _Plan(names, finals, sel, pl))


@dataclass(frozen=True)
class _Plan:
    """What ``instrack run`` is to do: the stages by name, the final steps, the scenes and
    their splits, the pipeline file's contents."""

    names: list
    finals: list
    selection: object
    """the scenes (:class:`~instrack.scannetpp.Selection`): ids, splits, what is missing"""
    pipeline: object


def _write_run_report(a, run, summary) -> None:
    """run_report.json, with each unit's estimate when the run was given --cost-model."""
    from .units import write_json_atomic

    doc = summary.to_json()
    if getattr(a, "cost_model", None):
        from .doctor import work_counter
        from .plan import attach_estimates, ratio_lines

        keep = getattr(run.configs.get("subsample"), "target_keep", None) or 0.2
        attach_estimates(doc, a.cost_model, work_counter(a.scannetpp, keep))
        for line in ratio_lines(doc):
            print(line, file=sys.stderr)
    write_json_atomic(a.out / "run_report.json", doc)


def _run_locked(a, run, plan: _Plan) -> int:
    from .runner import StopRun, run_stages
    from .stages import STAGES

    names, finals, pl, sel = plan.names, plan.finals, plan.pipeline, plan.selection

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
        summary = run_stages([STAGES[n] for n in names], run, sel.scene_ids, ex,
                             force=a.force, on_error=a.on_error,
                             progress=progress, schedule=getattr(a, "schedule", "scene"))
    except StopRun as stop:
        summary = stop.summary
        print(f"error: {stop.result.reason}", file=sys.stderr)
        status = 2 if stop.environment else 1
    finally:
        ex.close()
    summary.not_downloaded = sel.not_downloaded
    summary.listed = {n: len(ids) for n, ids in sel.listed.items()}
    _write_run_report(a, run, summary)
    print(summary.table(names))
    if status == 0 and finals:
        from .pack import FINAL_STEPS, run_final
        from .stages import STAGES

        status = run_final({n: FINAL_STEPS[n] for n in finals}, run, sel.splits, summary,
                           a.quiet, [STAGES[n] for n in pl.stages])
    failed = summary.failed_scenes()
    if status in (0, 1) and failed:
        print(f"{len(failed)} scene(s) skipped: {', '.join(sorted(failed))} (reasons above and "
              f"in {a.out / 'run_report.json'})", file=sys.stderr)
        status = 1
    n_missing = sel.missing_count
    if status == 0 and n_missing and not a.allow_partial:
        print(f"partial: {n_missing} scene(s) of the selected splits not downloaded; the "
              "splits are marked partial in the dataset card (exit 3; --allow-partial takes a "
              "partial split as complete)", file=sys.stderr)
        status = 3
    return status


def make_executor(kind: str = "auto", workers: int = 1, **kw):
    """``serial``, ``local`` (a process pool), ``ray``, or ``auto`` (serial for 1 worker)."""
    if kind == "ray":
        from .ray_executor import RayExecutor

        return RayExecutor(workers=workers, **kw)
    from .executors import LocalPoolExecutor, SerialExecutor

    if kind == "serial" or (kind == "auto" and workers <= 1):
        return SerialExecutor()
    if kind in ("local", "auto"):
        return LocalPoolExecutor(workers)
    raise ValueError(f"unknown executor {kind!r} (serial, local, ray)")


def main(argv: list[str] | None = None, after_unit=None) -> int:
    """The command line; ``after_unit``: the runner's fault-injection hook (tests only; see
    :class:`instrack.runner.RunContext`)."""
    ap = build_parser()
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    from .errors import DataError, EnvironmentProblem, environment_problem

    try:
        return a.func(a, after_unit=after_unit) if after_unit is not None else a.func(a)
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
