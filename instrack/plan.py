"""The estimate checked against runs, and a whole release planned: ``instrack doctor --report
OUT``, ``instrack doctor --plan``, and the estimates ``instrack run --cost-model FILE`` records.

A plan counts each scene's work (:class:`~instrack.cost.Work`: measured from the files where the
scene is downloaded, else the release's typical scene, :data:`~instrack.cost.TYPICAL_SIZE`,
with a frame count from :data:`~instrack.cost.TYPICAL_FRAMES`), estimates each scene's seconds
alone with the cost model, and schedules the scenes as the runner does
(:func:`~instrack.cost.schedule_chains`: scene-major chains, longest first, one per core). The
shard step runs after the units, in the driver, and adds its seconds per kept frame; the output
bytes are the calibration's bytes per kept pixel.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from .cost import TYPICAL_SIZE, CostModel, Work, schedule_chains, typical_frames
from .errors import DataError


def load_model(path: Path) -> CostModel:
    """The cost model of an ``instrack doctor --json`` file (or of a bare model's JSON)."""
    try:
        d = json.loads(Path(path).read_text())
        d = d.get("cost_model", d) if isinstance(d, dict) else None
        if not isinstance(d, dict) or "coef" not in d:
            raise DataError("holds no cost model (write one with `instrack doctor ROOT --json "
                            "FILE`, which calibrates)", path=path)
        return CostModel.from_json(d)
    except (OSError, UnicodeDecodeError, ValueError, TypeError) as exc:
        raise DataError(f"not a readable cost model ({exc})", path=path)


def scene_estimates(model: CostModel, scene_ids, work_of) -> dict:
    """scene id -> {stage: estimated seconds} for the scenes that can run (``work_of(scene_id)``:
    its Work, or None)."""
    out = {}
    for sid in scene_ids:
        w = work_of(sid)
        if w is not None:
            out[sid] = model.stage_seconds(w)
    return out


def attach_estimates(doc: dict, model_path: Path, work_of) -> None:
    """Add ``estimate_s`` to each unit of a run report that ran, from the model of
    ``model_path`` and each scene's work (``work_of(scene_id)``)."""
    scenes = sorted({r["scene_id"] for r in doc["results"]})
    est = scene_estimates(load_model(model_path), scenes, work_of)
    for r in doc["results"]:
        e = est.get(r["scene_id"], {}).get(r["stage"])
        if e is not None and r["status"] == "done":
            r["estimate_s"] = round(e, 3)
    doc["cost_model"] = str(model_path)


def stage_ratios(doc: dict) -> dict:
    """stage -> {"estimate_s", "seconds", "units"} over the units that ran with an estimate."""
    out: dict = {}
    for r in doc["results"]:
        if r["status"] == "done" and "estimate_s" in r:
            s = out.setdefault(r["stage"], {"estimate_s": 0.0, "seconds": 0.0, "units": 0})
            s["estimate_s"] += r["estimate_s"]
            s["seconds"] += r["seconds"]
            s["units"] += 1
    return out


def ratio_lines(doc: dict) -> list[str]:
    rows = stage_ratios(doc)
    if not rows:
        return []
    est = sum(v["estimate_s"] for v in rows.values())
    took = sum(v["seconds"] for v in rows.values())
    parts = [f"{st} {v['estimate_s'] / max(v['seconds'], 1e-9):.2f}x" for st, v in rows.items()]
    return [f"estimate / run: {est:.1f} s / {took:.1f} s = {est / max(took, 1e-9):.2f}x "
            f"({', '.join(parts)}; over {max(v['units'] for v in rows.values())} scene(s))"]


def print_report(out: Path, model_path: Path | None, work_of) -> int:
    """``doctor --report OUT``: each stage's estimate beside what the run's units took
    (``work_of(scene_id, target_keep)``: a scene's Work)."""
    path = Path(out) / "run_report.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"not a readable run report ({exc})", path=path)
    if model_path is not None:
        keep = _report_keep(doc)
        attach_estimates(doc, model_path, lambda s: work_of(s, keep))
    rows = stage_ratios(doc)
    if not rows:
        print(f"{path}: no unit with an estimate (run with --cost-model FILE, or give doctor "
              "--cost-model FILE)")
        return 1
    print(f"{'stage':<10} {'units':>5} {'estimate s':>11} {'run s':>9} {'ratio':>6}")
    for st, v in rows.items():
        print(f"{st:<10} {v['units']:>5} {v['estimate_s']:>11.1f} {v['seconds']:>9.1f} "
              f"{v['estimate_s'] / max(v['seconds'], 1e-9):>6.2f}")
    est = sum(v["estimate_s"] for v in rows.values())
    took = sum(v["seconds"] for v in rows.values())
    print(f"{'all':<10} {'':>5} {est:>11.1f} {took:>9.1f} {est / max(took, 1e-9):>6.2f}")
    return 0


def _report_keep(doc: dict) -> float:
    for r in doc["results"]:
        if r["stage"] == "subsample" and r.get("stats", {}).get("usable"):
            return r["stats"]["kept"] / r["stats"]["usable"]
    return 0.2


# ---------------------------------------------------------------------------------------------
# the plan
@dataclass(frozen=True)
class Plan:
    """A release sized: the arithmetic of ``doctor --plan`` (tested on hand-made tables)."""

    scenes: int
    measured: int
    kept_frames: int
    alone_s: list
    pack_s: float
    machines: dict
    """label -> (nodes, cores, wall seconds, idle share)"""
    units_bytes: float
    shards_bytes: float

    @property
    def chain_seconds(self) -> float:
        return float(sum(self.alone_s))


def make_plan(works: dict, measured: set, model: CostModel, machines: dict) -> Plan:
    """``works``: scene id -> Work; ``machines``: label -> (nodes, cores per node)."""
    alone = [model.estimate(w) for w in works.values()]
    kept = sum(w.kept for w in works.values())
    kept_px = sum(w.kept * w.pixels for w in works.values())
    pack = model.pack_fixed + model.pack_per_kept_pixel * kept_px
    sized = {}
    for label, (nodes, cores) in machines.items():
        wall, idle = schedule_chains(alone, nodes, cores)
        sized[label] = (nodes, cores, wall + pack, idle)
    b = model.bytes_per_kept_pixel or {}
    return Plan(len(works), len(measured & set(works)), kept, alone, pack, sized,
                b.get("units", 0.0) * kept_px, b.get("shards", 0.0) * kept_px)


def release_works(root: Path, split_ids: dict, target_keep: float, work_of) -> tuple[dict, set]:
    """scene id -> Work for every scene of the split lists: measured (``work_of(scene_id)``)
    where the scene is under ``root/data``, else the typical scene; and the measured ones."""
    works, measured = {}, set()
    for sid in sorted({s for ids in split_ids.values() for s in ids}):
        w = None
        if (Path(root) / "data" / sid).is_dir():
            w = work_of(sid)
        if w is not None:
            measured.add(sid)
        else:
            n = typical_frames(sid)
            w = Work(TYPICAL_SIZE["faces"], n, n, max(1, round(target_keep * n)), n,
                     TYPICAL_SIZE["width"], TYPICAL_SIZE["height"])
        works[sid] = w
    return works, measured


def print_plan(p: Plan, split_ids: dict, model_source: str) -> None:
    from .cost import SHARED_RATE, TYPICAL_FRAMES

    n_split = ", ".join(f"{k} {len(v)}" for k, v in sorted(split_ids.items()))
    print(f"plan: {p.scenes} scenes ({n_split}): {p.measured} measured from their files, "
          f"{p.scenes - p.measured} not downloaded, sized as the release's typical scene "
          f"({TYPICAL_SIZE['width']}x{TYPICAL_SIZE['height']}, {TYPICAL_SIZE['faces']:,} faces, "
          f"frames drawn by scene id from the real L3DD validation file's "
          f"{min(TYPICAL_FRAMES):,}-{max(TYPICAL_FRAMES):,} per scene)")
    srt = sorted(p.alone_s)
    print(f"work: {p.kept_frames:,} kept frames; a scene alone on two cores: median "
          f"{srt[len(srt) // 2] / 60:.1f} min, longest {srt[-1] / 60:.1f} min; all scenes one "
          f"after another {p.chain_seconds / 3600:.1f} h (the cost model: {model_source})")
    for label, (nodes, cores, wall, idle) in p.machines.items():
        print(f"  {label}: {wall / 3600:.1f} h wall ({nodes} x {cores} cores, "
              f"{nodes * cores * wall / 3600:.0f} core-hours, {100 * idle:.1f}% idle at the "
              f"tail)")
    print(f"derived: scene-major chains, longest first, one per core (each stage reserves one "
          f"CPU); two chains on two cores each progress at {SHARED_RATE:.2f} of their speed "
          f"alone (benchmarks/cluster.py); the shard step after the units, "
          f"{p.pack_s / 3600:.2f} h in the driver, is in each wall time")
    print(f"output: per-scene units {p.units_bytes / 1e12:.2f} TB, shards "
          f"{p.shards_bytes / 1e12:.2f} TB (bytes per kept pixel measured in the calibration "
          "runs)")
