"""Synthetic-scene specs that match a real L3DD file: its scene ids, object ids and labels."""

from __future__ import annotations

from pathlib import Path

from .textsources import read_source


def spec_from_l3dd(path: Path, split: str = "nvs_sem_val", step: int = 30) -> list[dict]:
    """One spec entry per scene of the file: every object id named (targets and entities)
    with its label (the entity text after the first underscore, underscores as spaces), and
    enough iPhone frames for every ``frames_used`` position, images every ``step`` frames."""
    import json

    from .errors import DataError

    try:
        raw = json.loads(Path(path).read_text())
        records, _ = read_source("l3dd", Path(path))
    except (OSError, UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError is one
        raise DataError(f"not a usable L3DD file ({exc})", path=path)
    try:
        return _spec(raw, records, split, step)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DataError(f"an L3DD record lacks what the spec needs ({type(exc).__name__}: "
                        f"{exc})", path=path)


def _spec(raw, records, split: str, step: int) -> list[dict]:
    labels: dict = {}
    last: dict = {}
    for r in raw:
        sid = r["scene_id"]
        objs = labels.setdefault(sid, {})
        for ent in r.get("entities") or []:
            for name in ent[1]:
                oid, _, lab = str(name).partition("_")
                objs.setdefault(int(oid), lab.replace("_", " ") or "object")
        objs.setdefault(int(r["object_id"]), r.get("object_name") or "object")
    for rec in records:
        last[rec.scene_id] = max([last.get(rec.scene_id, 0), *rec.frames_used])
    return [{"scene_id": sid, "split": split, "frames": last.get(sid, 0) + step + 1,
             "image_stride": step,
             "objects": [{"id": i, "label": objs[i]} for i in sorted(objs)]}
            for sid, objs in sorted(labels.items())]
