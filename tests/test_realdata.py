"""A real download as a user has it: the real v2 split files, odd scene ids, partial downloads,
wrong roots, and the ScanNet++ toolkit's conventions (objectId, overlap ties, depth
conversion, the iPhone as a pinhole, a partial rgb/, timestamp gaps), plus logs to a file."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import SMALL
from instrack.cli import main
from instrack.synth import read_stamp, synthesize

META = Path(__file__).resolve().parents[1] / "fixtures" / "scannetpp-meta"
SPLITS = META / "splits"

#: real folder names of the v2 release that are not 10 hex characters (all in nvs_sem_train)
ODD_TRAIN = ["7104910700000", "511061232", "4897e95232"]


def real_split(name: str) -> list[str]:
    return [ln.strip() for ln in (SPLITS / f"{name}.txt").read_text().splitlines() if ln.strip()]


@pytest.fixture(scope="module")
def partial_root(tmp_path_factory):
    """Three train scenes under real odd ids and one val scene, with the REAL split files
    (856 + 50 + 50 + 50 + 12 ids) beside data/: a partial download."""
    if not SPLITS.is_dir():
        pytest.fail(f"the real split files are expected at {SPLITS}")
    val = real_split("nvs_sem_val")[0]
    assert all(s in real_split("nvs_sem_train") for s in ODD_TRAIN)
    root = tmp_path_factory.mktemp("partial")
    spec = [{"scene_id": s, "split": "nvs_sem_train",
             "objects": [{"id": k + 1, "label": lab} for k, lab in
                         enumerate(["chair", "table", "lamp", "sofa", "shelf"])]}
            for s in ODD_TRAIN]
    spec.append({"scene_id": val, "split": "nvs_sem_val",
                 "objects": [{"id": 4, "label": "chair"}, {"id": 9, "label": "bed"}]})
    # 120 frames: the objects show in enough kept frames to be prompted (60 gave the val
    # scene's two objects too few, and a scene with nothing to prompt has no sample)
    synthesize(root, len(spec), 3, replace(SMALL, frames=120), spec)
    shutil.rmtree(root / "splits")
    shutil.copytree(SPLITS, root / "splits")
    shutil.copytree(META / "metadata", root / "metadata", dirs_exist_ok=True)
    return root, val


def run_cli(args, tmp_path, name="err.log") -> tuple[int, str, str]:
    """The installed command line in a subprocess, stderr to a FILE (not a terminal)."""
    err = tmp_path / name
    with open(err, "w") as fe:
        p = subprocess.run([sys.executable, "-m", "instrack.cli", *args], stdout=subprocess.PIPE,
                           stderr=fe, text=True, env={**__import__("os").environ,
                                                      "INSTRACK_PROGRESS_INTERVAL": "0"})
    return p.returncode, p.stdout, err.read_text()


def test_partial_download_runs_the_present_scenes_and_says_so_once(partial_root, tmp_path):
    root, val = partial_root
    out = tmp_path / "out"
    code, stdout, err = run_cli(["run", "--scannetpp", str(root), "--out", str(out),
                                 "--workers", "2"], tmp_path)
    assert code == 3, err
    lines = [ln for ln in err.splitlines() if "not under" in ln]
    assert len(lines) == 1 and "902 scene(s)" in lines[0], err
    assert "nvs_sem_train: 3 of 856 downloaded" in lines[0]
    assert "no iPhone RGB" not in err and "skipped" not in err
    # logs to a file: plain lines, no carriage return, no escape sequence
    assert "\r" not in err and "\x1b" not in err
    assert any(ln.startswith("raster: 4/4 (100%)") for ln in err.splitlines()), err
    report = json.loads((out / "run_report.json").read_text())
    assert report["listed"] == {"nvs_sem_train": 856, "nvs_sem_val": 50}
    assert len(report["not_downloaded"]["nvs_sem_train"]) == 853
    assert len(report["not_downloaded"]["nvs_sem_val"]) == 49 and val not in \
        report["not_downloaded"]["nvs_sem_val"]
    assert report["failed"] == {}
    card = (out / "README.md").read_text()
    assert "3 (partial: 3 of 856 downloaded)" in card and "1 (partial: 1 of 50" in card
    assert "## Not downloaded" in card and "and 833 more" in card
    # odd ids are opaque strings end to end: folders, shard keys, manifests, the loader
    from instrack.data import InsTrack

    got = {s.meta["scene_id"] for s in InsTrack(out, "nvs_sem_train").samples()}
    assert got == set(ODD_TRAIN)
    keys = [s.key for s in InsTrack(out, "nvs_sem_train").samples()]
    assert any(k.startswith("7104910700000_") for k in keys)
    assert sorted((out / "scenes").iterdir()) == sorted(out / "scenes" / s
                                                        for s in ODD_TRAIN + [val])
    # accepted as complete on request: exit 0, the card still says partial
    code, _, err = run_cli(["run", "--scannetpp", str(root), "--out", str(out),
                            "--allow-partial"], tmp_path, "err2.log")
    assert code == 0, err
    assert "partial" in (out / "README.md").read_text()


def test_selected_scene_ids_are_taken_as_written(partial_root, tmp_path):
    root, _ = partial_root
    out = tmp_path / "out"
    assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet",
                 "--scenes", "511061232,4897e95232", "--stages", "subsample"]) == 0
    assert sorted(p.name for p in (out / "scenes").iterdir()) == ["4897e95232", "511061232"]
    # an id that is in a split file but not downloaded is 'not downloaded', not an error
    code = main(["run", "--scannetpp", str(root), "--out", str(tmp_path / "o2"), "--quiet",
                 "--scenes", "511061232," + real_split("nvs_sem_train")[0],
                 "--stages", "subsample"])
    assert code == 3


@pytest.mark.parametrize("case", ["missing", "no-data", "nothing-downloaded", "bad-split"])
def test_wrong_roots_stop_before_anything_is_written(partial_root, tmp_path, case, capsys):
    root, _ = partial_root
    args = {"missing": ["--scannetpp", str(tmp_path / "typo")],
            "no-data": ["--scannetpp", str(tmp_path)],
            "nothing-downloaded": ["--scannetpp", str(root), "--split", "nvs_test"],
            "bad-split": ["--scannetpp", str(root), "--split", "nvs_sem_tarin"]}[case]
    out = tmp_path / "out"
    assert main(["run", *args, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    want = {"missing": "does not exist", "no-data": "no data/ folder",
            "nothing-downloaded": "nvs_test (50 listed)", "bad-split": "not found"}[case]
    assert want in err[0]
    assert not out.exists()


def test_doctor_shows_splits_missing_scenes_and_no_split(partial_root, tmp_path):
    root, val = partial_root
    # a downloaded scene in no split file
    shutil.copytree(root / "data" / ODD_TRAIN[0], tmp_path / "r" / "data" / "extra00000")
    for p in ("splits", "metadata"):
        shutil.copytree(root / p, tmp_path / "r" / p)
    for s in ODD_TRAIN[:2]:
        shutil.copytree(root / "data" / s, tmp_path / "r" / "data" / s)
    code, out, _ = run_cli(["doctor", str(tmp_path / "r"), "--no-estimate", "--json",
                            str(tmp_path / "d.json")], tmp_path)
    assert code == 0, out
    assert "split nvs_sem_train: 2 of 856 scenes downloaded" in out
    assert "split nvs_sem_val: 0 of 50 scenes downloaded" in out
    assert "in no split file: 1 downloaded scene(s): extra00000" in out
    doc = json.loads((tmp_path / "d.json").read_text())
    by = {r["scene_id"]: r for r in doc["scenes"]}
    assert by["7104910700000"]["split"] == "nvs_sem_train" and by["extra00000"]["split"] == "none"
    assert len(doc["splits"]["nvs_sem_train"]["not_downloaded"]) == 854
    assert doc["no_split"] == ["extra00000"]


# ---------------------------------------------------------------------------------------------
# the toolkit's conventions, each on data written here
def _anno_root(tmp_path, groups, n_vertices=6):
    from instrack.scannetpp import ScenePaths

    p = ScenePaths(tmp_path, "0a0b0c0d0e")
    p.segments.parent.mkdir(parents=True)
    p.segments.write_text(json.dumps({"segIndices": list(range(n_vertices))}))
    p.segments_anno.write_text(json.dumps({"segGroups": groups}))
    return p


def test_object_id_is_painted_not_the_group_id(tmp_path):
    from instrack.scannetpp.annotation import read_annotation, read_segments, resolve_objects

    p = _anno_root(tmp_path, [
        {"id": 1, "objectId": 40, "label": "chair", "segments": [0, 1]},
        {"id": 2, "objectId": 2, "label": "table", "segments": [2, 3]},
        {"id": 3, "objectId": 17, "label": "lamp", "segments": [4, 5]}])
    groups = read_annotation(p.segments_anno, "s")
    seg = read_segments(p.segments, 6, "s")
    anno = resolve_objects(groups, seg, np.array([[0, 1, 2], [3, 4, 5]]))
    np.testing.assert_array_equal(anno.vertex_object, [40, 40, 2, 2, 17, 17])
    assert anno.labels == {40: "chair", 2: "table", 17: "lamp"}
    assert anno.id_mismatches() == [{"id": 1, "objectId": 40, "label": "chair"},
                                    {"id": 3, "objectId": 17, "label": "lamp"}]


def test_two_groups_with_one_object_id_are_an_error(tmp_path):
    from instrack.errors import DataError
    from instrack.scannetpp.annotation import read_annotation

    p = _anno_root(tmp_path, [{"id": 1, "objectId": 5, "label": "a", "segments": [0]},
                              {"id": 2, "objectId": 5, "label": "b", "segments": [1]}])
    with pytest.raises(DataError, match="objectId 5 appears in two segGroups"):
        read_annotation(p.segments_anno, "s")


def test_overlap_ties_go_to_the_earlier_group_as_in_the_toolkit(tmp_path):
    """The toolkit's single-label 3D ground truth (semantic/transforms/mesh.py): the smallest
    instance wins, np.argmin over the groups in file order, so the earlier one on ties."""
    from instrack.scannetpp.annotation import resolve_objects
    from instrack.scene import SegGroup

    seg = np.arange(6)
    faces = np.array([[0, 1, 2]])
    a = SegGroup(1, 11, "a", (0, 1, 2))
    b = SegGroup(2, 22, "b", (2, 3, 4))  # same size as a, shares vertex 2
    c = SegGroup(3, 33, "c", (2, 3, 4, 5))  # larger
    for groups, want in (([a, b, c], 11), ([b, a, c], 22), ([c, b, a], 22), ([c, a, b], 11)):
        anno = resolve_objects(groups, seg, faces, overlap="smallest")
        assert anno.vertex_object[2] == want, [g.label for g in groups]
        assert anno.vertex_object[3] == 22  # b is smaller than c
    # a toolkit-style reference computed here, independently, on random overlaps
    rng = np.random.default_rng(0)
    for _ in range(30):
        n = 40
        groups = [SegGroup(k + 1, k + 1, str(k), tuple(sorted(set(
            rng.integers(0, n, rng.integers(2, 9)).tolist())))) for k in range(8)]
        anno = resolve_objects(groups, np.arange(n), faces, overlap="smallest")
        for v in range(n):
            owners = [g for g in groups if v in g.segments]
            if not owners:
                assert anno.vertex_object[v] == 0
                continue
            sizes = [len(g.segments) for g in owners]
            assert anno.vertex_object[v] == owners[int(np.argmin(sizes))].object_id


@pytest.fixture(scope="module")
def real_like(tmp_path_factory):
    """One scene with what real data has and synth's default lacks: iPhone distortion in
    cameras.txt, aligned_pose drifting from COLMAP, objectId != id, stamped frames."""
    root = tmp_path_factory.mktemp("reallike")
    cfg = replace(SMALL, iphone_distortion=(0.05, -0.02, 0.001, 0.0005), aligned_drift_m=0.3,
                  object_id_offset=1000, stamp_frames=True, colmap_unregistered_every=7)
    synthesize(root, 1, 9, cfg)
    return root, next((root / "data").iterdir()).name


def test_synth_writes_what_the_release_has(real_like):
    from instrack.scannetpp import ScenePaths

    root, sid = real_like
    p = ScenePaths(root, sid)
    assert (p.iphone_colmap / "points3D.txt").read_text().startswith("# 3D point list")
    seg = json.loads(p.segments.read_text())["segIndices"]
    assert seg == list(range(len(seg)))  # identity: one segment per vertex
    groups = json.loads(p.segments_anno.read_text())["segGroups"]
    assert all(g["id"] == g["objectId"] + 1000 for g in groups)
    cams = (p.iphone_colmap / "cameras.txt").read_text().splitlines()[-1].split()
    assert cams[1] == "OPENCV" and [float(x) for x in cams[-4:]] == [0.05, -0.02, 0.001, 0.0005]
    d = ScenePaths(root, sid)
    synthesize(root / "dslr", 1, 9, replace(SMALL, dslr_frames=4))
    dsid = next((root / "dslr" / "data").iterdir()).name
    ns = json.loads(ScenePaths(root / "dslr", dsid).dslr_transforms.read_text())
    assert ns["has_mask"] is True
    assert d.iphone_video.is_file()


def test_iphone_is_a_pinhole_unless_the_distortion_is_asked_for(real_like):
    from instrack.scannetpp import ScenePaths
    from instrack.scannetpp.frames import read_iphone_frames

    root, sid = real_like
    p = ScenePaths(root, sid)
    pin = [f for f in read_iphone_frames(p, "colmap") if not f.pose_problem]
    dist = [f for f in read_iphone_frames(p, "colmap", distortion=True) if not f.pose_problem]
    assert pin and {f.camera.model for f in pin} == {"PINHOLE"}
    assert {f.camera.model for f in dist} == {"OPENCV"}
    assert pin[0].camera.params == dist[0].camera.params[:4]
    assert dist[0].camera.params[4:] == (0.05, -0.02, 0.001, 0.0005)


def test_object_id_offset_reaches_maps_and_card(real_like, tmp_path):
    root, sid = real_like
    out = tmp_path / "out"
    assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "scenes" / sid / "raster" / "frames.json").read_text())
    assert doc["objects"] and all(o["group_id"] == o["object_id"] + 1000 for o in doc["objects"])
    import cv2

    ids = set()
    for f in doc["frames"]:
        m = cv2.imread(str(out / "scenes" / sid / "raster" / "maps" /
                           f"{f['frame_id']}.inst.png"), cv2.IMREAD_UNCHANGED)
        ids |= set(np.unique(m).tolist())
    assert ids - {0} and ids - {0} <= {o["object_id"] for o in doc["objects"]}
    card = (out / "README.md").read_text()
    assert f"segGroups whose id differs from their objectId: {len(doc['objects'])}" in card
    # aligned poses drift from the images' own (COLMAP) poses: the pose fit shows it
    fits = [f["pose_fit"]["agree"] for f in doc["frames"]]
    assert np.median(fits[-5:]) < np.median(fits[:5])


def test_partial_rgb_folder_falls_back_to_the_video_per_frame(real_like, tmp_path, capsys):
    """rgb/ holding only some frames (the toolkit's COLMAP-only extraction): the other frames
    come from rgb.mkv, each frame's pixels are its own."""
    from instrack.doctor import inspect_scene
    from instrack.scannetpp import ScannetppScene, ScenePaths
    from instrack.scannetpp.pixels import iter_frame_data
    from instrack.streams import iter_video_frames

    root, sid = real_like
    dst = tmp_path / "r"
    shutil.copytree(root / "data" / sid, dst / "data" / sid)
    p = ScenePaths(dst, sid)
    p.iphone_rgb_dir.mkdir()
    import cv2

    for n, img in iter_video_frames(p.iphone_video, range(0, SMALL.frames, 3)):
        cv2.imwrite(str(p.iphone_rgb(f"frame_{n:06d}")), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    frames = ScannetppScene(dst, sid).frames()
    assert all(f.image_problem is None for f in frames)
    assert sum(f.video is None for f in frames) == len(range(0, SMALL.frames, 3))
    got = list(iter_frame_data(p, frames, "iphone"))
    assert all(fd.rgb is not None for fd in got)
    for fd in got:
        assert read_stamp(fd.rgb) == int(fd.frame.frame_id[6:])
        assert (fd.rgb_sha256 is None) == (fd.frame.video is not None)
    r = inspect_scene(dst, sid)
    assert any("rgb/ holds 20 of 60 posed frames" in n and "decoded from rgb.mkv" in n
               for n in r.notes), r.notes
    out = tmp_path / "out"
    assert main(["run", "--scannetpp", str(dst), "--out", str(out), "--quiet",
                 "--stages", "subsample,raster"]) == 0
    doc = json.loads((out / "scenes" / sid / "raster" / "frames.json").read_text())
    assert doc["sources"]["rgb"] == "extracted+video:rgb.mkv" and not doc["dropped"]


@pytest.fixture(scope="module")
def gap_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("gap")
    synthesize(root, 1, 4, replace(SMALL, frames=120, video_gap=(20, 6), stamp_frames=True))
    return root, next((root / "data").iterdir()).name


def test_a_timestamp_gap_is_detected_and_both_numberings_read(gap_root):
    from instrack.doctor import inspect_scene
    from instrack.scannetpp import ScannetppScene, ScenePaths
    from instrack.scannetpp.pixels import iter_frame_data
    from instrack.streams import video_info

    root, sid = gap_root
    info = video_info(ScenePaths(root, sid).iphone_video)
    assert info.gaps == ((20, 6),) and info.frames == 120 - 6
    assert inspect_scene(root, sid).video_gaps == [[20, 6]]
    for numbering in ("decode", "time"):
        scene = ScannetppScene(root, sid, frame_numbering=numbering)
        frames = scene.frames()
        data = {fd.frame.frame_id: fd for fd in iter_frame_data(scene.paths, frames, "iphone")}
        f30 = data["frame_000030"]
        stamp = read_stamp(f30.rgb)
        # decode: the 31st decoded frame is time slot 36; time: slot 30 is slot 30
        assert stamp == (36 if numbering == "decode" else 30), numbering
        in_gap = [k for k, fd in data.items() if fd.rgb is None]
        if numbering == "time":
            assert in_gap == [f"frame_{n:06d}" for n in range(21, 27)]
        else:
            assert in_gap == [f"frame_{n:06d}" for n in range(114, 120)]  # past the end
        assert all(fd.depth_mm is not None for fd in data.values())


def test_the_fit_shows_which_numbering_is_right(gap_root, tmp_path):
    root, sid = gap_root
    med, nccs = {}, {}
    for numbering in ("decode", "time"):
        out = tmp_path / numbering
        assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet",
                     "--stages", "subsample,raster", "--frame-numbering", numbering]) == 0
        doc = json.loads((out / "scenes" / sid / "raster" / "frames.json").read_text())
        assert doc["sources"]["video"]["gaps"] == [{"after_frame": 20, "missing_slots": 6}]
        assert doc["sources"]["video"]["numbering"] == numbering
        ncc = {int(f["frame_id"][6:]): f["pose_fit"]["rgb_ncc"] for f in doc["frames"]
               if f["pose_fit"]["rgb_ncc"] is not None}
        after = [v for n, v in ncc.items() if n > 26]
        before = [v for n, v in ncc.items() if n <= 20]
        assert len(after) >= 3 and len(before) >= 2
        med[numbering] = (float(np.median(before)), float(np.median(after)))
        nccs[numbering] = ncc
    # before the gap both numberings read the same frames; after it only 'time' still fits
    common = [n for n in nccs["time"] if n <= 20 and n in nccs["decode"]]
    assert common and all(nccs["time"][n] == nccs["decode"][n] for n in common)
    assert abs(med["time"][1] - med["time"][0]) < 0.1, med
    assert med["decode"][1] < med["time"][1] - 0.2, med


def test_no_rgb_fit_without_a_gap(tmp_path):
    root = tmp_path / "r"
    synthesize(root, 1, 4, SMALL)
    sid = next((root / "data").iterdir()).name
    out = tmp_path / "out"
    assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet",
                 "--stages", "subsample,raster"]) == 0
    doc = json.loads((out / "scenes" / sid / "raster" / "frames.json").read_text())
    assert doc["sources"]["video"]["gaps"] == []
    assert all("rgb_ncc" not in f["pose_fit"] for f in doc["frames"])


def test_progress_is_plain_lines_off_a_terminal_and_a_bar_on_one():
    import io

    from instrack.progress import PlainProgress, progress

    buf = io.StringIO()
    t = [0.0]
    bar = PlainProgress(total=4, desc="raster", unit="scene", stream=buf, interval=10,
                        clock=lambda: t[0])
    for k in range(4):
        t[0] += 6
        bar.update(1)
        bar.set_postfix_str(f"scene{k} done\r\x1b[A")
    bar.close()
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("raster: 2/4 (50%)") and "ETA 0:00:12" in lines[0]
    assert lines[-1].startswith("raster: 4/4 (100%)") and "\r" not in buf.getvalue() \
        and "\x1b" not in buf.getvalue()
    assert len(lines) == 3  # at 12 s, 24 s and at close

    class Tty(io.StringIO):
        def isatty(self):
            return True

    from tqdm import tqdm

    assert isinstance(progress(total=3, desc="x", stream=Tty()), tqdm)
    assert isinstance(progress(total=3, desc="x", stream=io.StringIO()), PlainProgress)


def test_real_metadata_reads_as_opaque_strings():
    """The v2 split files as they are: unsorted, LF, one without a final newline; odd ids."""
    from instrack.scannetpp import read_split

    got = {n: read_split(META, n, SPLITS / f"{n}.txt") for n in
           ("nvs_sem_train", "nvs_sem_val", "nvs_test", "sem_test", "nvs_test_small")}
    assert [len(got[n]) for n in ("nvs_sem_train", "nvs_sem_val", "nvs_test", "sem_test")] == \
        [856, 50, 50, 50]
    assert all(isinstance(s, str) for ids in got.values() for s in ids)
    assert set(ODD_TRAIN) <= set(got["nvs_sem_train"]) and "717485935" in got["nvs_sem_train"]
    assert len({s for n in ("nvs_sem_train", "nvs_sem_val", "nvs_test", "sem_test")
                for s in got[n]}) == 1006
    types = json.loads((META / "metadata" / "scene_types.json").read_text())
    assert set(types) == {s for n in ("nvs_sem_train", "nvs_sem_val", "nvs_test", "sem_test")
                          for s in got[n]}


# ---------------------------------------------------------------------------------------------
# the shards are the whole product: sensor depth inside, nothing read from the raw root
@pytest.mark.parametrize("encoding", ["deflate-f32", "lz4-u16", "deflate-f32-frames"])
def test_lidar_member_is_the_depth_bin_frame_of_its_position(tmp_path, encoding):
    from instrack.data import InsTrack
    from instrack.scannetpp import ScenePaths
    from instrack.streams import iter_depth_bin

    root = tmp_path / "r"
    synthesize(root, 1, 2, replace(SMALL, frames=90, depth_encoding=encoding))
    sid = next((root / "data").iterdir()).name
    out = tmp_path / "out"
    assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet",
                 "--lidar-faults", "off"]) == 0
    raw = dict(iter_depth_bin(ScenePaths(root, sid).iphone_depth_bin))
    n = 0
    for split in ("nvs_sem_train", "nvs_sem_val"):
        for s in InsTrack(out, split).samples():
            assert s.meta["sensor_depth"] == {"source": "depth.bin", "faults": False}
            for fr, mm in zip(s.meta["frames"], s.lidar_mm):
                want = raw[int(fr["frame_id"][6:])]  # the toolkit's conversion for floats
                assert fr["lidar"] and mm.dtype == np.uint16 and mm.shape == (192, 256)
                assert mm.tobytes() == want.tobytes(), fr["frame_id"]
                n += 1
            assert np.array_equal(s.lidar_m[0], mm_to_m(s.lidar_mm[0]))
    assert n >= 10


def mm_to_m(mm):
    return mm.astype(np.float32) / np.float32(1000)


def _bench_outputs(out: Path, work: Path) -> dict:
    """bench run, bench score, bench train and show over ``out``: their files' bytes."""
    assert main(["bench", "run", "--model", "copy,lift", "--dataset", str(out), "--split", "val",
                 "--report", str(work / "rep")]) == 0
    assert main(["bench", "score", "--dataset", str(out), "--split", "val", "--predictions",
                 str(work / "rep" / "predictions" / "lift"), "--report", str(work / "score")]) == 0
    assert main(["bench", "train", "--dataset", str(out), "--split", "train", "--out",
                 str(work / "ck.pt"), "--epochs", "1", "--eval-crops", "8",
                 "--val-prompts", "4", "--objects-per-frame", "1", "--track-frames", "2",
                 "--max-steps", "3"]) == 0
    assert main(["show", "--dataset", str(out), "--split", "val", "--random", "2", "--out",
                 str(work / "sheets")]) == 0
    files = {}
    for p in sorted(work.rglob("*")):
        if p.is_file() and p.suffix in (".json", ".md", ".jpg", ".png") and \
                "loss" not in p.name and "results.png" != p.name:
            files[str(p.relative_to(work))] = p.read_bytes()
    import torch

    doc = torch.load(work / "ck.pt", weights_only=True)
    # what the training read from the shards: its crops' bytes, scenes and manifest (the
    # weights of two full trainings may differ by float rounding: README, "Reproducibility")
    files["training"] = json.dumps([doc["crops_sha256"], doc["crops"], doc["scenes"],
                                    doc["manifest_sha256"]]).encode()
    return files


def test_benchmark_training_and_show_need_only_the_shards(tmp_path):
    """Packed, then the ScanNet++ root moved away: the same outputs as with it there."""
    root = tmp_path / "r"
    synthesize(root, 2, 8, replace(SMALL, frames=90))
    out = tmp_path / "out"
    assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet"]) == 0
    card = (out / "README.md").read_text()
    assert "added simulated sensor faults" in card
    from instrack.data import InsTrack

    s = next(iter(InsTrack(out, "nvs_sem_val").samples()))
    assert s.meta["sensor_depth"] == {"source": "depth.bin", "faults": True}
    with_root = _bench_outputs(out, tmp_path / "a")
    rep = json.loads((tmp_path / "a" / "rep" / "results.json").read_text())
    assert set(rep["lift"]["sensor_depth"]) == {"lidar+faults"}
    root.rename(tmp_path / "moved-away")
    without = _bench_outputs(out, tmp_path / "b")
    assert with_root.keys() == without.keys() and len(with_root) > 10
    differ = [k for k in with_root if with_root[k] != without[k]]
    assert not differ, differ
    # the pose-fit sheets come from the raster units too
    assert main(["show", "--dataset", str(out), "--stats", "--out", str(tmp_path / "plots")]) == 0


def test_pack_time_faults_are_seeded_and_recorded(tmp_path):
    from instrack.data import InsTrack

    root = tmp_path / "r"
    synthesize(root, 1, 2, replace(SMALL, frames=90))
    outs = {}
    for name, flag in (("on", "on"), ("on2", "on"), ("off", "off")):
        outs[name] = tmp_path / name
        assert main(["run", "--scannetpp", str(root), "--out", str(outs[name]), "--quiet",
                     "--lidar-faults", flag]) == 0
    def lidar(o):
        return [m for sp in ("nvs_sem_train", "nvs_sem_val")
                for s in InsTrack(o, sp).samples() for m in s.lidar_mm]
    a, b, c = lidar(outs["on"]), lidar(outs["on2"]), lidar(outs["off"])
    assert all(x.tobytes() == y.tobytes() for x, y in zip(a, b))  # seeded: byte-identical
    holes = [np.count_nonzero((x == 0) & (y > 0)) for x, y in zip(a, c)]
    assert min(holes) > 0  # faults punch holes into every frame
    assert "no simulated faults" in (outs["off"] / "README.md").read_text()


def test_loader_takes_the_split_aliases_and_names_the_splits_there(partial_root, tmp_path,
                                                                     capsys):
    from instrack.data import InsTrack
    from instrack.errors import DataError

    root, _ = partial_root
    out = tmp_path / "out"
    assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet",
                 "--allow-partial", "--split", "nvs_sem_val"]) == 0
    assert InsTrack(out, "val").split == "nvs_sem_val" and len(InsTrack(out, "val")) >= 1
    with pytest.raises(DataError, match="there: nvs_sem_val"):
        InsTrack(out, "nvs_sem_tarin")
    assert main(["run", "--scannetpp", str(root), "--out", str(tmp_path / "o"), "--quiet",
                 "--split-file", "nvs_sem_val"]) == 2
    assert "NAME=PATH" in capsys.readouterr().err
