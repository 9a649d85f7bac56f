"""The PLY format: the scene mesh (binary or ASCII) and its header counts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import DataError
from .scene import Mesh


def read_mesh(path: Path, scene: str | None = None) -> Mesh:
    """Read a PLY triangle mesh with trimesh's PLY parser (``trimesh.exchange.ply.load_ply``:
    the arrays as stored, no ``Trimesh`` built: building one, and the scene-to-mesh copy
    ``trimesh.load`` makes, took 2 s of a 2.1M-face scan's 2.05 s; the parser alone 0.055 s).

    Truncated or corrupt files, non-triangle faces, out-of-range indices and non-finite
    vertices raise :class:`DataError`.
    """
    from trimesh.exchange.ply import load_ply

    path = Path(path)
    if not path.is_file():
        raise DataError("mesh file not found", scene=scene, path=path)
    header_counts = ply_header_counts(path, scene)
    try:
        with open(path, "rb") as f:
            m = load_ply(f)
        vertices = np.asarray(m["vertices"], dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(m.get("faces") if m.get("faces") is not None else np.zeros((0, 3)))
    except Exception as exc:  # trimesh raises many types on corrupt input
        raise DataError(f"cannot read PLY ({type(exc).__name__}: {exc})", scene=scene, path=path)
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
    colors = m.get("vertex_colors")
    if colors is None or len(colors) != len(vertices):
        colors = np.zeros((len(vertices), 3), np.uint8)
    return Mesh(vertices, faces.astype(np.int32), np.asarray(colors)[:, :3].astype(np.uint8))


def ply_header_counts(path: Path, scene) -> dict:
    """Element counts from a PLY header, and a size check for binary files."""
    with open(path, "rb") as f:
        head = f.read(65536)
    if not head.startswith(b"ply"):
        raise DataError("not a PLY file (no 'ply' magic)", scene=scene, path=path)
    end = head.find(b"end_header")
    if end < 0:
        raise DataError("PLY header has no end_header", scene=scene, path=path)
    counts, fmt = {}, "ascii"
    sizes = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
             "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
             "float": 4, "float32": 4, "double": 8, "float64": 8}
    fixed, current, has_list = {}, None, {}
    for n, line in enumerate(head[:end].decode("ascii", "replace").splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        try:
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                current = tok[1]
                counts[current] = int(tok[2])
                if counts[current] < 0:
                    raise ValueError("negative count")
                fixed[current], has_list[current] = 0, False
            elif tok[0] == "property" and current is not None:
                if tok[1] == "list":
                    has_list[current] = True
                else:
                    fixed[current] += sizes.get(tok[1], 0)
        except (IndexError, ValueError) as exc:
            raise DataError(f"PLY header line {n} is malformed ({line.strip()[:60]!r}: {exc})",
                            scene=scene, path=path)
    if fmt.startswith("binary") and not any(has_list.values()):
        need = sum(fixed[k] * counts[k] for k in counts)
        body = path.stat().st_size - (end + len(b"end_header\n"))
        if body < need:
            raise DataError(f"PLY is truncated: {body} body bytes, need {need}",
                            scene=scene, path=path)
    return counts
