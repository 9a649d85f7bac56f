"""The pixels of chosen frames: RGB, anonymization masks and sensor depth, in one sequential pass
per stream (``rgb.mkv``, ``rgb_mask.mkv``, ``depth.bin``) or from the extracted files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DataError
from ..scene import Frame, FrameData
from ..units import sha256_bytes
from .frames import frame_number
from .layout import ScenePaths, Stream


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
    from .. import streams
    from ..codecs import read_png_map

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
