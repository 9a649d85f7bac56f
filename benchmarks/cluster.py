"""Sizing a full regeneration (1,006 scenes) on N nodes x C cores, from measured per-scene costs.

    python benchmarks/cluster.py [--keep DIR] [--scenes 1006] [--seed 0]

The costs come from one release-form synthetic scene at the iPhone's 1920x1440 with a 2.1M-face
mesh, run with the default flags (``benchmarks/pipeline.py``'s scene and run; ``--keep DIR``
reuses one it kept): per unit its wall seconds and peak memory (``run_report.json``), per stage
the bytes it wrote, and the shards' bytes. A scene's cost is modelled as a fixed part (reading
the mesh and building its BVH, measured here) plus a part proportional to its iPhone frames;
the frame counts of the 1,006 scenes are drawn (seeded) from the real L3DD validation file's
50 scenes (the last frame each scene's records use: a lower bound of its video's length).
Scenes are scheduled scene-major (one chain per scene, as ``instrack run`` does), longest
first, on N x C slots: a chain reserves one core (its casts use two threads, and two chains on
two cores finish sooner than one at a time on both). What a scene costs on one core of a
busy node is measured too: the scene and a copy of it (hard links, another id) run by
``instrack run --workers 2`` on this machine's two cores, right after the scene alone; each
chain's wall time there, over its wall time alone on both cores, gives a chain's speed on a
shared core; a node's last chains speed up as their neighbours finish, up to their speed
alone (``schedule_shared``). The
table gives the hours to the last scene, the idle share of the cores (the tail, where cores
wait for the last long scenes), the memory a node needs, and the disk for units and shards;
the hours of the earlier scheduling, one chain per two cores, are printed beside it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from instrack.cost import longest_first, schedule_chains  # noqa: E402
from instrack.l3ddspec import spec_from_l3dd  # noqa: E402

L3DD = Path(__file__).resolve().parents[1] / "fixtures" / "l3dd_val_scannetpp.json"


def measured_run(keep: Path | None) -> tuple[Path, Path]:
    """(root, out) of a pipeline.py run at full size: reused from ``keep`` when it has one."""
    import subprocess

    work = keep or Path("/tmp/instrack-cluster")
    if not (work / "out" / "run_report.json").is_file():
        subprocess.run([sys.executable, str(Path(__file__).with_name("pipeline.py")), "--keep",
                        str(work)], check=True)
    return work / "root", work / "out"


def fixed_seconds(root: Path) -> float:
    """Reading a scene's mesh and annotation and building the packet caster's BVH."""
    from instrack.raster.casters import make_caster, resolve_backend
    from instrack.scannetpp import ScannetppScene

    sid = next((root / "data").iterdir()).name
    t0 = time.perf_counter()
    scene = ScannetppScene(root, sid)
    mesh = scene.mesh()
    scene.annotation()
    make_caster(mesh.vertices, mesh.faces, resolve_backend("auto"))
    return time.perf_counter() - t0


def chain_seconds(root: Path, sid: str) -> tuple[float, float]:
    """(alone, paired): a scene's chain wall seconds (its units' seconds) run alone,
    ``instrack run --workers 1``, and when it and a copy of it run at once, ``--workers 2``
    (the mean of the two chains), one right after the other (this VM's speed drifts). The copy:
    the scene's files hard-linked under a second id (the json files naming the id rewritten),
    in a temporary root beside ``root``."""
    import os
    import shutil
    import subprocess
    import tempfile

    twin = sid[:-1] + ("0" if sid[-1] != "0" else "1")
    cli = "import sys; from instrack.cli import main; sys.exit(main(sys.argv[1:]))"

    def chains(r: Path, out: Path, workers: int) -> dict:
        subprocess.run([sys.executable, "-c", cli, "run", "--scannetpp", str(r), "--out",
                        str(out), "--workers", str(workers), "--quiet"], check=True,
                       stdout=subprocess.DEVNULL)
        found: dict = {}
        for u in json.loads((out / "run_report.json").read_text())["results"]:
            if u["status"] == "done":
                found[u["scene_id"]] = found.get(u["scene_id"], 0.0) + u["seconds"]
        return found

    # beside the root: hard links need the same file system
    with tempfile.TemporaryDirectory(prefix="instrack-pair-", dir=root.parent) as tmp:
        alone = chains(root, Path(tmp) / "alone", 1)
        r2 = Path(tmp) / "root"
        shutil.copytree(root, r2, copy_function=os.link)
        dst = r2 / "data" / twin
        shutil.copytree(r2 / "data" / sid, dst, copy_function=os.link)
        for p in dst.rglob("*.json"):  # the annotation's sceneId fields
            text = p.read_text()
            if sid in text:
                p.unlink()
                p.write_text(text.replace(sid, twin))
        for split in (r2 / "splits").glob("*.txt"):
            ids = split.read_text().split()
            if sid in ids:
                split.unlink()
                split.write_text("\n".join(ids + [twin]) + "\n")
        paired = chains(r2, Path(tmp) / "paired", 2)
        if set(alone) != {sid} or len(paired) != 2:
            raise SystemExit(f"the timing runs did not run the scenes: {sorted(alone)}, "
                             f"{sorted(paired)}")
        return alone[sid], float(np.mean(list(paired.values())))


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", type=Path, default=None, help="a pipeline.py --keep directory")
    ap.add_argument("--scenes", type=int, default=1006)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    root, out = measured_run(a.keep)
    rep = json.loads((out / "run_report.json").read_text())
    units = [r for r in rep["results"] if r["status"] == "done"]
    sid = units[0]["scene_id"]
    frames_in = json.loads((out / "scenes" / sid / "subsample" / "subsample.json")
                           .read_text())["stats"]["frames_in"]
    wall = sum(r["seconds"] for r in units)
    peak = max(r["peak_rss_mb"] for r in units)
    fixed = fixed_seconds(root)
    per_frame = max(0.0, wall - fixed) / frames_in
    unit_bytes = du(out / "scenes" / sid) / frames_in
    shard_bytes = du(out / "shards") / frames_in
    lengths = np.array([s["frames"] for s in spec_from_l3dd(L3DD)], np.float64)
    rng = np.random.default_rng(a.seed)
    frames = rng.choice(lengths, size=a.scenes, replace=True)
    costs = fixed + per_frame * frames  # one chain alone on two cores
    alone, paired = chain_seconds(root, sid)
    per_core = costs * (paired / alone)  # one chain on one core of a busy node
    parts = ", ".join(f"{r['stage']} {r['seconds']:.1f}" for r in units)
    print(f"measured on scene {sid}: {frames_in} iPhone frames at full size, units "
          f"{wall:.1f} s in all ({parts}), "
          f"fixed part {fixed:.1f} s, {per_frame * 1000:.1f} ms per frame in; peak memory of "
          f"a unit {peak:.0f} MB; units {unit_bytes / 1e6:.2f} MB and shards "
          f"{shard_bytes / 1e6:.2f} MB per frame in; timed again, one after the other: the "
          f"scene's chain alone {alone:.1f} s, two chains at once on the two cores {paired:.1f} "
          f"s each ({2 * alone / paired:.2f}x the work per core-second)")
    print(f"{a.scenes} scenes with {frames.sum():,.0f} frames (per scene {np.median(frames):,.0f} "
          f"median, {frames.min():,.0f} to {frames.max():,.0f}; L3DD val lengths): "
          f"{per_core.sum() / 3600 / 2:.0f} hours of a 2-core machine running two chains "
          f"({costs.sum() / 3600:.0f} one chain at a time); units "
          f"{unit_bytes * frames.sum() / 1e12:.2f} TB, shards "
          f"{shard_bytes * frames.sum() / 1e12:.2f} TB\n")
    print("| nodes x cores | chains at once | hours | idle share (tail) | memory per node | "
          "hours, a chain per 2 cores |")
    print("|---|---|---|---|---|---|")
    for nodes, cores in ((1, 2), (1, 8), (1, 32), (4, 8), (4, 32), (16, 32), (64, 32)):
        slots = nodes * cores
        span, idle = schedule_chains(list(costs), nodes, cores, alone / paired)
        before = longest_first(list(costs), nodes * max(1, cores // 2))
        print(f"| {nodes} x {cores} | {slots} | {span / 3600:.1f} | {100 * idle:.1f}% | "
              f"{cores * peak / 1024:.1f} GB | {before / 3600:.1f} |")


if __name__ == "__main__":
    main()
