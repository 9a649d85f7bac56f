"""WebDataset shards, their manifest, and safe reading.

Layout: ``OUT/shards/<split>/instrack-<split>-%06d.tar`` and the manifest
``OUT/shards/<split>.json`` (the wids shard-list format: ``{"__kind__":
"wids-shard-index-v1", "wids_version": 1, "name", "shardlist": [{"url", "nsamples",
"filesize", "sha256"}]}``, urls relative to the manifest). One sample per clip, key
``<scene_id>_<clip:04d>`` (no dots); members ``<key>.json`` and per frame i
``<key>.fNNN.jpg`` (RGB), ``<key>.fNNN.depth.png`` (uint16 mm, 0 invalid), ``<key>.fNNN.inst.png``
(uint16 objectId, 0 background), ``<key>.fNNN.valid.png`` (uint8, 255 = usable pixel) and,
with ``with_pix2face``, ``<key>.fNNN.p2f.zrle`` (int32 pixel-to-face, -1 = none, in the raster
stage's ``P2F1`` runs + deflate format: :func:`instrack.codecs.decode_p2f`). Members are
sorted within a sample, samples by key; mtime, uid, gid, names and mode are fixed, so the
same inputs give byte-identical tars. Shards roll at ``max_count`` samples or ``max_bytes``.
A split's shards are written into a temporary directory and swapped in; the manifest is
written last (a split without its manifest is not complete).
"""

from __future__ import annotations

import io
import json
import shutil
import tarfile
from pathlib import Path

import numpy as np

from . import __version__
from .errors import DataError
from .units import sha256_path, swap_in, temp_dir, write_json_atomic

MANIFEST_KIND = "wids-shard-index-v1"


# ---------------------------------------------------------------------------------------------
# writing
class ShardWriter:
    """Writes samples (``{member suffix: bytes}``) into rolling, deterministic tar shards."""

    def __init__(self, directory: Path, pattern: str, max_count: int, max_bytes: int):
        self.dir, self.pattern = Path(directory), pattern
        self.max_count, self.max_bytes = max_count, max_bytes
        self.shards: list[dict] = []
        self._tar = None
        self._fh = None
        self._count = 0

    def _open(self):
        name = self.pattern % len(self.shards)
        self._path = self.dir / name
        self._fh = open(self._path, "wb")
        self._tar = tarfile.open(fileobj=self._fh, mode="w", format=tarfile.USTAR_FORMAT)
        self._count = 0

    def _close(self):
        if self._tar is None:
            return
        self._tar.close()
        self._fh.close()
        data_sha = sha256_path(self._path)
        self.shards.append({"url": self._path.name, "nsamples": self._count,
                            "filesize": self._path.stat().st_size, "sha256": data_sha})
        self._tar = self._fh = None

    def write(self, key: str, members: dict) -> None:
        if "." in key or "/" in key:
            raise ValueError(f"sample key {key!r} must not contain '.' or '/'")
        size = sum(len(v) + 512 for v in members.values())
        if self._tar is not None and (self._count >= self.max_count or
                                      self._fh.tell() + size > self.max_bytes):
            self._close()
        if self._tar is None:
            self._open()
        for suffix in sorted(members):
            data = members[suffix]
            ti = tarfile.TarInfo(f"{key}.{suffix}")
            ti.size, ti.mtime, ti.mode = len(data), 0, 0o644
            ti.uid = ti.gid = 0
            ti.uname = ti.gname = ""
            self._tar.addfile(ti, io.BytesIO(data))
        self._count += 1

    def close(self) -> list[dict]:
        self._close()
        return self.shards


def write_split(out_root: Path, split: str, samples, cfg) -> dict:
    """Write ``samples`` (iterable of ``(key, members)``) as the shards of ``split``, at most
    ``cfg.max_count`` samples and ``cfg.max_bytes`` bytes a shard (``cfg``: the pack step's
    :class:`~instrack.pack.config.ShardsConfig`).

    Returns the manifest. Shards go to a temporary directory first; the old split (if any)
    loses its manifest, is swapped out, and the new manifest is written last.
    """
    base = Path(out_root) / "shards"
    final, mpath = base / split, base / f"{split}.json"
    tmp = temp_dir(final)
    try:
        w = ShardWriter(tmp, f"instrack-{split}-%06d.tar", cfg.max_count, cfg.max_bytes)
        for key, members in samples:
            w.write(key, members)
        shards = w.close()
        manifest = {"__kind__": MANIFEST_KIND, "wids_version": 1, "name": f"instrack-{split}",
                    "instrack_version": __version__,
                    "shardlist": [dict(s, url=f"{split}/{s['url']}") for s in shards],
                    "nsamples": sum(s["nsamples"] for s in shards)}
        if mpath.exists():
            mpath.unlink()
        swap_in(tmp, final)
        write_json_atomic(mpath, manifest)
        return manifest
    except OSError as exc:  # disk full, permissions: the machine's problem, named
        shutil.rmtree(tmp, ignore_errors=True)
        from .errors import environment_problem

        env = environment_problem(exc, final)
        if env is None:
            raise
        raise env from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# ---------------------------------------------------------------------------------------------
# reading
def read_manifest(out_root, split: str) -> dict:
    """The split's wids manifest, from a directory or a URL (:mod:`instrack.remote`)."""
    from .remote import as_location

    loc = as_location(out_root)
    rel = f"shards/{split}.json"
    try:
        raw = loc.read_bytes(rel)
    except DataError as exc:
        if "not found" in str(exc):
            raise DataError(f"no manifest for split {split!r} (the split is not complete)",
                            path=loc.join(rel))
        raise
    try:
        m = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"manifest is not valid JSON ({exc})", path=loc.join(rel))
    if m.get("__kind__") != MANIFEST_KIND or not isinstance(m.get("shardlist"), list):
        raise DataError("not a wids shard-list manifest", path=loc.join(rel))
    return m


def shard_paths(out_root, split: str) -> list[tuple]:
    """(path, manifest entry) per shard: a Path for a directory, a URL string for a URL."""
    from .remote import as_location

    loc = as_location(out_root)
    return [(loc.join(f"shards/{s['url']}"), s)
            for s in read_manifest(loc, split)["shardlist"]]


def verify_split(out_root, split: str) -> list[str]:
    """sha256 and size of every shard against the manifest; returns problems (empty = ok).
    A URL's shards are streamed once each, hashed as they come."""
    from .remote import as_location

    loc = as_location(out_root)
    if loc.url:
        return _verify_remote(loc, split)
    problems = []
    for path, s in shard_paths(loc, split):
        if not path.is_file():
            problems.append(f"{path}: missing")
            continue
        if path.stat().st_size != s["filesize"]:
            problems.append(f"{path}: {path.stat().st_size} bytes, manifest says {s['filesize']}")
        elif sha256_path(path) != s["sha256"]:
            problems.append(f"{path}: sha256 differs from the manifest")
    return problems


def _verify_remote(loc, split: str) -> list[str]:
    import hashlib

    problems = []
    for s in read_manifest(loc, split)["shardlist"]:
        rel = f"shards/{s['url']}"
        h, n = hashlib.sha256(), 0
        try:
            with loc.open_shard(rel, s["filesize"]) as f:
                for chunk in iter(lambda: f.read(1 << 20), b""):
                    h.update(chunk)
                    n += len(chunk)
        except DataError as exc:
            problems.append(str(exc))
            continue
        if n != s["filesize"]:
            problems.append(f"{loc.join(rel)}: {n} bytes, manifest says {s['filesize']}")
        elif h.hexdigest() != s["sha256"]:
            problems.append(f"{loc.join(rel)}: sha256 differs from the manifest")
    return problems


def _check_name(name: str, shard: Path) -> None:
    if (not name or name.startswith("/") or "/" in name or "\\" in name or ".." in name.split(".")
            or name.startswith("..")):
        raise DataError(f"unsafe member name {name!r}", path=shard)


def iter_tar_samples(shard, stream=None, take=None):
    """Yield ``(key, {suffix: bytes})`` from one shard, never trusting the tar.

    ``stream``: the shard's bytes as a binary stream (a URL's, read front to back); else the
    file ``shard`` is opened. Member names with ``/``, ``..`` or an absolute path, non-regular
    members and truncated data raise :class:`DataError` naming the shard. Nothing is unpickled
    here or downstream. A sample is yielded only once all its members are read. ``take(i)``:
    whether the shard's i-th sample is wanted; one that is not is yielded as ``(key, None)``,
    its members' data not read (another consumer's, which checks them).
    """
    if stream is None:
        shard = Path(shard)
    try:
        tf = (tarfile.open(shard, mode="r:") if stream is None else
              tarfile.open(fileobj=stream, mode="r|"))
    except DataError:
        raise
    except (tarfile.TarError, OSError) as exc:
        raise DataError(f"cannot open shard ({exc})", path=shard)
    key, members, index, wanted = None, {}, -1, True
    with tf:
        try:
            for ti in tf:
                _check_name(ti.name, shard)
                if not ti.isreg():
                    raise DataError(f"member {ti.name!r} is not a regular file", path=shard)
                k, _, suffix = ti.name.partition(".")
                if not suffix:
                    raise DataError(f"member {ti.name!r} has no extension", path=shard)
                if k != key:
                    if key is not None:
                        yield key, members if wanted else None
                    key, members, index = k, {}, index + 1
                    wanted = take is None or take(index)
                if suffix in members:
                    raise DataError(f"member {ti.name!r} appears twice", path=shard)
                if not wanted:
                    members[suffix] = None
                    continue
                f = tf.extractfile(ti)
                data = f.read() if f is not None else b""
                if len(data) != ti.size:
                    raise DataError(f"member {ti.name!r} is truncated ({len(data)} of "
                                    f"{ti.size} bytes)", path=shard)
                members[suffix] = data
        except (tarfile.TarError, EOFError, OSError) as exc:
            raise DataError(f"shard is truncated or corrupt ({type(exc).__name__}: {exc})",
                            path=shard)
    if key is not None:
        yield key, members if wanted else None


def decode_png(data: bytes) -> np.ndarray:
    """A PNG member as stored (:func:`instrack.codecs.decode_png_map`)."""
    from .codecs import decode_png_map

    return decode_png_map(data)


def decode_jpg(data: bytes) -> np.ndarray:
    """JPEG -> (H, W, 3) uint8 RGB."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a JPEG")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)  # the same bytes as img[..., ::-1], 10x faster

