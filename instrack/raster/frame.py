"""Rasterize one frame: pixel-to-face, instance-ID and depth maps, and per-object visibility."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import Camera
from ..fpmath import dot_rows
from ..geometry import face_planes  # noqa: F401 - re-exported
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
    from .casters import rotate_rows

    d32, _, valid = camera_rays32(camera)
    R = np.asarray(cam_to_world[:3, :3], dtype=np.float32)
    dirs = rotate_rows(d32, np.ascontiguousarray(R.T))  # elementwise: no BLAS kernel per CPU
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
    from .casters import rotate_rows

    d32, z32, valid = camera_rays32(camera)
    n = len(d32)
    depth = np.empty(n, np.float32)
    inst = np.empty(n, np.uint16)
    all_valid = bool(valid.all())
    origin = np.asarray(cam_to_world[:3, 3], dtype=np.float64)
    Rt = np.ascontiguousarray(np.asarray(cam_to_world[:3, :3], dtype=np.float32).T)
    o_local = caster._local_origin(origin)
    planes = caster.planes

    def post(a, b, face, t):  # on the caster's threads, chunk by chunk
        if not all_valid:
            face[~valid[a:b]] = -1
            t[~valid[a:b]] = np.inf
        hit = face >= 0  # the depth from the hit face's plane, as the packet kernel's
        if hit.any():
            w = rotate_rows(d32[a:b][hit], Rt)  # the kernel's float32 world directions
            t[hit] = hit_t_exact(None, None, o_local, w, face[hit], planes).astype(np.float32)
        d = t * z32[a:b]  # inf on misses
        d[(d < near_m) | (d > far_m)] = 0.0
        depth[a:b] = d
        inst[a:b] = face_object_ext[face + 1]

    hits = caster.cast(origin, d32, check_finite=False, rotation=cam_to_world[:3, :3],
                       post=post, width=camera.width)
    h, w = camera.height, camera.width
    return RasterMaps(hits.face_id.reshape(h, w), inst.reshape(h, w), depth.reshape(h, w))


def face_object_lookup(face_object: np.ndarray) -> np.ndarray:
    """(F,) object ids -> (F + 1,) uint16 lookup with a leading background entry."""
    ext = np.zeros(len(face_object) + 1, np.uint16)
    ext[1:] = face_object
    return ext


def hit_t_exact(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray,
                dirs: np.ndarray, face_id: np.ndarray, planes: np.ndarray | None = None
                ) -> np.ndarray:
    """(N,) float64 ray parameters of rays that hit ``face_id``, from the face's plane in
    float64 (elementwise, a fixed order): Embree's own t is float32 computed with the CPU's
    reciprocal approximation, whose last bit differs between CPUs (measured: an emulated AVX2
    CPU against this AMD one moved 8.5% of a frame's t by one float32 ulp). ``planes``: the
    mesh's :func:`face_planes`, when the caller keeps them."""
    pl = (face_planes(vertices, faces) if planes is None else planes)[face_id]
    o = np.asarray(origin, np.float64)
    d = np.asarray(dirs, np.float64)
    den = dot_rows(pl[:, :3], d)
    num = pl[:, 3] - dot_rows(pl[:, :3], o)
    return num / np.where(den == 0, 1.0, den)


def hit_barycentrics(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray,
                     dirs: np.ndarray, face_id: np.ndarray, t: np.ndarray | None = None,
                     planes: np.ndarray | None = None):
    """Barycentrics (u, v) of hits (float32, point = (1-u-v) p0 + u p1 + v p2) from their faces
    (and the hits' ray parameters; by default the exact ones, :func:`hit_t_exact`), for casters
    that report face ids only (the packet kernel). Elementwise float64 arithmetic in a fixed
    order, so the values are the same on every CPU."""
    if t is None:
        t = hit_t_exact(vertices, faces, origin, dirs, face_id, planes)
    tri = np.asarray(vertices, np.float64)[faces[face_id]]
    p0 = tri[:, 0]
    e1, e2 = tri[:, 1] - p0, tri[:, 2] - p0
    q = (np.asarray(origin, np.float64)[None] + np.asarray(t, np.float64)[:, None]
         * dirs.astype(np.float64)) - p0
    d11, d12, d22 = dot_rows(e1, e1), dot_rows(e1, e2), dot_rows(e2, e2)
    q1, q2 = dot_rows(q, e1), dot_rows(q, e2)
    den = d11 * d22 - d12 * d12
    den = np.where(den == 0, 1.0, den)
    u = (d22 * q1 - d12 * q2) / den
    v = (d11 * q2 - d12 * q1) / den
    return u.astype(np.float32), v.astype(np.float32)


def render_colours(caster: Caster, camera: Camera, cam_to_world: np.ndarray, faces: np.ndarray,
                   colours: np.ndarray, normals: np.ndarray | None = None, *,
                   vertices: np.ndarray | None = None,
                   planes: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB of the mesh's vertex colours (barycentric), black on misses.

    colours: (V, 3) float32; normals: optional (F, 3) unit face normals for a head-light
    shading (the synthetic scenes' look); None renders flat colours. ``vertices``: the mesh's
    (V, 3) vertices: the barycentrics are then computed from the hit faces (any caster, the
    packet kernel included); without them the caster reports them (embreex, open3d)."""
    origin, dirs = world_rays(camera, cam_to_world)
    hits = caster.cast(origin, dirs, barycentrics=vertices is None)
    f = hits.face_id
    ok = f >= 0
    img = np.zeros((len(f), 3), np.float32)
    fo = f[ok]
    if vertices is None:
        u, v = hits.u[ok, None], hits.v[ok, None]
    else:
        u, v = hit_barycentrics(vertices, faces, origin, dirs[ok], fo, planes=planes)
        u, v = u[:, None], v[:, None]
    tri = faces[fo]
    c = (1 - u - v) * colours[tri[:, 0]] + u * colours[tri[:, 1]] + v * colours[tri[:, 2]]
    if normals is not None:
        c = c * (0.35 + 0.65 * np.abs(dot_rows(normals[fo], dirs[ok])[:, None]))
    img[ok] = c
    return np.clip(img, 0, 255).astype(np.uint8).reshape(camera.height, camera.width, 3)


@dataclass(frozen=True)
class FrameOutputs:
    """What the raster stage writes and records of one frame, without full-frame arrays.

    run_values / run_lengths: the pixel-to-face map's runs in row-major order (int32 face id,
    -1 = no hit; uint32 length; neighbouring runs differ).
    depth_rows / inst_rows: (H, 1 + 2W) uint8 PNG scanlines of the uint16 depth (mm) and
    instance maps, filter "sub" (type byte 1, then big-endian samples minus their left
    neighbour, byte-wise modulo 256), ready for deflate.
    pixels: (n_ids,) int64 pixel count per instance id; boxes: (n_ids, 4) int32 inclusive
    (x0, y0, x1, y1) per id (x0 = W, x1 = -1 when absent).
    seen_face: (F,) bool, faces some pixel hits (:func:`seen_vertices` gives their vertices).
    hit_pixels: pixels with a face.
    """

    height: int
    width: int
    run_values: np.ndarray
    run_lengths: np.ndarray
    depth_rows: np.ndarray
    inst_rows: np.ndarray
    pixels: np.ndarray
    boxes: np.ndarray
    seen_face: np.ndarray
    hit_pixels: int


class FrameRasterizer:
    """The raster stage's per-frame work for one scene mesh and its face -> object table.

    With the packet caster, everything runs fused behind the cast in the compiled kernel
    (``pk_frame``), chunk by chunk on the caster's threads; other backends compute the same
    outputs from :func:`rasterize`'s maps in numpy (:func:`outputs_from_maps`; the tests hold
    the two equal)."""

    def __init__(self, caster: Caster, face_object_ext: np.ndarray, near_m: float = 0.05,
                 far_m: float = 20.0):
        self.caster = caster
        self.lookup = np.ascontiguousarray(face_object_ext, dtype=np.uint16)
        self.n_ids = int(self.lookup.max()) + 1
        self.near_m, self.far_m = float(near_m), float(far_m)
        self.fused = hasattr(caster, "frame")
        if self.fused:
            from .casters import PacketTable

            self.table = PacketTable(self.lookup, self.n_ids, self.near_m, self.far_m)

    def __call__(self, camera: Camera, cam_to_world: np.ndarray) -> FrameOutputs:
        if not self.fused:
            maps = rasterize(self.caster, camera, cam_to_world, self.lookup, self.near_m,
                             self.far_m)
            return outputs_from_maps(maps, self.n_ids, self.caster.n_faces)
        d32, z32, valid = camera_rays32(camera)
        valid_u8 = _as_u8(valid)
        from .casters import PacketRays

        out = self.caster.frame(PacketRays(np.asarray(cam_to_world[:3, 3], dtype=np.float64),
                                           d32, z32, valid_u8, cam_to_world[:3, :3],
                                           camera.width), self.table)
        values, lengths = join_runs(out.runs)
        box = np.empty((self.n_ids, 4), np.int32)
        box[:, :2] = out.boxes[:, :, :2].min(axis=0)
        box[:, 2:] = out.boxes[:, :, 2:].max(axis=0)
        return FrameOutputs(camera.height, camera.width, values, lengths, out.depth_rows,
                            out.inst_rows, out.pixels.sum(axis=0), box, out.seen.view(bool),
                            out.hits)


def _as_u8(valid: np.ndarray) -> np.ndarray | None:
    """A camera's valid-pixel mask as the kernel takes it: None when every pixel is valid,
    else uint8 (cached with the camera's rays)."""
    hit = _VALID_U8.get(id(valid))
    if hit is None or hit[0] is not valid:
        _VALID_U8.clear()
        u8 = None if valid.all() else np.ascontiguousarray(valid, dtype=np.uint8)
        hit = _VALID_U8[id(valid)] = (valid, u8)
    return hit[1]


_VALID_U8: dict = {}


def sampled_depth_m(out: FrameOutputs, h: int, w: int) -> np.ndarray:
    """(h, w) float32 metres (0 = none) of the frame's depth map at the map pixels holding the
    centres of an (h, w) grid over the same image (a sensor's pixels: x = floor((u + 0.5) W /
    w)), read from the PNG scanlines: only the h rows read are unfiltered ("sub" undone by a
    byte-wise running sum modulo 256)."""
    from ..codecs import depth_to_m

    ys = ((np.arange(h) + 0.5) * (out.height / h)).astype(np.int64)
    xs = ((np.arange(w) + 0.5) * (out.width / w)).astype(np.int64)
    lanes = out.depth_rows[ys, 1:].reshape(h, out.width, 2)
    raw = np.cumsum(lanes, axis=1, dtype=np.uint8)[:, xs]
    return depth_to_m((raw[..., 0].astype(np.uint16) << 8) | raw[..., 1])


def seen_vertices(seen_face: np.ndarray, faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V,) bool: the vertices of the faces marked in ``seen_face`` (F,) bool."""
    seen = np.zeros(n_vertices, bool)
    seen[faces[np.flatnonzero(seen_face)]] = True
    return seen


def join_runs(runs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Runs of consecutive chunks -> the runs of the whole map (equal neighbours joined), in
    new arrays."""
    values = np.concatenate([r[0] for r in runs])
    lengths = np.concatenate([r[1] for r in runs])
    if len(values) < 2:
        return values, lengths
    start = np.ones(len(values), bool)
    np.not_equal(values[1:], values[:-1], out=start[1:])
    if start.all():
        return values, lengths
    idx = np.flatnonzero(start)
    return values[idx], np.add.reduceat(lengths, idx).astype(np.uint32)


def outputs_from_maps(maps: RasterMaps, n_ids: int, n_faces: int) -> FrameOutputs:
    """:class:`FrameOutputs` from full maps, in numpy (backends without the fused kernel)."""
    from scipy import ndimage

    from ..codecs import depth_to_mm, map_runs, sub_filter_rows

    h, w = maps.instance.shape
    values, lengths = map_runs(maps.face_id)
    pixels = np.bincount(maps.instance.ravel(), minlength=n_ids).astype(np.int64)
    boxes = np.empty((n_ids, 4), np.int32)
    boxes[:, :2], boxes[:, 2:] = np.int32([w, h]), -1
    for oid, sl in enumerate(ndimage.find_objects(maps.instance, max_label=n_ids - 1), 1):
        if sl is not None:
            boxes[oid] = (sl[1].start, sl[0].start, sl[1].stop - 1, sl[0].stop - 1)
    if pixels[0]:  # background's box, as the kernel keeps it for every id
        bg = maps.instance == 0
        ys, xs = np.flatnonzero(bg.any(axis=1)), np.flatnonzero(bg.any(axis=0))
        boxes[0] = (xs[0], ys[0], xs[-1], ys[-1])
    seen = np.zeros(n_faces, bool)
    hit = values >= 0
    seen[values[hit]] = True
    return FrameOutputs(h, w, values, lengths, sub_filter_rows(depth_to_mm(maps.depth)),
                        sub_filter_rows(maps.instance), pixels, boxes, seen,
                        int(lengths[hit].sum()))
