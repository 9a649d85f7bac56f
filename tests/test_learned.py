"""The learned reference model: the shards in a real training loop, its honesty rules, and
its reference step on a hand-made frame."""

import hashlib
import json
from types import SimpleNamespace

import numpy as np
import pytest

from instrack.cli import main

torch = pytest.importorskip("torch")


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def trained(pipeline_out, tmp_path_factory):
    from instrack.bench.learned import TrainConfig
    from instrack.bench.learned_train import train

    work = tmp_path_factory.mktemp("learned")
    cfg = TrainConfig(epochs=2, max_steps=12, eval_crops=64, val_prompts=8,
                      objects_per_frame=1, track_frames=4)
    runs = [train(pipeline_out, "train", work / f"ck{k}.pt", cfg, 0, progress=False)
            for k in range(2)]
    return work, runs


def test_training_lowers_the_loss(trained):
    work, runs = trained
    r = runs[0]
    assert r["crops"]["ref"] > 50 and r["crops"]["track"] > 20
    for i in (0, 1):  # both networks, on fixed training crops
        assert r["eval_after"][i] < r["eval_before"][i]
    assert 10_000 < r["parameters"] <= 2_000_000
    assert (work / "ck0.loss.png").stat().st_size > 5000
    v = r["validation"]
    assert v["split"] == "nvs_sem_val" and v["prompts"] == 8
    assert len(v["overall_s_miou"]) >= 1 and 0 <= v["overall_s_miou"][-1] <= 100


def test_same_seed_same_checkpoint(trained, pipeline_out):
    work, runs = trained
    strip = ("seconds", "data_seconds")
    assert {k: v for k, v in runs[0].items() if k not in strip} == \
        {k: v for k, v in runs[1].items() if k not in strip}
    a = torch.load(work / "ck0.pt", weights_only=True)
    b = torch.load(work / "ck1.pt", weights_only=True)
    assert a["losses"] == b["losses"]
    for net in ("ref", "track"):
        assert all(torch.equal(a[net][k], b[net][k]) for k in a[net])
    assert _sha(work / "ck0.pt") == _sha(work / "ck1.pt")
    manifest = pipeline_out / "shards" / "nvs_sem_train.json"
    assert a["manifest_sha256"] == _sha(manifest) and a["seed"] == 0
    from instrack.bench.learned import split_scenes

    assert a["scenes"] == split_scenes(pipeline_out, "nvs_sem_train") and len(a["scenes"]) == 2


def test_learned_model_is_benchmarked_like_the_others(trained, pipeline_out, tmp_path):
    work, _ = trained
    assert main(["bench", "run", "--model", "lift,learned", "--checkpoint",
                 str(work / "ck0.pt"), "--dataset", str(pipeline_out), "--split", "val",
                 "--report", str(tmp_path), "--write-depth"]) == 0
    r = json.loads((tmp_path / "results.json").read_text())
    assert r["learned"]["overall"]["n"] == r["lift"]["overall"]["n"] > 10
    assert 0 <= r["learned"]["overall"]["s_miou"] <= 100
    rec = r["learned"]["model_record"]  # the report names the checkpoint and its training
    assert rec["checkpoint_sha256"] == _sha(work / "ck0.pt")
    assert rec["trained_on"]["manifest_sha256"] == _sha(
        pipeline_out / "shards" / "nvs_sem_train.json")
    md = (tmp_path / "results.md").read_text()
    assert "ck0.pt" in md and "Reference-frame IoU" in md
    ref = r["learned"]["reference_iou"]
    assert ref["mask"]["iou"] == pytest.approx(100.0)  # a mask prompt is its own reference
    assert r["lift"]["reference_iou"]["mask"]["iou"] == pytest.approx(100.0)
    assert main(["bench", "score", "--dataset", str(pipeline_out), "--split", "val",
                 "--predictions", str(tmp_path / "predictions" / "learned"),
                 "--report", str(tmp_path / "again")]) == 0
    again = json.loads((tmp_path / "again" / "results.json").read_text())["learned"]
    for g in ("overall", "point", "box", "mask"):
        assert again[g] == r["learned"][g]
    assert main(["bench", "run", "--model", "learned", "--dataset", str(pipeline_out),
                 "--split", "val", "--report", str(tmp_path / "x")]) == 2  # no checkpoint


def test_a_split_it_trained_on_is_refused(trained, pipeline_out, tmp_path, capsys):
    work, _ = trained
    code = main(["bench", "run", "--model", "learned", "--checkpoint", str(work / "ck0.pt"),
                 "--dataset", str(pipeline_out), "--split", "train", "--report",
                 str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 2
    assert "trained on 2 scene(s) of split nvs_sem_train" in err and "ck0.pt" in err
    assert not (tmp_path / "r" / "results.json").exists()


def test_an_old_or_foreign_checkpoint_is_refused(tmp_path):
    from instrack.bench.learned import load
    from instrack.errors import DataError

    old = tmp_path / "old.pt"
    torch.save({"state_dict": {}, "config": {}}, old)
    with pytest.raises(DataError, match="older instrack"):
        load(old)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="not an instrack checkpoint"):
        load(junk)


DEMO_CHECKPOINT = __import__("pathlib").Path(__file__).parents[1] / "fixtures" / \
    "learned-train-demo.pt"


def _hand_made_frame():
    """A frame drawn by hand: a wall with a horizontal gradient 3 m away, a red box and a
    blue disc standing 1 m in front of it, a green box to the side."""
    h, w = 144, 192
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[...] = np.stack([120 + xx // 8, 110 + yy // 8, 100 + 0 * xx], -1).astype(np.uint8)
    depth = np.full((h, w), 3.0, np.float32) + 0.002 * xx
    red = (yy >= 40) & (yy < 100) & (xx >= 20) & (xx < 70)
    blue = (yy - 75) ** 2 + (xx - 120) ** 2 < 22 ** 2
    green = (yy >= 20) & (yy < 50) & (xx >= 155) & (xx < 185)
    for m, c, d in ((red, (200, 40, 40), 2.0), (blue, (40, 60, 200), 1.8),
                    (green, (50, 170, 60), 2.4)):
        rgb[m] = c
        depth[m] = d
    return rgb, depth, {"red": red, "blue": blue, "green": green}


def test_a_click_on_a_hand_made_object_gives_that_object():
    """The committed checkpoint's reference step (``make train-demo`` trains it on synthetic
    scenes; it never saw this frame): a click on an object, or its box, gives that object."""
    from instrack.bench.learned import load, reference_masks
    from instrack.masks import iou, tight_box

    nets, _ = load(DEMO_CHECKPOINT)
    rgb, depth, objects = _hand_made_frame()
    sample = SimpleNamespace(rgb=[rgb])
    clicks = {"red": (45, 70), "blue": (120, 75), "green": (170, 35)}
    items = [SimpleNamespace(sample=sample, prompt={"type": "point", "points": [list(p)],
                                                    "ref_frame": 0})
             for p in clicks.values()]
    items += [SimpleNamespace(sample=sample, prompt={"type": "box", "ref_frame": 0,
                                                     "box": tight_box(m)})
              for m in objects.values()]
    masks = reference_masks(nets, items, [depth])
    for (name, m), click, box in zip(objects.items(), masks[:3], masks[3:]):
        others = [o for n, o in objects.items() if n != name]
        assert iou(click, m) > 0.7, (name, iou(click, m))
        assert iou(box, m) > 0.8, (name, iou(box, m))
        assert all((click & o).sum() < 0.05 * o.sum() for o in others), name


def test_colour_model_on_the_masks_box_is_the_whole_frames():
    """colour_model works on the mask's box grown by its ring: the same bytes as dilating and
    counting over the whole frame (masks touching the border, several blobs, none)."""
    import cv2

    from instrack.bench.crops import colour_model

    def whole_frame(rgb, mask, bins=8):
        q = rgb.astype(np.int32) * bins // 256
        idx = (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]
        r = max(2, int(np.sqrt(max(1, np.count_nonzero(mask))) / 3))
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        ring = cv2.dilate(mask.astype(np.uint8), k).astype(bool) & ~mask
        n = bins ** 3
        fg = np.bincount(idx[mask], minlength=n).astype(np.float64)
        bg = np.bincount(idx[ring], minlength=n).astype(np.float64)
        fg = (fg + 0.5) / (fg.sum() + 0.5 * n)
        bg = (bg + 0.5) / (bg.sum() + 0.5 * n)
        return (fg / (fg + bg)).astype(np.float32)

    rng = np.random.default_rng(0)
    for _ in range(40):
        h, w = (int(v) for v in rng.integers(20, 300, 2))
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        m = np.zeros((h, w), bool)
        yy, xx = np.ogrid[:h, :w]
        for _ in range(int(rng.integers(0, 4))):
            cy, cx, ry, rx = rng.integers(0, h), rng.integers(0, w), rng.integers(1, h), \
                rng.integers(1, w)
            m |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 < 1
        assert colour_model(rgb, m).tobytes() == whole_frame(rgb, m).tobytes()
