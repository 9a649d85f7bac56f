"""Synthetic scenes written in exactly the ScanNet++ on-disk layout (see :mod:`instrack.scannetpp`).

A scene is a closed room (floor, four walls, ceiling) with furniture-like instances (boxes,
cylinders, spheres; several sharing a label; some resting on others; some touching), one
segGroup that overlaps another object, unannotated surfaces (the ceiling and one clutter
object), an iPhone stream that walks the room in ``laps`` loops (dense, with revisits) and a
DSLR fisheye stream. Images are rendered from the mesh with the Embree caster, so every map the
pipeline makes can be checked against what was drawn.

Everything derives from ``(seed, scene_id)``: the same arguments give byte-identical files.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from .camera import Camera
from .geometry import cam_to_world_to_colmap, look_at, scannetpp_nerfstudio_from_c2w
from .scannetpp import ScenePaths, split_path
from .seeds import derive_rng
from .codecs import sensor_depth_to_mm
from .streams import DEPTH_H, DEPTH_W

log = logging.getLogger(__name__)

FURNITURE = [("table", "box"), ("chair", "box"), ("cabinet", "box"), ("box", "box"),
             ("trash bin", "cylinder"), ("lamp", "cylinder"), ("ball", "sphere"),
             ("plant pot", "cylinder"), ("monitor", "box"), ("bookshelf", "box"),
             ("chair", "box"), ("pillow", "sphere")]
SURFACE_LABELS = ("floor", "wall", "ceiling")


@dataclass(frozen=True)
class SynthConfig:
    """How one synthetic scene is made."""

    faces: int = 20000
    """target face count (furniture ~30%, room surfaces the rest; reached within a few %)"""
    frames: int = 240
    """iPhone frames in pose_intrinsic_imu.json (the 'video')"""
    image_stride: int = 1
    """write an RGB JPEG for every k-th iPhone frame only (the rest are 'not extracted')"""
    width: int = 192
    """iPhone RGB width in pixels (the real stream is 1920)"""
    height: int = 144
    """iPhone RGB height in pixels (the real stream is 1440)"""
    laps: int = 2
    """loops of the room the iPhone walks; later laps revisit the first lap's views"""
    lap_jitter_m: float = 0.01
    """how far (metres) later laps stray from the first"""
    speed_variation: float = 0.8
    """walking speed varies by this fraction along the loop (people slow down and dwell;
    0 = constant speed)"""
    n_objects: int = 10
    """furniture instances when no spec gives the objects"""
    dslr_frames: int = 24
    """DSLR images (0 = no DSLR stream)"""
    dslr_width: int = 219
    """DSLR width in pixels (the real resized images are 1752)"""
    dslr_height: int = 146
    """DSLR height in pixels (the real resized images are 1168)"""
    segment_size: int = 1
    """vertices per segment: 1 = identity segIndices, one segment per vertex, as the current
    ScanNet++ release; >1 writes segments with gaps in their ids (checks map reading)"""
    offset_m: tuple = (0.0, 0.0, 0.0)
    """translation of the whole scene (to test float32 precision far from the origin)"""
    depth_noise: float = 0.005
    """relative std of the iPhone sensor depth noise"""
    release_form: bool = True
    """write the iPhone stream as the release ships it (rgb.mkv, rgb_mask.mkv, depth.bin);
    False: extracted rgb/*.jpg, rgb_masks/*.png, depth/*.png"""
    depth_encoding: Literal["lz4-u16", "deflate-f32", "deflate-f32-frames"] = "lz4-u16"
    """depth.bin encoding (release form): deflate-f32, lz4-u16 or deflate-f32-frames"""
    anonymize_every: int = 7
    """every k-th iPhone frame (and DSLR image) gets an anonymized rectangle in its mask
    (0 = no masks written)"""
    stamp_frames: bool = False
    """draw each iPhone frame's number as a 12-bit block code at the top of its RGB (tests
    read it back to check which video frame landed where)"""
    colmap_unregistered_every: int = 10
    """iphone/colmap registers every frame but every k-th (0 = no iphone/colmap)"""
    iphone_distortion: tuple = (0.0, 0.0, 0.0, 0.0)
    """k1 k2 p1 p2 written into iphone/colmap/cameras.txt (OPENCV) while the images stay
    pinhole, as on real data, where the toolkit ignores them"""
    aligned_drift_m: float = 0.0
    """aligned_pose drifts from the COLMAP poses (the images' own) linearly along the walk,
    this far at the last frame (the real aligned poses are ARKit's, not COLMAP's)"""
    video_gap: tuple = (0, 0)
    """A,K: rgb.mkv / rgb_mask.mkv leave out the K time slots after decoded frame A (a
    timestamp gap; poses and depth.bin keep every slot); 0,0 = none"""
    object_id_offset: int = 0
    """each segGroup's id is its objectId + this (real files may have id != objectId; maps,
    prompts and text name the objectId)"""


@dataclass
class _Part:
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    object_id: int
    label: str
    yaw: float = 0.0
    extra_groups: list = field(default_factory=list)  # (id, label, vertex mask)


def make_scene_ids(n: int, seed: int) -> list[str]:
    """n distinct 10-hex-digit ids, as ScanNet++ scene ids look."""
    ids, k = [], 0
    while len(ids) < n:
        h = hashlib.sha256(f"instrack-synth:{seed}:{k}".encode()).hexdigest()[:10]
        if h not in ids:
            ids.append(h)
        k += 1
    return ids


# ---------------------------------------------------------------------------------------------
# geometry
def _grid(p0, e1, e2, n1, n2):
    """A planar grid from corner p0 spanned by e1 (n1 cells) and e2 (n2 cells)."""
    a = np.linspace(0, 1, n1 + 1)
    b = np.linspace(0, 1, n2 + 1)
    A, B = np.meshgrid(a, b, indexing="ij")
    v = p0 + A.reshape(-1, 1) * e1 + B.reshape(-1, 1) * e2
    idx = np.arange((n1 + 1) * (n2 + 1)).reshape(n1 + 1, n2 + 1)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], axis=-1).reshape(-1, 4)
    f = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return v, f


def _subdivide(v, f, times):
    import trimesh

    for _ in range(times):
        v, f = trimesh.remesh.subdivide(v, f)
    return v, f


def _primitive(shape, size):
    import trimesh

    if shape == "box":
        m = trimesh.creation.box(extents=size)
    elif shape == "cylinder":
        m = trimesh.creation.cylinder(radius=size[0] / 2, height=size[2], sections=20)
    else:
        m = trimesh.creation.icosphere(subdivisions=2, radius=size[0] / 2)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _colors(n, base, rng, texture=0.35):
    c = np.asarray(base, dtype=np.float64)[None, :] * (1 - texture + texture * 2 * rng.random((n, 1)))
    return np.clip(c, 0, 255).astype(np.uint8)


def build_room(rng: np.random.Generator, cfg: SynthConfig, objects: list[tuple[int, str]],
               label_surfaces: bool = True):
    """Parts of one room. objects: [(object_id, label)] for the furniture and labelled surfaces.

    Surfaces (floor, walls) take the ids of objects labelled so; without one they get fresh ids
    when ``label_surfaces`` (the default scenes), else stay unannotated (a spec's scenes).
    """
    n_furn = sum(1 for _, lab in objects if lab not in SURFACE_LABELS)
    area = max(20.0, 1.2 * n_furn)
    W = float(np.sqrt(area) * rng.uniform(1.0, 1.25))
    D = float(area / W)
    H = float(rng.uniform(2.6, 3.0))
    furn = [(oid, lab) for oid, lab in objects if lab not in SURFACE_LABELS]
    parts, placed = _place_furniture(rng, furn, W, D)
    # an unannotated clutter object touching the first one
    if placed:
        x, y, rx, ry, _, _ = placed[0]
        v, f = _primitive("box", np.array([0.25, 0.25, 0.25]))
        v = v - [0, 0, v[:, 2].min()] + [x + rx + 0.125, y, 0.0]
        parts.append(_Part(v, f, rng.integers(40, 255, size=3), 0, "clutter"))
    # subdivide furniture to ~30% of the face budget
    furn_faces = sum(len(p.faces) for p in parts)
    times = 0
    while furn_faces * 4 ** (times + 1) <= 0.3 * cfg.faces:
        times += 1
    for p in parts:
        p.vertices, p.faces = _subdivide(p.vertices, p.faces, times)
        p.colors = _colors(len(p.vertices), p.colors, rng)
    budget = max(cfg.faces - sum(len(p.faces) for p in parts), 12)
    parts += _room_surfaces(rng, objects, (W, D, H), budget, label_surfaces)
    # one segGroup overlapping the first box: its upper half, a 'drawer'
    boxes = [p for p in parts if p.object_id and p.label not in SURFACE_LABELS]
    if boxes:
        p = boxes[0]
        zmid = (p.vertices[:, 2].min() + p.vertices[:, 2].max()) / 2
        used = {oid for oid, _ in objects} | {q.object_id for q in parts}
        new_id = next(i for i in range(1, 65535) if i not in used)
        p.extra_groups.append((new_id, "drawer", p.vertices[:, 2] > zmid))
    return parts, (W, D, H)


def _furniture_spot(rng, size, placed, W, D, stack_on):
    """(x, y, z0) of a footprint outside the camera corridor (elliptic radius 0.3..0.75),
    resting on ``stack_on`` when given; ``size`` shrinks to fit what it rests on."""
    for _attempt in range(200):
        if stack_on is not None:
            size[:2] = np.minimum(size[:2], 0.8 * 2 * np.array(stack_on[2:4]))
            return stack_on[0], stack_on[1], stack_on[4]
        inner = rng.random() < 0.3
        if inner:
            r = rng.uniform(0.0, 0.22)
        else:
            r = rng.uniform(0.82, 0.98)
        phi = rng.uniform(0, 2 * np.pi)
        x, y = r * np.cos(phi) * W / 2, r * np.sin(phi) * D / 2
        x = float(np.clip(x, -W / 2 + size[0] / 2 + 0.02, W / 2 - size[0] / 2 - 0.02))
        y = float(np.clip(y, -D / 2 + size[1] / 2 + 0.02, D / 2 - size[1] / 2 - 0.02))
        if all(abs(x - p[0]) >= (size[0] / 2 + p[2]) or abs(y - p[1]) >= (size[1] / 2 + p[3])
               for p in placed):
            return x, y, 0.0
    return x, y, 0.0  # crowded room: allow interpenetration rather than loop forever


def _place_furniture(rng, furn, W, D):
    """Furniture parts and their footprints ``(x, y, rx, ry, top, part_index)``."""
    parts: list[_Part] = []
    placed = []
    shapes = {lab: shp for lab, shp in FURNITURE}
    for k, (oid, lab) in enumerate(furn):
        shape = shapes.get(lab, ["box", "cylinder", "sphere"][int(rng.integers(3))])
        if shape == "sphere":
            s = rng.uniform(0.25, 0.5)
            size = np.array([s, s, s])
        else:
            size = np.array([rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.9), rng.uniform(0.3, 1.2)])
        stack_on = None
        if k % 5 == 4 and placed:  # rest on an earlier object
            stack_on = placed[int(rng.integers(len(placed)))]
        x, y, z0 = _furniture_spot(rng, size, placed, W, D, stack_on)
        v, f = _primitive(shape, size)
        v = v - [0, 0, v[:, 2].min()]
        yaw = float(rng.uniform(-0.3, 0.3)) if shape == "box" else 0.0
        c, s_ = np.cos(yaw), np.sin(yaw)
        v = v @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]]).T + [x, y, z0]
        base = rng.integers(40, 255, size=3)
        parts.append(_Part(v, f, np.zeros((0, 3), np.uint8), oid, lab, yaw))
        placed.append((x, y, size[0] / 2, size[1] / 2, z0 + size[2], len(parts) - 1))
        parts[-1].colors = base  # replaced after subdivision
    return parts, placed


def _room_surfaces(rng, objects, dims, budget, label_surfaces) -> list:
    """Floor, ceiling and four walls as grids, cells in proportion to their area."""
    W, D, H = dims
    surf_ids = {lab: [oid for oid, l2 in objects if l2 == lab] for lab in SURFACE_LABELS}
    surfaces = [
        ("floor", np.array([-W / 2, -D / 2, 0]), np.array([W, 0, 0]), np.array([0, D, 0])),
        ("ceiling", np.array([-W / 2, -D / 2, H]), np.array([0, D, 0]), np.array([W, 0, 0])),
        ("wall", np.array([-W / 2, -D / 2, 0]), np.array([0, 0, H]), np.array([W, 0, 0])),
        ("wall", np.array([W / 2, -D / 2, 0]), np.array([0, 0, H]), np.array([0, D, 0])),
        ("wall", np.array([W / 2, D / 2, 0]), np.array([0, 0, H]), np.array([-W, 0, 0])),
        ("wall", np.array([-W / 2, D / 2, 0]), np.array([0, 0, H]), np.array([0, -D, 0])),
    ]
    total_area = sum(np.linalg.norm(e1) * np.linalg.norm(e2) for _, _, e1, e2 in surfaces)
    default_ids = iter(range(max([oid for oid, _ in objects] + [0]) + 1, 65535))
    wall_k, parts = 0, []
    for lab, p0, e1, e2 in surfaces:
        a1, a2 = np.linalg.norm(e1), np.linalg.norm(e2)
        cells = budget / 2 * a1 * a2 / total_area
        n1 = max(1, int(round(np.sqrt(cells * a1 / a2))))
        n2 = max(1, int(round(cells / n1)))
        v, f = _grid(p0, e1, e2, n1, n2)
        if lab == "wall":
            ids = surf_ids["wall"]
            oid = ids[wall_k] if wall_k < len(ids) else None
            wall_k += 1
        elif lab == "floor":
            oid = surf_ids["floor"][0] if surf_ids["floor"] else None
        else:
            oid = surf_ids["ceiling"][0] if surf_ids["ceiling"] else 0
        if oid is None:  # an unlabelled wall or floor: a fresh id, or unannotated
            oid = next(default_ids) if label_surfaces else 0
        base = {"floor": (150, 120, 90), "ceiling": (230, 230, 230), "wall": (200, 195, 185)}[lab]
        parts.append(_Part(v, f, _colors(len(v), base, rng, 0.25), oid, lab))
    return parts


# ---------------------------------------------------------------------------------------------
# writing
def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY: float x y z, uchar red green blue; uchar-counted int faces."""
    vd = np.empty(len(vertices), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                        ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vd["x"], vd["y"], vd["z"] = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    vd["red"], vd["green"], vd["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    fd = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    fd["n"] = 3
    fd["i"] = faces
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(vertices)}\nproperty float x\nproperty float y\n"
              "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vd.tobytes())
        fh.write(fd.tobytes())


def _dump_json(path: Path, obj, indent=None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=indent))


def assemble(parts, cfg: SynthConfig, scene_id: str):
    """Concatenate parts -> vertices (float32-rounded), faces, colors, segIndices, segGroups."""
    vs, fs, cs, seg = [], [], [], []
    groups, nv, next_seg = [], 0, 0
    seg_by_obj: dict[int, list] = {}
    obb_pts: dict[int, list] = {}
    labels: dict[int, str] = {}
    rng = derive_rng(0, scene_id, "segments")
    for p in parts:
        n = len(p.vertices)
        local = np.arange(n) // max(1, cfg.segment_size)
        s = next_seg + local
        next_seg = int(s.max()) + 1  # identity segIndices for segment_size 1
        if cfg.segment_size > 1:
            next_seg += int(rng.integers(0, 3))  # gaps: ids are a map
        vs.append(p.vertices)
        fs.append(p.faces + nv)
        cs.append(p.colors)
        seg.append(s)
        if p.object_id:
            seg_by_obj.setdefault(p.object_id, []).extend(np.unique(s).tolist())
            obb_pts.setdefault(p.object_id, []).append(p.vertices)
            labels[p.object_id] = p.label
        for gid, lab, vmask in p.extra_groups:
            segs = np.unique(s[vmask])
            # a segment straddling the cut belongs to both groups
            seg_by_obj.setdefault(gid, []).extend(segs.tolist())
            obb_pts.setdefault(gid, []).append(p.vertices[np.isin(s, segs)])
            labels[gid] = lab
        nv += n
    vertices = np.concatenate(vs) + np.asarray(cfg.offset_m, dtype=np.float64)
    vertices = vertices.astype(np.float32).astype(np.float64)
    for oid in sorted(seg_by_obj):
        pts = np.concatenate(obb_pts[oid]) + np.asarray(cfg.offset_m)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        groups.append({"id": int(oid) + cfg.object_id_offset, "objectId": int(oid),
                       "label": labels[oid],
                       "segments": sorted(set(int(x) for x in seg_by_obj[oid])),
                       "obb": {"centroid": ((lo + hi) / 2).tolist(),
                               "axesLengths": (hi - lo).tolist(),
                               "normalizedAxes": [1, 0, 0, 0, 1, 0, 0, 0, 1]}})
    return (vertices, np.concatenate(fs).astype(np.int32), np.concatenate(cs).astype(np.uint8),
            np.concatenate(seg).astype(np.int64), groups)


def iphone_trajectory(rng, room, cfg: SynthConfig) -> np.ndarray:
    """(T, 4, 4) camera-to-world poses: ``laps`` loops around the room, looking in and out."""
    W, D, H = room
    T = cfg.frames
    per_lap = int(np.ceil(T / cfg.laps))
    s = np.arange(per_lap) / per_lap
    # speed 1 + v cos(3 * 2 pi s): slow stretches where frames pile up, as in real captures
    v = cfg.speed_variation
    phi = 2 * np.pi * s + v * np.sin(3 * 2 * np.pi * s) / 3
    a, b = 0.5 * W / 2, 0.5 * D / 2
    swing = 1.0 * np.sin(3 * phi + rng.uniform(0, 2 * np.pi))
    poses = []
    for lap in range(cfg.laps):
        j = rng.normal(0, cfg.lap_jitter_m, size=(per_lap, 3)) if lap else np.zeros((per_lap, 3))
        for k in range(per_lap):
            if len(poses) == T:
                break
            eye = np.array([a * np.cos(phi[k]), b * np.sin(phi[k]), 1.4 + 0.15 * np.sin(5 * phi[k])])
            eye = eye + j[k]
            yaw = phi[k] + np.pi / 2 + swing[k]
            look = np.array([np.cos(yaw), np.sin(yaw), -0.35 + 0.15 * np.sin(2 * phi[k])])
            poses.append(look_at(eye, eye + look))
    out = np.stack(poses)
    out[:, :3, 3] += np.asarray(cfg.offset_m)
    return out


def dslr_trajectory(rng, room, cfg: SynthConfig) -> np.ndarray:
    W, D, H = room
    n = cfg.dslr_frames
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, 1)
    poses = []
    for k in range(n):
        eye = np.array([0.35 * W / 2 * np.cos(phi[k]), 0.35 * D / 2 * np.sin(phi[k]),
                        1.2 + 0.3 * np.sin(3 * phi[k])])
        target = np.array([0.9 * W / 2 * np.cos(phi[k] + 0.4), 0.9 * D / 2 * np.sin(phi[k] + 0.4),
                           0.6])
        poses.append(look_at(eye, target))
    out = np.stack(poses)
    out[:, :3, 3] += np.asarray(cfg.offset_m)
    return out


def render_depth(caster, camera: Camera, pose) -> np.ndarray:
    from .raster.frame import world_rays

    origin, dirs = world_rays(camera, pose)
    hits = caster.cast(origin, dirs)
    z = hits.t * camera.ray_directions()[:, 2].astype(np.float32)
    z[hits.face_id < 0] = 0
    return z.reshape(camera.height, camera.width)


STAMP_BITS = 12


def stamp_blocks(width: int, height: int) -> list[tuple[int, int, int, int]]:
    """The (x0, y0, x1, y1) block of each stamp bit, most significant first."""
    bw, bh = max(2, width // (STAMP_BITS + 4)), max(4, height // 12)
    return [(bw * (k + 2), 0, bw * (k + 3), bh) for k in range(STAMP_BITS)]


def stamp_number(img: np.ndarray, n: int) -> np.ndarray:
    """Draw ``n`` as white (1) / black (0) blocks along the top of a (H, W, 3) image."""
    out = img.copy()
    for k, (x0, y0, x1, y1) in enumerate(stamp_blocks(img.shape[1], img.shape[0])):
        out[y0:y1, x0:x1] = 255 if (n >> (STAMP_BITS - 1 - k)) & 1 else 0
    return out


def read_stamp(img: np.ndarray) -> int:
    """The number :func:`stamp_number` drew (block centres thresholded at 128)."""
    n = 0
    for x0, y0, x1, y1 in stamp_blocks(img.shape[1], img.shape[0]):
        cy, cx = (y0 + y1) // 2, (x0 + x1) // 2
        n = (n << 1) | int(img[cy, cx].mean() >= 128)
    return n


def anon_mask(width: int, height: int, k: int, every: int) -> np.ndarray:
    """(H, W) uint8 mask, 255 = valid; every ``every``-th frame has a 0 rectangle ("a face")."""
    m = np.full((height, width), 255, np.uint8)
    if every and k % every == every // 2:
        m[height // 3: height // 3 + height // 4, width // 2: width // 2 + width // 5] = 0
    return m


def colmap_points2d(vertices: np.ndarray, camera: Camera, T: np.ndarray, rng,
                    n: int = 6) -> str:
    """A POINTS2D line: ``x y point3d_id`` of a few mesh vertices in front of the camera."""
    idx = rng.choice(len(vertices), size=min(len(vertices), 64), replace=False)
    R, t = T[:3, :3], T[:3, 3]
    pc = (vertices[idx] - t) @ R
    front = pc[:, 2] > 0.1
    uv = camera.project(pc[front])
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & \
        (uv[:, 1] < camera.height)
    ids = idx[front][inside][:n]
    return " ".join(f"{x:.2f} {y:.2f} {int(i)}" for (x, y), i in zip(uv[inside][:n], ids))


def write_scene(root: Path, scene_id: str, seed: int, cfg: SynthConfig,
                objects: list[tuple[int, str]] | None = None) -> dict:
    """Write one synthetic scene under ``root/data/scene_id``; returns a summary dict."""
    from .raster.casters import EmbreeCaster, make_caster

    rng = derive_rng(seed, scene_id, "synth")
    from_spec = objects is not None
    if objects is None:
        objects = [(k + 1, FURNITURE[k % len(FURNITURE)][0]) for k in range(cfg.n_objects)]
    parts, room = build_room(rng, cfg, objects, label_surfaces=not from_spec)
    vertices, faces, colors, seg, groups = assemble(parts, cfg, scene_id)
    paths = ScenePaths(Path(root), scene_id)
    write_ply(paths.mesh, vertices, faces, colors)
    paths.mesh_mask.write_text("")
    _dump_json(paths.segments, {"params": {"segMinVerts": cfg.segment_size, "kThresh": 0.0},
                                "sceneId": scene_id, "segIndices": seg.tolist()})
    _dump_json(paths.segments_anno, {"sceneId": f"scannetpp.{scene_id}", "appId": "instrack.synth",
                                     "annId": 0, "segGroups": groups}, indent=1)
    caster = EmbreeCaster(vertices, faces)  # barycentrics for the colours
    depth_caster = make_caster(vertices, faces, "auto")
    v = vertices[faces]
    normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    normals = normals.astype(np.float32)
    colf = colors.astype(np.float32)

    # iPhone
    cam = Camera("PINHOLE", cfg.width, cfg.height,
                 (0.78 * cfg.width, 0.78 * cfg.width, cfg.width / 2, cfg.height / 2))
    dcam = cam.scaled(DEPTH_W, DEPTH_H)  # the LiDAR map is 256x192 whatever the RGB size
    poses = iphone_trajectory(rng, room, cfg)
    points_rng = derive_rng(seed, scene_id, "points2d")
    _write_iphone(paths, cfg, cam, dcam, poses, (caster, depth_caster), faces, colf, normals,
                  vertices, rng,
                  derive_rng(seed, scene_id, "depth-noise"), points_rng)

    if cfg.dslr_frames:
        _write_dslr(paths, cfg, dslr_trajectory(rng, room, cfg), caster, faces, colf, normals,
                    vertices, points_rng)
    return {"scene_id": scene_id, "vertices": len(vertices), "faces": len(faces),
            "objects": len(groups), "frames": len(poses)}


def _write_dslr(paths, cfg, dposes, caster, faces, colf, normals, vertices, points_rng):
    """The DSLR stream: fisheye JPEGs, anonymization masks, dslr/colmap, transforms.json."""
    import cv2

    from .raster.frame import render_colours

    w, h = cfg.dslr_width, cfg.dslr_height
    fcam = Camera("OPENCV_FISHEYE", w, h, (0.46 * w, 0.46 * w, w / 2 + 0.7, h / 2 - 0.4,
                                           -0.02, 0.003, -0.0005, 0.00005))
    paths.dslr_images_dir.mkdir(parents=True, exist_ok=True)
    images, frames, test_frames = [], [], []
    for k, T in enumerate(dposes):
        name = f"DSC{k + 1:05d}.JPG"
        rgb = render_colours(caster, fcam, T, faces, colf, normals)
        cv2.imwrite(str(paths.dslr_images_dir / name), rgb[:, :, ::-1],
                    [cv2.IMWRITE_JPEG_QUALITY, 92])
        if cfg.anonymize_every:
            paths.dslr_mask_dir.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(paths.dslr_mask_dir / name.replace(".JPG", ".png")),
                        anon_mask(w, h, k, cfg.anonymize_every))
        images.append((name, T))
        rec = {"file_path": name, "transform_matrix": scannetpp_nerfstudio_from_c2w(T).tolist(),
               "mask_path": name.replace(".JPG", ".png"), "is_bad": bool(k % 11 == 5)}
        (test_frames if k % 10 == 9 else frames).append(rec)
    _write_colmap(paths.dslr_colmap, "OPENCV_FISHEYE", fcam, tuple(fcam.params), images,
                  vertices, points_rng)
    fx, fy, cx, cy, k1, k2, k3, k4 = fcam.params
    _dump_json(paths.dslr_transforms, {
        "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": w, "h": h, "k1": k1, "k2": k2,
        "k3": k3, "k4": k4, "camera_model": "OPENCV_FISHEYE", "frames": frames,
        "test_frames": test_frames, "has_mask": bool(cfg.anonymize_every)}, indent=1)


def _pose_record(i: int, T: np.ndarray, n: int, unaligned: np.ndarray, cam: Camera,
                 cfg: SynthConfig) -> dict:
    """One frame of pose_intrinsic_imu.json; ``aligned_pose`` drifts from the images' pose T
    by ``cfg.aligned_drift_m`` at the last frame."""
    drift = np.asarray([1.0, -0.5, 0.25]) / np.linalg.norm([1.0, -0.5, 0.25])
    aligned = T.copy()
    aligned[:3, 3] += cfg.aligned_drift_m * i / max(1, n - 1) * drift
    return {"timestamp": round(i / 60.0, 6), "pose": (unaligned @ T).tolist(),
            "intrinsic": cam.K.tolist(),
            "imu": {"gravity": [0.0, 0.0, -9.81], "rotation_rate": [0.0, 0.0, 0.0]},
            "aligned_pose": aligned.tolist()}


def _write_iphone(paths, cfg, cam, dcam, poses, casters, faces, colf, normals, vertices, rng,
                  noise_rng, points_rng) -> None:
    """pose_intrinsic_imu.json, the RGB / mask / depth streams (release or extracted form) and
    iphone/colmap. ``casters``: (embreex caster for the colours, fastest caster for depth)."""
    caster, depth_caster = casters
    import cv2

    from .raster.frame import render_colours
    from .streams import VideoWriter, write_depth_bin

    d = paths.iphone_dir
    d.mkdir(parents=True, exist_ok=True)
    unaligned = np.eye(4)
    unaligned[:3, 3] = rng.normal(0, 1, 3)
    rgb_video = VideoWriter(paths.iphone_dir / "rgb.mkv") if cfg.release_form else None
    mask_video = (VideoWriter(paths.iphone_dir / "rgb_mask.mkv", gray=True)
                  if cfg.release_form and cfg.anonymize_every else None)
    meta, depth_frames = {}, []
    gap_at, gap_k = (tuple(cfg.video_gap) + (0, 0))[:2]
    gap = range(gap_at + 1, gap_at + 1 + gap_k) if gap_k else range(0)
    for i, T in enumerate(poses):
        fid = f"frame_{i:06d}"
        meta[fid] = _pose_record(i, T, len(poses), unaligned, cam, cfg)
        if not cfg.release_form and i % cfg.image_stride:
            continue  # extracted form: only every k-th frame was extracted
        bgr = render_colours(caster, cam, T, faces, colf, normals)[:, :, ::-1]
        if cfg.stamp_frames:
            bgr = stamp_number(bgr, i)
        mask = anon_mask(cam.width, cam.height, i, cfg.anonymize_every)
        z = render_depth(depth_caster, dcam, T)
        z = (z * (1 + cfg.depth_noise * noise_rng.standard_normal(z.shape, np.float32))
             ).astype(np.float32)  # the sensor's float32 metres
        if cfg.release_form:
            if i not in gap:  # the phone dropped these slots; the sensor did not
                rgb_video.write(bgr, i)
                if mask_video:
                    mask_video.write(mask, i)
            depth_frames.append(z)
            continue
        mm = sensor_depth_to_mm(z)  # as the toolkit extracts depth.bin
        paths.iphone_rgb_dir.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(paths.iphone_rgb(fid)), bgr, [cv2.IMWRITE_JPEG_QUALITY, 92])
        paths.iphone_depth_dir.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(paths.iphone_depth(fid)), mm)
        if cfg.anonymize_every:
            paths.iphone_mask_dir.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(paths.iphone_mask(fid)), mask)
    if rgb_video:
        rgb_video.close()
    if mask_video:
        mask_video.close()
    if cfg.release_form:
        write_depth_bin(paths.iphone_depth_bin, depth_frames, cfg.depth_encoding)
    _dump_json(paths.iphone_poses, meta)
    if cfg.colmap_unregistered_every:
        _write_colmap(paths.iphone_colmap, "OPENCV", cam,
                      tuple(cam.params) + tuple(float(k) for k in cfg.iphone_distortion),
                      [(f"frame_{i:06d}.jpg", T) for i, T in enumerate(poses)
                       if i % cfg.colmap_unregistered_every != cfg.colmap_unregistered_every - 3],
                      vertices, points_rng)


def _write_colmap(directory: Path, model: str, cam: Camera, params: tuple, images, vertices,
                  rng) -> None:
    """cameras.txt (one camera) and images.txt (pose line + POINTS2D line per image), with
    the header comments COLMAP writes."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: 1\n"
        f"1 {model} {cam.width} {cam.height} {' '.join(f'{p:.17g}' for p in params)}\n")
    lines = []
    for k, (name, T) in enumerate(images):
        q, t = cam_to_world_to_colmap(T)
        lines.append(f"{k + 1} {' '.join(f'{x:.17g}' for x in q)} "
                     f"{' '.join(f'{x:.17g}' for x in t)} 1 {name}\n"
                     f"{colmap_points2d(vertices, cam, T, rng)}\n")
    (directory / "points3D.txt").write_text(  # the release has it; a header is enough here
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0, mean track length: 0\n")
    (directory / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        f"# Number of images: {len(images)}, mean observations per image: 6\n" + "".join(lines))


def load_spec(path: Path) -> list[dict]:
    """A spec: ``{"scenes": [{"scene_id", "split"?, "objects": [{"id", "label"}], "frames"?,
    "image_stride"?}]}``; object ids and labels are used verbatim."""
    from .errors import DataError

    try:
        d = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"not a readable JSON spec ({exc})", path=path)
    scenes = d.get("scenes") if isinstance(d, dict) else d
    if not isinstance(scenes, list):
        raise DataError("a spec is a list of scenes or {\"scenes\": [...]}", path=path)
    for k, sc in enumerate(scenes):
        problem = _spec_problem(sc)
        if problem:
            raise DataError(f"scene entry {k}: {problem}", path=path)
    return scenes


def _spec_problem(sc) -> str | None:
    """What is wrong with one spec entry, or None."""
    if not isinstance(sc, dict):
        return "not an object"
    if not isinstance(sc.get("scene_id"), str) or not sc["scene_id"]:
        return "scene_id must be a non-empty string"
    if sc.get("split", "nvs_sem_train") not in ("nvs_sem_train", "nvs_sem_val"):
        return f"split must be nvs_sem_train or nvs_sem_val, not {sc['split']!r}"
    for key in ("frames", "image_stride", "faces", "n_objects"):
        v = sc.get(key, 1)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            return f"{key} must be a positive integer, not {v!r}"
    objs = sc.get("objects", [])
    if not isinstance(objs, list) or not all(
            isinstance(o, dict) and isinstance(o.get("id"), int) and o["id"] >= 1 and
            isinstance(o.get("label", ""), str) for o in objs):
        return "objects must be [{\"id\": positive int, \"label\": str}, ...]"
    return None


def _write_scene_job(args) -> dict:
    return write_scene(*args)


def assign_splits(scene_ids: list) -> list[dict]:
    """The one rule for which synthetic scenes go to validation: the first quarter (rounded
    down, at least one when there are two or more scenes), the rest to train."""
    n = len(scene_ids)
    n_val = max(1, n // 4) if n > 1 else 0
    return [{"scene_id": s, "split": "nvs_sem_val" if k < n_val else "nvs_sem_train"}
            for k, s in enumerate(scene_ids)]


def synthesize(root: Path, n_scenes: int = 4, seed: int = 0, cfg: SynthConfig = SynthConfig(),
               spec: list[dict] | None = None, progress=None, workers: int = 1) -> list[dict]:
    """Write a whole synthetic ScanNet++ root (scenes + split files + metadata); ``workers``
    processes write scenes in parallel."""
    from dataclasses import replace

    root = Path(root)
    if spec is None:
        spec = assign_splits(make_scene_ids(n_scenes, seed))
    splits = {"nvs_sem_train": [], "nvs_sem_val": []}
    jobs = []
    for sc in spec:
        c = cfg
        for key in ("frames", "image_stride", "faces", "n_objects"):
            if key in sc:
                c = replace(c, **{key: int(sc[key])})
        objs = None
        if sc.get("objects"):
            objs = [(int(o["id"]), str(o["label"])) for o in sc["objects"]]
        jobs.append((root, sc["scene_id"], seed, c, objs))
        splits.setdefault(sc.get("split", "nvs_sem_train"), []).append(sc["scene_id"])
    out = []
    if workers > 1 and len(jobs) > 1:  # scenes are independent: same bytes in any order
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            for k, summary in enumerate(pool.map(_write_scene_job, jobs)):
                out.append(summary)
                if progress:
                    progress(k + 1, len(jobs), summary["scene_id"])
    else:
        for k, job in enumerate(jobs):
            out.append(write_scene(*job))
            if progress:
                progress(k + 1, len(jobs), job[1])
    for name, ids in splits.items():
        p = split_path(root, name)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("".join(f"{s}\n" for s in ids))
    meta = root / "metadata"
    meta.mkdir(parents=True, exist_ok=True)
    labels = sorted({g for lab, _ in FURNITURE for g in [lab]} | set(SURFACE_LABELS) | {"drawer"})
    (meta / "instance_classes.txt").write_text("".join(f"{x}\n" for x in labels))
    (meta / "semantic_classes.txt").write_text("".join(f"{x}\n" for x in labels))
    from dataclasses import asdict

    # the marker tools read to know the data is synthetic (its LiDAR exact, for one)
    from .lidar import SYNTH_MARKER

    (root / SYNTH_MARKER).write_text(json.dumps(
        {"generator": "instrack synth", "seed": seed, "config": asdict(cfg),
         "scenes": [sc["scene_id"] for sc in spec]}, indent=1, sort_keys=True, default=str) + "\n")
    return out
