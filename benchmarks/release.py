"""The release form against the extracted form.

One synthetic scene in the release form (rgb.mkv, depth.bin, rgb_mask.mkv) at the real iPhone
size, and its extracted twin made the way the toolkit extracts (every decoded video frame to
rgb/frame_%06d.jpg at quality 92, depth.bin to depth/*.png, the mask video to rgb_masks/).
Then, in this process:

* the whole pipeline (``instrack run``, default flags) on each form;
* the decoding the release run does: one pass over the kept frames of rgb.mkv, rgb_mask.mkv
  and depth.bin (what :func:`instrack.scannetpp.iter_frame_data` reads), and its share of the
  release run's time.

(``instrack doctor``'s estimate against runs: ``benchmarks/doctor_estimate.py``.)

    python benchmarks/release.py                       # 600 frames, 1920x1440, 500k faces
    python benchmarks/release.py --frames 120 --width 480 --height 360   # a quick look
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2

from instrack.cli import main
from instrack.scannetpp import ScannetppScene, ScenePaths
from instrack.scannetpp.pixels import iter_frame_data
from instrack.streams import iter_depth_bin, iter_video_frames
from instrack.synth import SynthConfig, synthesize


def extract(release: Path, extracted: Path, sid: str) -> None:
    """The toolkit's extraction: every video frame to JPEG 92, depth.bin and masks to PNGs."""
    shutil.copytree(release, extracted)
    p = ScenePaths(extracted, sid)
    p.iphone_rgb_dir.mkdir()
    for n, img in iter_video_frames(p.iphone_video, range(10 ** 6)):
        cv2.imwrite(str(p.iphone_rgb(f"frame_{n:06d}")), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    p.iphone_depth_dir.mkdir()
    for n, mm in iter_depth_bin(p.iphone_depth_bin):
        cv2.imwrite(str(p.iphone_depth(f"frame_{n:06d}")), mm)
    p.iphone_mask_dir.mkdir()
    for n, m in iter_video_frames(p.iphone_mask_video, range(10 ** 6), gray=True):
        cv2.imwrite(str(p.iphone_mask(f"frame_{n:06d}")), m)
    for q in (p.iphone_video, p.iphone_mask_video, p.iphone_depth_bin):
        q.unlink()


def timed_run(root: Path, out: Path, repeats: int = 2) -> float:
    """The fastest of ``repeats`` fresh runs (the first in a process also pays for imports)."""
    best = float("inf")
    for _ in range(repeats):
        shutil.rmtree(out, ignore_errors=True)
        t = time.perf_counter()
        assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet"]) == 0
        best = min(best, time.perf_counter() - t)
    return best


def main_bench() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1440)
    ap.add_argument("--faces", type=int, default=500_000)
    ap.add_argument("--keep", type=Path, default=None, help="work here and keep the files")
    a = ap.parse_args()
    work = a.keep or Path(tempfile.mkdtemp(prefix="instrack-release-"))
    rel, ext = work / "release", work / "extracted"
    cfg = replace(SynthConfig(), faces=a.faces, frames=a.frames, width=a.width, height=a.height,
                  dslr_frames=0)
    t = time.perf_counter()
    if not rel.is_dir():
        synthesize(rel, 1, 0, cfg)
    sid = next((rel / "data").iterdir()).name
    if not ext.is_dir():
        extract(rel, ext, sid)
    print(f"scene {sid}: {a.frames} frames {a.width}x{a.height}, {a.faces} target faces "
          f"(made in {time.perf_counter() - t:.0f} s)")
    t_rel = timed_run(rel, work / "out-release")
    t_ext = timed_run(ext, work / "out-extracted")
    sel = json.loads((work / "out-release" / "scenes" / sid / "subsample" /
                      "subsample.json").read_text())
    kept_ids = {k["frame_id"] for k in sel["kept"]}
    scene = ScannetppScene(rel, sid)
    kept = [f for f in scene.frames("iphone") if f.frame_id in kept_ids]
    t = time.perf_counter()
    n = sum(1 for fd in iter_frame_data(scene.paths, kept, "iphone") if fd.rgb is not None)
    t_dec = time.perf_counter() - t
    print(f"kept frames: {len(kept)} of {a.frames}; decoded: {n}")
    print("| what | seconds | per kept frame (s) |")
    print("|---|---|---|")
    for name, s in (("instrack run, release form (rgb.mkv, depth.bin, rgb_mask.mkv)", t_rel),
                    ("instrack run, extracted form (JPEG, PNG)", t_ext),
                    ("decoding the kept frames of the three streams", t_dec)):
        print(f"| {name} | {s:.2f} | {s / max(1, len(kept)):.3f} |")
    print(f"decoding / release run: {100 * t_dec / t_rel:.1f}% (target <= 15%)")
    print(f"release run / extracted run: {t_rel / t_ext:.2f}x")
    if a.keep is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main_bench()
