import json

import pytest
from jsonschema import ValidationError

from instrack.schemas import SCHEMA_DIR, validate, validator


@pytest.mark.parametrize("path", sorted(SCHEMA_DIR.glob("*.schema.json")), ids=lambda p: p.name)
def test_schemas_are_valid_2020_12(path):
    doc = json.loads(path.read_text())
    assert doc["$schema"].endswith("2020-12/schema")
    validator(path.name.split(".")[0])


@pytest.mark.parametrize("name, rel", [("subsample", "subsample/subsample.json"),
                                       ("frames", "raster/frames.json"),
                                       ("prompts", "prompts/prompts.json"),
                                       ("marker", "raster/_SUCCESS.json"),
                                       ("marker", "prompts/_SUCCESS.json"),
                                       ("text", "text/text.json")])
def test_stage_records_validate(pipeline_out, name, rel):
    files = sorted(pipeline_out.glob(f"scenes/*/{rel}"))
    assert len(files) == 3
    for f in files:
        validate(name, json.loads(f.read_text()))


def test_run_report_validates_with_cpu_and_memory_per_unit(pipeline_out):
    """run_report.json: one result per unit, each with its wall and CPU seconds, peak memory
    and worker; a raster unit keeps a core busy (its CPU time is no less than a tenth of its
    wall time, and no more than the machine's cores allow)."""
    import os

    rep = json.loads((pipeline_out / "run_report.json").read_text())
    validate("run_report", rep)
    raster = [r for r in rep["results"] if r["stage"] == "raster"]
    assert len(raster) == 3
    for r in raster:
        assert r["status"] == "done" and r["peak_rss_mb"] > 0
        assert 0.1 * r["seconds"] < r["cpu_seconds"] <= (os.cpu_count() + 1) * r["seconds"]
    bad = dict(rep, results=[dict(raster[0], cpu_seconds=-1.0)])
    with pytest.raises(ValidationError):
        validate("run_report", bad)


def test_schema_rejects_extra_and_wrong_fields(pipeline_out):
    rec = json.loads(next(pipeline_out.glob("scenes/*/prompts/prompts.json")).read_text())
    rec["prompts"][0]["surprise"] = 1
    with pytest.raises(ValidationError):
        validate("prompts", rec)
    rec["prompts"][0].pop("surprise")
    rec["prompts"][0]["object_ids"] = [0]
    with pytest.raises(ValidationError):
        validate("prompts", rec)


def test_run_statistics_are_one_typed_record(pipeline_out):
    """stats.json is the packer's RunStats: it validates, reads back into the record and
    writes the same JSON again; the card's table and the printed one come from that record."""
    from instrack.pack.card import statistics_table
    from instrack.pack.stats import RunStats, SplitStats

    doc = json.loads((pipeline_out / "stats.json").read_text())
    validate("stats", doc)
    stats = RunStats.read(pipeline_out / "stats.json")
    assert stats.as_json() == doc
    assert all(isinstance(st, SplitStats) for _, st in stats)
    table = statistics_table(stats)
    assert table in (pipeline_out / "README.md").read_text()
    for sp, st in stats:
        assert f"| {sp} | {st.scenes} | {st.frames_in} | {st.frames_kept} | {st.samples} |" \
            in table
        assert st.prompts == st.point + st.box + st.mask + st.text
    doc[next(iter(stats.splits))]["samples"] = -1
    with pytest.raises(ValidationError):
        validate("stats", doc)
