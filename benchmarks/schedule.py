"""Scene-major against stage-major scheduling: the same scenes, workers and outputs.

Six synthetic release-form scenes of unequal size (frames and faces grow with the scene's
index: the slowest is several times the fastest, as real ScanNet++ scenes are), the default
pipeline from an empty output with ``--workers W``, once per schedule. Printed: wall seconds,
the workers' idle share (1 - busy unit seconds / (W x wall), from ``run_report.json``'s per-unit
start and end times), and whether the two outputs are byte-identical.

    python benchmarks/schedule.py                     # 6 scenes, 2 workers
    python benchmarks/schedule.py --scenes 8 --width 320 --height 240
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from instrack.cli import main
from instrack.synth import SynthConfig, assign_splits, make_scene_ids, synthesize


def digest(d: Path) -> dict:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


def prepare(root: Path, n: int, width: int, height: int) -> None:
    spec = assign_splits(make_scene_ids(n, 0))
    for k, sc in enumerate(spec):  # unequal sizes: the last scene ~6x the first
        sc.update(frames=60 + 60 * k, faces=5000 + 12000 * k)
    synthesize(root, spec=spec, cfg=replace(SynthConfig(), width=width, height=height,
                                            dslr_frames=0), workers=2)


def run(root: Path, out: Path, schedule: str, workers: int) -> dict:
    t = time.perf_counter()
    code = main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet",
                 "--workers", str(workers), "--schedule", schedule])
    wall = time.perf_counter() - t
    assert code == 0, code
    units = [r for r in json.loads((out / "run_report.json").read_text())["results"]
             if r["status"] == "done"]
    start = min(u["started"] for u in units)
    end = max(u["ended"] for u in units)
    busy = sum(u["ended"] - u["started"] for u in units)
    return {"wall": wall, "stages": end - start,
            "idle": 1 - busy / (workers * (end - start)),
            "digest": {**digest(out / "shards"), **digest(out / "scenes")}}


def main_bench() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=192)
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="instrack-schedule-"))
    try:
        prepare(work / "root", a.scenes, a.width, a.height)
        rows = {s: run(work / "root", work / s, s, a.workers) for s in ("stage", "scene")}
        print(f"{a.scenes} scenes of unequal size, {a.width}x{a.height}, --workers {a.workers}")
        print("| schedule | wall s | per-scene stages s | workers idle |")
        print("|---|---|---|---|")
        for s, r in rows.items():
            print(f"| {s}-major | {r['wall']:.1f} | {r['stages']:.1f} | {100 * r['idle']:.0f}% |")
        a, b = rows["scene"]["digest"], rows["stage"]["digest"]
        differ = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        print(f"scene / stage wall: {rows['scene']['wall'] / rows['stage']['wall']:.2f}; units "
              f"and shards byte-identical: {not differ} ({len(a)} files)" +
              (f"; differ: {differ[:8]}" if differ else ""))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main_bench()
