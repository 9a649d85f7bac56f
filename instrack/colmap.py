"""The COLMAP text format: ``cameras.txt`` and ``images.txt`` (world-to-camera poses, OpenCV
axes) as :class:`~instrack.camera.Camera` records and camera-to-world matrices.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .camera import Camera
from .errors import DataError
from .geometry import colmap_to_cam_to_world
from .inputs import read_text


def read_colmap_cameras(path: Path, scene=None) -> dict[int, Camera]:
    """COLMAP ``cameras.txt`` -> {camera_id: Camera}. Unknown models raise DataError."""
    path = Path(path)
    cams = {}
    for n, line in enumerate(read_text(path, scene).splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        try:
            cid, model, w, h = int(tok[0]), tok[1], int(tok[2]), int(tok[3])
            params = tuple(float(t) for t in tok[4:])
        except (IndexError, ValueError) as exc:
            raise DataError(f"line {n} is malformed ({exc})", scene=scene, path=path)
        try:
            cams[cid] = Camera(model, w, h, params)
        except DataError as exc:
            raise DataError(f"line {n}: {exc.detail}", scene=scene, path=path)
    if not cams:
        raise DataError("no cameras", scene=scene, path=path)
    return cams


def read_colmap_images(path: Path, scene=None) -> list[tuple[str, int, np.ndarray, str | None]]:
    """COLMAP ``images.txt`` -> [(name, camera_id, cam_to_world (4, 4), pose problem)].

    Each image takes two lines (the pose line, then its 2D points, possibly empty).
    """
    path = Path(path)
    lines = read_text(path, scene).splitlines()
    out, k = [], 0
    while k < len(lines):
        line = lines[k].strip()
        if not line or line.startswith("#"):
            k += 1
            continue
        tok = line.split()
        try:
            q = [float(t) for t in tok[1:5]]
            t = [float(x) for x in tok[5:8]]
            cam_id, name = int(tok[8]), tok[9]
        except (IndexError, ValueError) as exc:
            raise DataError(f"line {k + 1} is malformed ({exc})", scene=scene, path=path)
        problem = None
        if not np.all(np.isfinite(q + t)):
            T, problem = np.full((4, 4), np.nan), "pose contains NaN or inf"
        else:
            qn = np.linalg.norm(q)
            if abs(qn - 1) > 1e-3:
                problem = f"quaternion norm {qn:.6g} is not 1"
            T = colmap_to_cam_to_world(q, t)
        out.append((name, cam_id, T, problem))
        k += 2  # skip the POINTS2D line
    return out
