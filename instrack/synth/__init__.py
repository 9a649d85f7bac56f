"""Synthetic scenes written in exactly the ScanNet++ on-disk layout (see :mod:`instrack.scannetpp`).

A scene is a closed room (floor, four walls, ceiling) with furniture-like instances (boxes,
cylinders, spheres; several sharing a label; some resting on others; some touching), one
segGroup that overlaps another object, unannotated surfaces (the ceiling and one clutter
object), an iPhone stream that walks the room in ``laps`` loops (dense, with revisits) and a
DSLR fisheye stream. Images are rendered from the mesh with the Embree caster, so every map the
pipeline makes can be checked against what was drawn.

Modules: :mod:`.config` (the settings), :mod:`.room` (geometry and annotation), :mod:`.capture`
(trajectories and what the cameras see), :mod:`.writers` (one scene's files); this module
writes a whole root (scenes, split lists, metadata).

Everything derives from ``(seed, scene_id)``: the same arguments give byte-identical files.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from ..scannetpp.layout import split_path
from .config import SynthConfig
from .room import FURNITURE, SURFACE_LABELS
from .capture import anon_mask, read_stamp, stamp_number
from .writers import write_ply, write_scene

__all__ = ["SynthConfig", "anon_mask", "assign_splits", "load_spec", "make_scene_ids", "read_stamp",
           "stamp_number", "synthesize", "write_ply", "write_scene"]


def make_scene_ids(n: int, seed: int) -> list[str]:
    """n distinct 10-hex-digit ids, as ScanNet++ scene ids look."""
    ids, k = [], 0
    while len(ids) < n:
        h = hashlib.sha256(f"instrack-synth:{seed}:{k}".encode()).hexdigest()[:10]
        if h not in ids:
            ids.append(h)
        k += 1
    return ids


#: a spec entry's integer settings (each a SynthConfig field)
SPEC_INTS = ("frames", "image_stride", "faces", "n_objects", "width", "height")


def load_spec(path: Path) -> list[dict]:
    """A spec: ``{"scenes": [{"scene_id", "split"?, "objects": [{"id", "label"}], "frames"?,
    "image_stride"?, "faces"?, "n_objects"?, "width"?, "height"?, "release_form"?}]}``;
    object ids and labels are used verbatim; a key given overrides the command's setting for
    that scene (so one root holds scenes of several sizes and forms)."""
    from ..errors import DataError

    try:
        d = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"not a readable JSON spec ({exc})", path=path)
    scenes = d.get("scenes") if isinstance(d, dict) else d
    if not isinstance(scenes, list):
        raise DataError("a spec is a list of scenes or {\"scenes\": [...]}", path=path)
    for k, sc in enumerate(scenes):
        problem = _spec_problem(sc)
        if problem:
            raise DataError(f"scene entry {k}: {problem}", path=path)
    return scenes


def _spec_problem(sc) -> str | None:
    """What is wrong with one spec entry, or None."""
    if not isinstance(sc, dict):
        return "not an object"
    if not isinstance(sc.get("scene_id"), str) or not sc["scene_id"]:
        return "scene_id must be a non-empty string"
    if sc.get("split", "nvs_sem_train") not in ("nvs_sem_train", "nvs_sem_val"):
        return f"split must be nvs_sem_train or nvs_sem_val, not {sc['split']!r}"
    for key in SPEC_INTS:
        v = sc.get(key, 1)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            return f"{key} must be a positive integer, not {v!r}"
    if not isinstance(sc.get("release_form", True), bool):
        return f"release_form must be true or false, not {sc['release_form']!r}"
    objs = sc.get("objects", [])
    if not isinstance(objs, list) or not all(
            isinstance(o, dict) and isinstance(o.get("id"), int) and o["id"] >= 1 and
            isinstance(o.get("label", ""), str) for o in objs):
        return "objects must be [{\"id\": positive int, \"label\": str}, ...]"
    return None


def _write_scene_job(args) -> dict:
    return write_scene(*args)


def assign_splits(scene_ids: list) -> list[dict]:
    """The one rule for which synthetic scenes go to validation: the first quarter (rounded
    down, at least one when there are two or more scenes), the rest to train."""
    n = len(scene_ids)
    n_val = max(1, n // 4) if n > 1 else 0
    return [{"scene_id": s, "split": "nvs_sem_val" if k < n_val else "nvs_sem_train"}
            for k, s in enumerate(scene_ids)]


def synthesize(root: Path, n_scenes: int = 4, seed: int = 0, cfg: SynthConfig | None = None,
               spec: list[dict] | None = None, progress=None, workers: int = 1) -> list[dict]:
    """Write a whole synthetic ScanNet++ root (scenes + split files + metadata); ``workers``
    processes write scenes in parallel."""
    from dataclasses import replace

    cfg = SynthConfig() if cfg is None else cfg
    root = Path(root)
    if spec is None:
        spec = assign_splits(make_scene_ids(n_scenes, seed))
    splits = {"nvs_sem_train": [], "nvs_sem_val": []}
    jobs = []
    for sc in spec:
        c = cfg
        for key in SPEC_INTS:
            if key in sc:
                c = replace(c, **{key: int(sc[key])})
        if "release_form" in sc:
            c = replace(c, release_form=bool(sc["release_form"]))
        objs = None
        if sc.get("objects"):
            objs = [(int(o["id"]), str(o["label"])) for o in sc["objects"]]
        jobs.append((root, sc["scene_id"], seed, c, objs))
        splits.setdefault(sc.get("split", "nvs_sem_train"), []).append(sc["scene_id"])
    from ..executors import pool_map

    out: list = [None] * len(jobs)
    for k, (i, summary) in enumerate(pool_map(_write_scene_job, jobs, workers,
                                              single_thread=False)):
        out[i] = summary  # scenes are independent: the same bytes in any order
        if progress:
            progress(k + 1, len(jobs), summary["scene_id"])
    for name, ids in splits.items():
        p = split_path(root, name)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("".join(f"{s}\n" for s in ids))
    meta = root / "metadata"
    meta.mkdir(parents=True, exist_ok=True)
    named = {lab for job in jobs for _, lab in (job[4] or [])}
    labels = sorted({lab for lab, _ in FURNITURE} | set(SURFACE_LABELS) | {"drawer"} | named)
    # as ScanNet++'s own lists: the semantic classes start with the surfaces, the instance
    # classes (the objects one prompts) hold none of them
    things = [x for x in labels if x.strip().lower() not in SURFACE_LABELS]
    (meta / "instance_classes.txt").write_text("".join(f"{x}\n" for x in things))
    (meta / "semantic_classes.txt").write_text("".join(
        f"{x}\n" for x in [*SURFACE_LABELS, *things]))
    from dataclasses import asdict

    # the marker tools read to know the data is synthetic (its LiDAR exact, for one)
    from ..lidar import SYNTH_MARKER

    (root / SYNTH_MARKER).write_text(json.dumps(
        {"generator": "instrack synth", "seed": seed, "config": asdict(cfg),
         "scenes": [sc["scene_id"] for sc in spec]}, indent=1, sort_keys=True, default=str) + "\n")
    return out
