"""How far ``instrack doctor``'s estimate is from the run, scene by scene (issue #51's table).

    python benchmarks/doctor_estimate.py [--work DIR] [--no-big] [--workers-synth 2]

Writes a root of five scenes of three kinds (issue #51's held-out table, made here by
``instrack synth --spec``, as no other tool's writer is available):

* two small scenes: 240 frames at 192x144, 30k faces, extracted;
* two L3DD-like scenes: 9,000 posed frames whose ``rgb/`` holds every 30th (300 JPEGs, the
  toolkit's COLMAP-only extraction), no video;
* one ScanNet++-size scene: 600 frames at 1920x1440, 2.1M faces, the release form (``--no-big``
  leaves it out).

Then ``instrack doctor ROOT --json`` (its calibration included in its time), and each scene run
alone, ``instrack run --scenes ID --workers 1`` into its own output directory. The measured
seconds of a scene are the sum of its units' seconds in ``run_report.json`` (what doctor
estimates: the shard step and the card are the split's). Prints scene, kind, estimate,
measured and their ratio, and the total; ``doctor --report OUT`` on each output prints the
ratio per stage.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

SMALL = {"frames": 240, "faces": 30000, "release_form": False}
L3DD = {"frames": 9000, "image_stride": 30, "release_form": False}
BIG = {"frames": 600, "width": 1920, "height": 1440, "faces": 2100000, "release_form": True}
KINDS = {"small": "240 frames, 30k faces, extracted",
         "l3dd": "9,000 posed frames, rgb/ holds 300",
         "big": "600 frames at 1920x1440, 2.1M faces, release form"}


def spec(big: bool) -> list[dict]:
    out = [dict(SMALL, scene_id="5ee7c22ba0", split="nvs_sem_train", kind="small"),
           dict(SMALL, scene_id="a08d9a2476", split="nvs_sem_val", kind="small"),
           dict(L3DD, scene_id="3e928dc2f6", split="nvs_sem_train", kind="l3dd"),
           dict(L3DD, scene_id="4422722c49", split="nvs_sem_val", kind="l3dd")]
    if big:
        out.append(dict(BIG, scene_id="036bce3393", split="nvs_sem_train", kind="big"))
    return out


def instrack(*args: str) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).parent / "instrack"
    return subprocess.run([str(exe), *args], capture_output=True, text=True)


def unit_seconds(out: Path, scene: str) -> dict:
    rep = json.loads((out / "run_report.json").read_text())
    return {r["stage"]: r["seconds"] for r in rep["results"]
            if r["scene_id"] == scene and r["status"] == "done"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("out/doctor-estimate"))
    ap.add_argument("--no-big", action="store_true")
    ap.add_argument("--workers-synth", type=int, default=2)
    a = ap.parse_args()
    root = a.work / "scannetpp"
    scenes = spec(not a.no_big)
    if not (root / "data").is_dir():
        a.work.mkdir(parents=True, exist_ok=True)
        sp = a.work / "spec.json"
        sp.write_text(json.dumps({"scenes": [{k: v for k, v in s.items() if k != "kind"}
                                             for s in scenes]}, indent=1))
        t0 = time.perf_counter()
        p = instrack("synth", str(root), "--spec", str(sp), "--seed", "3", "--dslr-frames", "0",
                     "--workers", str(a.workers_synth))
        assert p.returncode == 0, p.stderr
        print(f"synthesized in {time.perf_counter() - t0:.0f} s", flush=True)
    t0 = time.perf_counter()
    p = instrack("doctor", str(root), "--json", str(a.work / "doctor.json"))
    print(f"doctor: {time.perf_counter() - t0:.1f} s (exit {p.returncode})", flush=True)
    est = {r["scene_id"]: r["estimate_s"]
           for r in json.loads((a.work / "doctor.json").read_text())["scenes"]}
    rows, tot_e, tot_m = [], 0.0, 0.0
    for s in scenes:
        sid, out = s["scene_id"], a.work / f"out-{s['scene_id']}"
        if not (out / "run_report.json").is_file():
            p = instrack("run", "--scannetpp", str(root), "--out", str(out), "--scenes", sid,
                         "--workers", "1", "--quiet")
            assert p.returncode in (0, 3), p.stderr  # 3: the other scenes of the splits
        m = sum(unit_seconds(out, sid).values())
        e = est.get(sid) or 0.0
        tot_e, tot_m = tot_e + e, tot_m + m
        rows.append((sid, KINDS[s["kind"]], e, m))
        print(f"{sid}  {KINDS[s['kind']]:<48} estimate {e:8.1f} s  run {m:7.1f} s  "
              f"ratio {e / m:5.2f}", flush=True)
    print(f"total: estimate {tot_e:.1f} s, run {tot_m:.1f} s, ratio {tot_e / tot_m:.2f}")
    (a.work / "table.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
