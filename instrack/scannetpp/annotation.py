"""The annotation: ``segments.json`` (vertex -> segment), ``segments_anno.json`` (segGroups), and
the policies that turn them into vertex and face object ids.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..inputs import load_json
from ..scene import Annotation, SegGroup
from .layout import FacePolicy, OverlapPolicy

log = logging.getLogger(__name__)


def read_segments(path: Path, n_vertices: int, scene: str | None = None) -> np.ndarray:
    """``segments.json`` -> (V,) int64 segment id per vertex (read as a map, not as 0..V-1)."""
    d = load_json(Path(path), scene)
    seg = d.get("segIndices") if isinstance(d, dict) else None
    if seg is None:
        raise DataError("segments.json has no segIndices", scene=scene, path=path)
    seg = np.asarray(seg)
    if seg.ndim != 1 or not np.issubdtype(seg.dtype, np.integer):
        raise DataError("segIndices is not a flat list of integers", scene=scene, path=path)
    if len(seg) != n_vertices:
        raise DataError(f"segIndices has {len(seg)} entries but the mesh has {n_vertices} "
                        "vertices", scene=scene, path=path)
    return seg.astype(np.int64)


def read_annotation(path: Path, scene: str | None = None,
                    skipped: list | None = None) -> list[SegGroup]:
    """``segments_anno.json`` -> segGroups in file order.

    The object id is the group's ``objectId`` (its ``id`` when absent). A group whose objectId
    is <= 0 (0 is background; the release's ids start at 1) is left out and appended to
    ``skipped`` as ``{"id", "label", "reason"}``; other malformed groups, ids above 65535 and
    an objectId used by two groups raise DataError."""
    d = load_json(Path(path), scene)
    if not isinstance(d, dict) or not isinstance(d.get("segGroups"), list):
        raise DataError("segments_anno.json has no segGroups list", scene=scene, path=path)
    groups, seen = [], set()
    for k, g in enumerate(d["segGroups"]):
        try:
            gid = int(g["id"])
            oid = int(g.get("objectId", gid))
            segs = tuple(int(s) for s in g["segments"])
            label = str(g.get("label", ""))
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"segGroup #{k} is malformed ({exc!r})", scene=scene, path=path)
        if oid <= 0:
            log.warning("scene %s: segGroup #%d (%r) has objectId %d <= 0 (background): "
                        "skipped", scene, k, label, oid)
            if skipped is not None:
                skipped.append({"id": oid, "label": label, "reason":
                                f"segGroup #{k} has objectId {oid} <= 0 (0 is background)"})
            continue
        if oid > 65535:
            raise DataError(f"segGroup #{k} has objectId {oid}: ids must be 1..65535 (0 is "
                            "background and maps are uint16)", scene=scene, path=path)
        if oid in seen:
            raise DataError(f"objectId {oid} appears in two segGroups", scene=scene, path=path)
        seen.add(oid)
        groups.append(SegGroup(gid, oid, label, segs, g.get("obb")))
    return groups


def resolve_objects(groups, seg_indices: np.ndarray, faces: np.ndarray, *,
                    overlap: OverlapPolicy = "smallest", face_policy: FacePolicy = "majority",
                    scene: str | None = None, path=None) -> Annotation:
    """Vertex and face object ids from segGroups (see the module docstring for the policies).

    A segGroup naming a segment id that no vertex has raises :class:`DataError`.
    """
    if overlap not in ("smallest", "last", "first"):
        raise ValueError(f"unknown overlap policy {overlap!r}")
    if face_policy not in ("majority", "first_vertex"):
        raise ValueError(f"unknown face policy {face_policy!r}")
    seg_ids, seg_inv = np.unique(seg_indices, return_inverse=True)
    seg_inv = seg_inv.reshape(-1)
    seg_size = np.bincount(seg_inv, minlength=len(seg_ids))
    # per group: its segment positions and its vertex count
    members = []
    for g in groups:
        s = np.asarray(g.segments, dtype=np.int64)
        pos = np.searchsorted(seg_ids, s)
        bad = (pos >= len(seg_ids)) | (seg_ids[np.minimum(pos, len(seg_ids) - 1)] != s)
        if s.size and bad.any():
            raise DataError(f"segGroup {g.id} ({g.label!r}) names segment {int(s[bad][0])}, "
                            f"which no vertex has (largest segment id {int(seg_ids[-1])})",
                            scene=scene, path=path)
        pos = np.unique(pos)
        members.append((g, pos, int(seg_size[pos].sum())))
    if overlap == "smallest":  # paint largest first so the smallest ends on top; among equal
        # sizes the earlier group is painted last (the toolkit's argmin keeps the first)
        order = sorted(range(len(members)), key=lambda k: (-members[k][2], -k))
    elif overlap == "last":
        order = list(range(len(members)))
    else:
        order = list(range(len(members)))[::-1]
    seg_obj = np.zeros(len(seg_ids), np.int32)
    seg_count = np.zeros(len(seg_ids), np.int32)
    for k in order:
        g, pos, _ = members[k]
        seg_obj[pos] = g.object_id
        seg_count[pos] += 1
    vertex_object = seg_obj[seg_inv]
    vertex_groups = seg_count[seg_inv]
    face_object = face_objects(faces, vertex_object, face_policy)
    return Annotation(tuple(groups), vertex_object, face_object, vertex_groups, overlap,
                      face_policy)


def face_objects(faces: np.ndarray, vertex_object: np.ndarray,
                 policy: FacePolicy = "majority") -> np.ndarray:
    """(F, 3) faces + (V,) vertex ids -> (F,) int32 face ids.

    ``majority``: the id at least two vertices share, else the first vertex's (so a face whose
    three vertices all differ keeps the toolkit's answer). ``first_vertex``: ``faces[:, 0]``.
    """
    a = vertex_object[faces[:, 0]]
    if policy == "first_vertex":
        return a.astype(np.int32)
    b, c = vertex_object[faces[:, 1]], vertex_object[faces[:, 2]]
    out = a.copy()
    bc = (b == c) & (a != b)
    out[bc] = b[bc]
    return out.astype(np.int32)
