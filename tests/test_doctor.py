"""instrack.doctor: what a root holds, which scenes are broken and why, and the cost of a run."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from conftest import TINY
from instrack.cli import main
from instrack.scannetpp import ScenePaths


# ---------------------------------------------------------------------------------------------
# instrack doctor
def test_doctor_reports_each_broken_scene(tiny_root, tmp_path):
    root, summaries = tiny_root
    good = summaries[0]["scene_id"]
    dst = tmp_path / "root"
    breakers = {
        "a0000000a1": ("mesh not found", lambda p: p.mesh.unlink()),
        "a0000000a2": ("no segments_anno.json", lambda p: p.segments_anno.unlink()),
        "a0000000a3": ("no iPhone RGB", lambda p: p.iphone_video.unlink()),
        "a0000000a4": ("truncated", lambda p: p.iphone_depth_bin.write_bytes(
            p.iphone_depth_bin.read_bytes()[:300000])),
        "a0000000a5": ("cannot read video", lambda p: p.iphone_video.write_bytes(
            np.random.default_rng(0).bytes(4096))),
        "a0000000a6": ("pose_intrinsic_imu.json not found", lambda p: p.iphone_poses.unlink()),
    }
    shutil.copytree(root / "data" / good, dst / "data" / good)
    for sid, (_, brk) in breakers.items():
        shutil.copytree(root / "data" / good, dst / "data" / sid)
        brk(ScenePaths(dst, sid))
    report = tmp_path / "doctor.json"
    assert main(["doctor", str(dst), "--json", str(report), "--no-estimate"]) == 1
    doc = {s["scene_id"]: s for s in json.loads(report.read_text())["scenes"]}
    assert doc[good]["ok"] and doc[good]["rgb"] == "video"
    assert doc[good]["release"] == "v2 (rgb.mkv)" and doc[good]["depth"] == "depth.bin (lz4-u16)"
    assert doc[good]["video_frames"] == doc[good]["json_frames"] == TINY.frames
    for sid, (what, _) in breakers.items():
        assert not doc[sid]["ok"], sid
        assert any(what in p and sid in p for p in doc[sid]["problems"]), doc[sid]["problems"]


def test_doctor_estimates_the_cost(tiny_root, tmp_path, capsys):
    root, summaries = tiny_root
    report = tmp_path / "doctor.json"
    assert main(["doctor", str(root), "--json", str(report), "--calibration-repeats", "1",
                 "--recalibrate"]) == 0
    doc = json.loads(report.read_text())
    assert all(s["estimate_s"] > 0 for s in doc["scenes"])
    assert doc["estimate_total_s"] == pytest.approx(sum(s["estimate_s"] for s in doc["scenes"]))
    assert "estimated `instrack run` time" in capsys.readouterr().out
