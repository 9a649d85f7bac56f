"""The "Reading the shards" recipes of docs/loading.md, run as written, on shards whose object
ids exceed 255, against the raster stage's own maps (instance ids, depth, validity,
pixel-to-face)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import IDS, TINY
from recipes import run_python
from instrack.cli import main
from instrack.codecs import read_p2f
from instrack.synth import synthesize

@pytest.fixture(scope="module")
def big_ids(tmp_path_factory):
    base = tmp_path_factory.mktemp("bigids")
    spec = [{"scene_id": "b0000000b1", "split": "nvs_sem_val",
             "objects": [{"id": i, "label": f"object {i}"} for i in IDS]}]
    synthesize(base / "root", spec=spec, cfg=replace(TINY, dslr_frames=0))
    out = base / "out"
    # contiguous samples: clips of equal length, which the plain huggingface recipe needs (the
    # targets policy's samples are as long as their targets are visible: mixed_lengths below)
    assert main(["run", "--scannetpp", str(base / "root"), "--out", str(out), "--quiet",
                 "--with-pix2face", "--lidar-faults", "off", "--frames", "contiguous"]) == 0
    return out, base


def _truth(out: Path):
    """Frame 0 of the split's first sample, from the raster unit's files (not the shards)."""
    import tarfile

    shard = sorted((out / "shards" / "nvs_sem_val").glob("*.tar"))[0]
    first = tarfile.open(shard).getnames()[0].split(".")[0]
    meta = json.loads(tarfile.open(shard).extractfile(f"{first}.json").read())
    fid = meta["frames"][0]["frame_id"]
    maps = out / "scenes" / meta["scene_id"] / "raster" / "maps"
    rd = lambda n: cv2.imread(str(maps / f"{fid}.{n}"), cv2.IMREAD_UNCHANGED)  # noqa: E731
    return {"inst": rd("inst.png"), "depth_mm": rd("depth.png"), "valid": rd("valid.png") >= 128,
            "p2f": read_p2f(maps / f"{fid}.p2f.zrle"), "lidar_mm": rd("lidar.png")}


def _run(name: str, out: Path, cache: Path) -> dict:
    return run_python(name, {"OUT": out, "SPLIT": "nvs_sem_val", "CACHE": cache})


def test_the_maps_have_ids_above_255(big_ids):
    out, _ = big_ids
    t = _truth(out)
    assert t["inst"].dtype == np.uint16 and t["inst"].max() > 255
    assert {int(i) for i in np.unique(t["inst"])} - {0} <= set(IDS)


@pytest.mark.parametrize("name", ["instrack", "webdataset", "wids", "huggingface", "tarfile",
                                  "huggingface-repo", "croissant"])
def test_recipe_decodes_exact_maps(big_ids, name):
    out, base = big_ids
    ns = _run(name, out, base / f"cache-{name}")
    t = _truth(out)
    assert t["lidar_mm"].shape == (192, 256) and t["lidar_mm"].dtype == np.uint16
    for key in ("inst", "depth_mm", "valid", "p2f", "lidar_mm"):
        got = np.asarray(ns[key])
        assert got.dtype == t[key].dtype and np.array_equal(got, t[key]), (name, key)


def test_stock_webdataset_decoding_differs(big_ids):
    """The documentation's warning stays true: without the handlers the instance map is wrong."""
    out, base = big_ids
    inst = np.asarray(_run("webdataset-stock", out, base / "cache-stock")["inst"])
    t = _truth(out)["inst"]
    assert inst.dtype == np.uint8 and inst.shape != t.shape
    assert not np.array_equal(inst[..., 0].astype(np.uint16), t)


def test_wds_decoders_depth_in_metres(big_ids):
    import webdataset as wds

    from instrack.data import wds_decoders

    out, _ = big_ids
    urls = [str(p) for p in sorted((out / "shards" / "nvs_sem_val").glob("*.tar"))]
    s = next(iter(wds.WebDataset(urls, shardshuffle=False).decode(*wds_decoders("m"), "rgb8")))
    d = s["f000.depth.png"]
    assert d.dtype == np.float32
    assert np.array_equal(d, _truth(out)["depth_mm"].astype(np.float32) / 1000)
    with pytest.raises(ValueError):
        wds_decoders("cm")


def test_pix2face_members_are_the_compressed_raster_files(big_ids):
    import tarfile

    out, _ = big_ids
    shard = sorted((out / "shards" / "nvs_sem_val").glob("*.tar"))[0]
    with tarfile.open(shard) as tf:
        p2f = [m for m in tf.getmembers() if m.name.endswith(".p2f.zrle")]
        inst = [m for m in tf.getmembers() if m.name.endswith(".inst.png")]
    assert p2f and len(p2f) == len(inst)
    h, w = _truth(out)["p2f"].shape
    assert all(m.size < 4 * h * w / 4 for m in p2f)  # well under the raw int32 map


def test_huggingface_webdataset_refuses_mixed_clip_lengths(mixed_lengths):
    from datasets import load_dataset

    out, base = mixed_lengths
    files = [str(p) for p in sorted((out / "shards" / "nvs_sem_val").glob("*.tar"))]
    with pytest.raises(ValueError, match="same prefix or the same types"):
        load_dataset("webdataset", data_files={"x": files}, split="x",
                     cache_dir=str(base / "hf-refused"))


@pytest.mark.parametrize("fixture", ["big_ids", "mixed_lengths"])
def test_huggingface_generator_recipe(request, fixture):
    out, base = request.getfixturevalue(fixture)
    ns = _run("huggingface-generator", out, base / f"cache-gen-{fixture}")
    t = _truth(out)
    for key in ("inst", "depth_mm", "valid", "p2f"):
        got = np.asarray(ns[key])
        assert got.dtype == t[key].dtype and np.array_equal(got, t[key]), key
    assert len(ns["ds"]) == len(list(__import__("instrack.data", fromlist=["InsTrack"])
                                     .InsTrack(out, "nvs_sem_val").samples()))
