"""Scenes per hour: local pool with 1 and 2 workers and Ray with 2 workers, same scenes.

    python benchmarks/scale.py [--scenes 6] [--faces 60000] [--frames 300]

Runs the whole pipeline (per-scene stages and shards) from an empty output directory once per
executor and checks that all three produce identical shards.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from instrack.cli import main as cli  # noqa: E402
from instrack.synth import SynthConfig, synthesize  # noqa: E402


def shard_digest(out: Path) -> str:
    h = hashlib.sha256()
    for p in sorted((out / "shards").rglob("*")):
        if p.is_file():
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--faces", type=int, default=60000)
    ap.add_argument("--frames", type=int, default=300)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "root"
        synthesize(root, a.scenes, 0, SynthConfig(faces=a.faces, frames=a.frames, width=320,
                                                   height=240, dslr_frames=0, n_objects=12))
        rows = []
        for name, args in [("local pool, 1 worker", ["--workers", "1"]),
                           ("local pool, 2 workers", ["--workers", "2"]),
                           ("Ray, 2 workers", ["--executor", "ray", "--workers", "2"])]:
            out = Path(tmp) / name.replace(" ", "_").replace(",", "")
            t0 = time.perf_counter()
            rc = cli(["run", "--scannetpp", str(root), "--out", str(out), "--quiet", *args])
            dt = time.perf_counter() - t0
            assert rc == 0, name
            rows.append((name, dt, a.scenes / dt * 3600, shard_digest(out)))
    same = len({r[3] for r in rows}) == 1
    print(f"{a.scenes} synthetic scenes, {a.faces} faces, {a.frames} frames at 320x240\n")
    print("| executor | wall s | scenes / hour | x 1 worker |\n|---|---|---|---|")
    for name, dt, sph, _ in rows:
        print(f"| {name} | {dt:.1f} | {sph:.0f} | {rows[0][1] / dt:.2f} |")
    print(f"\nshards identical across executors: {same}")


if __name__ == "__main__":
    main()
