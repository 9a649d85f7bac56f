"""The PLY format: the scene mesh (binary or ASCII) and its header counts.

Binary meshes laid out as the release's ``mesh_aligned_0.05.ply`` is (scalar vertex
properties, triangles as one ``list`` property, any other elements of scalar properties) are
read here with numpy alone, straight into arrays; anything else (ASCII, polygons with other
than three corners, lists in other elements, non-``uchar`` colours) goes through trimesh's PLY
parser. Both give the same arrays where both apply (tested); the numpy reader exists because
importing trimesh costs about a second per process, more than reading a 2.1M-face scan.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DataError
from .scene import Mesh

#: PLY scalar types -> numpy type codes (without byte order)
_TYPES = {"char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "i2",
          "ushort": "u2", "int16": "i2", "uint16": "u2", "int": "i4", "uint": "u4",
          "int32": "i4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
          "float64": "f8"}


@dataclass(frozen=True)
class _Element:
    name: str
    count: int
    #: (name, type) for a scalar; (name, "list", count type, item type) for a list
    properties: tuple


@dataclass(frozen=True)
class _Header:
    format: str
    elements: tuple
    body_offset: int


def read_mesh(path: Path, scene: str | None = None) -> Mesh:
    """Read a PLY triangle mesh: binary ones in the release's layout with numpy
    (:func:`_read_binary`), others with trimesh's PLY parser (``trimesh.exchange.ply.load_ply``:
    the arrays as stored, no ``Trimesh`` built).

    Truncated or corrupt files, non-triangle faces, out-of-range indices and non-finite
    vertices raise :class:`DataError`.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError("mesh file not found", scene=scene, path=path)
    header = _read_header(path, scene)
    header_counts = _check_size(path, header, scene)
    arrays = _read_binary(path, header, scene) or _read_with_trimesh(path, scene)
    vertices, faces, colors = arrays
    nv, nf = header_counts.get("vertex"), header_counts.get("face")
    if nv is not None and len(vertices) != nv or nf is not None and len(faces) != nf:
        raise DataError(f"PLY is truncated or corrupt: header says {nv} vertices / {nf} faces, "
                        f"read {len(vertices)} / {len(faces)}", scene=scene, path=path)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise DataError(f"mesh has no triangle faces (faces shape {faces.shape})",
                        scene=scene, path=path)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise DataError("face indices out of range", scene=scene, path=path)
    if not np.all(np.isfinite(vertices)):
        raise DataError("mesh has non-finite vertex coordinates", scene=scene, path=path)
    if colors is None or len(colors) != len(vertices):
        colors = np.zeros((len(vertices), 3), np.uint8)
    return Mesh(vertices, faces.astype(np.int32), np.asarray(colors)[:, :3].astype(np.uint8))


def _read_with_trimesh(path: Path, scene):
    from trimesh.exchange.ply import load_ply

    try:
        with open(path, "rb") as f:
            m = load_ply(f)
        vertices = np.asarray(m["vertices"], dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(m.get("faces") if m.get("faces") is not None else np.zeros((0, 3)))
    except Exception as exc:  # trimesh raises many types on corrupt input
        raise DataError(f"cannot read PLY ({type(exc).__name__}: {exc})", scene=scene, path=path)
    return vertices, faces, m.get("vertex_colors")


def _read_binary(path: Path, header: _Header, scene):
    """(vertices (V, 3) float64, faces (F, 3), colours (V, 3) uint8 or None) of a binary PLY
    whose layout the numpy reader takes (see the module's docstring), else None."""
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(header.format)
    if order is None:  # ASCII
        return None
    dtypes = []
    for el in header.elements:
        fields = []
        for prop in el.properties:
            if len(prop) == 2:
                fields.append((prop[0], order + _TYPES[prop[1]]))
            elif el.name == "face" and len(el.properties) == 1:  # triangles, fixed width
                fields += [("n", order + _TYPES[prop[2]]), ("v", order + _TYPES[prop[3]], (3,))]
            else:
                return None
        dtypes.append(np.dtype(fields))
    names = [el.name for el in header.elements]
    if "vertex" not in names or "face" not in names:
        return None
    vdt = dtypes[names.index("vertex")]
    if not {"x", "y", "z"} <= set(vdt.names) or any(
            c in vdt.names and vdt[c] != np.uint8 for c in ("red", "green", "blue")):
        return None
    data = {}
    with open(path, "rb") as f:
        f.seek(header.body_offset)
        for el, dt in zip(header.elements, dtypes):
            raw = f.read(el.count * dt.itemsize)
            if len(raw) < el.count * dt.itemsize:
                raise DataError(f"PLY is truncated: element {el.name!r} needs "
                                f"{el.count * dt.itemsize} bytes, {len(raw)} left",
                                scene=scene, path=path)
            data[el.name] = np.frombuffer(raw, dt)
    v, fc = data["vertex"], data["face"]
    if len(fc) and not (fc["n"] == 3).all():  # polygons: trimesh triangulates or refuses
        return None
    vertices = np.empty((len(v), 3), np.float64)
    for k, c in enumerate("xyz"):
        vertices[:, k] = v[c]
    colors = (np.stack([v[c] for c in ("red", "green", "blue")], axis=1)
              if {"red", "green", "blue"} <= set(vdt.names) else None)
    return vertices, fc["v"], colors


def _read_header(path: Path, scene) -> _Header:
    with open(path, "rb") as f:
        head = f.read(65536)
    if not head.startswith(b"ply"):
        raise DataError("not a PLY file (no 'ply' magic)", scene=scene, path=path)
    end = head.find(b"end_header")
    if end < 0:
        raise DataError("PLY header has no end_header", scene=scene, path=path)
    nl = head.find(b"\n", end)
    body_offset = (nl + 1) if nl >= 0 else len(head)
    fmt, elements, current = "ascii", [], None
    for n, line in enumerate(head[:end].decode("ascii", "replace").splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        try:
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                count = int(tok[2])
                if count < 0:
                    raise ValueError("negative count")
                current = (tok[1], count, [])
                elements.append(current)
            elif tok[0] == "property" and current is not None:
                if tok[1] == "list":
                    if tok[2] not in _TYPES or tok[3] not in _TYPES:
                        raise ValueError("unknown type")
                    current[2].append((tok[4], "list", tok[2], tok[3]))
                else:
                    if tok[1] not in _TYPES:
                        raise ValueError("unknown type")
                    current[2].append((tok[2], tok[1]))
        except (IndexError, ValueError) as exc:
            raise DataError(f"PLY header line {n} is malformed ({line.strip()[:60]!r}: {exc})",
                            scene=scene, path=path)
    return _Header(fmt, tuple(_Element(nm, c, tuple(p)) for nm, c, p in elements), body_offset)


def _check_size(path: Path, header: _Header, scene) -> dict:
    """The element counts; for a binary file without lists, its body checked long enough."""
    counts = {el.name: el.count for el in header.elements}
    if header.format.startswith("binary") and not any(
            len(p) > 2 for el in header.elements for p in el.properties):
        need = sum(el.count * sum(np.dtype(_TYPES[p[1]]).itemsize for p in el.properties)
                   for el in header.elements)
        body = path.stat().st_size - header.body_offset
        if body < need:
            raise DataError(f"PLY is truncated: {body} body bytes, need {need}",
                            scene=scene, path=path)
    return counts


def ply_header_counts(path: Path, scene) -> dict:
    """Element counts from a PLY header, and a size check for binary files."""
    return _check_size(Path(path), _read_header(Path(path), scene), scene)
