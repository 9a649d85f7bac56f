"""Pose helpers: validation, COLMAP quaternions, the ScanNet++ nerfstudio axis permutation."""

from __future__ import annotations

import numpy as np

from .errors import DataError

#: tolerance on ``R^T R = I`` and ``det R = 1`` for a pose to count as a rigid transform
ORTHONORMAL_TOL = 1e-4


def check_pose(T, *, scene=None, path=None, frame=None) -> np.ndarray:
    """Return ``T`` as a (4, 4) float64 rigid transform or raise :class:`DataError`.

    Rejects wrong shapes, NaN/inf, a bottom row other than ``0 0 0 1``, and a rotation that is
    not orthonormal with determinant +1 (which also rejects scale).
    """
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"pose is not numeric ({exc})", scene=scene, path=path, frame=frame)
    if T.shape != (4, 4):
        raise DataError(f"pose has shape {T.shape}, expected (4, 4)", scene=scene, path=path,
                        frame=frame)
    if not np.all(np.isfinite(T)):
        raise DataError("pose contains NaN or inf", scene=scene, path=path, frame=frame)
    if np.max(np.abs(T[3] - [0, 0, 0, 1])) > 1e-6:
        raise DataError(f"pose bottom row is {T[3].tolist()}, expected [0, 0, 0, 1]",
                        scene=scene, path=path, frame=frame)
    R = T[:3, :3]
    err = np.max(np.abs(R.T @ R - np.eye(3)))
    det = np.linalg.det(R)
    if err > ORTHONORMAL_TOL or abs(det - 1) > ORTHONORMAL_TOL:
        raise DataError(f"pose rotation is not orthonormal (|R^T R - I| = {err:.3g}, "
                        f"det = {det:.6g})", scene=scene, path=path, frame=frame)
    return T


def pose_problem(T) -> str | None:
    """The reason ``T`` is not a valid pose, or None (the non-raising form of check_pose)."""
    try:
        check_pose(T)
    except DataError as exc:
        return exc.detail
    return None


def quat_to_rotmat(qw, qx, qy, qz) -> np.ndarray:
    """Hamilton quaternion (COLMAP order w, x, y, z) -> (3, 3) rotation; normalised first."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise DataError(f"quaternion {q.tolist()} is not a rotation")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotmat_to_quat(R) -> np.ndarray:
    """(3, 3) rotation -> (4,) quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q if q[0] >= 0 else -q


def colmap_to_cam_to_world(qvec, tvec) -> np.ndarray:
    """COLMAP world-to-camera (q, t) -> (4, 4) camera-to-world."""
    R = quat_to_rotmat(*qvec)
    T = np.eye(4)
    T[:3, :3] = R.T
    from . import fpmath

    T[:3, 3] = -fpmath.matmul(R.T, np.asarray(tvec, dtype=np.float64))
    return T


def cam_to_world_to_colmap(T) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) camera-to-world -> COLMAP world-to-camera (qvec (4,), tvec (3,))."""
    w2c = np.linalg.inv(np.asarray(T, dtype=np.float64))
    return rotmat_to_quat(w2c[:3, :3]), w2c[:3, 3].copy()


def scannetpp_nerfstudio_from_c2w(c2w) -> np.ndarray:
    """Forward transform the ScanNet++ toolkit applies when writing ``transform_matrix``.

    ``c2w[0:3, 1:3] *= -1; c2w = c2w[[1, 0, 2, 3], :]; c2w[2, :] *= -1`` (OpenCV -> OpenGL
    camera axes, then a permutation of the world axes).
    """
    M = np.array(c2w, dtype=np.float64, copy=True)
    M[0:3, 1:3] *= -1
    M = M[[1, 0, 2, 3], :]
    M[2, :] *= -1
    return M


def scannetpp_nerfstudio_to_c2w(transform_matrix) -> np.ndarray:
    """Exact inverse of :func:`scannetpp_nerfstudio_from_c2w`: back to mesh frame, OpenCV axes."""
    M = np.array(transform_matrix, dtype=np.float64, copy=True)
    M[2, :] *= -1
    M = M[[1, 0, 2, 3], :]
    M[0:3, 1:3] *= -1
    return M


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) camera-to-world with OpenCV axes: z toward ``target``, y down (against ``up``)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def view_geometry(frames: list) -> tuple[np.ndarray, np.ndarray]:
    """(unit viewing directions (N, 3), camera centres (N, 3)) of frame records holding a
    ``cam_to_world`` (frames.json, a shard sample's json)."""
    T = np.asarray([fr["cam_to_world"] for fr in frames], np.float64).reshape(-1, 4, 4)
    d = T[:, :3, 2]
    return d / np.linalg.norm(d, axis=1, keepdims=True), T[:, :3, 3]


def view_angles(directions: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Degrees between each of ``directions`` (N, 3) and ``ref`` (3,), all unit vectors."""
    from . import fpmath

    return np.degrees(fpmath.arccos(fpmath.dot_rows(directions, ref)))


def face_planes(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 4) float64 per face its plane: the normal n = (p1 - p0) x (p2 - p0) and n . p0."""
    tri = np.asarray(vertices, np.float64)[faces]
    from . import fpmath

    p0 = tri[:, 0]
    n = np.cross(tri[:, 1] - p0, tri[:, 2] - p0)
    return np.concatenate([n, fpmath.dot_rows(n, p0)[:, None]], axis=1)
