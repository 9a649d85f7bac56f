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


def test_schema_rejects_extra_and_wrong_fields(pipeline_out):
    rec = json.loads(next(pipeline_out.glob("scenes/*/prompts/prompts.json")).read_text())
    rec["prompts"][0]["surprise"] = 1
    with pytest.raises(ValidationError):
        validate("prompts", rec)
    rec["prompts"][0].pop("surprise")
    rec["prompts"][0]["object_ids"] = [0]
    with pytest.raises(ValidationError):
        validate("prompts", rec)
