"""A dataset directory where it is published: a local path, ``http(s)://`` or any fsspec URL
(``s3://``, ``gs://``, ``hf://``, ``file://``).

:class:`Location` reads the small files (manifests, the card, ``croissant.json``, ``stats.json``)
whole and opens each shard as a stream (:meth:`Location.open_shard`), never copying the dataset
unless a cache is asked for. HTTP is read with the standard library (``urllib``): a GET per
shard, resumed after a dropped connection with a ``Range`` request where the server accepts
ranges and otherwise by reading the shard again from its start and skipping what was already
read. Other schemes go through fsspec (``s3://`` needs the ``s3`` extra, s3fs; its endpoint is
the usual ``AWS_ENDPOINT_URL`` / ``FSSPEC_S3_ENDPOINT_URL``, or ``storage_options``).

Faults are the local ones' faults: a connection that drops, a server that stops, a truncated
response or a slow one is retried ``retries`` times with exponential backoff, then raises a
:class:`~instrack.errors.DataError` naming the URL; a 404 (or 403) is not retried. Timeouts
are per socket operation (``timeout`` seconds). A stream never returns bytes past what the
server sent, so the tar reader above it never yields a partial sample.

With ``cache_dir`` whole shards are kept on disk by their sha256 (so two datasets never share
a name), checked as they are written, and evicted least recently used beyond ``cache_bytes``.
"""

from __future__ import annotations

import hashlib
import http.client
import io
import os
import shutil
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

from .errors import DataError

#: the errors of a network read that a retry may cure (not a 404)
TRANSIENT = (OSError, TimeoutError, ConnectionError, EOFError, http.client.HTTPException)


def is_url(root) -> bool:
    return isinstance(root, str) and "://" in root


def as_location(root, **options) -> "Location":
    """``root`` itself when it is a :class:`Location`, else one made for it."""
    return root if isinstance(root, Location) else Location(root, **options)


class _Truncated(OSError):
    """The server ended a response before its length."""


class Location:
    """A dataset directory: ``root`` a path or a URL; options as the module docstring says."""

    def __init__(self, root, *, retries: int = 3, timeout: float = 60.0, backoff: float = 0.5,
                 cache_dir=None, cache_bytes: int | None = None, storage_options=None):
        self.url = is_url(root)
        self.root = str(root).rstrip("/") if self.url else Path(root)
        self.retries, self.timeout, self.backoff = retries, timeout, backoff
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self.cache_bytes = cache_bytes
        self.http = self.url and self.root.split("://", 1)[0] in ("http", "https")
        self._fs = None
        self._storage = storage_options or {}
        self._small: dict[str, bytes] = {}

    def __str__(self) -> str:
        return str(self.root)

    def join(self, rel: str) -> str | Path:
        return f"{self.root}/{rel}" if self.url else self.root / rel

    # -- whole small files ------------------------------------------------------------------
    def read_bytes(self, rel: str) -> bytes:
        """A small file whole (a URL's once: the manifests, the card and stats.json are read
        by several steps, and ``exists`` reads what it finds)."""
        if not self.url:
            p = self.root / rel
            if not p.is_file():
                raise DataError("not found", path=p)
            return p.read_bytes()
        if rel not in self._small:
            with self.open_shard(rel) as f:
                self._small[rel] = f.read()
        return self._small[rel]

    def exists(self, rel: str) -> bool:
        if not self.url:
            return (self.root / rel).exists()
        try:
            self.read_bytes(rel)
            return True
        except DataError as exc:
            if "not found" in str(exc):
                return False
            raise

    # -- streams -----------------------------------------------------------------------------
    def open_shard(self, rel: str, size: int | None = None, sha256: str | None = None):
        """A binary stream of ``rel``. With ``sha256`` (``verify``) the whole file is read
        first, into the cache or a spooled temporary file, and checked: a shard whose bytes
        differ from the manifest raises before anything of it is read."""
        if sha256 is not None:
            return self._verified(rel, size, sha256)
        if not self.url:
            return open(self.root / rel, "rb")
        return io.BufferedReader(_Stream(self, rel, size), 1 << 20)

    def _verified(self, rel: str, size, sha256: str):
        if self.cache_dir is not None:
            hit = self.cache_dir / f"{sha256}.tar"
            if hit.is_file():
                os.utime(hit)  # most recently used
                return open(hit, "rb")
        tmp = tempfile.SpooledTemporaryFile(64 << 20, dir=self.cache_dir)
        h = hashlib.sha256()
        src = open(self.root / rel, "rb") if not self.url else io.BufferedReader(
            _Stream(self, rel, size), 1 << 20)
        with src:
            for chunk in iter(lambda: src.read(1 << 20), b""):
                h.update(chunk)
                tmp.write(chunk)
        if h.hexdigest() != sha256 or (size is not None and tmp.tell() != size):
            tmp.close()
            raise DataError(f"sha256 differs from the manifest ({tmp.tell()} bytes read)",
                            path=self.join(rel))
        if self.cache_dir is not None:
            self._store(tmp, sha256)
            return open(self.cache_dir / f"{sha256}.tar", "rb")
        tmp.seek(0)
        return tmp

    def _store(self, tmp, sha256: str) -> None:
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        part = self.cache_dir / f".{sha256}.part{os.getpid()}"
        tmp.seek(0)
        with open(part, "wb") as f:
            shutil.copyfileobj(tmp, f)
        tmp.close()
        os.replace(part, self.cache_dir / f"{sha256}.tar")  # never half-written under its name
        if self.cache_bytes is not None:
            files = sorted(self.cache_dir.glob("*.tar"), key=lambda p: p.stat().st_mtime)
            total = sum(p.stat().st_size for p in files)
            for p in files[:-1]:  # the newest stays, whatever its size
                if total <= self.cache_bytes:
                    break
                total -= p.stat().st_size
                p.unlink(missing_ok=True)

    # -- the transports ------------------------------------------------------------------------
    def _open_at(self, rel: str, pos: int, ranges: bool):
        """(raw response, accepts ranges) for ``rel`` from byte ``pos``."""
        url = self.join(rel)
        if self.http:
            req = urllib.request.Request(url, headers={"Range": f"bytes={pos}-"}
                                         if pos and ranges else {})
            try:
                resp = urllib.request.urlopen(req, timeout=self.timeout)
            except urllib.error.HTTPError as exc:
                if exc.code in (401, 403, 404, 410):
                    raise DataError(f"not found (HTTP {exc.code})", path=url)
                raise ConnectionError(f"HTTP {exc.code}")
            accepts = resp.headers.get("Accept-Ranges", "").lower() == "bytes"
            if pos and resp.status != 206:  # the whole body again: skip what was read
                _skip(resp, pos)
            return resp, accepts
        fs, path = self._filesystem(url)
        try:
            f = fs.open(path, "rb")
        except FileNotFoundError:
            raise DataError("not found", path=url)
        if pos:
            f.seek(pos)
        return f, True

    def _filesystem(self, url: str):
        import fsspec

        if self._fs is None:
            try:
                self._fs = fsspec.core.url_to_fs(url, **self._storage)[0]
            except ImportError as exc:
                raise DataError(f"this URL's filesystem is not installed ({exc}; s3:// needs "
                                "`pip install 'instrack[s3]'`)", path=url)
        return self._fs, self._fs._strip_protocol(url)


def _skip(resp, n: int) -> None:
    while n:
        chunk = resp.read(min(n, 1 << 20))
        if not chunk:
            raise _Truncated("the response ended before the bytes already read")
        n -= len(chunk)


class _Stream(io.RawIOBase):
    """One remote file read front to back, resumed after transient faults (bounded)."""

    def __init__(self, loc: Location, rel: str, size: int | None):
        self.loc, self.rel, self.size = loc, rel, size
        self.pos, self.ranges, self.f = 0, False, None
        self._call(self._reopen)

    def readable(self) -> bool:
        return True

    def _reopen(self) -> None:
        _close_quietly(self.f)
        self.f, self.ranges = self.loc._open_at(self.rel, self.pos, self.ranges)
        if self.size is None and self.loc.http and not self.pos:
            n = self.f.headers.get("Content-Length")
            self.size = int(n) if n else None

    def readinto(self, b) -> int:
        def once():
            n = self.f.readinto(b)
            if not n and self.size is not None and self.pos < self.size:
                raise _Truncated(f"the response ended at byte {self.pos} of {self.size}")
            return n

        n = self._call(once, reopen=True)
        self.pos += n
        return n

    def _call(self, fn, reopen: bool = False):
        for attempt in range(self.loc.retries + 1):
            try:
                return fn()
            except TRANSIENT as exc:
                if attempt == self.loc.retries:
                    raise DataError(f"network read failed after {self.loc.retries + 1} attempts "
                                    f"at byte {self.pos} ({type(exc).__name__}: {exc})",
                                    path=self.loc.join(self.rel))
                time.sleep(self.loc.backoff * 2 ** attempt)
                if reopen:
                    try:
                        self._reopen()
                    except TRANSIENT:
                        continue  # counted as the next attempt's failure

    def close(self) -> None:
        _close_quietly(self.f)
        super().close()


def _close_quietly(f) -> None:
    """Close a response whose connection may already be gone."""
    if f is not None:
        try:
            f.close()
        except TRANSIENT:
            pass
