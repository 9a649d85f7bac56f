import json
import shutil

import numpy as np
from pycocotools import mask as mask_utils

from instrack import masks
from instrack.cli import main
from instrack.stages.prompts import PromptsConfig, build_prompts, make_clips
from instrack.codecs import read_png_map


def _scene_dirs(out):
    return sorted(p for p in (out / "scenes").iterdir() if p.is_dir())


def _check_visual(p, gt, n_clicks):
    if p["type"] == "mask":
        rle = dict(p["mask"], counts=p["mask"]["counts"].encode())
        dec = mask_utils.decode(rle).astype(bool)  # pycocotools itself
        assert np.array_equal(dec, gt)
    elif p["type"] == "box":
        ys, xs = np.nonzero(gt)
        assert p["box"] == [xs.min(), ys.min(), xs.max(), ys.max()]
    else:
        pts = p["points"]
        assert len(pts) == n_clicks and len({tuple(q) for q in pts}) == n_clicks
        for x, y in pts + ([p["centre_point"]] if "centre_point" in p else []):
            assert x % 1 == 0.5 and y % 1 == 0.5
            assert gt[int(y), int(x)]
        if not p["erosion_fallback"]:
            er = masks.erode(gt, 2)
            assert all(er[int(y), int(x)] for x, y in pts)


def _visible(frames, oid):
    return [k for k, f in enumerate(frames)
            if any(v["object_id"] == oid and v["pixels"] >= max(1, 0.001 * f["camera"]["width"]
                                                                * f["camera"]["height"])
                   for v in f["visibility"])]


def test_prompts_counted_as_the_paper_counts_them(pipeline_out):
    """The default (scene scope): per object one reference frame, five one-click point
    prompts inside the mask, one box, one mask; at most 20 objects; exactly 5 points per box."""
    n_box = 0
    for sd in _scene_dirs(pipeline_out):
        rec = json.loads((sd / "prompts" / "prompts.json").read_text())
        frames = json.loads((sd / "raster" / "frames.json").read_text())["frames"]
        assert rec["config"]["scope"] == "scene"
        assert len(rec["chosen"]) <= 20
        by_obj = {}
        for p in rec["prompts"]:
            by_obj.setdefault(p["object_ids"][0], []).append(p)
        boxes = [p for p in rec["prompts"] if p["type"] == "box"]
        points = [p for p in rec["prompts"] if p["type"] == "point"]
        assert len(boxes) <= 20 and len(points) == 5 * len(boxes)
        assert rec["stats"]["point_prompts"] == len(points) == rec["stats"]["clicks"]
        n_box += len(boxes)
        for oid, ps in by_obj.items():
            assert oid in rec["chosen"] and len(_visible(frames, oid)) >= 5
            assert sorted(p["type"] for p in ps) == ["box", "mask"] + ["point"] * 5
            assert len({(p["clip"], p["ref_frame"]) for p in ps}) == 1  # one reference frame
            p0 = ps[0]
            clip = rec["clips"][p0["clip"]]
            assert clip["frame_ids"][p0["ref_frame"]] == p0["ref_frame_id"]
            # visible in >= min(5, clip length) frames of the clip holding the reference
            px = clip["objects"][str(oid)]
            assert sum(v >= 1 for v in px) >= min(5, len(clip["frame_ids"]))
            inst = read_png_map(sd / "raster" / "maps" / f"{p0['ref_frame_id']}.inst.png")
            for p in ps:
                _check_visual(p, inst == oid, 1)
            clicks = [tuple(p["points"][0]) for p in ps if p["type"] == "point"]
            assert len(set(clicks)) == 5
    assert n_box >= 10


def test_clip_scope_prompts(tiny_root, tmp_path):
    """--prompt-scope clip: a reference frame per (object, clip), one 5-click point prompt
    with the centre point."""
    root, _ = tiny_root
    assert main(["run", "--scannetpp", str(root), "--out", str(tmp_path), "--quiet",
                 "--prompt-scope", "clip", "--stages", "subsample,raster,prompts"]) == 0
    n_prompts = 0
    for sd in _scene_dirs(tmp_path):
        rec = json.loads((sd / "prompts" / "prompts.json").read_text())
        frames = json.loads((sd / "raster" / "frames.json").read_text())["frames"]
        assert rec["config"]["scope"] == "clip"
        fidx = {f["frame_id"]: k for k, f in enumerate(frames)}
        for p in rec["prompts"]:
            n_prompts += 1
            oid = p["object_ids"][0]
            assert oid in rec["chosen"] and len(_visible(frames, oid)) >= 5
            clip = rec["clips"][p["clip"]]
            assert clip["frame_ids"][p["ref_frame"]] == p["ref_frame_id"]
            inst = read_png_map(sd / "raster" / "maps" / f"{p['ref_frame_id']}.inst.png")
            _check_visual(p, inst == oid, 5)
            px = clip["objects"][str(oid)]
            assert sum(v >= 1 for v in px) >= min(5, len(clip["frame_ids"]))
            assert all(k in fidx for k in clip["frame_ids"])
        n_pt = sum(p["type"] == "point" for p in rec["prompts"])
        assert n_pt == sum(p["type"] == "box" for p in rec["prompts"])
    assert n_prompts > 30


def test_clips_cover_every_frame():
    r = lambda a, b: list(range(a, b))  # noqa: E731
    assert make_clips(50, 24, 24) == [r(0, 24), r(24, 48), r(26, 50)]
    assert make_clips(10, 24, 24) == [r(0, 10)]
    assert make_clips(30, 24, 12) == [r(0, 24), r(6, 30)]
    assert make_clips(0, 24, 24) == []


def test_prompts_identical_across_worker_counts(tiny_root, pipeline_out, tmp_path):
    root, _ = tiny_root
    assert main(["run", "--scannetpp", str(root), "--out", str(tmp_path), "--quiet",
                 "--workers", "2"]) == 0
    for sd in _scene_dirs(pipeline_out):
        a = (sd / "prompts" / "prompts.json").read_bytes()
        b = (tmp_path / "scenes" / sd.name / "prompts" / "prompts.json").read_bytes()
        assert a == b


def test_seed_changes_prompts_but_not_frames(tiny_root, pipeline_out, tmp_path):
    root, _ = tiny_root
    out = tmp_path / "o"
    shutil.copytree(pipeline_out, out)
    assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet",
                 "--seed", "5"]) == 0
    changed = 0
    for sd in _scene_dirs(pipeline_out):
        assert (sd / "raster" / "frames.json").read_bytes() == \
            (out / "scenes" / sd.name / "raster" / "frames.json").read_bytes()
        changed += (sd / "prompts" / "prompts.json").read_bytes() != \
            (out / "scenes" / sd.name / "prompts" / "prompts.json").read_bytes()
    assert changed >= 2


def _toy_doc(n_frames, objects, width=20, height=10, share=0.001):
    """A frames document with given per-frame visible pixel counts {oid: [px per frame]}."""
    frames = []
    for k in range(n_frames):
        vis = [{"object_id": o, "pixels": px[k], "bbox": [0, 0, 1, 1], "touches_border": True,
                "vertex_fraction": 0.5} for o, px in objects.items() if px[k] > 0]
        frames.append({"frame_id": f"frame_{k:06d}", "position": k, "visibility": vis,
                       "camera": {"model": "PINHOLE", "width": width, "height": height,
                                  "params": [10, 10, 10, 5]}, "cam_to_world": np.eye(4).tolist(),
                       "rgb": "", "visible_min_px": max(1.0, share * width * height)})
    return {"frames": frames, "objects": [{"object_id": o, "label": f"l{o}", "vertices": 9}
                                          for o in objects]}


def test_edge_cases_split_thin_border_tiny():
    from instrack.seeds import derive_rng

    # object 1: split in two by an occluder; 2: one pixel thick (thinner than the erosion);
    # 3: touches the border; 4: only 3 pixels
    inst = np.zeros((20, 30), np.uint16)
    inst[2:9, 1:8] = 1
    inst[2:9, 15:22] = 1
    inst[12, 2:15] = 2
    inst[0:8, 24:30] = 3
    inst[15, 17:20] = 4
    objs = {1: [98] * 6, 2: [13] * 6, 3: [48] * 6, 4: [3] * 6}
    doc = _toy_doc(6, objs, 30, 20, share=0.001)  # 1 px suffices to be visible
    cfg = PromptsConfig(clip_frames=6)
    rec = build_prompts("s", doc, lambda k: inst, cfg, lambda *k: derive_rng(0, *k))
    by = {(p["object_ids"][0], p["type"]): p for p in rec["prompts"]}
    assert by[(1, "box")]["box"] == [1, 2, 21, 8] and by[(1, "box")]["components"] == 2
    assert by[(2, "point")]["erosion_fallback"] is True
    assert all(inst[int(y), int(x)] == 2 for x, y in by[(2, "point")]["points"])
    assert by[(3, "mask")]["touches_border"] is True and by[(1, "mask")]["touches_border"] is False
    assert (4, "point") not in by and rec["stats"]["skipped_too_small"] == 1
    assert rec["stats"]["erosion_fallbacks"] == 1


def test_centre_point_by_hand_and_against_the_whole_image_transform():
    """The deepest pixel of a mask, worked from its box alone, is the whole image's: by hand
    on a rectangle and a ring (the image border counts as outside), and equal to the
    distance transform of the whole padded image on random masks with holes, several parts
    and the image border touched."""
    import cv2

    m = np.zeros((9, 12), bool)
    m[1:8, 2:9] = True  # 7 x 7, outside pixels at x = 1 and 9, y = 0 and 8: only (5, 4) is
    assert masks.centre_point(m) == [5.5, 4.5]  # 4 from all of them
    wide = np.zeros((9, 12), bool)
    wide[1:8, 2:11] = True  # 7 x 9: x = 5, 6, 7 on row 4 are all 4 deep; the first wins
    assert masks.centre_point(wide) == [5.5, 4.5]
    edge = np.zeros((6, 6), bool)
    edge[:, :3] = True  # on the left, top and bottom borders, which count as outside (x = -1,
    # y = -1, y = 6) beside x = 3: column 1 is 2 deep on rows 1-4, the first is (1, 1)
    assert masks.centre_point(edge) == [1.5, 1.5]

    def whole(mask):
        d = cv2.distanceTransform(np.pad(mask.astype(np.uint8), 1), cv2.DIST_L2,
                                  cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
        y, x = divmod(int(np.argmax(d)), mask.shape[1])
        return [x + 0.5, y + 0.5]

    rng = np.random.default_rng(3)
    for _ in range(200):
        h, w = (int(v) for v in rng.integers(4, 90, 2))
        mask = np.zeros((h, w), bool)
        for _ in range(int(rng.integers(1, 4))):
            y0, x0 = int(rng.integers(0, h)), int(rng.integers(0, w))
            mask[y0:y0 + int(rng.integers(1, h)), x0:x0 + int(rng.integers(1, w))] = True
        if rng.random() < 0.5:
            mask &= rng.random((h, w)) > 0.2
        assert masks.centre_point(mask) == whole(mask)


def test_max_objects_and_exclusions():
    from instrack.seeds import derive_rng

    objs = {o: [50] * 6 for o in range(1, 31)}
    doc = _toy_doc(6, objs, share=0.01)
    cfg = PromptsConfig(exclude_labels=("L7",))
    inst = np.zeros((10, 20), np.uint16)
    rec = build_prompts("s", doc, lambda k: inst, cfg, lambda *k: derive_rng(3, *k))
    assert len(rec["chosen"]) == 20 and 7 not in rec["candidates"]
    again = build_prompts("s", doc, lambda k: inst, cfg, lambda *k: derive_rng(3, *k))
    assert again["chosen"] == rec["chosen"]


def _walk_doc(n_frames=96, n_objects=4):
    """A frames document of a camera walking one loop of a room, looking outward: frame k
    looks along angle 2 pi k / n; object o is visible in the quarter of the loop that faces
    it (and the instance maps paint it over the whole frame there)."""
    doc = _toy_doc(n_frames, {o: [0] * n_frames for o in range(1, n_objects + 1)})
    for k, fr in enumerate(doc["frames"]):
        a = 2 * np.pi * k / n_frames
        z = np.array([np.cos(a), np.sin(a), 0.0])
        y = np.array([0.0, 0.0, -1.0])
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = np.cross(y, z), y, z
        T[:3, 3] = [np.cos(a), np.sin(a), 1.5]
        fr["cam_to_world"] = T.tolist()
        o = 1 + (k * n_objects) // n_frames
        fr["visibility"] = [{"object_id": o, "pixels": 200, "bbox": [0, 0, 19, 9],
                             "touches_border": True, "vertex_fraction": 0.5}]
    return doc


def _walk_prompts(frames_policy, seed=0, **kw):
    from instrack.seeds import derive_rng

    doc = _walk_doc(**kw)
    n = len(doc["frames"])
    owner = [1 + (k * 4) // n for k in range(n)]
    cfg = PromptsConfig(frames=frames_policy, n_points=2, erosion_px=0)
    return doc, build_prompts("s", doc, lambda k: np.full((10, 20), owner[k], np.uint16), cfg,
                              lambda *k: derive_rng(seed, *k))


def test_view_diverse_samples_spread_wider_and_keep_the_object_in_view():
    """On the same scene, view-diverse clips span far wider views than contiguous ones; every
    prompted object is visible in at least min_frames of its sample's frames, and some frames
    of a sample do not show it; the draw is seeded and deterministic."""
    doc, ct = _walk_prompts("contiguous")
    _, vd = _walk_prompts("view-diverse")
    ang = {k: [c["spread"]["view_angle_deg"] for c in r["clips"]] for k, r in
           (("ct", ct), ("vd", vd))}
    assert len(ang["ct"]) == len(ang["vd"]) == 4
    assert min(ang["vd"]) > 120 > max(ang["ct"]) + 30  # a contiguous clip: a quarter turn
    assert vd["config"]["frames"] == "view-diverse"
    for p in vd["prompts"]:
        clip = vd["clips"][p["clip"]]
        seen = clip["objects"][str(p["object_ids"][0])]
        assert sum(px > 0 for px in seen) >= PromptsConfig().min_frames
        assert 0 in seen  # frames where it is absent are part of the sample
        assert clip["frame_ids"][p["ref_frame"]] == p["ref_frame_id"]
    for c in vd["clips"]:
        ids = [int(f.split("_")[1]) for f in c["frame_ids"]]
        assert ids == sorted(set(ids)) and len(ids) == 24
    assert _walk_prompts("view-diverse")[1] == vd
    assert _walk_prompts("view-diverse", seed=1)[1]["clips"] != vd["clips"]


def test_spread_figures_equal_a_hand_computation():
    """Three frames: looking along +x from (0, 0, 0), along +y from (3, 4, 0), along -x from
    (0, 0, 0): the widest pair of views is 180 degrees, the baseline 5 m; an object seen in
    the first two frames spans 90 degrees, one seen in one frame 0."""
    from instrack.stages.prompts import clip_spread

    def frame(z, c):
        T = np.eye(4)
        T[:3, 2], T[:3, 3] = z, c
        return {"cam_to_world": T.tolist()}

    frames = [frame([1, 0, 0], [0, 0, 0]), frame([0, 1, 0], [3, 4, 0]),
              frame([-1, 0, 0], [0, 0, 0])]
    s = clip_spread(frames, [0, 1, 2], {7: [0, 1], 8: [2], 9: [5]})
    assert s == {"view_angle_deg": 180.0, "baseline_m": 5.0, "objects": {"7": 90.0, "8": 0.0}}
    assert clip_spread(frames, [0, 1], {})["view_angle_deg"] == 90.0
