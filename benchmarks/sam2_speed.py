"""SAM 2 through the benchmark's tracker: seconds per prompt on one sample, three ways in the
same process: the adapter before (every frame encoded again for every prompt and direction,
SAM 2's one-frame cache, float32), its frames encoded once (float32: SAM 2's own arithmetic),
and encoded once in bfloat16 (autocast, the memory attention fused: instrack/bench/sam2_fused.py),
with the peak memory after each, and the bfloat16 masks compared with the float32 ones.

    python benchmarks/sam2_speed.py [--frames 24] [--width 1920 --height 1440] [--prompts 8]
                              [--before 1] [--float32 2] [--image-size 1024]
                              [--device cpu|cuda|auto]

The sample is made in memory: ``--frames`` JPEG frames of the release's size (a lit box moving
over a textured background). Random weights (``sam2.1_hiera_t``): the cost of the network is the
same with Meta's weights. The prompts are the release's mix (:func:`make_prompts`) on
reference frames across the clip, all distinct, so none is skipped as a repeat. ``--before N``
times N prompts the old way (each costs about a sample's worth of image encodes), ``--float32
N`` N prompts in float32 with the frames encoded once (0 skips either). Peak RSS is the
process's so far, so the bfloat16 run (the smallest) goes first.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from instrack.bench.sam2 import SAM2  # noqa: E402
from instrack.bench.trackers import TrackInput, make_tracker  # noqa: E402
from instrack.data import Sample  # noqa: E402


def make_sample(n: int, w: int, h: int) -> tuple[Sample, list]:
    import cv2

    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (h // 8, w // 8, 3), np.uint8), (5, 5), 2)
    base = cv2.resize(base, (w, h), interpolation=cv2.INTER_LINEAR)
    members, frames, boxes = {}, [], []
    for k in range(n):
        img = base.copy()
        x0, y0 = int(w * (0.1 + 0.6 * k / max(1, n - 1))), int(h * 0.3)
        x1, y1 = x0 + w // 6, y0 + h // 4
        img[y0:y1, x0:x1] = (230, 190, 70)
        boxes.append([x0, y0, x1 - 1, y1 - 1])
        jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])[1]
        members[f"f{k:03d}.jpg"] = jpg.tobytes()
        frames.append({"frame_id": f"frame_{k:06d}", "cam_to_world": np.eye(4).tolist(),
                       "camera": {"model": "PINHOLE", "width": w, "height": h,
                                  "params": [0.8 * w, 0.8 * w, w / 2, h / 2]}})
    sample = Sample("bench_0000", {"frames": frames, "prompts": [], "objects": []}, members)
    return sample, boxes


def make_prompts(n: int, boxes: list, frames: int, w: int, h: int) -> list[dict]:
    """``n`` prompts in the release's composition, every one a distinct input to SAM 2: per
    object a mask prompt, a box prompt and five one-click point prompts on the object's
    reference frame (seven an object; the objects' reference frames spread over the clip, each
    object's box shrunk by its index so no two are alike)."""
    from instrack.masks import encode_rle

    n_obj = -(-n // 7)
    refs = np.linspace(0, frames - 1, n_obj).round().astype(int)
    out = []
    for j in range(n):
        o, kind = divmod(j, 7)
        r = int(refs[o])
        x0, y0, x1, y1 = boxes[r]
        x0, y0, x1, y1 = x0 + o, y0 + o, x1 - o, y1 - o
        p = {"prompt_id": f"p{j}", "ref_frame": r, "object_ids": [o + 1], "clip": 0}
        if kind == 0:
            m = np.zeros((h, w), bool)
            m[y0:y1 + 1, x0:x1 + 1] = True
            p.update(type="mask", mask=encode_rle(m))
        elif kind == 1:
            p.update(type="box", box=[x0, y0, x1, y1])
        else:
            t = (kind - 1) / 6
            p.update(type="point", points=[[x0 + t * (x1 - x0) + o, y0 + (1 - t) * (y1 - y0)]])
        out.append(p)
    return out


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2


def timed(tracker, inputs) -> tuple[float, list]:
    t = time.perf_counter()
    rles = tracker.predict_rles(inputs, None)
    return (time.perf_counter() - t) / max(1, len(inputs)), rles


def mean_iou(a: list, b: list) -> float:
    from instrack.masks import decode_rle, iou

    return float(np.mean([iou(decode_rle(x), decode_rle(y)) for ra, rb in zip(a, b)
                          for x, y in zip(ra, rb)]))


def mask_prompts_back(inputs: list, rles: list) -> float:
    """The lowest IoU of a mask prompt's returned mask on its reference frame with the prompt
    (issue #42 asks >= 0.95); nan without mask prompts."""
    from instrack.masks import decode_rle, iou

    got = [iou(decode_rle(r[inp.ref_frame]), decode_rle(inp.prompt["mask"]))
           for inp, r in zip(inputs, rles) if inp.prompt["type"] == "mask"]
    return min(got) if got else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1440)
    ap.add_argument("--prompts", type=int, default=8)
    ap.add_argument("--before", type=int, default=1, help="prompts timed the old way")
    ap.add_argument("--float32", type=int, default=2, help="prompts timed in float32")
    ap.add_argument("--image-size", type=int, default=None, help="SAM 2's input (1024)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    import torch

    opts = {"random_weights": "true", "device": a.device}
    if a.image_size:
        opts["sam2_image_size"] = str(a.image_size)
    bf16 = make_tracker("sam2", dict(opts, sam2_dtype="bfloat16"))
    fp32 = make_tracker("sam2", dict(opts, sam2_dtype="float32"))
    sample, boxes = make_sample(a.frames, a.width, a.height)
    prompts = make_prompts(a.prompts, boxes, a.frames, a.width, a.height)
    work = SimpleNamespace(n=a.frames, depths=None)
    inputs = [TrackInput(sample, p, work) for p in prompts]
    bf16.predictor, fp32.predictor  # noqa: B018 - built before timing
    rss0 = peak_rss_gb()
    t_bf16, rles_bf16 = timed(bf16, inputs)
    rss_bf16 = peak_rss_gb()
    t_fp32, rles_fp32 = timed(fp32, inputs[: a.float32]) if a.float32 else (float("nan"), [])
    rss_fp32 = peak_rss_gb()
    SAM2.max_cached_frames = 0  # SAM 2's own one-frame cache: the adapter before
    t_before = (sum(timed(fp32, [inp])[0] for inp in inputs[: a.before]) / a.before
                if a.before else float("nan"))
    device = "cuda" if a.device == "auto" and torch.cuda.is_available() else a.device
    iou = mean_iou(rles_bf16[: a.float32], rles_fp32) if a.float32 else float("nan")
    res = {"frames": a.frames, "image": f"{a.width}x{a.height}", "device": device,
           "torch_threads": torch.get_num_threads(), "prompts_bfloat16": len(inputs),
           "prompts_float32": a.float32, "prompts_before": a.before,
           "s_per_prompt_before": t_before, "s_per_prompt_float32": t_fp32,
           "s_per_prompt_bfloat16": t_bf16, "speedup_float32": t_before / t_fp32,
           "speedup_bfloat16": t_before / t_bf16, "peak_rss_gb_model": rss0,
           "peak_rss_gb_bfloat16": rss_bf16, "peak_rss_gb_float32": rss_fp32,
           "mean_iou_bfloat16_vs_float32": iou,
           "min_mask_prompt_iou_on_reference": mask_prompts_back(inputs, rles_bf16)}
    from instrack.bench.sam2 import native_bfloat16, resolve_dtype

    cap = torch.backends.cpu.get_cpu_capability() if device == "cpu" else device
    res.update(cpu_capability=cap, native_bfloat16=native_bfloat16(device),
               auto_dtype=resolve_dtype("auto", device), bfloat16_over_float32=t_bf16 / t_fp32)
    print(f"SAM 2 (sam2.1_hiera_t, random weights, input {a.image_size or 1024}) on {device}, "
          f"{torch.get_num_threads()} threads: a {a.frames}-frame {a.width}x{a.height} sample")
    print(f"CPU capability {cap}; native bfloat16: {res['native_bfloat16']}; the default is "
          f"float32 on every host, --sam2-dtype auto would run {res['auto_dtype']} here; "
          f"bfloat16 / float32 seconds a prompt: {t_bf16:.1f} / {t_fp32:.1f} = "
          f"{t_bf16 / t_fp32:.2f}x")
    print("| adapter | prompts timed | s per prompt | peak RSS after (GB) |\n|---|---|---|---|")
    print(f"| before: every frame encoded per prompt and direction, float32 | {a.before} | "
          f"{t_before:.1f} | {peak_rss_gb():.2f} |")
    print(f"| frames encoded once, float32 (SAM 2's arithmetic) | {a.float32} | {t_fp32:.1f} | "
          f"{rss_fp32:.2f} |")
    print(f"| frames encoded once, bfloat16, fused memory attention | {len(inputs)} | "
          f"{t_bf16:.1f} | {rss_bf16:.2f} |")
    print(f"the sample's {len(inputs)} prompts in bfloat16: {t_bf16 * len(inputs) / 60:.1f} "
          "minutes, its frames' encoding included")
    print(f"speed-up over before: {t_before / t_fp32:.1f}x float32, {t_before / t_bf16:.1f}x "
          f"bfloat16; model alone {rss0:.2f} GB; mean IoU of the bfloat16 masks with the "
          f"float32 ones {iou:.3f} (random weights); each mask prompt back on its reference "
          f"frame at IoU >= {res['min_mask_prompt_iou_on_reference']:.3f}")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
