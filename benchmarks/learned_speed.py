"""The learned model's cost per prompt beside ``lift``'s, in one process on the same samples:
``bench run``'s whole per-sample path (decoding, sensor depth, the reference mask: GrabCut
for lift, the reference step for learned; tracking; scoring), each model warmed up first (its
checkpoint loaded, torch imported), one thread, as each ``--workers`` process runs.

    python benchmarks/learned_speed.py --dataset OUT --checkpoint CKPT [--samples 12]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--samples", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()

    import itertools

    import torch

    torch.set_num_threads(1)
    from instrack.bench.run import Job, process_sample
    from instrack.data import InsTrack, resolve_split

    split = resolve_split(a.dataset, a.split)
    samples = list(itertools.islice(InsTrack(a.dataset, split).samples(), a.samples))
    for s in samples:
        s.rgb, s.instance, s.valid, s.lidar_mm  # noqa: B018 - decoded once, for both
    n_prompts = sum(len(s.meta["prompts"]) for s in samples)
    import tempfile

    times = {"lift": [], "learned": []}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(a.repeats + 1):  # the first round warms both up
            for m in ("lift", "learned"):
                d = Path(tmp) / f"{m}{rep}"
                from instrack.bench.predictions import start_or_resume

                start_or_resume(d, {"model": m})
                job = Job(compute=((m, m),), dirs=((m, str(d)),),
                          options=(("checkpoint", str(a.checkpoint)),))
                t = time.perf_counter()
                for s in samples:
                    process_sample(s, job)
                if rep:
                    times[m].append(time.perf_counter() - t)
    best = {m: min(v) / n_prompts for m, v in times.items()}
    print(f"{len(samples)} samples, {n_prompts} prompts of {split}, best of {a.repeats}:")
    print("| model | ms per prompt | ratio to lift |")
    print("|---|---|---|")
    for m in ("lift", "learned"):
        print(f"| {m} | {1000 * best[m]:.1f} | {best[m] / best['lift']:.2f} |")


if __name__ == "__main__":
    main()
