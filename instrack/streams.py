"""The iPhone streams as ScanNet++ ships them: ``rgb.mkv`` / ``rgb_mask.mkv`` and ``depth.bin``.

Conventions (from the toolkit's extraction, ``docs/scannetpp-release.md``):

* Video frame ``frame_%06d`` is the n-th DECODED frame of the stream counting from 0 (the
  toolkit extracts with ``ffmpeg -start_number 0`` and selects ``eq(n, K)``). Decoding is
  sequential: :func:`iter_video_frames` walks the stream once and converts only the frames
  asked for (a frame that is not asked for is decoded, as its successors may depend on it,
  but never converted to RGB).
* ``rgb_mask.mkv``: anonymization masks, 255 = valid, 0 = anonymized; decoded to gray and
  thresholded at 128 (the stream is lossy).
* ``depth.bin``: 256x192 LiDAR depth per frame, 0 = invalid, in one of three encodings, tried
  in this order: ``deflate-f32`` (the whole file one raw-deflate stream of float32 metres,
  (N, 192, 256)), else per frame a 4-byte little-endian size and that many bytes, either
  ``lz4-u16`` (an lz4 block of uint16 millimetres) or ``deflate-f32-frames`` (a raw-deflate
  stream of float32 metres). Every reader returns uint16 millimetres; float metres are
  converted as the toolkit's extraction does (``(depth * 1000).astype(np.uint16)``: float32,
  truncated), so the bytes equal the toolkit's extracted ``depth/frame_%06d.png``.

Video decoding uses PyAV (FFmpeg's libraries): it counts frames exactly by demuxing packets
without decoding (OpenCV's ``CAP_PROP_FRAME_COUNT`` is container metadata, an estimate in
Matroska), decodes H.264 and HEVC, and lets the decoder use both cores.
"""

from __future__ import annotations

import struct
import zlib
from contextlib import contextmanager
from fractions import Fraction
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from .codecs import sensor_depth_to_mm
from .errors import DataError

DEPTH_W, DEPTH_H = 256, 192
DEPTH_ENCODINGS = ("deflate-f32", "lz4-u16", "deflate-f32-frames")


def _av():
    try:
        import av
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise ImportError("reading rgb.mkv needs PyAV: pip install av") from exc
    return av


# ---------------------------------------------------------------------------------------------
# video
@dataclass(frozen=True)
class VideoInfo:
    """What a video file holds: ``frames`` decoded-frame count (packets with data), size, codec.

    fps: the stream's frame rate; slots: (frames,) int64 time slot of each decoded frame in
    presentation order, ``round((pts - pts_0) * time_base * fps)`` (None when the packets carry
    no timestamps); gaps: ``(decode index of the frame before the gap, missing slots)`` per
    timestamp gap. Without gaps the decode index and the time slot are the same number.
    """

    path: Path
    frames: int
    width: int
    height: int
    codec: str
    fps: float | None = None
    gaps: tuple = ()
    slots: np.ndarray | None = field(default=None, repr=False, compare=False)
    #: (frames,) int64 packet timestamps in presentation order (None when some packet has
    #: none, or two share one): frame k is the one whose pts is ``pts[k]``
    pts: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def missing_slots(self) -> int:
        return sum(k for _, k in self.gaps)


def _slots(pts: list, time_base, fps) -> np.ndarray | None:
    """Time slot per frame (presentation order) from packet timestamps."""
    if not pts or any(p is None for p in pts) or not time_base:
        return None
    t = np.sort(np.asarray(pts, np.int64))
    if not fps:  # no declared rate: the median step
        d = np.diff(t)
        step = float(np.median(d[d > 0])) * float(time_base) if np.any(d > 0) else 0
        fps = 1.0 / step if step else None
    if not fps:
        return None
    return np.rint((t - t[0]) * float(time_base) * float(fps)).astype(np.int64)


_INFO: dict = {}


def video_info(path: Path, scene: str | None = None) -> VideoInfo:
    """Frame count and timestamp gaps (by demuxing, no decoding), size and codec of a video;
    the reader and the raster stage of one scene ask for it in the same process, so the last
    file's answer is kept (keyed by path, size and mtime: a changed file is read again)."""
    path = Path(path)
    try:
        st = path.stat()
        key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    except OSError:
        key = None
    if key is not None and key in _INFO:
        return _INFO[key]
    info = _read_video_info(path, scene)
    if key is not None:
        if len(_INFO) >= 4:  # a scene's rgb and mask videos, and a neighbour's
            _INFO.pop(next(iter(_INFO)))
        _INFO[key] = info
    return info


def _read_video_info(path: Path, scene) -> VideoInfo:
    av = _av()
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise DataError("no video stream", scene=scene, path=path)
            st = c.streams.video[0]
            pts = [p.pts for p in c.demux(st) if p.size]
            rate = st.average_rate or st.guessed_rate
            fps = float(rate) if rate else None
            slots = _slots(pts, st.time_base, fps)
            gaps = ()
            if slots is not None and len(slots) > 1:
                step = np.diff(slots)
                at = np.flatnonzero(step > 1)
                gaps = tuple((int(i), int(step[i] - 1)) for i in at)
            order = (np.sort(np.asarray(pts, np.int64))
                     if pts and all(p is not None for p in pts) else None)
            if order is not None and len(order) > 1 and not np.all(np.diff(order) > 0):
                order = None  # repeated timestamps: pts cannot name a frame
            return VideoInfo(path, len(pts), st.codec_context.width, st.codec_context.height,
                             st.codec_context.name, fps, gaps, slots, order)
    except DataError:
        raise
    except (av.FFmpegError, OSError, ValueError) as exc:
        raise DataError(f"cannot read video ({exc})", scene=scene, path=path)


def iter_video_frames(path: Path, indices: Iterable[int], scene: str | None = None,
                      gray: bool = False) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(index, image)`` for the wanted frame indices, in increasing order, in ONE pass.

    image: (H, W, 3) uint8 BGR, or (H, W) uint8 with ``gray``. Frame k is the k-th decoded
    frame (the toolkit's ``select=eq(n,k)``). Indices past the end of the stream are not
    yielded (the caller reports them); a decoding error raises DataError.

    Frames no reference points at and nobody wants are not decoded (the decoder's
    ``skip_frame = NONREF`` set per packet; a reference frame is always decoded, so every
    wanted frame comes out with the same pixels): with x264's defaults that is most
    B-frames, 45% of a mask video's frames. The frames are then named by their timestamps
    (``VideoInfo.pts``); a video whose packets carry none, or repeat one, or whose decoded
    frames carry none, is decoded whole.
    """
    av = _av()
    want = sorted(set(int(i) for i in indices))
    if not want:
        return
    path = Path(path)
    k = 0
    try:
        for n, frame in _frames(av, path, video_info(path, scene).pts, set(want)):
            if n == want[k]:
                yield n, frame.to_ndarray(format="gray" if gray else "bgr24")
                k += 1
                if k == len(want):
                    return
            elif n > want[k]:
                raise DataError(f"frame {want[k]} not decoded (frame {n} came next)",
                                scene=scene, path=path)
    except (av.FFmpegError, OSError, ValueError) as exc:
        raise DataError(f"cannot decode video frame {want[min(k, len(want) - 1)]} ({exc})",
                        scene=scene, path=path)


class _NoTimestamps(Exception):
    """The first decoded frame has no timestamp: frames cannot be named by theirs."""


def _frames(av, path: Path, pts: np.ndarray | None, want: set) -> Iterator:
    """``(index, frame)`` in presentation order: by timestamp, skipping the unwanted
    non-reference frames, when ``pts`` names the frames; else every frame, counted."""
    if pts is not None:
        with _opened(av, path) as (c, st):
            try:
                yield from _skipping_frames(c, st, pts, want)
                return
            except _NoTimestamps:  # raised before any frame was yielded
                pass
    with _opened(av, path) as (c, st):
        yield from enumerate(c.decode(st))


@contextmanager
def _opened(av, path: Path):
    """``(container, its first video stream)``, decoded on the decoder's own threads."""
    with av.open(str(path)) as c:
        st = c.streams.video[0]
        st.thread_type = "AUTO"
        yield c, st


def _skipping_frames(container, st, pts: np.ndarray, want: set) -> Iterator:
    """``(index, frame)`` of the decoded frames (indices by timestamp), the non-reference
    frames nobody wants skipped; stops after the last wanted frame."""
    wanted_pts = {int(pts[i]) for i in want if i < len(pts)}
    index = {int(p): i for i, p in enumerate(pts)}
    cc = st.codec_context
    last, first = max(want), True
    for packet in container.demux(st):
        if packet.size:
            cc.skip_frame = "DEFAULT" if packet.pts in wanted_pts else "NONREF"
        for frame in cc.decode(packet if packet.size else None):
            if frame.pts is None and first:
                raise _NoTimestamps
            first = False
            i = index.get(frame.pts)
            if i is None:
                raise ValueError(f"a decoded frame's timestamp {frame.pts} is no packet's")
            yield i, frame
            if i >= last:
                return


# ---------------------------------------------------------------------------------------------
# depth.bin
FRAME_BYTES_U16 = DEPTH_W * DEPTH_H * 2
FRAME_BYTES_F32 = DEPTH_W * DEPTH_H * 4


def _m_to_mm(d: np.ndarray) -> np.ndarray:
    """A sensor's float32 metres -> uint16 mm, the toolkit's conversion (truncated)."""
    return sensor_depth_to_mm(d)


def detect_depth_encoding(path: Path, scene: str | None = None) -> str:
    """Which of :data:`DEPTH_ENCODINGS` a depth.bin uses.

    The per-frame forms are checked first, as their test is exact (the first frame decodes to
    exactly one 256x192 frame); raw deflate has no header, so garbage can decode for a few
    bytes and the whole-stream test only looks at the first 64 KiB.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError("file not found", scene=scene, path=path)
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if len(head) < 4:
        raise DataError(f"depth.bin is {len(head)} bytes long", scene=scene, path=path)
    size = struct.unpack("<I", head[:4])[0]
    payload = b""
    if size <= 4 * FRAME_BYTES_F32:  # a frame never compresses to more than its raw size
        with open(path, "rb") as f:
            payload = f.read(4 + size)[4:]
    try:
        import lz4.block

        if len(lz4.block.decompress(payload, uncompressed_size=FRAME_BYTES_U16)) == \
                FRAME_BYTES_U16:
            return "lz4-u16"
    except Exception:  # lz4 raises LZ4BlockError, a plain Exception subclass
        pass
    try:
        if len(zlib.decompress(payload, -15)) == FRAME_BYTES_F32:
            return "deflate-f32-frames"
    except zlib.error:
        pass
    d = zlib.decompressobj(-15)
    try:
        out = d.decompress(head, FRAME_BYTES_F32)
        if len(out) >= min(FRAME_BYTES_F32, 4096) or (d.eof and out):
            return "deflate-f32"
    except zlib.error:
        pass
    raise DataError("depth.bin is in none of the three known encodings (raw-deflate float32 "
                    "stream, per-frame lz4 uint16, per-frame raw-deflate float32)",
                    scene=scene, path=path)


def _iter_sized(path: Path, scene) -> Iterator[tuple[int, bytes]]:
    with open(path, "rb") as f:
        n = 0
        while True:
            head = f.read(4)
            if not head:
                return
            if len(head) < 4:
                raise DataError(f"depth.bin is truncated inside the size of frame {n}",
                                scene=scene, path=path)
            size = struct.unpack("<I", head)[0]
            payload = f.read(size)
            if len(payload) < size:
                raise DataError(f"depth.bin is truncated inside frame {n} ({len(payload)} of "
                                f"{size} bytes)", scene=scene, path=path)
            yield n, payload
            n += 1


def iter_depth_bin(path: Path, indices: Iterable[int] | None = None, scene: str | None = None,
                   encoding: str | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(index, (192, 256) uint16 mm)`` for the wanted frames (all when None), streaming.

    A truncated or corrupt file raises DataError naming the frame; indices past the end are
    not yielded.
    """
    path = Path(path)
    enc = encoding or detect_depth_encoding(path, scene)
    want = None if indices is None else sorted(set(int(i) for i in indices))
    if want is not None and not want:
        return
    wset = None if want is None else set(want)
    last = None if want is None else want[-1]
    if enc == "deflate-f32":
        yield from _iter_deflate_stream(path, wset, last, scene)
        return
    import lz4.block

    for n, payload in _iter_sized(path, scene):
        if last is not None and n > last:
            return
        if wset is not None and n not in wset:
            continue
        try:
            if enc == "lz4-u16":
                raw = lz4.block.decompress(payload, uncompressed_size=FRAME_BYTES_U16)
                img = np.frombuffer(raw, "<u2").reshape(DEPTH_H, DEPTH_W).astype(np.uint16)
            else:
                raw = zlib.decompress(payload, -15)
                img = _m_to_mm(np.frombuffer(raw, "<f4").reshape(DEPTH_H, DEPTH_W))
        except Exception as exc:  # zlib.error, LZ4BlockError, ValueError (wrong size)
            raise DataError(f"depth.bin frame {n} does not decode ({exc})", scene=scene,
                            path=path)
        yield n, img


def _iter_deflate_stream(path: Path, wset, last, scene):
    d = zlib.decompressobj(-15)
    buf, n = bytearray(), 0
    with open(path, "rb") as f:
        while True:
            chunk = f.read(1 << 20)
            try:
                buf += d.decompress(chunk) if chunk else d.flush()
            except zlib.error as exc:
                raise DataError(f"depth.bin does not decode near frame {n} ({exc})",
                                scene=scene, path=path)
            while len(buf) >= FRAME_BYTES_F32:
                if wset is None or n in wset:
                    img = np.frombuffer(bytes(buf[:FRAME_BYTES_F32]), "<f4")
                    yield n, _m_to_mm(img.reshape(DEPTH_H, DEPTH_W))
                del buf[:FRAME_BYTES_F32]
                n += 1
                if last is not None and n > last:
                    return
            if not chunk:
                break
    if not d.eof:
        raise DataError(f"depth.bin is truncated (the deflate stream ends inside frame {n})",
                        scene=scene, path=path)
    if buf:
        raise DataError(f"depth.bin ends with {len(buf)} bytes of a partial frame {n}",
                        scene=scene, path=path)


def count_depth_bin(path: Path, scene: str | None = None) -> tuple[str, int]:
    """(encoding, number of frames) of a depth.bin, streaming through it once (nothing kept)."""
    path = Path(path)
    enc = detect_depth_encoding(path, scene)
    if enc != "deflate-f32":
        return enc, sum(1 for _ in _iter_sized(path, scene))
    d, total = zlib.decompressobj(-15), 0
    with open(path, "rb") as f:
        try:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                total += len(d.decompress(chunk))
        except zlib.error as exc:
            raise DataError(f"depth.bin does not decode ({exc})", scene=scene, path=path)
    if not d.eof or total % FRAME_BYTES_F32:
        raise DataError("depth.bin is truncated", scene=scene, path=path)
    return enc, total // FRAME_BYTES_F32


def write_depth_bin(path: Path, frames_mm: list[np.ndarray], encoding: str = "lz4-u16") -> None:
    """Write (192, 256) frames as a depth.bin in one of the release encodings: uint16 mm, or
    float32 metres (the sensor's values, written as they are in the float encodings and
    converted as the toolkit converts them for lz4)."""
    import lz4.block

    def f32(m):
        return m.astype("<f4") if m.dtype == np.float32 else m.astype("<f4") / np.float32(1000)

    def u16(m):
        return sensor_depth_to_mm(m) if m.dtype == np.float32 else m.astype("<u2")

    parts = []
    if encoding == "deflate-f32":
        c = zlib.compressobj(6, zlib.DEFLATED, -15)
        for m in frames_mm:
            parts.append(c.compress(f32(m).tobytes()))
        parts.append(c.flush())
    else:
        for m in frames_mm:
            if encoding == "lz4-u16":
                payload = lz4.block.compress(u16(m).astype("<u2").tobytes(), store_size=False)
            elif encoding == "deflate-f32-frames":
                c = zlib.compressobj(6, zlib.DEFLATED, -15)
                payload = c.compress(f32(m).tobytes()) + c.flush()
            else:
                raise ValueError(f"unknown depth.bin encoding {encoding!r}")
            parts.append(struct.pack("<I", len(payload)) + payload)
    Path(path).write_bytes(b"".join(parts))


class VideoWriter:
    """Encode BGR (or gray) uint8 frames one at a time as H.264 (``crf``; yuv420p, or gray for
    masks) with PyAV: the release's ``rgb.mkv`` / ``rgb_mask.mkv`` form, for synthetic scenes."""

    def __init__(self, path: Path, fps: int = 60, gray: bool = False, crf: int = 17,
                 fast: bool = False):
        self.path, self.fps, self.gray, self.crf, self.fast = Path(path), fps, gray, crf, fast
        self._c = self._st = None
        self._slot = -1

    def write(self, img: np.ndarray, slot: int | None = None) -> None:
        """Encode one frame; ``slot``: its time slot (presentation time ``slot / fps``), by
        default the next one (a skipped slot is a timestamp gap, as a phone that drops frames
        leaves)."""
        av = _av()
        if self._c is None:
            # bitexact: no random segment UID or date in the Matroska header, so the same
            # frames give the same bytes
            self._c = av.open(str(self.path), "w", format="matroska",
                              container_options={"fflags": "+bitexact"})
            st = self._st = self._c.add_stream("libx264", rate=self.fps)
            st.height, st.width = img.shape[:2]
            st.pix_fmt = "gray" if self.gray else "yuv420p"
            # one encoder thread and x264's C code (asm=0): with x264's threads the first GOP's
            # bytes differed between runs of the same frames, and with its assembly (one
            # thread) a scene's stream differed between processes fed the same YUV planes in 2
            # of 3 runs; its C code is also the same on every CPU. A synthetic root must be
            # byte-identical. It costs 3.3x the encode (15 vs 4.5 ms a 384x288 frame).
            st.options = {"crf": str(self.crf), "preset": "veryfast", "threads": "1",
                          "x264-params": "asm=0"}
            st.codec_context.thread_count = 1
            if self.fast:  # not byte-identical: calibration scenes only (SynthConfig.fast_video)
                st.options = {"crf": str(self.crf), "preset": "veryfast"}
                st.codec_context.thread_count = 0
        fr = av.VideoFrame.from_ndarray(np.ascontiguousarray(img),
                                        format="gray" if self.gray else "bgr24")
        self._slot = self._slot + 1 if slot is None else int(slot)
        fr.pts = self._slot
        fr.time_base = Fraction(1, self.fps)
        for p in self._st.encode(fr):
            self._c.mux(p)

    def close(self) -> None:
        if self._c is not None:
            for p in self._st.encode():
                self._c.mux(p)
            self._c.close()
            self._c = None
