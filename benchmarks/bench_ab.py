"""Two checkouts' benchmark fast path on the same prepared dataset, back to back.

A virtual machine's speed drifts between runs (up to 50% an hour apart on the release
machine), so a speed-up is measured as a ratio of runs made one after the other: each
checkout's ``run_models(copy, flow, lift)`` from empty predictions (predict + score), then
again over its own predictions (scoring alone), in a fresh process with ``PYTHONPATH`` set to
that checkout. Prepare the dataset once with ``python benchmarks/bench.py --keep WORK
--prepare-only``.

    git worktree add /tmp/old v0.1.0-previous     # any older checkout with its kernel built
    python benchmarks/bench_ab.py --dataset WORK/instrack /tmp/old .
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = r"""
import json, sys, time
from pathlib import Path
import instrack
from instrack.bench.run import run_models
rep, dataset, split, workers = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], int(sys.argv[4])
dirs = {m: rep / m for m in ("copy", "flow", "lift")}
t = time.perf_counter()
r = run_models(dirs, dataset, split, workers=workers)
first = time.perf_counter() - t
t = time.perf_counter()
run_models(dirs, dataset, split, workers=workers)
print(json.dumps({"package": instrack.__file__, "predict_score": first,
                  "score": time.perf_counter() - t,
                  "s_miou": {m: r[m]["overall"]["s_miou"] for m in r}}))
"""


def run(checkout: Path, dataset: Path, split: str, workers: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="instrack-ab-") as rep:
        env = dict(os.environ, PYTHONPATH=str(checkout.resolve()))
        out = subprocess.run([sys.executable, "-c", CHILD, rep, str(dataset), split,
                              str(workers)], env=env, capture_output=True, text=True,
                             check=True, cwd=rep)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkouts", nargs="+", type=Path, help="old first, then new")
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="nvs_sem_val")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    from instrack.data import InsTrack

    n = sum(len(s.meta["prompts"]) for s in InsTrack(a.dataset, a.split).samples())
    rows = [(c, run(c, a.dataset, a.split, a.workers)) for c in a.checkouts]
    print(f"{n} prompts, --workers {a.workers}")
    print("| checkout | predict + score s | per prompt | scoring alone s | S-mIoU copy / flow / "
          "lift |")
    print("|---|---|---|---|---|")
    for c, r in rows:
        s = r["s_miou"]
        print(f"| {c} | {r['predict_score']:.1f} | {r['predict_score'] / n:.3f} | "
              f"{r['score']:.1f} | {s['copy']:.2f} / {s['flow']:.2f} / {s['lift']:.2f} |")
    base = rows[0][1]["predict_score"]
    for c, r in rows[1:]:
        print(f"{c} / {rows[0][0]}: {r['predict_score'] / base:.2f}x")


if __name__ == "__main__":
    main()
