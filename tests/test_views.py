"""Training shapes (instrack.views): K frames, a long side of S pixels, only some fields, clips of
M prompts; the default is today's loader, array for array."""

from __future__ import annotations

import io
import json
import shutil
import tarfile

import cv2
import numpy as np
import pytest

from instrack.data import InsTrack, default_transform
from instrack.errors import DataError
from instrack.masks import decode_rle
from instrack.views import choose_frames, resize_nearest, scaled_shape

SPLIT = "nvs_sem_train"


def _member(sample, i, suffix, flag=cv2.IMREAD_UNCHANGED):
    """A member decoded straight from its bytes with OpenCV (not through the loader)."""
    return cv2.imdecode(np.frombuffer(sample.members[f"f{i:03d}.{suffix}"], np.uint8), flag)


def test_the_default_is_todays_arrays(pipeline_out):
    """All frames at full size: rgb, float depth and masks as the loader made them before
    training shapes (decoded here from the members with OpenCV, stacked anew)."""
    n = 0
    for item in InsTrack(pipeline_out, SPLIT).prompts():
        s, p = item.sample, item.prompt
        out = default_transform(item)
        rgb = np.stack([_member(s, i, "jpg", cv2.IMREAD_COLOR)[..., ::-1]
                        for i in range(s.n_frames)])
        depth = np.stack([_member(s, i, "depth.png").astype(np.float32) / np.float32(1000)
                          for i in range(s.n_frames)])
        inst = np.stack([_member(s, i, "inst.png") for i in range(s.n_frames)])
        masks = np.isin(inst, np.asarray(p["object_ids"], np.uint16))
        assert np.array_equal(out["rgb"], rgb) and out["rgb"].dtype == np.uint8
        assert np.array_equal(out["depth_m"], depth) and out["depth_m"].dtype == np.float32
        assert np.array_equal(out["gt_masks"], masks) and out["gt_masks"].dtype == bool
        assert out["ref_frame"] == p["ref_frame"] and p is item.stored_prompt
        assert list(out["frames"]) == list(range(s.n_frames))
        if "points" in p:
            assert np.array_equal(out["points"], np.asarray(p["points"], np.float32))
        if "box" in p:
            assert out["box"].tolist() == p["box"]
        if p["type"] == "mask":
            assert np.array_equal(out["mask"], decode_rle(p["mask"]))
        n += 1
    assert n > 20


def _nearest_cv2(a, shape):
    return cv2.resize(a, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST_EXACT)


def _nearest(a, shape):
    """Nearest neighbour by its definition, pixel by pixel in exact fractions: the source
    pixel under each destination pixel's centre."""
    from fractions import Fraction

    rows = [int((j + Fraction(1, 2)) * a.shape[0] / shape[0]) for j in range(shape[0])]
    cols = [int((i + Fraction(1, 2)) * a.shape[1] / shape[1]) for i in range(shape[1])]
    return np.array([[a[r, c] for c in cols] for r in rows], a.dtype)


def test_resized_maps_are_the_full_maps_resized_nearest(pipeline_out):
    """At size S every map is the full-size map sampled by nearest neighbour (by its
    definition, in exact fractions): masks, ids (never blended), valid, depth."""
    size = 40
    full = {it.stored_prompt["prompt_id"]: it for it in InsTrack(pipeline_out, SPLIT).prompts()}
    ds = InsTrack(pipeline_out, SPLIT, size=size,
                  fields=("rgb", "masks", "instance", "valid", "depth_mm"))
    n = 0
    for item in ds.prompts():
        ref = full[item.prompt["prompt_id"]]
        h, w = ref.rgb[0].shape[:2]
        shape = scaled_shape(h, w, size)
        assert max(shape) == size and item.stack("rgb").shape[1:3] == shape
        for k, i in enumerate(item.frames):
            assert np.array_equal(item.gt_masks[k], _nearest(ref.gt_masks[i], shape))
            inst = _nearest(ref.sample.instance[i], shape)
            assert np.array_equal(item.instance[k], inst)
            assert set(np.unique(item.instance[k])) <= set(np.unique(ref.sample.instance[i]))
            assert np.array_equal(item.valid[k], _nearest(ref.sample.valid[i], shape))
            assert np.array_equal(item.depth_mm[k], _nearest(ref.sample.depth_mm[i], shape))
        if item.prompt["type"] == "mask":
            assert np.array_equal(item.mask_prompt(), _nearest(ref.mask_prompt(), shape))
        n += 1
    assert n > 20


def test_reduced_jpeg_decode_is_close_to_a_full_decode_resized(pipeline_out):
    """The JPEG decoded at 1/2 (DCT scaling) and area-resized differs from a full decode
    area-resized by about a grey level on average."""
    s = next(InsTrack(pipeline_out, SPLIT).samples())
    h, w = s.rgb[0].shape[:2]
    shape = scaled_shape(h, w, 40)  # 96 -> 40: decoded at 1/2 (48x36), then area
    for i in range(s.n_frames):
        got = s.frame_cache.frame("rgb", i, 40).astype(np.int16)
        want = cv2.resize(s.rgb[i], (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
        diff = np.abs(got - want.astype(np.int16))
        assert got.shape == want.shape and diff.mean() < 2.5 and np.percentile(diff, 99) < 24


def test_points_and_boxes_scale_with_the_frame(pipeline_out):
    """A scaled box holds the resized mask's pixels (one pixel of slack at each edge); a
    scaled click falls on the resized mask or next to it."""
    ds = InsTrack(pipeline_out, SPLIT, size=48)
    n = 0
    for item in ds.prompts():
        p, m = item.prompt, item.gt_masks[item.ref_index]
        if "box" in p and m.any():
            ys, xs = np.nonzero(m)
            x0, y0, x1, y1 = p["box"]
            assert x0 <= xs.min() + 1 and y0 <= ys.min() + 1
            assert x1 >= xs.max() - 1 and y1 >= ys.max() - 1
            n += 1
        for x, y in p.get("points", []):
            r, c = int(y), int(x)
            near = m[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2]
            assert near.any()
        if "points" in p:
            sx, sy = p["scale"]
            assert np.allclose(np.asarray(p["points"]),
                               np.asarray(item.stored_prompt["points"]) * [sx, sy])
    assert n > 5


def test_k_frames_hold_the_reference_and_follow_seed_and_epoch(pipeline_out):
    def draw(seed, epoch):
        ds = InsTrack(pipeline_out, SPLIT, frames=4, seed=seed, fields=("rgb",))
        return {it.prompt["prompt_id"]: (it.frames, it.ref_index)
                for it in ds.prompts(epoch=epoch)}

    a, again, other_epoch, other_seed = draw(0, 0), draw(0, 0), draw(0, 1), draw(1, 0)
    assert a == again
    for frames, _ in a.values():
        assert len(frames) == 4 and frames == sorted(set(frames))
    items = list(InsTrack(pipeline_out, SPLIT, frames=4, fields=("rgb",)).prompts())
    assert all(it.frames[it.ref_index] == it.prompt["ref_frame"] for it in items)
    assert sum(a[k] != other_epoch[k] for k in a) > len(a) // 2
    assert sum(a[k] != other_seed[k] for k in a) > len(a) // 2
    assert choose_frames(10, [3], 20, 0, 0, "x") == list(range(10))
    assert choose_frames(10, [3, 7], 1, 0, 0, "x") == [3, 7]


def test_items_share_the_samples_arrays(pipeline_out):
    """A sample's prompts at full size share one rgb array (decoded once), not copies."""
    items = list(InsTrack(pipeline_out, SPLIT, fields=("rgb", "masks")).prompts())
    by_sample: dict = {}
    for it in items:
        by_sample.setdefault(it.sample.key, []).append(it.stack("rgb"))
    many = [v for v in by_sample.values() if len(v) > 1]
    assert many and all(all(a is v[0] for a in v) for v in many)


def _rewrite(out, split, fn):
    """Every shard of ``split`` with each member's bytes replaced by ``fn(name, bytes)``."""
    for shard in sorted((out / "shards" / split).glob("*.tar")):
        with tarfile.open(shard) as tf:
            members = [(ti, tf.extractfile(ti).read()) for ti in tf.getmembers()]
        with tarfile.open(shard, "w", format=tarfile.USTAR_FORMAT) as tf:
            for ti, data in members:
                data = fn(ti.name, data)
                ti.size = len(data)
                tf.addfile(ti, io.BytesIO(data))


def test_fields_decode_nothing_else(pipeline_out, tmp_path):
    """With depth and valid members corrupt, rgb + masks still read (a handler skips no
    sample); asking for depth is the DataError naming the member."""
    out = tmp_path / "o"
    shutil.copytree(pipeline_out / "shards", out / "shards")
    _rewrite(out, SPLIT, lambda name, d: b"garbage" if name.endswith(
        (".depth.png", ".valid.png", ".lidar.png")) else d)
    want = [it.prompt["prompt_id"] for it in InsTrack(pipeline_out, SPLIT).prompts()]
    ds = InsTrack(out, SPLIT, fields=("rgb", "masks"), size=32, frames=3, handler="warn")
    got = [default_transform(it)["prompt_id"] for it in ds.prompts()]
    assert got == want and ds.skipped == 0
    with pytest.raises(DataError, match=r"depth\.png does not decode"):
        default_transform(next(InsTrack(out, SPLIT, fields=("rgb", "depth")).prompts()))
    with pytest.raises(ValueError, match="not asked for"):
        next(InsTrack(out, SPLIT, fields=("rgb",)).prompts()).depth_m  # noqa: B018
    bad = InsTrack(out, SPLIT, fields=("rgb", "valid"), handler="warn")
    with pytest.warns(UserWarning):
        assert list(bad.prompts()) == [] and bad.skipped == len(bad)


def test_a_resumed_epoch_with_training_shapes_gives_each_prompt_once(pipeline_out):
    import torch  # noqa: F401  (the test extra installs it)
    from torch.utils.data import DataLoader

    from instrack.data import torch_prompts

    kw = dict(seed=3, frames=3, size=32, fields=("rgb", "masks"))
    whole = list(DataLoader(torch_prompts(pipeline_out, SPLIT, **kw), batch_size=None,
                            num_workers=2))
    first, last = [], {}
    for item in DataLoader(torch_prompts(pipeline_out, SPLIT, **kw), batch_size=None,
                           num_workers=2):
        first.append(item)
        last[item["consumer"]] = item["position"]
        if len(first) == len(whole) // 3:
            break
    rest = list(DataLoader(torch_prompts(pipeline_out, SPLIT, resume=last, **kw),
                           batch_size=None, num_workers=2))
    ids = [it["prompt_id"] for it in first + rest]
    assert sorted(ids) == sorted(it["prompt_id"] for it in whole) and len(set(ids)) == len(ids)
    frames = {it["prompt_id"]: it["frames"].tolist() for it in whole}
    assert all(it["frames"].tolist() == frames[it["prompt_id"]] for it in rest)
    got = {it["prompt_id"]: it for it in whole}
    one = next(iter(InsTrack(pipeline_out, SPLIT, **kw).prompts()))
    ref = got[one.prompt["prompt_id"]]
    assert np.array_equal(ref["rgb"].numpy(), one.stack("rgb"))
    assert np.array_equal(ref["gt_masks"].numpy(), one.stack("masks"))


def test_clips_of_m_prompts_hold_each_prompt_once(pipeline_out):
    want = sorted(it.prompt["prompt_id"] for it in InsTrack(pipeline_out, SPLIT).prompts())
    ds = InsTrack(pipeline_out, SPLIT, prompts_per_item=3, frames=4, size=32,
                  fields=("rgb", "masks", "instance"))
    got = []
    for clip in ds.prompts():
        assert 1 <= len(clip.prompts) <= 3 and len(clip.frames) == 4
        objs = [o for p in clip.prompts for o in p["object_ids"]]
        assert len(objs) == len(set(objs))
        out = default_transform(clip)
        assert out["gt_masks"].shape[:2] == (len(clip.prompts), 4)
        for p, r, m in zip(clip.prompts, clip.ref_index, out["gt_masks"]):
            assert clip.frames[r] == p["ref_frame"]
            assert np.array_equal(m, np.isin(clip.stack("instance"), p["object_ids"]))
        got += [p["prompt_id"] for p in clip.prompts]
    assert sorted(got) == want


def test_bad_shapes_are_value_errors(pipeline_out):
    for kw in ({"frames": 0}, {"size": -2}, {"fields": ("rgb", "colour")},
               {"prompts_per_item": 1.5}):
        with pytest.raises(ValueError):
            InsTrack(pipeline_out, SPLIT, **kw)


def test_resize_nearest_is_opencvs_but_at_ties():
    """OpenCV's INTER_NEAREST_EXACT agrees everywhere but on the rows and columns whose centre
    falls exactly on a source pixel's edge (its fixed point takes the pixel before)."""
    rng = np.random.default_rng(0)
    for h, w, shape in ((1440, 1920, (384, 512)), (72, 96, (30, 40)), (37, 53, (11, 29)),
                        (10, 10, (25, 7))):
        a = rng.integers(0, 65535, (h, w), dtype=np.uint16)
        ours, cv = resize_nearest(a, shape), _nearest_cv2(a, shape)
        tie_r = (2 * np.arange(shape[0]) + 1) * h % (2 * shape[0]) == 0
        tie_c = (2 * np.arange(shape[1]) + 1) * w % (2 * shape[1]) == 0
        same = ~tie_r[:, None] & ~tie_c[None, :]
        assert np.array_equal(ours[same], cv[same])
        if h < 100:
            assert np.array_equal(ours, _nearest(a, shape))


def test_the_sample_meta_is_json(pipeline_out):
    """The item's scaled prompt record stays plain JSON."""
    it = next(iter(InsTrack(pipeline_out, SPLIT, size=50).prompts()))
    json.dumps(it.prompt)
