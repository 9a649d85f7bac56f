"""Where a ScanNet++ scene's files are, the split lists, and which scenes a run selects.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ..errors import DataError

OverlapPolicy = Literal["smallest", "last", "first"]


PoseSource = Literal["aligned", "colmap"]


RgbSource = Literal["auto", "video", "extracted"]


FrameNumbering = Literal["decode", "time"]


FacePolicy = Literal["majority", "first_vertex"]


Stream = Literal["iphone", "dslr"]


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
