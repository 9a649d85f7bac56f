"""The frame lists of the two streams: iPhone (``pose_intrinsic_imu.json`` or ``iphone/colmap``;
RGB extracted or in ``rgb.mkv``) and DSLR (``dslr/colmap`` or ``nerfstudio/transforms.json``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np

from ..camera import Camera
from ..colmap import read_colmap_cameras, read_colmap_images
from ..errors import DataError
from ..geometry import pose_problem, scannetpp_nerfstudio_to_c2w
from ..inputs import load_json
from ..scene import Frame
from .layout import FrameNumbering, PoseSource, RgbSource, ScenePaths, Stream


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
    d = load_json(pj, scene)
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
        from ..streams import video_info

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
    ns = load_json(paths.dslr_transforms, scene) if paths.dslr_transforms.is_file() else None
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
