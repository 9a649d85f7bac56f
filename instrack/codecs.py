"""Codecs of the files a unit writes: depth in millimetres, the pixel-to-face stream, the PNG
maps.

* Depth: metres <-> uint16 millimetres, 0 = invalid (ScanNet++'s convention).
* Pixel-to-face (``*.p2f.zrle``): (H, W) int32, -1 = no hit, run-length encoded in row-major
  order and deflated (zlib container) as one stream of little-endian
  ``b"P2F1", uint32 H, W, N, int32 value_delta[N], uint32 run_length[N]``; run values are
  ``cumsum(value_delta)`` and the runs cover H * W pixels. Any zlib reader decodes it.
* PNG maps: standard greyscale PNGs (8- or 16-bit, one IDAT, no interlace), every row with the
  "sub" filter, written here from scanlines (the raster kernel makes them while it casts) and
  read by cv2, PIL or any PNG reader.

Deflate gives the same stream on every CPU for the same input, level and library version:
zlib-ng (the ``zlib-ng`` package, pinned; level 2) for every PNG map and libdeflate (the
``deflate`` package, which bundles a pinned libdeflate) for the pixel-to-face stream, each the
faster of the two on what it codes (benchmarks/raster.py: a 1920x1440 depth PNG 4 ms with
zlib-ng, 13 ms with libdeflate; the pixel-to-face stream 4 ms with libdeflate, 6 with zlib-ng).
Their CPU-specific code computes checksums, copies and match lengths, never which match is
taken (the same streams measured on this AVX-512 CPU and on an emulated AVX2 one). ISA-L, used
before, picks its match finder by the CPU at run time (AVX-512 hosts run another level-3
algorithm than AVX2 ones), so its bytes were not the same on every machine. Inflating is
ISA-L's (any zlib reader gives the same bytes back). The output is a plain zlib stream.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from .errors import DataError

P2F_MAGIC = b"P2F1"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


DEFLATE_LEVELS = range(0, 13)


#: zlib-ng's level for the PNG maps (level 1's quick strategy codes label maps 2.7x larger)
PNG_LEVEL = 2


def deflate(data, level: int = 1) -> bytes:
    """zlib-container deflate of ``data`` with libdeflate at ``level`` (0-12, 0: stored): the
    same bytes on every CPU for the same input, level and version."""
    if int(level) not in DEFLATE_LEVELS:
        raise ValueError(f"deflate level {level} outside libdeflate's 0..12")
    import deflate as libdeflate

    return libdeflate.zlib_compress(memoryview(data).cast("B"), int(level))


def deflate_png(data, level: int = 1) -> bytes:
    """zlib-container deflate of a PNG's scanlines with zlib-ng at :data:`PNG_LEVEL` (0:
    stored): the same bytes on every CPU for the same input and version."""
    from zlib_ng import zlib_ng

    return zlib_ng.compress(memoryview(data).cast("B"), PNG_LEVEL if level else 0)


def deflate_library() -> str:
    """The deflate encoders the maps are written with, for the card and doctor."""
    from importlib.metadata import version

    return (f"zlib-ng (zlib-ng {version('zlib-ng')}, level {PNG_LEVEL}) for the PNG maps, "
            f"libdeflate (deflate {version('deflate')}) for pixel-to-face: the same streams on "
            "every CPU")


def jpeg_library() -> str:
    """The JPEG encoder the RGB frames are written with, for the card and doctor."""
    import re

    import cv2

    m = re.search(r"JPEG:\s*(\S+) \(ver ([^)]+)\)", cv2.getBuildInformation())
    lib = f"{m.group(1).removeprefix('build-')} {m.group(2)}" if m else "unknown"
    return (f"OpenCV's {lib}, accurate integer DCT (libjpeg-turbo's SIMD paths give its C "
            "code's bytes)")


def inflate(data: bytes) -> bytes:
    from isal import isal_zlib

    return isal_zlib.decompress(data)


# ---------------------------------------------------------------------------------------------
# depth
def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Depth in metres -> uint16 millimetres (the on-disk convention; 0 = invalid), rounded half
    to even and clipped to 0..65535 (the raster kernel's ``to_mm`` gives the same values)."""
    if depth_m.dtype == np.float32:  # the same values, in place (no float64 copies)
        x = depth_m * np.float32(1000.0)
        np.rint(x, out=x)
        return np.clip(x, 0, 65535, out=x).astype(np.uint16)
    return np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)


def sensor_depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """A sensor's float32 metres -> uint16 mm exactly as the ScanNet++ toolkit extracts
    ``depth.bin`` (``iphone/prepare_iphone_data.py``: ``(depth * 1000).astype(np.uint16)``, a
    float32 product truncated toward zero), so a ``depth.bin`` read here and the toolkit's
    extracted ``depth/*.png`` hold the same bytes. Values that cast leaves to the platform
    (NaN, inf, negative, 65.536 m or more) are 0 = invalid."""
    x = np.asarray(depth_m, dtype=np.float32) * np.float32(1000.0)
    ok = np.isfinite(x) & (x >= 0) & (x < 65536)
    return np.where(ok, x, 0).astype(np.uint16)


def depth_to_m(depth_mm: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """uint16 millimetres -> float32 metres (0 stays 0 = invalid), into ``out`` when given."""
    if out is not None:
        return np.divide(depth_mm, np.float32(1000.0), out=out, dtype=np.float32)
    d = np.asarray(depth_mm).astype(np.float32)
    d /= np.float32(1000.0)
    return d


# ---------------------------------------------------------------------------------------------
# pixel-to-face
def map_runs(face_id: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) int32 -> its row-major runs (values int32, lengths uint32)."""
    flat = face_id.ravel()
    starts = np.concatenate([np.zeros(1, np.int64), np.flatnonzero(flat[1:] != flat[:-1]) + 1])
    lengths = np.diff(np.append(starts, flat.size)).astype(np.uint32)
    return flat[starts].astype(np.int32), lengths


def encode_p2f_runs(height: int, width: int, values: np.ndarray, lengths: np.ndarray,
                    level: int = 1) -> bytes:
    """The P2F1 bytes of a map given as its runs (neighbouring values may not be equal)."""
    if int(lengths.sum()) != height * width:
        raise ValueError("pixel-to-face runs do not cover the image")
    deltas = np.empty(len(values), "<i4")  # neighbouring runs hold nearby faces
    if len(values):
        deltas[0] = values[0]
        np.subtract(values[1:], values[:-1], out=deltas[1:])
    header = P2F_MAGIC + np.array([height, width, len(values)], "<u4").tobytes()
    return deflate(b"".join([header, deltas.tobytes(), np.asarray(lengths, "<u4").tobytes()]),
                   level)


def decode_p2f(data: bytes) -> np.ndarray:
    """P2F1 bytes -> (H, W) int32 (ValueError on anything else)."""
    try:
        raw = inflate(data)
    except Exception as exc:
        raise ValueError(f"pixel-to-face payload does not inflate ({exc})") from None
    if raw[:4] != P2F_MAGIC or len(raw) < 16:
        raise ValueError("not a P2F1 pixel-to-face payload")
    h, w, n = (int(x) for x in np.frombuffer(raw[4:16], "<u4"))
    if len(raw) != 16 + 8 * n:
        raise ValueError(f"pixel-to-face payload has {len(raw)} bytes, expected {16 + 8 * n}")
    dvals = np.frombuffer(raw[16:16 + 4 * n], "<i4")
    lengths = np.frombuffer(raw[16 + 4 * n:], "<u4")
    if int(lengths.sum()) != h * w:
        raise ValueError("pixel-to-face runs do not cover the image")
    vals = np.cumsum(dvals, dtype=np.int32)
    return np.repeat(vals, lengths).reshape(h, w)


def read_p2f(path: Path) -> np.ndarray:
    """(H, W) int32 pixel-to-face map from a ``.p2f.zrle`` file."""
    path = Path(path)
    try:
        return decode_p2f(path.read_bytes())
    except ValueError as exc:
        raise DataError(str(exc), path=path) from None


# ---------------------------------------------------------------------------------------------
# PNG
def sub_filter_rows(img: np.ndarray) -> np.ndarray:
    """(H, W) uint8 or uint16 -> (H, 1 + W * bytes) uint8 PNG scanlines, filter "sub" (type
    byte 1, then big-endian samples minus their left neighbour's, byte-wise modulo 256)."""
    h, w = img.shape
    bpp = 2 if img.dtype == np.uint16 else 1
    if img.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"PNG maps are uint8 or uint16, not {img.dtype}")
    be = np.ascontiguousarray(img, dtype=">u2" if bpp == 2 else np.uint8).view(np.uint8)
    be = be.reshape(h, bpp * w)
    rows = np.empty((h, 1 + bpp * w), np.uint8)
    rows[:, 0] = 1
    rows[:, 1:1 + bpp] = be[:, :bpp]
    np.subtract(be[:, bpp:], be[:, :-bpp], out=rows[:, 1 + bpp:])
    return rows


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(
        ">I", zlib.crc32(data, zlib.crc32(kind)))


def encode_png_rows(rows: np.ndarray, width: int, bit_depth: int, level: int = 1) -> bytes:
    """A greyscale PNG from its filtered scanlines ((H, 1 + W * bit_depth / 8) uint8), deflated
    with :func:`deflate_png` (``level`` 0: stored)."""
    height = rows.shape[0]
    if rows.shape[1] != 1 + width * bit_depth // 8:
        raise ValueError(f"scanlines of {rows.shape[1]} bytes for a {width}-px, "
                         f"{bit_depth}-bit row")
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0)
    return b"".join([PNG_SIGNATURE, _chunk(b"IHDR", ihdr),
                     _chunk(b"IDAT", deflate_png(np.ascontiguousarray(rows), level)),
                     _chunk(b"IEND", b"")])


def encode_png(img: np.ndarray, level: int = 1) -> bytes:
    """PNG bytes of a (H, W) uint8 or uint16 image."""
    return encode_png_rows(sub_filter_rows(img), img.shape[1], 8 * img.dtype.itemsize, level)


def decode_png_map(data: bytes, dtype=None) -> np.ndarray:
    """A greyscale PNG map (instance ids, depth mm, LiDAR mm, valid masks) as stored: uint8
    or uint16, 2-D. With ``dtype``, a map of another type or shape is a ValueError, as is
    anything that is not a PNG. The one reader of every PNG map of the package: the raster
    units', the shards' and the predictions' depth."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("not a PNG")
    if dtype is not None and (img.dtype != dtype or img.ndim != 2):
        raise ValueError(f"expected a 2-D {np.dtype(dtype).name} PNG, got {img.dtype} "
                         f"{img.shape}")
    return img


def read_png_map(path: Path, dtype=None, scene: str | None = None) -> np.ndarray:
    """:func:`decode_png_map` of a file; DataError naming the scene and the file when it is
    missing, unreadable or (with ``dtype``) of another type."""
    try:
        return decode_png_map(Path(path).read_bytes(), dtype)
    except OSError as exc:
        raise DataError(f"cannot read PNG ({exc.strerror or exc})", scene=scene, path=path)
    except ValueError as exc:
        raise DataError(f"cannot read PNG map ({exc})", scene=scene, path=path)


# ---------------------------------------------------------------------------------------------
# images read at a reduced size
def decode_image_reduced(data: bytes, min_shape: tuple[int, int],
                         grey: bool = False) -> np.ndarray:
    """An encoded image (JPEG or anything cv2 reads) decoded at the largest reduction of 1/8,
    1/4 or 1/2 that keeps it at least ``min_shape`` (h, w) large (JPEG's DCT scaling: at 1/4 a
    sixteenth of the work of a full decode), else whole: (H, W, 3) BGR or, with ``grey``,
    (H, W) without a colour conversion."""
    import io

    import cv2
    from PIL import Image

    w, h = Image.open(io.BytesIO(data)).size  # the header only
    flags = ((8, cv2.IMREAD_REDUCED_GRAYSCALE_8, cv2.IMREAD_REDUCED_COLOR_8),
             (4, cv2.IMREAD_REDUCED_GRAYSCALE_4, cv2.IMREAD_REDUCED_COLOR_4),
             (2, cv2.IMREAD_REDUCED_GRAYSCALE_2, cv2.IMREAD_REDUCED_COLOR_2))
    flag = cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR
    for f, reduced_grey, reduced_colour in flags:
        if h // f >= min_shape[0] and w // f >= min_shape[1]:
            flag = reduced_grey if grey else reduced_colour
            break
    return cv2.imdecode(np.frombuffer(data, np.uint8), flag)
