"""Reader for scenes in the ScanNet++ layout. Every path convention of the dataset lives here.

Layout (see ``docs/scannetpp-release.md``)::

    ROOT/data/<scene_id>/scans/mesh_aligned_0.05.ply, segments.json, segments_anno.json
    ROOT/data/<scene_id>/iphone/pose_intrinsic_imu.json
    ROOT/data/<scene_id>/iphone/rgb.mkv (v1: rgb.mp4), rgb_mask.mkv, depth.bin   (as released)
    ROOT/data/<scene_id>/iphone/rgb/frame_%06d.jpg, depth/frame_%06d.png,
                                rgb_masks/frame_%06d.png                  (as extracted)
    ROOT/data/<scene_id>/iphone/colmap/{cameras,images}.txt            (optional)
    ROOT/data/<scene_id>/dslr/resized_images/*.JPG, resized_anon_masks/*.png,
                              colmap/{cameras,images}.txt, nerfstudio/transforms.json
    ROOT/splits/<name>.txt                                              (one scene id per line)

Policies, recorded in every output's metadata:

* object ids: a segGroup's ``objectId`` is what is painted into the vertices (the toolkit's
  ``common/utils/anno.py`` and ``semantic/transforms/mesh.py``; L3DD and SURPRISE3D name
  objectIds); its ``id`` is kept as ``group_id`` and the groups where the two differ are
  counted;
* overlapping segGroups (a vertex in two objects): ``smallest`` (default; the group with the
  fewest vertices wins, ties to the EARLIER group in file order, as the toolkit's 3D ground
  truth does: ``np.argmin`` over the groups in file order, ``semantic/transforms/mesh.py``),
  ``last`` (last group in file order wins, the toolkit's 2D rule) or ``first``;
* face -> object: ``majority`` (default; the id two or three of the face's vertices share, else
  the first vertex's) or ``first_vertex`` (the toolkit's ``faces[:, 0]``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from .camera import Camera
from .errors import DataError
from .geometry import colmap_to_cam_to_world, pose_problem, scannetpp_nerfstudio_to_c2w
from .units import sha256_bytes

log = logging.getLogger(__name__)

OverlapPolicy = Literal["smallest", "last", "first"]
PoseSource = Literal["aligned", "colmap"]
RgbSource = Literal["auto", "video", "extracted"]
FrameNumbering = Literal["decode", "time"]
FacePolicy = Literal["majority", "first_vertex"]
Stream = Literal["iphone", "dslr"]

SPLIT_NAMES = ("nvs_sem_train", "nvs_sem_val", "nvs_test", "sem_test")


# ---------------------------------------------------------------------------------------------
# paths
@dataclass(frozen=True)
class ScenePaths:
    """Every file of one scene, by the ScanNet++ release's names."""

    root: Path
    scene_id: str

    @property
    def scene_dir(self) -> Path:
        return Path(self.root) / "data" / self.scene_id

    @property
    def mesh(self) -> Path:
        return self.scene_dir / "scans" / "mesh_aligned_0.05.ply"

    @property
    def mesh_mask(self) -> Path:
        return self.scene_dir / "scans" / "mesh_aligned_0.05_mask.txt"

    @property
    def segments(self) -> Path:
        return self.scene_dir / "scans" / "segments.json"

    @property
    def segments_anno(self) -> Path:
        return self.scene_dir / "scans" / "segments_anno.json"

    @property
    def iphone_dir(self) -> Path:
        return self.scene_dir / "iphone"

    @property
    def iphone_rgb_dir(self) -> Path:
        return self.iphone_dir / "rgb"

    @property
    def iphone_depth_dir(self) -> Path:
        return self.iphone_dir / "depth"

    @property
    def iphone_poses(self) -> Path:
        return self.iphone_dir / "pose_intrinsic_imu.json"

    @property
    def iphone_colmap(self) -> Path:
        return self.iphone_dir / "colmap"

    @property
    def dslr_dir(self) -> Path:
        return self.scene_dir / "dslr"

    @property
    def dslr_images_dir(self) -> Path:
        return self.dslr_dir / "resized_images"

    @property
    def dslr_colmap(self) -> Path:
        return self.dslr_dir / "colmap"

    @property
    def dslr_transforms(self) -> Path:
        return self.dslr_dir / "nerfstudio" / "transforms.json"

    @property
    def dslr_transforms_undistorted(self) -> Path:
        return self.dslr_dir / "nerfstudio" / "transforms_undistorted.json"

    @property
    def iphone_video(self) -> Path:
        """``rgb.mkv`` (v2), else ``rgb.mp4`` (v1) if that exists."""
        mkv = self.iphone_dir / "rgb.mkv"
        mp4 = self.iphone_dir / "rgb.mp4"
        return mp4 if not mkv.is_file() and mp4.is_file() else mkv

    @property
    def iphone_mask_video(self) -> Path:
        mkv = self.iphone_dir / "rgb_mask.mkv"
        mp4 = self.iphone_dir / "rgb_mask.mp4"
        return mp4 if not mkv.is_file() and mp4.is_file() else mkv

    @property
    def iphone_mask_dir(self) -> Path:
        return self.iphone_dir / "rgb_masks"

    @property
    def iphone_depth_bin(self) -> Path:
        return self.iphone_dir / "depth.bin"

    @property
    def dslr_mask_dir(self) -> Path:
        return self.dslr_dir / "resized_anon_masks"

    def iphone_mask(self, frame_id: str) -> Path:
        return self.iphone_mask_dir / f"{frame_id}.png"

    def iphone_rgb(self, frame_id: str) -> Path:
        return self.iphone_rgb_dir / f"{frame_id}.jpg"

    def iphone_depth(self, frame_id: str) -> Path:
        return self.iphone_depth_dir / f"{frame_id}.png"


def split_path(root: Path, name: str) -> Path:
    return Path(root) / "splits" / f"{name}.txt"


def read_split(root: Path, name: str, path: Path | None = None) -> list[str]:
    """Scene ids of split ``name`` (``ROOT/splits/<name>.txt`` unless ``path`` is given)."""
    p = Path(path) if path is not None else split_path(root, name)
    if not p.is_file():
        raise DataError(f"split file for {name!r} not found", path=p)
    ids = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
    if len(set(ids)) != len(ids):
        raise DataError(f"split {name!r} lists a scene twice", path=p)
    return ids


def list_scenes(root: Path) -> list[str]:
    d = Path(root) / "data"
    return sorted(p.name for p in d.iterdir() if p.is_dir()) if d.is_dir() else []


def check_root(root: Path) -> None:
    """A ScanNet++ root exists and holds ``data/``: a DataError naming the path otherwise (the
    run stops before anything is written)."""
    root = Path(root)
    if not root.exists():
        raise DataError("ScanNet++ root does not exist", path=root)
    if not root.is_dir():
        raise DataError("ScanNet++ root is not a directory", path=root)
    if not (root / "data").is_dir():
        raise DataError("not a ScanNet++ root: no data/ folder (scenes are expected at "
                        "ROOT/data/<scene_id>/)", path=root)


@dataclass(frozen=True)
class Selection:
    """The scenes a run covers.

    scene_ids: the downloaded scenes to run, in split order. splits: split name -> its
    downloaded scene ids (what is packed). listed: split name -> every scene id its file
    lists. not_downloaded: split name -> the listed scene ids with no ``data/<id>/`` folder.
    Scene ids are opaque strings, compared as written (``7104910700000``, ``511061232``).
    """

    scene_ids: list
    splits: dict
    listed: dict
    not_downloaded: dict

    @property
    def missing_count(self) -> int:
        return sum(len(v) for v in self.not_downloaded.values())


def resolve_selection(root: Path, split_names=None, split_files=None,
                      scenes=None) -> Selection:
    """Split files and ``--scenes`` -> a :class:`Selection` (the default splits: the two
    InsTrack ones, nvs_sem_train and nvs_sem_val; every scene under ``data/`` when neither split
    file is there). A scene in two splits, an asked-for split without a file, a scene id in no
    split and not under ``data/``, and a selection with no downloaded scene raise DataError."""
    root = Path(root)
    check_root(root)
    overrides = dict(split_files or {})
    names = list(split_names or ["nvs_sem_train", "nvs_sem_val"])
    listed = {}
    for n in names:
        p = overrides.get(n)
        if p is None and not split_path(root, n).is_file():
            if split_names:  # asked for explicitly
                raise DataError(f"split {n!r} not found", path=split_path(root, n))
            continue
        listed[n] = read_split(root, n, p)
    owner = {}
    for n, ids in listed.items():
        for sid in ids:
            if sid in owner:
                raise DataError(f"scene {sid} is in both split {owner[sid]!r} and {n!r}")
            owner[sid] = n
    if not listed:
        listed = {"all": list_scenes(root)}
    here = set(list_scenes(root))  # the downloaded scenes: data/ listed once
    if scenes:
        unknown = [sid for sid in scenes if sid not in owner and sid not in here]
        if unknown:
            raise DataError(f"unknown scene ids {unknown}: in no split file and not under "
                            "data/", path=root / "data")
        chosen = set(scenes)
        extra = [sid for sid in dict.fromkeys(scenes)
                 if sid not in owner and listed.get("all") is None]
        listed = {n: [sid for sid in ids if sid in chosen] for n, ids in listed.items()}
        if extra:  # asked for by id but in no split file: their own split, never dropped
            listed["unsplit"] = extra
    downloaded = {n: [sid for sid in ids if sid in here] for n, ids in listed.items()}
    missing = {n: [sid for sid in ids if sid not in here] for n, ids in listed.items()}
    scene_ids = [sid for ids in downloaded.values() for sid in ids]
    if not scene_ids:
        what = ", ".join(f"{n} ({len(ids)} listed)" for n, ids in listed.items()) or "nothing"
        raise DataError(f"the selection names no downloaded scene: {what}; none has a "
                        "folder under data/", path=root / "data")
    return Selection(scene_ids, downloaded, listed, {n: v for n, v in missing.items() if v})


def _read_text(path: Path, scene) -> str:
    """A text file's content; missing or not UTF-8 text is a DataError naming it."""
    if not Path(path).is_file():
        raise DataError("file not found", scene=scene, path=path)
    try:
        return Path(path).read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"not UTF-8 text ({exc.reason} at byte {exc.start})", scene=scene,
                        path=path)


def _load_json(path: Path, scene: str):
    if not path.is_file():
        raise DataError("file not found", scene=scene, path=path)
    try:
        with open(path, "rb") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"not valid JSON ({exc})", scene=scene, path=path)


# ---------------------------------------------------------------------------------------------
# mesh and annotation
@dataclass(frozen=True)
class Mesh:
    """A scene mesh.

    vertices: (V, 3) float64 metres, mesh frame.
    faces: (F, 3) int32 vertex indices.
    colors: (V, 3) uint8 RGB (zeros if the file has none).
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def face_areas(self) -> np.ndarray:
        """(F,) float64 triangle areas in m^2."""
        v = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def read_mesh(path: Path, scene: str | None = None) -> Mesh:
    """Read a PLY triangle mesh with trimesh (``process=False`` keeps per-vertex arrays aligned).

    Truncated or corrupt files, non-triangle faces, out-of-range indices and non-finite
    vertices raise :class:`DataError`.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise DataError("mesh file not found", scene=scene, path=path)
    header_counts = ply_header_counts(path, scene)
    try:
        m = trimesh.load(str(path), file_type="ply", process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types on corrupt input
        raise DataError(f"cannot read PLY ({type(exc).__name__}: {exc})", scene=scene, path=path)
    vertices = np.asarray(m.vertices, dtype=np.float64)
    faces = np.asarray(m.faces)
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
    colors = getattr(m.visual, "vertex_colors", None)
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


@dataclass(frozen=True)
class SegGroup:
    """One annotated object: a segGroup of ``segments_anno.json``.

    group_id: the segGroup's ``id``; object_id: its ``objectId`` (``id`` when absent), the id
    painted into the maps and named by L3DD / SURPRISE3D. obb: dict with ``centroid`` (3,),
    ``axesLengths`` (3,), ``normalizedAxes`` (9,), or None.
    """

    group_id: int
    object_id: int
    label: str
    segments: tuple
    obb: dict | None = None

    @property
    def id(self) -> int:
        """The object id (``objectId``): what every map, prompt and text record names."""
        return self.object_id


@dataclass(frozen=True)
class Annotation:
    """The scene's objects and the per-vertex / per-face object ids they induce.

    vertex_object: (V,) int32 object id per vertex, 0 = unannotated.
    face_object: (F,) int32 object id per face, 0 = unannotated.
    vertex_groups: (V,) int32 number of segGroups containing each vertex (overlap > 1).
    """

    groups: tuple
    vertex_object: np.ndarray
    face_object: np.ndarray
    vertex_groups: np.ndarray
    overlap_policy: str
    face_policy: str
    skipped_groups: tuple = ()
    """segGroups left out, each ``{"id", "label", "reason"}``"""

    @property
    def labels(self) -> dict:
        return {g.object_id: g.label for g in self.groups}

    def id_mismatches(self) -> list[dict]:
        """The segGroups whose ``id`` differs from their ``objectId`` (the maps hold objectIds)."""
        return [{"id": g.group_id, "objectId": g.object_id, "label": g.label}
                for g in self.groups if g.group_id != g.object_id]

    def object_vertex_counts(self) -> dict:
        """object id -> number of vertices assigned to it after overlap resolution."""
        ids, counts = np.unique(self.vertex_object, return_counts=True)
        return {int(i): int(c) for i, c in zip(ids, counts) if i != 0}


def read_segments(path: Path, n_vertices: int, scene: str | None = None) -> np.ndarray:
    """``segments.json`` -> (V,) int64 segment id per vertex (read as a map, not as 0..V-1)."""
    d = _load_json(Path(path), scene)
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
    d = _load_json(Path(path), scene)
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


# ---------------------------------------------------------------------------------------------
# cameras and frames
@dataclass(frozen=True)
class Frame:
    """One image of a stream with its camera.

    frame_id: the source's name without extension (``frame_000120``, ``DSC01234``).
    position: index in the source's frame list (iPhone: key order of pose_intrinsic_imu.json).
    cam_to_world: (4, 4) float64, OpenCV axes, mesh frame; may be invalid (``pose_problem``).
    pose_problem: why the pose is unusable, or None.
    is_bad: the source's own blur flag (DSLR ``is_bad``).
    image_path: the extracted image (may not exist when the RGB comes from the video).
    video: the video the RGB is decoded from (iPhone release form), else None.
    video_index: the frame's index among the video's decoded frames (``frame_%06d`` -> n).
    image_problem: why the frame has no image (missing file, past the end of the video).
    mask_path: the extracted anonymization mask (PNG, 255 = valid), if the scene has them.
    """

    frame_id: str
    position: int
    image_path: Path
    camera: Camera
    cam_to_world: np.ndarray
    pose_problem: str | None = None
    is_bad: bool = False
    depth_path: Path | None = None
    video: Path | None = None
    video_index: int | None = None
    image_problem: str | None = None
    mask_path: Path | None = None


def read_colmap_cameras(path: Path, scene=None) -> dict[int, Camera]:
    """COLMAP ``cameras.txt`` -> {camera_id: Camera}. Unknown models raise DataError."""
    path = Path(path)
    cams = {}
    for n, line in enumerate(_read_text(path, scene).splitlines(), 1):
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
    lines = _read_text(path, scene).splitlines()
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


def first_image_size(candidates) -> tuple[int, int] | None:
    """(width, height) of the first readable image among ``candidates`` (paths), else None."""
    for p in candidates:
        size = _image_size(p) if Path(p).is_file() else None
        if size:
            return size
    return None


def _image_size(path: Path) -> tuple[int, int] | None:
    try:
        from PIL import Image

        with Image.open(path) as im:
            return im.size
    except (OSError, ValueError):
        return None


def iphone_rgb_form(paths: ScenePaths, rgb_source: RgbSource = "auto") -> str:
    """``video``, ``extracted`` or ``mixed``: where the iPhone RGB comes from.

    ``auto``: extracted ``rgb/frame_%06d.jpg`` when that directory holds JPEGs (the bytes are
    packed as they are, nothing re-encoded), else ``rgb.mkv`` / ``rgb.mp4``; ``mixed`` when
    ``rgb/`` holds JPEGs and the video is there too: a frame whose JPEG is absent (the
    toolkit's COLMAP-only extraction writes the registered subset) is decoded from the video.
    """
    has_dir = paths.iphone_rgb_dir.is_dir() and any(paths.iphone_rgb_dir.glob("*.jpg"))
    has_video = paths.iphone_video.is_file()
    if rgb_source == "extracted" or (rgb_source == "auto" and has_dir):
        if not has_dir:
            raise DataError("no extracted RGB frames (rgb/*.jpg)", scene=paths.scene_id,
                            path=paths.iphone_rgb_dir)
        return "mixed" if rgb_source == "auto" and has_video else "extracted"
    if rgb_source not in ("auto", "video"):
        raise ValueError(f"unknown rgb source {rgb_source!r}")
    if not has_video:
        raise DataError("no iPhone RGB: neither rgb.mkv / rgb.mp4 nor extracted rgb/*.jpg",
                        scene=paths.scene_id, path=paths.iphone_video)
    return "video"


def frame_number(frame_id: str) -> int | None:
    """``frame_000123`` -> 123 (the video index the toolkit extracts it from), else None."""
    head, _, num = frame_id.rpartition("_")
    return int(num) if head and num.isdigit() else None


def read_iphone_frames(paths: ScenePaths, pose_source: PoseSource = "aligned",
                       rgb_source: RgbSource = "auto", distortion: bool = False,
                       numbering: FrameNumbering = "decode") -> list[Frame]:
    """iPhone frames in the order of ``pose_intrinsic_imu.json`` (positions = key order).

    ``aligned`` (default): ``aligned_pose`` (camera-to-world, OpenCV axes, mesh frame) and the
    3x3 ``intrinsic`` (PINHOLE, at the RGB size). ``colmap``: poses and the camera of
    ``iphone/colmap`` for the registered subset; the other frames are kept with the reason
    "not registered by colmap". The COLMAP camera is OPENCV (k1 k2 p1 p2); the toolkit treats
    the iPhone as a pinhole everywhere, and so does this reader unless ``distortion`` is set.
    RGB from the video, the extracted frames or both (:func:`iphone_rgb_form`); a posed frame
    past the end of the video keeps an ``image_problem``; video frames without a pose are never
    listed. ``numbering``: which video frame ``frame_%06d`` names: the n-th decoded frame
    (``decode``, the toolkit's ``extract_rgb_in_colmap``) or the frame of time slot n
    (``time``, the toolkit's constant-rate ``extract_rgb``; a slot inside a timestamp gap has
    no frame). Both agree when the video has no timestamp gap; depth.bin is indexed by n.
    """
    scene, pj = paths.scene_id, paths.iphone_poses
    if pose_source not in ("aligned", "colmap"):
        raise ValueError(f"unknown pose source {pose_source!r} (aligned, colmap)")
    d = _load_json(pj, scene)
    if not isinstance(d, dict) or not d:
        raise DataError("expected a non-empty object of frames", scene=scene, path=pj)
    keys = list(d.keys())
    form, video, n_video, (w, h), slot_index, jpgs = _iphone_rgb(paths, keys, rgb_source,
                                                                 numbering)
    has_masks = paths.iphone_mask_dir.is_dir()

    def frame(key, i, cam, T, problem):
        idx = frame_number(key)
        idx = i if idx is None else idx
        from_video = video is not None and (form == "video" or key not in jpgs)
        if from_video and slot_index is not None:  # time numbering over a video with gaps
            slot, idx = idx, slot_index.get(idx)
            img_problem = (None if idx is not None else
                           f"time slot {slot} has no frame in {video.name} (a timestamp gap, "
                           "or past the end)")
            idx = -1 if idx is None else idx
        elif from_video:
            img_problem = (f"past the end of {video.name} ({n_video} frames)"
                           if idx >= n_video else None)
        else:
            img_problem = None if key in jpgs else "missing image"
        return Frame(key, i, paths.iphone_rgb(key), cam, T, problem, False,
                     paths.iphone_depth(key), video if from_video else None,
                     idx if from_video else None, img_problem,
                     paths.iphone_mask(key) if has_masks else None)

    if pose_source == "colmap":
        return _iphone_colmap_frames(paths, keys, frame, distortion)
    return [frame(key, i, Camera.pinhole(K, w, h), T, problem)
            for i, (key, T, K, problem) in enumerate(_aligned_poses(d, keys, scene, pj))]


def _iphone_rgb(paths: ScenePaths, keys: list, rgb_source: RgbSource,
                numbering: FrameNumbering) -> tuple:
    """(form, video or None, its frame count, (width, height), time slot -> decode index or
    None, the frame ids rgb/ holds a JPEG of) of the iPhone RGB."""
    scene = paths.scene_id
    form = iphone_rgb_form(paths, rgb_source)
    video, n_video, size, slot_index = None, None, None, None
    if numbering not in ("decode", "time"):
        raise ValueError(f"unknown frame numbering {numbering!r} (decode, time)")
    jpgs = ({p.stem for p in paths.iphone_rgb_dir.glob("*.jpg") if p.is_file()}
            if form != "video" else set())
    if form == "mixed" and all(k in jpgs for k in keys):
        form = "extracted"  # every frame extracted: the video is not needed
    if form in ("video", "mixed"):
        from .streams import video_info

        info = video_info(paths.iphone_video, scene)
        video, n_video, size = paths.iphone_video, info.frames, (info.width, info.height)
        slot_index = _slot_index(info, numbering)
    if form != "video":
        size = first_image_size(paths.iphone_rgb(k) for k in keys if k in jpgs) or size
        if size is None:
            raise DataError("no readable RGB frame in iphone/rgb", scene=scene,
                            path=paths.iphone_rgb_dir)
    return form, video, n_video, size, slot_index, jpgs


def _slot_index(info, numbering: FrameNumbering) -> dict | None:
    """time slot -> decode index (``time`` numbering of a video with timestamp gaps), else
    None: the frame number is the decode index."""
    if numbering != "time" or not info.gaps or info.slots is None:
        return None
    return {int(t): i for i, t in enumerate(info.slots)}


def _aligned_poses(d: dict, keys: list, scene, pj) -> list[tuple]:
    """(key, cam_to_world, K, problem) per record of pose_intrinsic_imu.json; a frame with a
    broken record keeps the first finite intrinsic and a reason to be dropped."""
    fallback, parsed = None, []
    for key in keys:
        rec = d[key]
        T = _matrix(rec.get("aligned_pose") if isinstance(rec, dict) else None, (4, 4))
        K = _matrix(rec.get("intrinsic") if isinstance(rec, dict) else None, (3, 3))
        if K is not None and fallback is None:
            fallback = K
        parsed.append((key, T, K))
    if fallback is None:
        raise DataError("no frame has a finite 3x3 intrinsic", scene=scene, path=pj)
    out = []
    for key, T, K in parsed:
        problem = "no valid 4x4 aligned_pose" if T is None else pose_problem(T)
        if T is None:
            T = np.full((4, 4), np.nan)
        if K is None:
            problem = problem or "no finite 3x3 intrinsic"
            K = fallback
        out.append((key, T, K, problem))
    return out


def _iphone_colmap_frames(paths: ScenePaths, keys: list, frame, distortion: bool) -> list[Frame]:
    scene = paths.scene_id
    images_txt = paths.iphone_colmap / "images.txt"
    cams = read_colmap_cameras(paths.iphone_colmap / "cameras.txt", scene)
    if not distortion:  # the toolkit's iPhone camera: fx fy cx cy of cameras.txt, no k1 k2 p1 p2
        cams = {cid: Camera("PINHOLE", c.width, c.height, (c.fx, c.fy, c.cx, c.cy))
                for cid, c in cams.items()}
    pos = {k: i for i, k in enumerate(keys)}
    registered = {}
    for name, cid, T, problem in read_colmap_images(images_txt, scene):
        fid = Path(strip_image_prefix(name)).stem
        if fid not in pos:
            raise DataError(f"colmap image {name} is not in pose_intrinsic_imu.json",
                            scene=scene, path=images_txt)
        if cid not in cams:
            raise DataError(f"image {name} names unknown camera {cid}", scene=scene,
                            path=images_txt)
        registered[fid] = (cams[cid], T, problem or pose_problem(T))
    if not registered:
        raise DataError("colmap registered no image", scene=scene, path=images_txt)
    any_cam = next(iter(registered.values()))[0]
    frames = []
    for i, key in enumerate(keys):
        if key in registered:
            cam, T, problem = registered[key]
        else:
            cam, T, problem = any_cam, np.full((4, 4), np.nan), "not registered by iphone/colmap"
        frames.append(frame(key, i, cam, T, problem))
    return frames


def strip_image_prefix(name: str) -> str:
    """A colmap image name without the ``dslr/`` or ``video/`` prefix some releases carry."""
    for prefix in ("dslr/", "video/", "iphone/", "rgb/"):
        if name.startswith(prefix):
            return name[len(prefix):]
    return name


def _matrix(value, shape) -> np.ndarray | None:
    """value as a float64 array of ``shape`` with finite entries, else None (K) / as is (T)."""
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if m.shape != shape:
        return None
    if shape == (3, 3) and not np.all(np.isfinite(m)):
        return None
    return m


def read_dslr_frames(paths: ScenePaths, source: Literal["colmap", "nerfstudio"] = "colmap",
                     include_test: bool = True) -> list[Frame]:
    """DSLR frames sorted by image name, with the fisheye camera of ``dslr/colmap``.

    ``colmap`` poses: ``images.txt`` (world-to-camera, inverted here). ``nerfstudio``: the
    toolkit's ``transform_matrix`` with its axis permutation inverted exactly. ``is_bad`` comes
    from ``transforms.json`` when the file exists.
    """
    scene = paths.scene_id
    ns = _load_json(paths.dslr_transforms, scene) if paths.dslr_transforms.is_file() else None
    ns_frames = _nerfstudio_frames(ns, include_test, scene, paths.dslr_transforms)
    if source == "nerfstudio":
        if ns is None:
            raise DataError("file not found", scene=scene, path=paths.dslr_transforms)
        cam = _nerfstudio_camera(ns, scene, paths.dslr_transforms)
        items = []
        for name, fr in ns_frames.items():
            M = _matrix(fr.get("transform_matrix"), (4, 4))
            if M is None:
                items.append((name, cam, np.full((4, 4), np.nan), "no valid 4x4 transform_matrix"))
                continue
            T = scannetpp_nerfstudio_to_c2w(M)
            items.append((name, cam, T, pose_problem(T)))
    else:
        cams = read_colmap_cameras(paths.dslr_colmap / "cameras.txt", scene)
        items = []
        for name, cid, T, problem in read_colmap_images(paths.dslr_colmap / "images.txt", scene):
            if cid not in cams:
                raise DataError(f"image {name} names unknown camera {cid}", scene=scene,
                                path=paths.dslr_colmap / "images.txt")
            items.append((strip_image_prefix(name), cams[cid], T, problem or pose_problem(T)))
    items.sort(key=lambda it: it[0])
    frames = []
    has_masks = paths.dslr_mask_dir.is_dir()
    for i, (name, cam, T, problem) in enumerate(items):
        is_bad = ns_frames.get(name, {}).get("is_bad", False) is True
        img = paths.dslr_images_dir / name
        mask = paths.dslr_mask_dir / f"{Path(name).stem}.png" if has_masks else None
        frames.append(Frame(Path(name).stem, i, img, cam, T, problem, is_bad,
                            image_problem=None if img.is_file() else "missing image",
                            mask_path=mask))
    return frames


def _nerfstudio_frames(ns, include_test: bool, scene, path) -> dict:
    """image name -> frame record of a transforms.json (validated: DataError naming the file)."""
    if ns is None:
        return {}
    if not isinstance(ns, dict):
        raise DataError("transforms.json is not a JSON object", scene=scene, path=path)
    out = {}
    for key in ("frames", "test_frames") if include_test else ("frames",):
        recs = ns.get(key, [])
        if not isinstance(recs, list):
            raise DataError(f"transforms.json {key!r} is not a list", scene=scene, path=path)
        for k, fr in enumerate(recs):
            if not isinstance(fr, dict) or not isinstance(fr.get("file_path"), str):
                raise DataError(f"transforms.json {key}[{k}] has no file_path", scene=scene,
                                path=path)
            out[Path(strip_image_prefix(fr["file_path"])).name] = fr
    return out


def _nerfstudio_camera(ns: dict, scene, path) -> Camera:
    model = ns.get("camera_model", "OPENCV_FISHEYE")
    try:
        base = tuple(float(ns[k]) for k in ("fl_x", "fl_y", "cx", "cy"))
        w, h = int(ns["w"]), int(ns["h"])
        extra = {"OPENCV_FISHEYE": ("k1", "k2", "k3", "k4"),
                 "OPENCV": ("k1", "k2", "p1", "p2")}.get(model, ())
        params = base + tuple(float(ns.get(k, 0.0)) for k in extra)
    except KeyError as exc:
        raise DataError(f"transforms.json lacks {exc}", scene=scene, path=path)
    except (TypeError, ValueError, OverflowError) as exc:
        raise DataError(f"transforms.json camera is malformed ({exc})", scene=scene, path=path)
    try:
        return Camera(str(model), w, h, params)
    except DataError as exc:
        raise DataError(exc.detail, scene=scene, path=path)


def read_frames(paths: ScenePaths, camera: Stream, pose_source: PoseSource = "aligned",
                rgb_source: RgbSource = "auto", distortion: bool = False,
                numbering: FrameNumbering = "decode") -> list[Frame]:
    """The frames of one stream (``pose_source``, ``rgb_source``, ``distortion`` and
    ``numbering`` apply to the iPhone)."""
    if camera == "iphone":
        return read_iphone_frames(paths, pose_source, rgb_source, distortion, numbering)
    if camera == "dslr":
        return read_dslr_frames(paths)
    raise ValueError(f"unknown camera stream {camera!r}")


# ---------------------------------------------------------------------------------------------
# one scene

@dataclass(frozen=True)
class ScannetppSource:
    """ScanNet++ scenes under ``root`` with the reader's policies: the runner's scene source
    (:class:`instrack.runner.SceneSource`)."""

    root: str
    overlap: OverlapPolicy = "smallest"
    """which segGroup owns a vertex listed in several"""
    face_policy: FacePolicy = "majority"
    """face -> object rule: the object of most of its vertices, or of its first vertex"""
    pose_source: PoseSource = "aligned"
    """iPhone poses: aligned_pose of pose_intrinsic_imu.json, or iphone/colmap (the toolkit's
    own; unregistered frames are dropped)"""
    rgb_source: RgbSource = "auto"
    """iPhone RGB: decoded from rgb.mkv / rgb.mp4, or extracted rgb/*.jpg; auto = extracted
    frames when rgb/ holds JPEGs, each missing one decoded from the video"""
    iphone_distortion: bool = False
    """with --pose-source colmap: apply the k1 k2 p1 p2 of iphone/colmap/cameras.txt (the
    toolkit treats the iPhone as a pinhole)"""
    frame_numbering: FrameNumbering = "decode"
    """which rgb.mkv frame frame_%06d names when the video has timestamp gaps: the n-th decoded
    frame (decode) or the frame of time slot n (time, the toolkit's constant-rate ffmpeg
    extraction); frames.json records the gaps and each frame's rgb_fit"""

    def open(self, scene_id: str) -> "Scene":
        return Scene(Path(self.root), scene_id, self.overlap, self.face_policy,
                     self.pose_source, self.rgb_source, self.iphone_distortion,
                     self.frame_numbering)

    def policies(self) -> dict:
        return {"overlap": self.overlap, "face": self.face_policy, "pose_source": self.pose_source,
                "rgb_source": self.rgb_source, "iphone_distortion": self.iphone_distortion,
                "frame_numbering": self.frame_numbering}

    def input_bytes(self, scene_id: str) -> int:
        return ScenePaths(Path(self.root), scene_id).mesh.stat().st_size


@dataclass
class Scene:
    """Lazy accessors over one scene's files (each file read once)."""

    root: Path
    scene_id: str
    overlap: OverlapPolicy = "smallest"
    face_policy: FacePolicy = "majority"
    pose_source: PoseSource = "aligned"
    rgb_source: RgbSource = "auto"
    iphone_distortion: bool = False
    frame_numbering: FrameNumbering = "decode"
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def paths(self) -> ScenePaths:
        return ScenePaths(Path(self.root), self.scene_id)

    def mesh(self) -> Mesh:
        if "mesh" not in self._cache:
            self._cache["mesh"] = read_mesh(self.paths.mesh, self.scene_id)
        return self._cache["mesh"]

    def cached(self, key, make):
        """``make()``, once per scene object: what stages of one chain share (the mesh's ray
        caster and its acceleration structure)."""
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def annotation(self) -> Annotation:
        if "anno" not in self._cache:
            mesh = self.mesh()
            seg = read_segments(self.paths.segments, mesh.n_vertices, self.scene_id)
            skipped: list = []
            groups = read_annotation(self.paths.segments_anno, self.scene_id, skipped)
            anno = resolve_objects(
                groups, seg, mesh.faces, overlap=self.overlap, face_policy=self.face_policy,
                scene=self.scene_id, path=self.paths.segments_anno)
            self._cache["anno"] = dataclasses.replace(anno, skipped_groups=tuple(skipped))
        return self._cache["anno"]

    def frames(self, camera: Stream = "iphone") -> list[Frame]:
        key = ("frames", camera)
        if key not in self._cache:
            self._cache[key] = read_frames(self.paths, camera, self.pose_source,
                                           self.rgb_source, self.iphone_distortion,
                                           self.frame_numbering)
        return self._cache[key]

    def input_files(self, camera: Stream) -> dict[str, Path]:
        """The raw files a pipeline run over this scene depends on (for checksums)."""
        p = self.paths
        files = {"mesh": p.mesh, "segments": p.segments, "segments_anno": p.segments_anno}
        if camera == "iphone":
            files["poses"] = p.iphone_poses
            form = iphone_rgb_form(p, self.rgb_source)
            if form in ("extracted", "mixed"):
                files["rgb_listing"] = p.iphone_rgb_dir
            if form in ("video", "mixed"):
                files["rgb_video"] = p.iphone_video
            if self.pose_source == "colmap":
                files["colmap_cameras"] = p.iphone_colmap / "cameras.txt"
                files["colmap_images"] = p.iphone_colmap / "images.txt"
            for k, q in (("depth_bin", p.iphone_depth_bin), ("mask_video", p.iphone_mask_video),
                         ("depth_listing", p.iphone_depth_dir),
                         ("mask_listing", p.iphone_mask_dir)):
                if q.exists():
                    files[k] = q
        else:
            if p.dslr_images_dir.is_dir():
                files["image_listing"] = p.dslr_images_dir
            files["colmap_cameras"] = p.dslr_colmap / "cameras.txt"
            files["colmap_images"] = p.dslr_colmap / "images.txt"
            if p.dslr_transforms.is_file():
                files["transforms"] = p.dslr_transforms
            if p.dslr_mask_dir.is_dir():
                files["mask_listing"] = p.dslr_mask_dir
        return files


# ---------------------------------------------------------------------------------------------
# pixels: RGB, anonymization masks and sensor depth of chosen frames, in one pass per stream
@dataclass
class FrameData:
    """The decoded inputs of one frame.

    rgb: (H, W, 3) uint8 BGR at the camera's size, or None with ``problem`` saying why.
    valid: (H, W) bool anonymization mask (True = usable pixel), or None when the scene has
    no masks. depth_mm: (192, 256) uint16 LiDAR depth, 0 = invalid, or None (DSLR, or none
    on disk).
    """

    frame: Frame
    rgb: np.ndarray | None
    problem: str | None = None
    valid: np.ndarray | None = None
    depth_mm: np.ndarray | None = None
    rgb_sha256: str | None = None
    """sha256 of the extracted image's bytes (None for video frames): what was decoded"""


def depth_form(paths: ScenePaths) -> str | None:
    """``png`` (extracted ``depth/``), ``bin`` (``depth.bin``) or None: the iPhone depth."""
    if paths.iphone_depth_dir.is_dir() and any(paths.iphone_depth_dir.glob("*.png")):
        return "png"
    return "bin" if paths.iphone_depth_bin.is_file() else None


def mask_form(paths: ScenePaths, camera: Stream) -> str | None:
    """``png`` (extracted masks), ``video`` (``rgb_mask.mkv``) or None."""
    if camera == "dslr":
        return "png" if paths.dslr_mask_dir.is_dir() else None
    if paths.iphone_mask_dir.is_dir():
        return "png"
    return "video" if paths.iphone_mask_video.is_file() else None


class _Lockstep:
    """Pulls ``(index, value)`` items from a sorted stream up to a wanted index."""

    def __init__(self, it):
        self.it, self.head = iter(it), None

    def get(self, index: int):
        while self.head is None or self.head[0] < index:
            try:
                self.head = next(self.it)
            except StopIteration:
                self.head = (float("inf"), None)
        return self.head[1] if self.head[0] == index else None


def iter_frame_data(paths: ScenePaths, frames: list[Frame], camera: Stream, *, rgb: bool = True,
                    masks: bool = True, depth: bool = True):
    """Yield a :class:`FrameData` per frame, iPhone frames in frame-number order (the order of
    the video and of depth.bin), DSLR frames in source order. Each video and depth.bin is read
    in one sequential pass; an unreadable image is a ``problem`` of its frame, never an
    exception; a broken depth.bin or mask video raises DataError naming the file."""
    from . import streams
    from .codecs import read_png_map

    scene = paths.scene_id

    def number(f):
        n = frame_number(f.frame_id) if camera == "iphone" else None
        return f.position if n is None else n

    frames = sorted(frames, key=number)  # video indices and depth.bin indices both increase
    key = [f.video_index if f.video_index is not None else number(f) for f in frames]
    dkey = [number(f) for f in frames]  # depth.bin is indexed by the frame's own number
    video = next((f.video for f in frames if f.video is not None), None) if rgb else None
    rgb_stream = (_Lockstep(streams.iter_video_frames(
        video, [k for f, k in zip(frames, key) if f.video is not None and k >= 0], scene))
        if video is not None else None)
    mform = mask_form(paths, camera) if masks else None
    mask_stream = (_Lockstep(streams.iter_video_frames(paths.iphone_mask_video,
                                                       [k for k in key if k >= 0], scene,
                                                       gray=True))
                   if mform == "video" else None)
    dform = depth_form(paths) if depth and camera == "iphone" else None
    depth_stream = (_Lockstep(streams.iter_depth_bin(paths.iphone_depth_bin, dkey, scene))
                    if dform == "bin" else None)
    for f, k, dk in zip(frames, key, dkey):
        img, problem, sha = (_frame_rgb(f, k, rgb_stream, video) if rgb and f.image_problem is None
                             else (None, f.image_problem, None))
        valid, mask_problem = _frame_mask(f, k, mform, mask_stream, paths)
        d = None
        if dform == "png":
            try:  # an unreadable or 8-bit depth PNG is a frame without depth
                d = read_png_map(paths.iphone_depth(f.frame_id), np.uint16)
            except DataError:
                d = None
        elif depth_stream is not None:
            d = depth_stream.get(dk)
        yield FrameData(f, img, problem or mask_problem, valid, d,
                        sha if img is not None else None)


def _frame_rgb(f: Frame, k: int, rgb_stream, video) -> tuple:
    """(BGR image or None, problem or None, sha256 of the source file or None) of a frame."""
    import cv2

    img, problem, sha = None, None, None
    if f.video is not None:
        img = rgb_stream.get(k)
        if img is None:
            problem = f"not decoded from {video.name}"
    else:
        try:
            raw = Path(f.image_path).read_bytes()
        except OSError:
            raw = b""
        img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR) if raw else None
        if img is None:
            problem = f"unreadable image {f.image_path.name}"
        else:
            sha = sha256_bytes(raw)
    if img is not None and img.shape[:2] != (f.camera.height, f.camera.width):
        problem = (f"image is {img.shape[1]}x{img.shape[0]}, the camera says "
                   f"{f.camera.width}x{f.camera.height}")
        img = None
    return img, problem, sha


def _frame_mask(f: Frame, k: int, mform, mask_stream, paths) -> tuple:
    """(anonymization mask as bool at the camera's size or None, problem or None)."""
    import cv2

    m, problem = None, None
    if mform == "png" and f.mask_path is not None:
        m = cv2.imread(str(f.mask_path), cv2.IMREAD_GRAYSCALE)
        if m is None:
            problem = f"unreadable anonymization mask {Path(f.mask_path).name}"
    elif mask_stream is not None:
        m = mask_stream.get(k)
        if m is None:
            problem = f"no frame {k} in {paths.iphone_mask_video.name}"
    valid = None if m is None else m >= 128
    if valid is not None and valid.shape != (f.camera.height, f.camera.width):
        valid = cv2.resize(valid.astype(np.uint8), (f.camera.width, f.camera.height),
                           interpolation=cv2.INTER_NEAREST).astype(bool)
    return valid, problem
