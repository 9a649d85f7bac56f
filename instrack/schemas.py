"""JSON Schemas of every record (``schemas/*.schema.json``) and validation against them."""

from __future__ import annotations

import json
from functools import lru_cache

from .resources import data_dir

SCHEMA_DIR = data_dir("schemas")


@lru_cache(maxsize=None)
def _registry():
    from referencing import Registry, Resource

    resources = []
    for p in sorted(SCHEMA_DIR.glob("*.schema.json")):
        doc = json.loads(p.read_text())
        res = Resource.from_contents(doc)
        resources += [(doc["$id"], res), (p.name, res)]
    return Registry().with_resources(resources)


@lru_cache(maxsize=None)
def validator(name: str):
    """A Draft 2020-12 validator for ``schemas/<name>.schema.json`` (checked and built once
    per process: the benchmark validates one prediction file per prompt)."""
    from jsonschema import Draft202012Validator

    doc = json.loads((SCHEMA_DIR / f"{name}.schema.json").read_text())
    Draft202012Validator.check_schema(doc)
    return Draft202012Validator(doc, registry=_registry())


def validate(name: str, record) -> None:
    """Raise ``jsonschema.ValidationError`` (the first, most relevant error) if invalid."""
    from jsonschema.exceptions import best_match

    err = best_match(validator(name).iter_errors(record))
    if err is not None:
        raise err
