"""The learned model's learning curve: trained on the first 1, 2, 4, ... and all scenes of the
training split (``bench train --scenes N``), each scored with ``bench run`` on the validation
split beside the weight-free ``lift`` (and the floors), Overall S-mIoU printed as a Markdown
table and plotted.

    python benchmarks/learning_curve.py --dataset OUT --work out/curve [--workers 2]

Every checkpoint is trained with the defaults of ``instrack bench train`` and the same seed;
only the number of training scenes changes. Writes ``WORK/learning_curve.json`` and
``WORK/learning_curve.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--val", default="val")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--counts", default="1,2,4,all",
                    help="numbers of training scenes (all: the whole split)")
    a = ap.parse_args()

    from instrack.bench.learned import split_scenes
    from instrack.cli import main as cli
    from instrack.data import resolve_split

    n_all = len(split_scenes(a.dataset, resolve_split(a.dataset, a.split)))
    counts = sorted({n_all if c == "all" else min(int(c), n_all) for c in a.counts.split(",")})
    a.work.mkdir(parents=True, exist_ok=True)
    rows = []
    lift = None
    for n in counts:
        ck = a.work / f"learned-{n}.pt"
        t0 = time.perf_counter()
        assert cli(["bench", "train", "--dataset", str(a.dataset), "--split", a.split,
                    "--out", str(ck), "--seed", str(a.seed), "--workers", str(a.workers),
                    "--scenes", str(n)]) == 0
        seconds = time.perf_counter() - t0
        rep = a.work / f"bench-{n}"
        models = "lift,learned" if lift is None else "learned"
        assert cli(["bench", "run", "--model", models, "--checkpoint", str(ck), "--dataset",
                    str(a.dataset), "--split", a.val, "--report", str(rep), "--workers",
                    str(a.workers)]) == 0
        res = json.loads((rep / "results.json").read_text())
        if lift is None:
            lift = res["lift"]
        r = res["learned"]
        rows.append({"scenes": n, "train_seconds": seconds,
                     **{g: r[g]["s_miou"] for g in ("overall", "text", "point", "box", "mask")},
                     "overall_s_sr": r["overall"]["s_sr"]})
    doc = {"dataset": str(a.dataset), "lift": {g: lift[g]["s_miou"] for g in
                                               ("overall", "text", "point", "box", "mask")},
           "rows": rows}
    doc["lift"]["overall_s_sr"] = lift["overall"]["s_sr"]
    (a.work / "learning_curve.json").write_text(json.dumps(doc, indent=1) + "\n")

    def f(x):
        return "-" if x is None else f"{x:.1f}"

    print("| training scenes | train (s) | Overall S-mIoU | S-SR | Text | Point | Box | Mask |")
    print("|---|---|---|---|---|---|---|---|")
    lf = doc["lift"]
    print(f"| lift (no training) | - | {f(lf['overall'])} | {f(lf['overall_s_sr'])} | "
          f"{f(lf['text'])} | {f(lf['point'])} | {f(lf['box'])} | {f(lf['mask'])} |")
    for r in rows:
        print(f"| {r['scenes']} | {r['train_seconds']:.0f} | {f(r['overall'])} | "
              f"{f(r['overall_s_sr'])} | {f(r['text'])} | {f(r['point'])} | {f(r['box'])} | "
              f"{f(r['mask'])} |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=110)
    ax.plot([r["scenes"] for r in rows], [r["overall"] for r in rows], "o-", label="learned")
    ax.axhline(lf["overall"], color="grey", ls="--", label="lift (no training)")
    ax.set_xscale("log", base=2)
    ax.set_xticks([r["scenes"] for r in rows])
    ax.set_xticklabels([str(r["scenes"]) for r in rows])
    ax.set_xlabel("training scenes")
    ax.set_ylabel("validation Overall S-mIoU")
    ax.set_title("learning curve")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(a.work / "learning_curve.png")
    print(f"plot: {a.work / 'learning_curve.png'}")


if __name__ == "__main__":
    main()
