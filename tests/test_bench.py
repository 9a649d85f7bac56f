import json
import shutil

import numpy as np
import pytest

from instrack.bench.metrics import DepthAccumulator, aggregate, frame_iou, prompt_scores
from instrack.bench.run import score
from instrack.cli import main
from instrack.errors import DataError
from instrack.masks import encode_rle


def r_sensor(report) -> dict:
    """Samples by where the models' sensor depth came from, as the report says."""
    r = json.loads((report / "results.json").read_text())
    return next(iter(r.values()))["sensor_depth"]


def r_samples(out) -> int:
    return json.loads((out / "shards" / "nvs_sem_val.json").read_text())["nsamples"]


def _m(h, w, box=None):
    m = np.zeros((h, w), bool)
    if box:
        x0, y0, x1, y1 = box
        m[y0:y1, x0:x1] = True
    return m


def test_metrics_on_hand_made_masks():
    """The headline over present frames, the reference frame not scored: frame 0 is the
    reference, frame 1 holds the target, frame 2 has none (absent)."""
    g = [_m(10, 10, (0, 0, 4, 4)), _m(10, 10, (2, 2, 6, 6)), _m(10, 10)]
    perfect = prompt_scores([x.copy() for x in g], g, 0)
    assert (perfect.s_miou, perfect.s_sr) == (1.0, 1.0)
    assert list(perfect.frame_iou) == [1] and perfect.absent == 1
    assert perfect.false_positives == 0
    # an empty prediction scores 0 on the headline; the earlier rule gave the absent frame 1
    e = prompt_scores([_m(10, 10)] * 3, g, 0)
    assert (e.s_miou, e.s_sr) == (0.0, 0.0) and e.false_positives == 0
    assert e.all_miou == pytest.approx(1 / 3) and e.all_sr == 0.0
    # a false positive on the absent frame is counted, not folded into the headline
    fp = prompt_scores([g[0], g[1], _m(10, 10, (0, 0, 1, 1))], g, 0)
    assert fp.s_miou == 1.0 and fp.absent == 1 and fp.false_positives == 1
    assert fp.all_miou == pytest.approx(2 / 3)
    # one bad frame: 4 shared pixels of 16 + 13 - 4 in frame 1
    bad = _m(10, 10, (2, 2, 4, 4)) | _m(10, 10, (6, 6, 9, 9))
    s = prompt_scores([g[0], bad, g[2]], g, 0)
    assert s.frame_iou[1] == pytest.approx(4 / 25) and s.s_sr == 0.0
    # IoU exactly 0.5 is not a success (strictly greater)
    half = _m(10, 10, (0, 0, 4, 2))
    assert frame_iou(half, g[0]) == 0.5
    assert prompt_scores([g[0], half], [g[0], g[0]], 0).s_sr == 0.0


def test_reference_frame_excluded_and_included():
    g = [_m(10, 10, (0, 0, 4, 4)), _m(10, 10, (2, 2, 6, 6))]
    pred = [g[0], _m(10, 10)]  # right on the reference frame, empty on the other
    assert prompt_scores(pred, g, 0).s_miou == 0.0
    inc = prompt_scores(pred, g, 0, include_reference=True)
    assert inc.s_miou == pytest.approx(0.5) and inc.s_sr == 0.0
    # a one-frame sample has nothing to score unless the reference counts
    one = prompt_scores([g[0]], [g[0]], 0)
    assert one.s_miou is None and one.s_sr is None
    assert prompt_scores([g[0]], [g[0]], 0, include_reference=True).s_miou == 1.0


def test_a_three_pixel_target_is_ignored():
    """Below the frame's visibility threshold the target is a sliver: neither right nor
    wrong, counted."""
    g = [_m(10, 10, (0, 0, 4, 4)), _m(10, 10, (0, 0, 3, 1)), _m(10, 10, (5, 5, 9, 9))]
    pred = [g[0], _m(10, 10), g[2]]
    s = prompt_scores(pred, g, 0, min_px=[5, 5, 5])
    assert s.slivers == 1 and list(s.frame_iou) == [2] and s.s_miou == 1.0 and s.s_sr == 1.0
    # with a threshold of 1 pixel the same frame is present and its empty prediction scores 0
    s1 = prompt_scores(pred, g, 0, min_px=[1, 1, 1])
    assert s1.slivers == 0 and s1.s_miou == pytest.approx(0.5) and s1.s_sr == 0.0


def test_aggregation_groups_and_both_sr_readings():
    def row(t, miou, sr, absent=0, fp=0, all_miou=0.0, all_sr=0.0):
        return {"type": t, "s_miou": miou, "s_sr": sr, "absent": absent,
                "false_positives": fp, "slivers": 0, "all_miou": all_miou, "all_sr": all_sr,
                "frame_iou": {"1": miou} if miou is not None else {}}

    rows = [row("text", 1.0, 1.0), row("point", 0.6, 0.0, absent=2, fp=1),
            row("box", 0.0, 0.0, absent=2), row("mask", 0.9, 1.0),
            row("point", None, None, absent=1, all_miou=1.0, all_sr=1.0)]
    a = aggregate(rows)
    assert a["text"]["s_miou"] == 100.0 and a["text"]["n"] == 1
    assert a["visual"]["s_miou"] == pytest.approx(30.0) and a["visual"]["n"] == 2
    assert a["visual"]["unscored"] == 1  # no present frame: not in the headline, counted
    # strict S-SR (every present frame > 0.5) vs the share of prompts with S-mIoU > 0.5
    assert a["visual"]["s_sr"] == 0.0 and a["visual"]["sr_miou50"] == pytest.approx(50.0)
    assert a["visual"]["false_positive_rate"] == pytest.approx(100 * 1 / 5)
    assert a["visual"]["all_frames"]["n"] == 3
    assert a["overall"]["s_miou"] == pytest.approx(100 * 1.6 / 3) and a["overall"]["n"] == 3
    assert a["mask"]["n"] == 1


def test_depth_metrics_median_scaled():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]], np.float32)
    acc = DepthAccumulator()
    acc.add(gt * 3, gt)  # a global scale is removed by median scaling
    assert acc.result()["abs_rel"] == pytest.approx(0.0) and acc.result()["pixels"] == 3
    acc = DepthAccumulator()
    pred = np.array([[1.0, 2.0], [4.4, 5.0]], np.float32)  # median(pred)=2 = median(gt)
    acc.add(pred, gt)
    r = acc.result()
    assert r["abs_rel"] == pytest.approx(100 * (0.4 / 4) / 3)
    assert r["delta_1_03"] == pytest.approx(100 * 2 / 3)


@pytest.fixture(scope="module")
def bench_report(pipeline_out, tmp_path_factory):
    rep = tmp_path_factory.mktemp("bench")
    assert main(["bench", "run", "--dataset", str(pipeline_out), "--split", "val",
                 "--report", str(rep), "--write-depth"]) == 0
    return rep


def test_lift_beats_flow_and_copy(bench_report):
    r = json.loads((bench_report / "results.json").read_text())
    v = {m: r[m]["visual"]["s_miou"] for m in ("copy", "flow", "lift")}
    assert v["lift"] > v["flow"] and v["lift"] > v["copy"]
    assert r["lift"]["visual"]["n"] > 10
    assert (bench_report / "results.png").stat().st_size > 5000
    md = (bench_report / "results.md").read_text()
    assert "| lift |" in md and "G2TAM (paper)" in md and "REAL ScanNet++" in md


def test_scores_by_spread_bucket_add_up_to_the_overall_ones(bench_report):
    """Per model and group, the buckets' shares add up to 1 and their share-weighted S-mIoU to
    the group's S-mIoU (each prompt's frames weigh 1 / its frame count in both)."""
    r = json.loads((bench_report / "results.json").read_text())
    for m in ("copy", "flow", "lift"):
        assert {"visual", "overall"} <= set(r[m]["by_spread"])
        for g, by in r[m]["by_spread"].items():
            assert abs(sum(b["share"] for b in by.values()) - 1) < 1e-9
            total = sum(b["share"] * b["s_miou"] for b in by.values() if b["s_miou"] is not None)
            assert abs(total - r[m][g]["s_miou"]) < 1e-6, (m, g, total, r[m][g]["s_miou"])
    assert sum(r["lift"]["by_spread"]["overall"][b]["share"] > 0 for b in ("<30", "30-90")) == 2


def test_spread_parts_by_hand():
    """A prompt over four frames: the reference looks along +x; the others along +x, +y (90
    degrees: the 30-90 bucket's upper edge belongs to >90) and at 45 degrees."""
    from instrack.bench.metrics import by_spread, spread_parts

    def T(z):
        m = np.eye(4)
        m[:3, 2] = np.asarray(z, float) / np.linalg.norm(z)
        return m.tolist()

    class S:
        meta = {"frames": [{"cam_to_world": T(z)} for z in
                           ([1, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0])]}

    parts = spread_parts(S, 0, {0: 1.0, 1: 0.5, 2: 0.0, 3: 0.25})
    assert parts == {"<30": [0.375, 0.5], "30-90": [0.0625, 0.25], ">90": [0.0, 0.25]}
    by = by_spread([{"type": "box", "spread": parts}])["visual"]
    assert by["<30"] == {"s_miou": 75.0, "share": 0.5} and by[">90"]["s_miou"] == 0.0


def test_scoring_a_predictions_dir_reproduces_the_table(pipeline_out, bench_report, tmp_path):
    r = json.loads((bench_report / "results.json").read_text())
    for m in ("copy", "lift"):
        again = score(pipeline_out, "val", bench_report / "predictions" / m)
        assert again == r[m]
    assert main(["bench", "score", "--dataset", str(pipeline_out), "--split", "val",
                 "--predictions", str(bench_report / "predictions" / "lift"),
                 "--report", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "results.json").read_text())["lift"] == r["lift"]


def _broken_copy(bench_report, tmp_path):
    pred = tmp_path / "pred"
    shutil.copytree(bench_report / "predictions" / "copy", pred)
    return pred, sorted((pred / "masks").glob("*.json"))


def test_missing_prompt(pipeline_out, bench_report, tmp_path):
    pred, files = _broken_copy(bench_report, tmp_path)
    victim = files[0]
    victim.unlink()
    with pytest.raises(DataError, match=victim.stem):
        score(pipeline_out, "val", pred)
    r = score(pipeline_out, "val", pred, allow_missing=True)
    assert r["missing"] == 1
    full = json.loads((bench_report / "results.json").read_text())["copy"]
    assert r["mask"]["n"] + r["visual"]["n"] == full["mask"]["n"] + full["visual"]["n"]


def test_wrong_size_and_malformed_rle(pipeline_out, bench_report, tmp_path):
    pred, files = _broken_copy(bench_report, tmp_path)
    doc = json.loads(files[1].read_text())
    h, w = doc["masks"][0]["size"]
    doc["masks"][0] = encode_rle(np.zeros((h + 1, w), bool))
    files[1].write_text(json.dumps(doc))
    with pytest.raises(DataError, match=f"{files[1].name}.*frame 0: mask is"):
        score(pipeline_out, "val", pred)
    doc["masks"][0] = {"size": [h, w], "counts": "not an rle!"}
    files[1].write_text(json.dumps(doc))
    with pytest.raises(DataError, match="malformed RLE"):
        score(pipeline_out, "val", pred)
    files[1].write_text("{not json")
    with pytest.raises(DataError, match="malformed"):
        score(pipeline_out, "val", pred)


def test_shuffled_order_changes_flow_not_lift(pipeline_out, bench_report, tmp_path):
    assert main(["bench", "run", "--model", "flow,lift", "--dataset", str(pipeline_out),
                 "--split", "val", "--report", str(tmp_path), "--shuffle"]) == 0
    plain = json.loads((bench_report / "results.json").read_text())
    shuf = json.loads((tmp_path / "results.json").read_text())
    assert shuf["lift"] == plain["lift"]  # geometry as memory does not care about order
    lift_dir = bench_report / "predictions" / "lift"
    for f in sorted((lift_dir / "masks").glob("*.json"))[:5]:
        assert f.read_bytes() == (tmp_path / "predictions" / "lift" / "masks" / f.name).read_bytes()
    assert shuf["flow"] != plain["flow"]


def test_lift_on_fisheye_frames(tiny_root, tmp_path):
    """DSLR maps stay fisheye (no --undistort): lift must project through the fisheye model.
    Measured on contiguous samples under the all-frames figure, as this test always has: on
    these 110x74 fisheye frames the stand-in depth is 15x10 pixels, and on the frames where the
    target is present lift does not beat copy (27 vs 37 S-mIoU on the targets policy's samples,
    20 vs 20 on contiguous ones); a pinhole projection would collapse it everywhere."""
    root, _ = tiny_root
    out = tmp_path / "dslr"
    assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet", "--camera",
                 "dslr", "--target-keep", "0.6", "--split", "nvs_sem_val",
                 "--prompt-scope", "clip",  # a mask prompt per (object, clip)
                 "--objects", "all",  # the tiny room's walls too: few DSLR frames
                 "--frames", "contiguous"]) == 0
    assert main(["bench", "run", "--model", "copy,lift", "--dataset", str(out), "--split",
                 "val", "--report", str(tmp_path / "rep")]) == 0
    # the DSLR stream has no depth sensor: the shards say so and the report names the stand-in
    assert r_sensor(tmp_path / "rep") == {"simulated": r_samples(out)}
    r = json.loads((tmp_path / "rep" / "results.json").read_text())
    assert r["lift"]["visual"]["n"] > 0
    lift, copy = (r[m]["mask"]["all_frames"]["s_miou"] for m in ("lift", "copy"))
    assert lift > copy + 2


def test_fast_path_matches_the_slow_reference_path(pipeline_out, bench_report):
    """Every prediction of copy and lift equals the slow full-frame path's; flow's are equal
    here too (the tolerance the issue allows is 0.5 S-mIoU); the scores of the RLE scorer equal
    the decoding scorer's."""
    from instrack.bench import reference
    from instrack.bench.predictions import load_prediction
    from instrack.data import InsTrack

    slow = {m: {} for m in ("copy", "flow", "lift")}
    n = 0
    for item in InsTrack(pipeline_out, "nvs_sem_val").prompts():
        for m in slow:
            masks, depths = reference.predict(m, item)  # the same sensor depth, from the shards
            fast = load_prediction(bench_report / "predictions" / m, item)
            if m != "flow":
                assert all(np.array_equal(a, b) for a, b in zip(masks, fast)), (m, item.prompt)
            slow[m][item.prompt["prompt_id"]] = (masks, depths)
        n += 1
    assert n > 20
    r = json.loads((bench_report / "results.json").read_text())
    for m in slow:
        ref = reference.score(pipeline_out, "nvs_sem_val", slow[m])
        for g in ("text", "visual", "overall", "mask", "point", "box"):
            if m == "flow":
                assert abs((ref[g]["s_miou"] or 0) - (r[m][g]["s_miou"] or 0)) <= 0.5
            else:
                assert ref[g] == r[m][g], (m, g)
        assert ref["depth"] == r[m]["depth"]


def test_workers_give_the_same_predictions_and_scores(pipeline_out, bench_report, tmp_path):
    assert main(["bench", "run", "--dataset", str(pipeline_out), "--split", "val",
                 "--report", str(tmp_path), "--workers", "2"]) == 0
    assert json.loads((tmp_path / "results.json").read_text()) == \
        json.loads((bench_report / "results.json").read_text())
    for m in ("copy", "flow", "lift"):
        a = sorted((bench_report / "predictions" / m / "masks").glob("*.json"))
        b = sorted((tmp_path / "predictions" / m / "masks").glob("*.json"))
        assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]


def test_bootstrap_intervals_over_scenes():
    from instrack.bench.metrics import bootstrap_intervals

    rows = [{"type": t, "s_miou": v, "s_sr": float(v > 0.5), "scene": s}
            for s, vals in (("a", [0.9, 0.8]), ("b", [0.2, 0.3, 0.1]), ("c", [0.5]))
            for v in vals for t in ("point", "text")]
    ci = bootstrap_intervals(rows)
    agg = aggregate(rows)
    for g in ("point", "text", "visual", "overall"):
        lo, hi = ci[g]["s_miou"]
        assert lo < agg[g]["s_miou"] < hi and ci[g]["scenes"] == 3
        assert 15 <= lo and hi <= 85 + 1e-9  # within the scene means' range
    assert ci["box"] is None and ci["mask"] is None
    assert bootstrap_intervals(rows) == ci  # seeded
    one = bootstrap_intervals([r for r in rows if r["scene"] == "a"])
    assert one["point"]["s_miou"][0] == one["point"]["s_miou"][1] == pytest.approx(85.0)


def test_rles_from_crops_and_label_runs_equal_pycocotools():
    from instrack.masks import LabelRuns, encode_rle_crop

    rng = np.random.default_rng(1)
    for _ in range(300):
        h, w = (int(v) for v in rng.integers(1, 40, 2))
        m = np.zeros((h, w), bool)
        y0, x0 = int(rng.integers(0, h)), int(rng.integers(0, w))
        y1, x1 = int(rng.integers(y0, h + 1)), int(rng.integers(x0, w + 1))
        m[y0:y1, x0:x1] = rng.random((y1 - y0, x1 - x0)) < rng.random()
        assert encode_rle_crop(m[y0:y1, x0:x1], y0, x0, (h, w)) == encode_rle(m)
        lab = rng.integers(0, 4, (h, w)).astype(np.uint16)
        ids = {int(v) for v in rng.integers(0, 4, 2)}
        assert LabelRuns(lab).rle(ids) == encode_rle(np.isin(lab, list(ids)))


def test_rle_runs_decode_pycocotools_strings_and_reject_malformed_ones():
    """The vectorised decoder that checks every prediction: its runs are the mask's own
    column-major runs (from a 0-run), and each kind of damage is refused."""
    from instrack.masks import check_rle_counts, rle_runs

    rng = np.random.default_rng(2)
    for t in range(300):
        h, w = (int(v) for v in rng.integers(1, 50, 2))
        m = rng.random((h, w)) < rng.random()
        if t % 5 == 0:
            m[:] = bool(t % 2)
        flat = m.T.ravel()
        edges = np.flatnonzero(flat[1:] != flat[:-1]) + 1
        bounds = np.concatenate([[0], edges, [flat.size]])
        want = list(np.diff(bounds))
        if flat[0]:
            want = [0] + want
        counts = encode_rle(m)["counts"].encode()
        assert rle_runs(counts).tolist() == want
        check_rle_counts(counts, [h, w])
        with pytest.raises(ValueError, match="add up to"):
            check_rle_counts(counts, [h + 1, w])
    big = np.zeros((1440, 1920), bool)
    big[100:1300, 50:1800] = rng.random((1200, 1750)) < 0.5  # runs whose numbers take 5 chars
    counts = encode_rle(big)["counts"].encode()
    assert int(rle_runs(counts).sum()) == 1440 * 1920
    with pytest.raises(ValueError, match="inside a number"):
        rle_runs(b"0g")  # 'g' - '0' = 55 has the continuation bit: the string ends mid-number
    with pytest.raises(ValueError, match="invalid character"):
        rle_runs(b"0 1")
    with pytest.raises(ValueError, match="add up to"):
        check_rle_counts(b"02", [1, 1])  # runs 0 and 2 for a 1-pixel mask
