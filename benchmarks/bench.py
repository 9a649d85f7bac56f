"""The PIST benchmark's speed: the fast path of ``instrack bench run`` against the slow
reference path, on a held-out synthetic scene at the real iPhone size.

The scene: the demo's validation scene (its objects from ``fixtures/l3dd_demo.json``) walked in
``--frames`` iPhone frames at 1920x1440 (the default 900 keep ~180 frames: clips of 24), its
L3DD records with ``frames_used`` rescaled onto that walk, and the default pipeline (scene
scope prompts, every visible record a text prompt). Then, in this process:

* the fast path, ``instrack bench run --model copy,flow,lift --workers W`` (each sample's frames
  decoded once, reference masks once per prompt for every model, flow fields once per sample,
  lift and flow on crops, RLE from crops, scoring on RLE), seconds per prompt;
* the slow reference path (:func:`instrack.bench.reference.run_reference`: each model and
  prompt computed on its own, on full frames, as the models were first written) on the same
  prompts, and the largest difference of any prediction and score.

    python benchmarks/bench.py                      # 900 frames, 1920x1440, 2 workers
    python benchmarks/bench.py --frames 300 --width 640 --height 480 --slow-prompts 40
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from instrack.cli import main
from instrack.l3ddspec import spec_from_l3dd
from instrack.synth import SynthConfig, synthesize

DEMO_L3DD = Path(__file__).resolve().parents[1] / "fixtures" / "l3dd_demo.json"
SCENE = "3f15a9266d"  # the demo's validation scene


def prepare(work: Path, frames: int, width: int, height: int, faces: int) -> tuple[Path, Path]:
    """(dataset root, L3DD file) of the benchmark scene, made once per work directory."""
    root, l3dd = work / "scannetpp", work / "l3dd.json"
    if not l3dd.is_file():
        raw = [r for r in json.loads(DEMO_L3DD.read_text()) if r["scene_id"] == SCENE]
        last = max(max(r["frames_used"]) for r in raw if r.get("frames_used"))
        for r in raw:  # the records' frame positions onto the shorter walk
            r["frames_used"] = [min(frames - 1, p * (frames - 1) // last)
                                for p in r.get("frames_used") or []]
        l3dd.write_text(json.dumps(raw))
    if not root.is_dir():
        spec = [dict(s, frames=frames, image_stride=1, split="nvs_sem_val")
                for s in spec_from_l3dd(DEMO_L3DD) if s["scene_id"] == SCENE]
        cfg = replace(SynthConfig(), faces=faces, width=width, height=height, dslr_frames=0)
        tmp = work / ".scannetpp.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        synthesize(tmp, spec=spec, cfg=cfg)
        tmp.rename(root)
    return root, l3dd


def build(work: Path, root: Path, l3dd: Path) -> Path:
    out = work / "instrack"
    if not (out / "shards" / "nvs_sem_val.json").is_file():
        assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet",
                     "--workers", "2", "--l3dd", str(l3dd)]) == 0
    return out


def compare(out: Path, root: Path, report: Path, workers: int, slow_prompts: int | None):
    import numpy as np

    from instrack.bench import reference
    from instrack.bench.metrics import aggregate, prompt_scores
    from instrack.bench.predictions import load_prediction
    from instrack.bench.run import run_models
    from instrack.data import InsTrack

    models = ("copy", "flow", "lift")
    samples = list(InsTrack(out, "nvs_sem_val").samples())
    n = sum(len(s.meta["prompts"]) for s in samples)
    fr = samples[0].meta["frames"][0]
    print(f"validation split: {len(samples)} samples, {n} prompts "
          f"({n / len(samples):.1f} per sample), {fr['camera']['width']}x{fr['camera']['height']}, "
          f"{np.mean([s.n_frames for s in samples]):.1f} frames per sample")
    shutil.rmtree(report, ignore_errors=True)
    dirs = {m: report / "predictions" / m for m in models}
    t = time.perf_counter()
    fast = run_models(dirs, out, "nvs_sem_val", workers=workers)
    t_fast = time.perf_counter() - t
    t = time.perf_counter()
    run_models(dirs, out, "nvs_sem_val", workers=workers)  # everything predicted: scoring
    t_score = time.perf_counter() - t
    rows = {m: {"slow": [], "fast": []} for m in models}
    same = {m: 0 for m in models}
    k, t_slow = 0, 0.0
    for item in InsTrack(out, "nvs_sem_val").prompts():
        if slow_prompts is not None and k >= slow_prompts:
            break
        k += 1
        for m in models:
            t = time.perf_counter()
            masks, _ = reference.predict(m, item)
            from instrack.bench.engine import frame_thresholds

            sc = prompt_scores(masks, item.gt_masks, item.prompt["ref_frame"], False,
                               item.sample.valid, frame_thresholds(item.sample))
            t_slow += time.perf_counter() - t
            pred = load_prediction(dirs[m], item)
            same[m] += all(np.array_equal(a, b) for a, b in zip(masks, pred))
            fs = prompt_scores(pred, item.gt_masks, item.prompt["ref_frame"], False,
                               item.sample.valid, frame_thresholds(item.sample))
            for key, v in (("slow", sc), ("fast", fs)):
                rows[m][key].append({"type": item.prompt["type"], "s_miou": v.s_miou,
                                     "s_sr": v.s_sr, "frame_iou": v.frame_iou})
    print("| path | prompts | seconds | seconds per prompt (copy + flow + lift) |")
    print("|---|---|---|---|")
    print(f"| fast, --workers {workers} (predict + score) | {n} | {t_fast:.1f} | "
          f"{t_fast / n:.3f} |")
    print(f"| fast, scoring alone (predictions there) | {n} | {t_score:.1f} | "
          f"{t_score / n:.3f} |")
    print(f"| slow reference path, 1 process | {k} | {t_slow:.1f} | {t_slow / k:.3f} |")
    print(f"speed-up per prompt: {t_slow / k / (t_fast / n):.1f}x (target: fast <= 0.2 s)")
    print("| model | identical predictions | S-mIoU slow | S-mIoU fast | overall S-mIoU (all "
          "prompts) |")
    print("|---|---|---|---|---|")
    for m in models:
        a, b = aggregate(rows[m]["slow"])["overall"], aggregate(rows[m]["fast"])["overall"]
        print(f"| {m} | {same[m]} / {k} | {a['s_miou']:.2f} | {b['s_miou']:.2f} | "
              f"{fast[m]['overall']['s_miou']:.2f} |")


def main_bench() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=900)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1440)
    ap.add_argument("--faces", type=int, default=300_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--slow-prompts", type=int, default=None,
                    help="run the slow path on the first N prompts only (default: all)")
    ap.add_argument("--keep", type=Path, default=None, help="work here and keep the files")
    ap.add_argument("--prepare-only", action="store_true")
    a = ap.parse_args()
    work = a.keep or Path(tempfile.mkdtemp(prefix="instrack-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    root, l3dd = prepare(work, a.frames, a.width, a.height, a.faces)
    out = build(work, root, l3dd)
    print(f"dataset ready in {time.perf_counter() - t:.0f} s: {out}")
    if a.prepare_only:
        return
    compare(out, root, work / "report", a.workers, a.slow_prompts)
    if a.keep is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main_bench()
