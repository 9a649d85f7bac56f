"""Rasterize one frame: pixel-to-face, instance-ID and depth maps, and per-object visibility."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import Camera
from .casters import Caster


@dataclass(frozen=True)
class RasterMaps:
    """Maps of one frame, all (H, W), row-major, pixel centres at +0.5.

    face_id: int32 mesh face index, -1 = no hit.
    instance: uint16 object id, 0 = background or unannotated.
    depth: float32 camera z in metres, 0 = no hit (or outside [near, far]).
    """

    face_id: np.ndarray
    instance: np.ndarray
    depth: np.ndarray


def camera_rays32(camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per camera, cached: float32 unit directions (H*W, 3) with unrecoverable pixels replaced
    by +z, their z components (H*W,), and the (H*W,) bool mask of valid pixels."""
    hit = _RAYS32.get(camera)
    if hit is None:
        d = camera.ray_directions()
        valid = np.all(np.isfinite(d), axis=1)
        d32 = np.where(valid[:, None], d, (0.0, 0.0, 1.0)).astype(np.float32)
        z32 = np.ascontiguousarray(d32[:, 2])
        for x in (d32, z32, valid):
            x.setflags(write=False)
        if len(_RAYS32) > 4:
            _RAYS32.clear()
        hit = _RAYS32[camera] = (d32, z32, valid)
    return hit


_RAYS32: dict = {}


def world_rays(camera: Camera, cam_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,) float64 and per-pixel world directions (H*W, 3) float32, unit length;
    unrecoverable pixels (outside a fisheye's range) get NaN rows."""
    d32, _, valid = camera_rays32(camera)
    R = np.asarray(cam_to_world[:3, :3], dtype=np.float32)
    dirs = d32 @ R.T
    if not valid.all():
        dirs[~valid] = np.nan
    return np.asarray(cam_to_world[:3, 3], dtype=np.float64), dirs


def rasterize(caster: Caster, camera: Camera, cam_to_world: np.ndarray,
              face_object_ext: np.ndarray, near_m: float = 0.05,
              far_m: float = 20.0) -> RasterMaps:
    """Cast one ray per pixel centre and derive the three maps.

    face_object_ext: (F + 1,) uint16 with ``[0] = 0`` and ``[f + 1]`` = face f's object id, so
    that ``face_object_ext[face_id + 1]`` maps misses to background without a mask.
    """
    d32, z32, valid = camera_rays32(camera)
    n = len(d32)
    depth = np.empty(n, np.float32)
    inst = np.empty(n, np.uint16)
    all_valid = bool(valid.all())

    def post(a, b, face, t):  # on the caster's threads, chunk by chunk
        if not all_valid:
            face[~valid[a:b]] = -1
            t[~valid[a:b]] = np.inf
        d = t * z32[a:b]  # inf on misses
        d[(d < near_m) | (d > far_m)] = 0.0
        depth[a:b] = d
        inst[a:b] = face_object_ext[face + 1]

    hits = caster.cast(np.asarray(cam_to_world[:3, 3], dtype=np.float64), d32,
                       check_finite=False, rotation=cam_to_world[:3, :3], post=post)
    h, w = camera.height, camera.width
    return RasterMaps(hits.face_id.reshape(h, w), inst.reshape(h, w), depth.reshape(h, w))


def face_object_lookup(face_object: np.ndarray) -> np.ndarray:
    """(F,) object ids -> (F + 1,) uint16 lookup with a leading background entry."""
    ext = np.zeros(len(face_object) + 1, np.uint16)
    ext[1:] = face_object
    return ext


def render_colours(caster: Caster, camera: Camera, cam_to_world: np.ndarray, faces: np.ndarray,
                   colours: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB of the mesh's vertex colours (barycentric), black on misses.

    colours: (V, 3) float32; normals: optional (F, 3) unit face normals for a head-light
    shading (the synthetic scenes' look); None renders flat colours."""
    origin, dirs = world_rays(camera, cam_to_world)
    hits = caster.cast(origin, dirs, barycentrics=True)
    f = hits.face_id
    ok = f >= 0
    img = np.zeros((len(f), 3), np.float32)
    fo = f[ok]
    u, v = hits.u[ok, None], hits.v[ok, None]
    tri = faces[fo]
    c = (1 - u - v) * colours[tri[:, 0]] + u * colours[tri[:, 1]] + v * colours[tri[:, 2]]
    if normals is not None:
        c = c * (0.35 + 0.65 * np.abs(np.sum(normals[fo] * dirs[ok], axis=1, keepdims=True)))
    img[ok] = c
    return np.clip(img, 0, 255).astype(np.uint8).reshape(camera.height, camera.width, 3)
