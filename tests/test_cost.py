"""instrack.cost and instrack.plan: the frames a run reads and keeps counted from the files, the
model's fit, the runner's scheduling, a plan's arithmetic on a hand-made size table, and the
estimate recorded beside a run's units."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from instrack.cli import main
from instrack.cost import (TERMS, TYPICAL_FRAMES, CostModel, Work, count_work, features, fit,
                           longest_first, schedule_chains, typical_frames)
from instrack.plan import make_plan

REPO = Path(__file__).resolve().parents[1]


def _ids(n: int) -> list[str]:
    return [f"frame_{i:06d}" for i in range(n)]


def test_the_typical_frame_counts_are_the_l3dd_files():
    from instrack.textsources import read_source

    recs, _ = read_source("l3dd", REPO / "fixtures" / "l3dd_val_scannetpp.json")
    last: dict = {}
    for r in recs:
        last[r.scene_id] = max([last.get(r.scene_id, 0), *r.frames_used])
    assert tuple(sorted(v + 1 for v in last.values())) == TYPICAL_FRAMES
    assert len({typical_frames(f"{k:010x}") for k in range(400)}) > 30  # the spread is used


def test_a_subset_extraction_reads_only_its_jpegs():
    """9,000 posed frames, rgb/ holding every 30th and no video (issue #51's L3DD scenes): the
    run reads 300 of them, keeps 60 and decodes nothing."""
    ids = _ids(9000)
    w = count_work(ids, set(ids[::30]), None, 20000, 192, 144, 0.2)
    assert (w.frames_posed, w.frames_in, w.kept, w.decoded) == (9000, 300, 60, 0)


def test_a_subset_extraction_beside_its_video_decodes_the_rest():
    ids = _ids(1000)
    w = count_work(ids, set(ids[::10]), 1000, 20000, 192, 144, 0.2)
    assert (w.frames_in, w.kept, w.decoded) == (1000, 200, 1000)
    every = count_work(ids, set(ids), 1000, 20000, 192, 144, 0.2)
    assert every.decoded == 0  # rgb/ holds every frame: the video is not decoded


def test_a_video_with_a_gap_reads_the_frames_it_holds():
    """A phone that dropped 6 time slots: 594 frames decode, so by decode index the last 6
    posed frames are past the video's end and are not read."""
    ids = _ids(600)
    w = count_work(ids, set(), 594, 20000, 192, 144, 0.2)
    assert (w.frames_in, w.kept, w.decoded) == (594, 119, 594)


@pytest.mark.slow
def test_doctor_counts_the_frames_the_subsample_stage_reads(tmp_path):
    """On written scenes (a subset extraction; a video with a gap and frames past its end), the
    frames doctor says the run reads are the subsample stage's usable frames, and the kept
    count is within one of the stage's."""
    from dataclasses import replace

    from conftest import SMALL
    from instrack.doctor import inspect_scene, scene_work
    from instrack.synth import synthesize

    root = tmp_path / "root"
    spec = [{"scene_id": "c0000000a1", "split": "nvs_sem_train", "frames": 300,
             "image_stride": 7, "release_form": False},
            {"scene_id": "c0000000a2", "split": "nvs_sem_val", "frames": 200}]
    synthesize(root, spec=spec, cfg=replace(SMALL, video_gap=(120, 5)))
    assert main(["run", "--scannetpp", str(root), "--out", str(tmp_path / "o"), "--quiet",
                 "--stages", "subsample"]) == 0
    for s in spec:
        sid = s["scene_id"]
        stats = json.loads((tmp_path / "o" / "scenes" / sid / "subsample" / "subsample.json")
                           .read_text())["stats"]
        w = scene_work(inspect_scene(root, sid), 0.2)
        assert w.frames_in == stats["usable"], (sid, w, stats)
        assert abs(w.kept - stats["kept"]) <= max(1, 0.05 * stats["kept"]), (sid, w, stats)
    gap = scene_work(inspect_scene(root, "c0000000a2"), 0.2)
    assert gap.frames_in < 200 and gap.decoded == gap.frames_in


def test_the_fit_recovers_known_costs():
    truth = {st: {t: v for t, v in zip(terms, (0.5, 2e-6, 3e-3, 1e-7))}
             for st, terms in TERMS.items()}
    model = CostModel(truth, 0.2)
    works = [Work(f, n * 3, n, max(1, n // 5), d, w, h)
             for f, n, d, w, h in [(20000, 240, 0, 192, 144), (20000, 240, 240, 192, 144),
                                   (20000, 60, 0, 192, 144), (2_000_000, 30, 30, 1920, 1440),
                                   (20000, 30, 0, 1920, 1440), (500000, 120, 120, 640, 480)]]
    samples = [(w, model.stage_seconds(w)) for w in works]
    got = CostModel(fit(samples, 0.2), 0.2)
    for w in works + [Work(2_100_000, 9000, 9000, 1800, 9000, 1920, 1440)]:
        assert got.estimate(w) == pytest.approx(model.estimate(w), rel=1e-3)
    assert all(v >= 0 for terms in got.coef.values() for v in terms.values())


def test_the_runners_scheduling():
    costs = [30.0, 20.0, 20.0, 10.0, 5.0]
    # chains that do not slow each other: longest-first list scheduling
    assert schedule_chains(costs, 1, 2, shared_rate=1.0)[0] == pytest.approx(
        longest_first(costs, 2)) == 45.0
    # a node with more cores than chains runs every chain at its speed alone
    assert schedule_chains(costs, 1, 64)[0] == pytest.approx(30.0)
    # two chains on two cores each progress at the shared rate
    assert schedule_chains([6.0, 6.0], 1, 2, shared_rate=0.6)[0] == pytest.approx(10.0)
    # alone on the two cores after its neighbour finished, a chain speeds up to its own speed
    t, _ = schedule_chains([6.0, 3.0], 1, 2, shared_rate=0.6)
    assert t == pytest.approx(5.0 + (6.0 - 3.0) / 1.0)  # 3 s of work at 0.6, then alone


def test_a_plan_on_a_hand_made_size_table():
    """Two scenes of known cost: the arithmetic by hand."""
    coef = {st: {t: 0.0 for t in terms} for st, terms in TERMS.items()}
    coef["raster"]["kept"] = 1.0  # a second per kept frame, nothing else
    model = CostModel(coef, 0.2, pack_per_kept_pixel=0.004, pack_fixed=3.0,
                      bytes_per_kept_pixel={"units": 2.0, "shards": 1.0})
    works = {"a": Work(1000, 100, 100, 20, 0, 10, 10), "b": Work(1000, 50, 50, 10, 0, 10, 10)}
    assert [model.estimate(w) for w in works.values()] == [20.0, 10.0]
    p = make_plan(works, {"a"}, model, {"big": (1, 64), "two cores": (1, 2), "one": (1, 1)})
    assert (p.scenes, p.measured, p.kept_frames, p.chain_seconds) == (2, 1, 30, 30.0)
    assert p.pack_s == pytest.approx(3.0 + 30 * 100 * 0.004)  # once, then per kept pixel
    assert p.machines["big"][2] == pytest.approx(20.0 + 15.0)
    # two chains on two cores at 0.6: b's 10 s take 16.7 s, a has done 10 of its 20 by then
    # and does the other 10 alone at full speed
    assert p.machines["two cores"][2] == pytest.approx(10 / 0.6 + 10.0 + 15.0)
    assert p.machines["one"][2] == pytest.approx(30.0 / 0.6 + 15.0)  # one core: half speed...
    assert p.units_bytes == 2.0 * 30 * 100 and p.shards_bytes == 1.0 * 30 * 100


def _model_file(tmp_path) -> Path:
    coef = {st: {t: (0.2 if t == "scene" else 0.0) for t in terms}
            for st, terms in TERMS.items()}
    coef["raster"]["kept_pixels"] = 1e-6
    f = tmp_path / "model.json"
    f.write_text(json.dumps({"cost_model": CostModel(coef, 0.2, pack_per_kept_pixel=1e-9,
                                                     bytes_per_kept_pixel={"units": 3.0,
                                                                           "shards": 1.0})
                             .to_json()}))
    return f


def test_doctor_plans_the_real_release(tmp_path, capsys):
    """The real v2 split lists, nothing downloaded: every scene typical, three machine sizes,
    the output size, each with how it was derived."""
    meta = REPO / "fixtures" / "scannetpp-meta"
    out = tmp_path / "plan.json"
    assert main(["doctor", str(meta), "--plan", "--cost-model", str(_model_file(tmp_path)),
                 "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "plan: 906 scenes (nvs_sem_train 856, nvs_sem_val 50): 0 measured" in text
    assert "machine-hours on this machine" in text and "Ray, 4 nodes x 8 cores" in text
    assert "derived: scene-major chains" in text and "TB" in text
    plan = json.loads(out.read_text())["plan"]
    walls = [m["wall_s"] for m in plan["machines"]]
    assert walls[0] > walls[1] > walls[2] > 0  # 1 machine of this size, 8 workers, 4 x 8
    assert plan["units_bytes"] == pytest.approx(3.0 * plan["shards_bytes"])


def test_a_cost_model_file_that_is_not_one_stops_the_run(tiny_root, tmp_path, capsys):
    root, _ = tiny_root
    bad = tmp_path / "bad.json"
    bad.write_text('{"scenes": []}')
    assert main(["run", "--scannetpp", str(root), "--out", str(tmp_path / "o"), "--quiet",
                 "--cost-model", str(bad)]) == 2
    assert "holds no cost model" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_a_run_records_the_estimate_and_doctor_reports_the_ratio(tiny_root, tmp_path, capsys):
    root, _ = tiny_root
    model = _model_file(tmp_path)
    out = tmp_path / "o"
    assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet",
                 "--cost-model", str(model)]) == 0
    assert "estimate / run:" in capsys.readouterr().err
    rep = json.loads((out / "run_report.json").read_text())
    from instrack.schemas import validate

    validate("run_report", rep)
    done = [r for r in rep["results"] if r["status"] == "done"]
    assert done and all(r["estimate_s"] > 0 for r in done)
    assert main(["doctor", str(root), "--report", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["stage", "units", "estimate", "s", "run", "s", "ratio"]
    assert {ln.split()[0] for ln in lines[1:]} == {"subsample", "raster", "prompts", "text",
                                                   "all"}
    ratio = float(lines[-1].split()[-1])
    est, took = (sum(r[k] for r in done) for k in ("estimate_s", "seconds"))
    assert ratio == pytest.approx(est / took, abs=0.01)


def test_features_are_the_terms():
    w = Work(10, 20, 30, 4, 5, 6, 7)
    f = features(w)
    assert {t for terms in TERMS.values() for t in terms} <= set(f)
    assert f["kept_pixels"] == 4 * 42 and f["decoded_pixels"] == 5 * 42
