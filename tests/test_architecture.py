"""The architecture's promises, checked: a stage is a module plus a pipeline entry, CLI options
follow the config dataclasses, no import cycle, no module over 600 lines, no function over 60
lines or with more than 7 positional parameters, a new data source is the Scene protocol."""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import typing
from pathlib import Path

import pytest

import instrack
from instrack.cli import build_parser, configure
from instrack.pack import FINAL_STEPS
from instrack.stages import STAGES
from recipes import recipe

PKG = Path(instrack.__file__).resolve().parent
REPO = PKG.parent
CONTRIBUTING = REPO / "docs" / "contributing.md"


def _recipe(name: str) -> str:
    return recipe(name).code


def test_a_new_stage_is_a_module_and_a_pipeline_entry(tiny_root, tmp_path):
    """docs/architecture.md's worked example, saved as instrack/stages/far.py of a copy of the
    package and listed in a pipeline file: it runs, has its option, its marker and its
    provenance."""
    root, summaries = tiny_root
    copy = tmp_path / "src"
    shutil.copytree(PKG, copy / "instrack", ignore=shutil.ignore_patterns("__pycache__"))
    for d in ("schemas", "pipelines"):
        shutil.copytree(REPO / d, copy / d)
    (copy / "instrack" / "stages" / "far.py").write_text(_recipe("new-stage"))
    text = (REPO / "pipelines" / "default.toml").read_text()
    text = text.replace('stages = ["subsample", "raster", "prompts", "text"]',
                        'stages = ["subsample", "raster", "prompts", "text", "far"]')
    assert '"far"' in text
    pipeline = tmp_path / "with_far.toml"
    pipeline.write_text(text + "\n[far]\nbeyond_m = 2.5\n")
    env = dict(os.environ, PYTHONPATH=str(copy))  # and cwd: python -m puts it first on sys.path
    cli = [sys.executable, "-m", "instrack.cli"]
    out = tmp_path / "out"
    r = subprocess.run(cli + ["run", "--scannetpp", str(root), "--out", str(out), "--quiet",
                              "--pipeline", str(pipeline), "--workers", "2"],
                       env=env, capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    for s in summaries:
        unit = out / "scenes" / s["scene_id"] / "far"
        marker = json.loads((unit / "_SUCCESS.json").read_text())
        assert marker["config"] == {"beyond_m": 2.5}
        share = json.loads((unit / "far.json").read_text())
        frames = json.loads((out / "scenes" / s["scene_id"] / "raster" / "frames.json")
                            .read_text())["frames"]
        assert sorted(share) == sorted(f["frame_id"] for f in frames)
        assert all(0.0 <= v <= 1.0 for v in share.values()) and any(v > 0 for v in share.values())
    manifest = json.loads((out / "shards" / "nvs_sem_val.json").read_text())
    tar = out / "shards" / manifest["shardlist"][0]["url"]
    import tarfile

    with tarfile.open(tar) as tf:
        meta = json.loads(tf.extractfile(next(m for m in tf if m.name.endswith(".json"))).read())
    assert "far" in meta["provenance"]["config_hash"]
    h = subprocess.run(cli + ["far", "--help"], env=env, capture_output=True, text=True,
                       cwd=tmp_path)
    assert h.returncode == 0 and "--beyond-m" in h.stdout and "--far-beyond-m" not in h.stdout
    assert "--far-m" in h.stdout  # the raster stage's option keeps its name


def _example(tp, default):
    """A value of type ``tp`` other than ``default``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:
        return next(a for a in args if a != default)
    if len([a for a in args if a is not type(None)]) == 1:
        tp = next(a for a in args if a is not type(None))
    if tp is bool:
        return not default
    if tp is int:
        return 3 if default != 3 else 4
    if tp is float:
        return 0.375 if default != 0.375 else 0.5
    if tp is tuple:
        return ("a", "b")
    if tp is str:
        return "x.txt" if default != "x.txt" else "y.txt"
    raise AssertionError(f"no example for {tp}")


def _as_arg(value) -> str:
    return ",".join(value) if isinstance(value, tuple) else str(value)


def test_every_config_field_is_an_option_that_reaches_the_config(tmp_path):
    parser = build_parser()
    for name, step in {**STAGES, **FINAL_STEPS}.items():
        cls = step.config_cls
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.name in getattr(cls, "hash_exclude", ()):
                continue  # inputs (text sources): options of their own
            value = _example(hints[f.name], f.default)
            flag = next(a.option_strings for a in parser._subparsers._group_actions[0]
                        .choices["run"]._actions if a.dest == f"cfg:{name}:{f.name}")
            argv = ["run", "--scannetpp", str(tmp_path), "--out", str(tmp_path / "o")]
            if isinstance(value, bool):
                argv.append(flag[0] if value else flag[1])
            else:
                argv += [flag[0], _as_arg(value)]
            _, run = configure(parser.parse_args(argv))
            assert getattr(run.configs[name], f.name) == value, (name, f.name, flag)


def test_field_docs_are_the_docstrings_under_each_field_and_reach_the_help(tmp_path,
                                                                          monkeypatch):
    from instrack.options import field_docs
    from instrack.stages.raster import RasterConfig

    src = tmp_path / "cfgmod.py"
    src.write_text(
        "from dataclasses import dataclass\n\n"
        "@dataclass\nclass Outer:\n"
        "    a: int = 1\n    \"\"\"The a,\n       on two lines.\"\"\"\n"
        "    b: int = 2\n"
        "    c: str = 'x'\n    \"\"\"The c.\"\"\"\n\n"
        "    @dataclass\n    class Inner:\n        d: float = 0.5\n        \"\"\"The d.\"\"\"\n")
    spec = importlib.util.spec_from_file_location("cfgmod", src)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "cfgmod", mod)  # where inspect finds a class's file
    spec.loader.exec_module(mod)
    assert field_docs(mod.Outer) == {"a": "The a, on two lines.", "c": "The c."}
    assert field_docs(mod.Outer.Inner) == {"d": "The d."}
    assert field_docs(int) == {}  # no source: no docs, no error
    # a real config class: each documented field's text is its option's help
    docs = field_docs(RasterConfig)
    assert docs["jpeg_quality"] and docs["deflate_level"]
    run = build_parser()._subparsers._group_actions[0].choices["run"]
    helps = {a.dest: a.help for a in run._actions}
    for name, text in docs.items():
        if f"cfg:raster:{name}" in helps:
            assert text.replace("%", "%%") in helps[f"cfg:raster:{name}"], name


def _modules():
    for p in sorted(PKG.rglob("*.py")):
        mod = ".".join(p.relative_to(PKG.parent).with_suffix("").parts)
        yield (mod[: -len(".__init__")] if mod.endswith(".__init__") else mod), p


def _imports(mod: str, path: Path, known: set) -> set:
    out = set()
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = mod.split(".") if is_pkg else mod.split(".")[:-1]
            if node.level:
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [target] + [f"{target}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out |= {n for n in names if n in known and n != mod}
    return out


def _registry_edges(mods: dict) -> dict:
    """A package whose __init__ imports its modules by name at run time (importlib over
    pkgutil.iter_modules: the stage registry) imports every module of the package."""
    out = {}
    for m, p in mods.items():
        text = p.read_text()
        if p.name == "__init__.py" and "iter_modules" in text and "import_module" in text:
            out[m] = {d for d in mods if d.startswith(m + ".") and d.count(".") == m.count(".") + 1}
    return out


def _with_parents(names: set, known: set) -> set:
    """Importing ``a.b.c`` runs ``a.b``'s __init__ first: the parents are imported too."""
    out = set(names)
    for n in names:
        parts = n.split(".")
        out |= {".".join(parts[:k]) for k in range(2, len(parts))} & known
    return out


def test_no_import_cycle():
    """Counting imports inside functions too (a cycle deferred to call time is still one), the
    modules a registry imports with importlib, and the packages an import runs."""
    mods = dict(_modules())
    known = set(mods)
    graph = {m: _with_parents(_imports(m, p, known), known) - {m} for m, p in mods.items()}
    # a module's own package __init__ has run before it: not an edge back
    graph = {m: {d for d in ds if not m.startswith(d + ".")} for m, ds in graph.items()}
    registry = _registry_edges(mods)
    assert registry.get("instrack.stages"), "the stage registry is not seen"
    for m, ds in registry.items():
        graph[m] |= ds
    state: dict = {}

    def visit(m, stack):
        state[m] = "open"
        for d in sorted(graph[m]):
            if state.get(d) == "open":
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d, stack + [d])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_no_function_over_60_lines():
    long = [f"{p.relative_to(REPO)}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
            for _, p in _modules() for n in ast.walk(ast.parse(p.read_text()))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
            and n.end_lineno - n.lineno + 1 > 60]
    assert not long, long


def test_no_module_over_600_lines():
    long = [f"{p.relative_to(REPO)} ({p.read_text().count(chr(10))} lines)"
            for _, p in _modules() if p.read_text().count("\n") > 600]
    assert not long, long


def test_no_function_with_more_than_7_positional_parameters():
    """Past seven, a function takes a small record or keyword-only options (self and cls not
    counted)."""
    many = []
    for _, p in _modules():
        for n in ast.walk(ast.parse(p.read_text())):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                pos = [x.arg for x in n.args.posonlyargs + n.args.args
                       if x.arg not in ("self", "cls")]
                if len(pos) > 7:
                    many.append(f"{p.relative_to(REPO)}:{n.lineno} {n.name} ({len(pos)})")
    assert not many, many


def test_every_stage_record_is_declared_read_and_valid(pipeline_out):
    """Each stage module declares its JSON record (UnitRecord); a run's records read back
    through it and validate against the schema it names; a missing one is a DataError naming
    the scene and the file."""
    from instrack.errors import DataError
    from instrack.stages import prompts, raster, subsample, text
    from instrack.units import UnitRecord

    records = {"subsample": subsample.SELECTION, "raster": raster.FRAMES,
               "prompts": prompts.PROMPTS, "text": text.TEXT}
    assert all(isinstance(r, UnitRecord) for r in records.values())
    scenes = sorted((pipeline_out / "scenes").iterdir())
    for sd in scenes:
        for stage, rec in records.items():
            doc = rec.read(sd / stage)
            rec.validate(doc)
            assert rec.path(sd / stage).read_text() == json.dumps(
                doc, sort_keys=True, indent=rec.indent) + "\n"  # the one byte layout
    with pytest.raises(DataError) as e:
        raster.FRAMES.read(pipeline_out / "scenes" / "nosuchscene" / "raster")
    assert "scene nosuchscene" in str(e.value) and "frames.json" in str(e.value)


def test_one_camera_record_from_the_reader_to_the_loader(tiny_root, pipeline_out):
    """The reader's Camera, the raster record's ``camera`` and the shard frame's ``camera``
    are one shape (Camera.to_json); the loader gives back the reader's Camera exactly."""
    from instrack.data import InsTrack
    from instrack.scannetpp import ScannetppScene
    from instrack.stages import raster

    root, _ = tiny_root
    n = 0
    for split in ("nvs_sem_train", "nvs_sem_val"):
        for sample in InsTrack(pipeline_out, split).samples():
            scene = ScannetppScene(root, sample.meta["scene_id"])
            by_id = {f.frame_id: f for f in scene.frames(sample.meta["camera"])}
            recs = {f["frame_id"]: f for f in raster.read_frames_doc(
                pipeline_out / "scenes" / sample.meta["scene_id"] / "raster")["frames"]}
            for fr, cam in zip(sample.meta["frames"], sample.cameras):
                assert fr["camera"] == recs[fr["frame_id"]]["camera"] == cam.to_json()
                assert cam == by_id[fr["frame_id"]].camera
                n += 1
    assert n > 10


def test_synth_options_come_from_synthconfig(tmp_path, monkeypatch):
    """``instrack synth``'s scene settings are SynthConfig's fields (old names kept)."""
    import instrack.synth as synth
    from instrack.cli import main

    seen = {}

    def fake(root, n, seed, cfg, spec=None, progress=None, workers=1):
        seen.update(cfg=cfg, n=n, seed=seed)
        return []

    monkeypatch.setattr(synth, "synthesize", fake)
    assert main(["synth", str(tmp_path / "r"), "--scenes", "2", "--objects", "3",
                 "--extracted", "--offset-m", "1,2.5,-3", "--depth-encoding", "deflate-f32",
                 "--lap-jitter-m", "0.125", "--stamp-frames"]) == 0
    cfg = seen["cfg"]
    assert (cfg.n_objects, cfg.release_form, cfg.offset_m, cfg.depth_encoding) == (
        3, False, (1.0, 2.5, -3.0), "deflate-f32")
    assert cfg.lap_jitter_m == 0.125 and cfg.stamp_frames is True and seen["n"] == 2
    untouched = {f.name for f in dataclasses.fields(cfg)} - {
        "n_objects", "release_form", "offset_m", "depth_encoding", "lap_jitter_m", "stamp_frames"}
    assert all(getattr(cfg, k) == getattr(synth.SynthConfig(), k) for k in untouched)


def _sources() -> dict:
    return {p.relative_to(PKG).as_posix(): p.read_text() for p in PKG.rglob("*.py")}


@pytest.mark.parametrize("pattern, home", [
    (r"IMREAD_UNCHANGED", "codecs.py"),  # reading a PNG map: codecs.decode_png_map
    (r'"val": "nvs_sem_val"', "data.py"),  # split-name aliases: data.SPLIT_ALIASES
    (r'"instrack-synth\.json"', "lidar.py"),  # the synthetic-root marker: lidar.SYNTH_MARKER
    (r"target_keep[^\n]*= 0\.\d", "stages/subsample.py"),  # the keep ratio: SubsampleConfig
    (r"ProcessPoolExecutor\(", "executors.py"),  # one bounded process pool
    (r"def read_colmap_", "colmap.py"),  # the COLMAP text format
    # which synthetic scenes go to val: assign_splits
    (r'"nvs_sem_val" if k <', "synth/__init__.py"),
    (r"frPyObjects", "masks.py"),  # COCO RLE compression: masks.compress_counts
])
def test_a_convention_has_one_home(pattern, home):
    """Each of these is implemented once: the pattern appears in its home module only."""
    where = sorted(rel for rel, text in _sources().items() if re.search(pattern, text))
    assert where == [home], where


def test_no_module_imports_a_private_helper_of_another():
    """``from ..masks import _check_total`` and the like: a helper used across modules is
    public, named so, in its one home."""
    bad = []
    for rel, text in _sources().items():
        for m in re.finditer(r"^\s*from \.+[\w.]* import \(?([^)\n]*)", text, re.M):
            names = [n.strip().split(" as ")[0] for n in m.group(1).split(",")]
            bad += [f"{rel}: {n}" for n in names if n.startswith("_") and n != "__version__"]
    assert not bad, bad


def test_the_library_and_the_cli_split_synthetic_scenes_alike(tmp_path):
    """6 and 14 scenes: ``instrack synth --l3dd`` and ``synthesize`` put the same first quarter
    (rounded down) in validation (they disagreed there)."""
    from instrack.synth import assign_splits

    for n, n_val in ((1, 0), (2, 1), (3, 1), (6, 1), (8, 2), (14, 3)):
        got = assign_splits([f"s{k}" for k in range(n)])
        want = ["nvs_sem_val"] * n_val + ["nvs_sem_train"] * (n - n_val)
        assert [g["split"] for g in got] == want


def test_a_new_data_source_implements_the_scene_protocol_and_nothing_else(tmp_path):
    """A toy source that is not ScanNet++ (tests/toysource.py: a room made in memory, frames
    rendered on the fly, no file layout) runs through every stage and the packing, and its
    samples load: the stages call nothing but the Scene protocol."""
    import dataclasses as dc

    from instrack.data import InsTrack
    from instrack.executors import LocalPoolExecutor
    from instrack.pack import FINAL_STEPS, run_final
    from instrack.runner import RunContext, resolve_configs, run_stages
    from instrack.stages import STAGES

    sys.path.insert(0, str(Path(__file__).parent))
    from toysource import LABELS, ToySource

    (tmp_path / "toy.txt").write_text("toy\n")
    names = ["subsample", "raster", "prompts", "text"]
    configs = {n: STAGES[n].config_cls() for n in names}
    configs["shards"] = FINAL_STEPS["shards"].config_cls()
    configs["prompts"] = dc.replace(configs["prompts"], clip_frames=8, clip_stride=8)
    configs, policies = resolve_configs(STAGES, configs)  # as the driver does
    run = RunContext(ToySource(str(tmp_path)), str(tmp_path / "out"), configs=configs,
                     stage_policies=policies)
    ex = LocalPoolExecutor(2)
    try:
        summary = run_stages([STAGES[n] for n in names], run, ["toy-a", "toy-b"], ex)
    finally:
        ex.close()
    assert not summary.failed_scenes(), summary.failed_scenes()
    splits = {"nvs_sem_train": ["toy-a"], "nvs_sem_val": ["toy-b"]}
    assert run_final({"shards": FINAL_STEPS["shards"]}, run, splits, summary, True,
                     [STAGES[n] for n in names]) == 0
    samples = list(InsTrack(tmp_path / "out", "val").samples())
    assert samples and all(s.meta["scene_id"] == "toy-b" for s in samples)
    labels = {p["label"] for s in samples for p in s.meta["prompts"]}
    assert labels and labels <= set(LABELS.values())
    s = samples[0]
    assert s.rgb[0].shape == (72, 96, 3) and s.instance[0].max() in LABELS


def test_doctor_sizes_the_run_with_the_pipelines_keep_ratio(tmp_path):
    """The keep ratio is the subsample config's: doctor reads it from the pipeline the run
    will use, and its estimate grows with it."""
    from instrack.cost import TERMS, CostModel
    from instrack.doctor import SceneReport, pipeline_keep, scene_work
    from instrack.stages.subsample import SubsampleConfig

    assert pipeline_keep(None) == SubsampleConfig().target_keep
    p = tmp_path / "half.toml"
    p.write_text('stages = ["subsample"]\n[subsample]\ntarget_keep = 0.5\n')
    assert pipeline_keep(p) == 0.5
    r = SceneReport("s")
    r.faces, r.json_frames, r.frames_in, r.width, r.height = 1000, 100, 100, 192, 144
    model = CostModel({st: {t: 1e-6 for t in terms} for st, terms in TERMS.items()}, 0.2)
    a, b = (model.estimate(scene_work(r, k)) for k in (0.2, 0.5))
    assert scene_work(r, 0.5).kept == 50 and b > a


#: the layers above the packer (the views and the commands): nothing below them imports them
ABOVE_PACK = ("instrack.show", "instrack.browse", "instrack.bench", "instrack.cli")


def test_no_upward_import_from_the_stages_or_the_packer():
    """The packer, the stages and everything they use import no view or command (show,
    browse, bench, cli): the views render the packer's record, not the other way round."""
    mods = dict(_modules())
    known = set(mods)
    low = [m for m in mods if m.startswith(("instrack.pack", "instrack.stages",
                                            "instrack.raster", "instrack.scannetpp"))]
    bad = {m: sorted(t for t in _imports(m, mods[m], known) if t.startswith(ABOVE_PACK))
           for m in low}
    assert not {m: t for m, t in bad.items() if t}


def test_the_test_map_is_true():
    """Every module and test file the test map (docs/contributing.md) names exists, and every
    module of the package with a test file of its own name is in the map."""
    text = CONTRIBUTING.read_text()
    table = text[text.index("| module | tests |"):]
    table = table[:table.index("\n\n")]
    named = set(re.findall(r"`(test_\w+\.py)`", table))
    assert named and all((REPO / "tests" / n).is_file() for n in named), named
    for mod in re.findall(r"`((?:\w+/)*\w+(?:\.py|/))`", table):
        if not mod.startswith("test_"):
            assert any((base / mod.rstrip("/")).exists() for base in (REPO / "instrack", REPO)), mod
    own = {p.name for p in (REPO / "tests").glob("test_*.py")}
    assert own <= named, sorted(own - named)
