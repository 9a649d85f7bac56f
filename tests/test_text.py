"""Text prompts: the real L3DD validation file joined onto synthetic scenes with its own ids."""

import json
from pathlib import Path

import numpy as np
import pytest

from instrack.cli import main
from instrack.l3ddspec import spec_from_l3dd
from instrack.stages.raster import RasterConfig
from instrack.stages.text import TextConfig, join_records, split_report
from instrack.synth import SynthConfig, synthesize
from instrack.textsources import parse_surprise3d, read_source

L3DD = Path(__file__).resolve().parents[1] / "fixtures" / "l3dd_val_scannetpp.json"
L3DD_SHA256 = "8e6279a26b373226d12f3a26a1d7b860207502e0940282472d79daa11d576814"


def test_fixture_is_the_real_file():
    import hashlib

    assert hashlib.sha256(L3DD.read_bytes()).hexdigest() == L3DD_SHA256


def test_parse_all_l3dd_records():
    ok, bad = read_source("l3dd", L3DD)
    assert len(ok) == 3774 and bad == []
    assert len({r.scene_id for r in ok}) == 50
    assert len({r.key for r in ok}) == 3774
    r = next(r for r in ok if r.key == "1427502735303137")
    assert r.targets == (1,) and r.anchors == (42,) and r.text.startswith("green colour")
    assert r.frames_used[:2] == (330, 360)


#: the scenes the join runs on: every 5th of the file's 50 by record count (10 scenes, 31 to 191
#: records, a fifth of them); all 50 took 3 minutes of the suite, for the same code paths. The
#: records of the other 40 are rejected as "scene not in the run", and counted.
def _scene_sample(spec: list) -> list:
    from collections import Counter

    n = Counter(r.scene_id for r in read_source("l3dd", L3DD)[0])
    ranked = sorted(spec, key=lambda s: (n[s["scene_id"]], s["scene_id"]))
    return ranked[2::5]


@pytest.fixture(scope="module")
def l3dd_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("l3dd_root")
    out = tmp_path_factory.mktemp("l3dd_out")
    spec = _scene_sample(spec_from_l3dd(L3DD))
    # no iphone/colmap (a quarter of the synthesis time of these 5k-11k-frame walks; the join
    # reads aligned poses), two scenes written at a time
    synthesize(root, spec=spec, cfg=SynthConfig(faces=4000, width=48, height=36, dslr_frames=0,
                                                release_form=False, colmap_unregistered_every=0),
               workers=2)
    assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet", "--workers",
                 "2", "--l3dd", str(L3DD)]) == 0
    return root, out


def test_every_l3dd_record_joined_or_rejected_for_visibility(l3dd_run):
    _, out = l3dd_run
    n_joined = n_rej = 0
    for sd in sorted((out / "scenes").iterdir()):
        text = json.loads((sd / "text" / "text.json").read_text())
        frames = json.loads((sd / "raster" / "frames.json").read_text())["frames"]
        clips = json.loads((sd / "prompts" / "prompts.json").read_text())["clips"]
        size = frames[0]["camera"]["width"] * frames[0]["camera"]["height"]
        thr = max(1.0, RasterConfig().min_visible_share * size)

        def visible_in(frame, targets, thr=thr):
            return sum(v["pixels"] for v in frame["visibility"]
                       if v["object_id"] in targets) >= thr

        by_id = {f["frame_id"]: f for f in frames}
        held = {f for c in clips for f in c["frame_ids"]}
        for rj in text["rejects"]:  # the default joins a target visible in one kept frame
            t = set(rj["object_ids"])
            if rj["reason"] == "target visible only in kept frames no sample holds":
                assert any(visible_in(f, t) for f in frames)  # view-diverse samples
                assert not any(visible_in(by_id[f], t) for f in held)
                continue
            assert rj["reason"] == "target never visible in a kept frame"
            assert not any(visible_in(f, t) for f in frames)
        for p in text["prompts"]:
            c = clips[p["clip"]]
            n = sum(visible_in(by_id[f], set(p["object_ids"])) for f in c["frame_ids"])
            assert n >= 1 and p["visible_frames"] == n
            gt = [visible_in(by_id[c["frame_ids"][p["ref_frame"]]], set(p["object_ids"]))]
            assert gt == [True]  # the oracle view shows the target
            assert p["source"] == "l3dd" and p["category"] == "referring"
            assert "." not in p["prompt_id"]
        n_joined += len(text["prompts"])
        n_rej += len(text["rejects"])
        assert "Llama" in text["licenses"]["l3dd"]
    ran = {sd.name for sd in (out / "scenes").iterdir()}
    records = [r for r in read_source("l3dd", L3DD)[0] if r.scene_id in ran]
    assert len(ran) == 10 and len(records) > 500
    assert n_joined + n_rej == len(records)
    assert n_joined > 0.9 * len(records)


def test_l3dd_split_report_counts(l3dd_run):
    root, out = l3dd_run
    docs = {sd.name: json.loads((sd / "text" / "text.json").read_text())
            for sd in (out / "scenes").iterdir()}
    val = (root / "splits" / "nvs_sem_val.txt").read_text().split()
    assert len(val) == 10
    rep = split_report(TextConfig(l3dd=(str(L3DD),)), {"nvs_sem_val": val[:8]}, docs)
    r = rep["nvs_sem_val"]
    outside = rep["(not in the run)"]
    assert r["read"] + outside["read"] == 3774
    assert outside["rejected"]["scene not in the run"] == outside["read"] > 0
    assert r["joined"] + sum(r["rejected"].values()) == r["read"]


def _frames_doc(objs_px):
    frames = [{"frame_id": f"frame_{k:06d}", "position": 10 * k,
               "camera": {"model": "PINHOLE", "width": 10, "height": 10, "params": [5, 5, 5, 5]},
               "cam_to_world": np.eye(4).tolist(), "rgb": "", "visible_min_px": 1.0,
               "visibility": [{"object_id": o, "pixels": px[k], "bbox": [0, 0, 1, 1],
                               "touches_border": False, "vertex_fraction": 1.0}
                              for o, px in objs_px.items() if px[k]]} for k in range(12)]
    return {"frames": frames, "objects": [{"object_id": o, "label": "x", "vertices": 3}
                                          for o in list(objs_px) + [9]]}


def test_surprise3d_records_joined_or_rejected():
    objs = {1: [5] * 6 + [0] * 6, 2: [0] * 6 + [7] * 6, 3: [0] * 11 + [4]}
    fd = _frames_doc(objs)
    clips = [{"clip": 0, "frame_ids": [f"frame_{k:06d}" for k in range(6)],
              "objects": {"1": [5] * 6}},
             {"clip": 1, "frame_ids": [f"frame_{k:06d}" for k in range(6, 12)],
              "objects": {"2": [7] * 6, "3": [0] * 5 + [4]}}]
    rows = [
        {"scene_id": "s", "object_id": 2, "ann_id": 4, "description": "the chair",
         "question_type": "common sense", "shiny_new_field": [1, 2]},
        {"scene_id": "s", "object_id": [1, 2], "description": "both of them",
         "question_type": "absolute distance"},
        {"scene_id": "s", "object_id": 77, "description": "no such object"},
        {"scene_id": "s", "object_id": 9, "description": "never seen"},
        {"scene_id": "s", "object_id": 3, "description": "seen once"},
        {"scene_id": "s", "object_id": "x", "description": "bad id"},
        {"scene_id": "elsewhere", "object_id": 1, "description": "other scene"},
        {"object_id": 1, "description": "no scene"},
    ]
    ok, bad = parse_surprise3d(rows, "t")
    assert [b.reason.split(":")[0] for b in bad] == ["malformed record"] * 2
    assert ok[0].extra == {"shiny_new_field": [1, 2]} and ok[0].category == "common sense"
    assert ok[1].targets == (1, 2)
    mine = [r for r in ok if r.scene_id == "s"]
    prompts, rejects = join_records("s", mine, {"clips": clips}, fd, TextConfig(min_frames=5))
    by_key = {p["source_key"]: p for p in prompts}
    assert sorted(by_key) == ["t:0", "t:1"]
    assert by_key["t:0"]["object_ids"] == [2] and by_key["t:0"]["clip"] == 1
    # the union is most visible in clip 1 (6 x 7 px against 6 x 5 px in clip 0)
    assert by_key["t:1"]["object_ids"] == [1, 2] and by_key["t:1"]["clip"] == 1
    assert by_key["t:1"]["category"] == "absolute distance"
    assert sorted(r["reason"] for r in rejects) == [
        "no clip with enough visibility", "object id not in segments_anno",
        "target never visible in a kept frame"]
    # the default (min_frames = 1): a target seen in one kept frame joins, its visibility
    # recorded so a trainer can filter
    prompts, rejects = join_records("s", mine, {"clips": clips}, fd, TextConfig())
    once = next(p for p in prompts if p["source_key"] == "t:4")
    assert once["clip"] == 1 and once["visible_frames"] == 1 and once["visible_px"] == 4
    assert once["ref_frame"] == 5
    assert sorted(r["reason"] for r in rejects) == [
        "object id not in segments_anno", "target never visible in a kept frame"]
