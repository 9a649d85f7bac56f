"""The on-disk layout of a run and the file conventions every writer shares.

Layout: ``<out>/scenes/<scene_id>/<stage>/`` holds one unit's files and, last, its marker
``_SUCCESS.json`` (what made it: config hash, seed, input checksums, package version, camera,
reader policies; its outputs' sha256; the stage's statistics). A unit directory without a
marker is not complete. Each stage declares its JSON record (a :class:`UnitRecord`: file name,
schema, read and write) and its other files in its own module; the codecs of the maps are in
:mod:`instrack.codecs`.

Conventions, one place each:

* :func:`sha256_path`: sha256 of a file (optionally cached by path, size and mtime);
* :func:`write_atomic` / :func:`write_json_atomic`: a file appears whole or not at all
  (temporary sibling, then rename);
* :func:`swap_in`: a finished temporary directory replaces the old one (old renamed to a trash
  sibling, new renamed in, only then the trash removed): a reader sees the old or the new
  whole, and the name is missing only between the two renames;
* :func:`input_checksum`, :func:`sha256_listing`, :func:`config_hash`: what a marker records
  of a unit's inputs and config;
* :class:`RunLock`: one run per output directory;
* :func:`clean_stale`: leftovers of killed runs (temporary and trash siblings, an unmarked
  directory) are removed before a unit is redone.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

MARKER = "_SUCCESS.json"
SCENES_DIR = "scenes"


def unit_dir(out_root: Path, stage: str, scene_id: str) -> Path:
    return Path(out_root) / SCENES_DIR / scene_id / stage


@dataclass(frozen=True)
class UnitRecord:
    """A stage's JSON record file: its name in the unit, its JSON Schema
    (``schemas/<schema>.schema.json``) and its byte layout (sorted keys, ``indent``), with the
    one way it is read and written. Each stage module declares its own."""

    name: str
    schema: str
    indent: int | None = None

    def path(self, unit: Path) -> Path:
        return Path(unit) / self.name

    def write(self, unit: Path, doc: dict) -> None:
        """Into a unit being built (its temporary directory: the marker makes it final)."""
        self.path(unit).write_text(json.dumps(doc, sort_keys=True, indent=self.indent) + "\n")

    def read(self, unit: Path) -> dict:
        """The record of a unit; DataError naming the file when missing or not JSON."""
        from .errors import DataError

        p = self.path(unit)
        scene = Path(unit).parent.name  # <out>/scenes/<scene>/<stage>
        try:
            return json.loads(p.read_text())
        except FileNotFoundError:
            raise DataError("file not found", scene=scene, path=p) from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataError(f"not valid JSON ({exc})", scene=scene, path=p) from None

    def validate(self, doc: dict) -> None:
        from .schemas import validate

        validate(self.schema, doc)


_HASH_CACHE: dict = {}


def sha256_path(path: Path, cache: bool = False) -> str:
    """sha256 hex of a file. ``cache``: remember it by (path, size, mtime) within the process
    (the runner, which checksums a scene's inputs for every stage); integrity checks read the
    bytes every time."""
    path = Path(path)
    key = None
    if cache:
        st = path.stat()
        key = (str(path), st.st_size, st.st_mtime_ns)
        if key in _HASH_CACHE:
            return _HASH_CACHE[key]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    if key is not None:
        _HASH_CACHE[key] = h.hexdigest()
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _tmp_sibling(path: Path, kind: str = "tmp") -> Path:
    return path.with_name(f".{path.name}.{kind}-{uuid.uuid4().hex}")


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` via a temporary sibling and a rename."""
    path = Path(path)
    tmp = _tmp_sibling(path)
    try:
        if isinstance(data, str):
            tmp.write_text(data)
        else:
            tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, obj, indent: int | None = 1) -> None:
    """JSON with sorted keys (stable bytes), written atomically."""
    write_atomic(path, json.dumps(obj, sort_keys=True, indent=indent, default=_json_default)
                 + "\n")


def _json_default(o):
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def temp_dir(final: Path) -> Path:
    """A fresh temporary sibling directory of ``final`` to build its new contents in. A
    file where one of its parent directories should be (``OUT/scenes/<scene>`` a file) is
    the output directory's problem, not the scene's: an EnvironmentProblem naming it."""
    from .errors import EnvironmentProblem

    final = Path(final)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocker = next((p for p in reversed(final.parents) if p.exists() and not p.is_dir()),
                       final.parent)
        raise EnvironmentProblem("exists and is not a directory: the output directory holds "
                                 "a file where instrack keeps a folder (move it away)", blocker)
    tmp = _tmp_sibling(final)
    tmp.mkdir()
    return tmp


def swap_in(tmp: Path, final: Path) -> None:
    """Replace ``final`` (if any) by the finished directory ``tmp``: the old one renamed
    aside, the new one renamed in, and only then the old one deleted (``final`` is missing
    only between two renames; a killed run's leftovers go with :func:`clean_stale`)."""
    final = Path(final)
    trash = None
    if final.exists():
        trash = _tmp_sibling(final, "trash")
        os.replace(final, trash)
    os.replace(tmp, final)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


def clean_stale(final: Path) -> None:
    """Remove leftovers of killed runs (temporary and trash siblings) and a final directory
    without its marker."""
    final = Path(final)
    for p in final.parent.glob(f".{final.name}.*-*"):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    if final.exists() and read_marker(final) is None:
        shutil.rmtree(final)


def read_marker(unit: Path) -> dict | None:
    """The marker of a unit directory, None when it is missing or unreadable (incomplete)."""
    m = Path(unit) / MARKER
    if not m.is_file():
        return None
    try:
        return json.loads(m.read_text())
    except json.JSONDecodeError:
        return None


# ---------------------------------------------------------------------------------------------
# input checksums (what a unit's marker records of its inputs)
#: inputs larger than this are fingerprinted, not hashed whole (an rgb.mkv is several GB)
FINGERPRINT_BYTES = 64 << 20


def input_checksum(path: Path) -> str:
    """sha256 of an input file; for files over :data:`FINGERPRINT_BYTES` (the iPhone videos
    and depth.bin) ``fp:`` + sha256 of its size and its first and last 4 MiB: a re-encoded or
    replaced video changes both ends, and a rerun over 900 scenes does not read terabytes."""
    path = Path(path)
    size = path.stat().st_size
    if size <= FINGERPRINT_BYTES:
        return sha256_path(path, cache=True)
    h = hashlib.sha256(str(size).encode())
    with open(path, "rb") as f:
        h.update(f.read(4 << 20))
        f.seek(size - (4 << 20))
        h.update(f.read(4 << 20))
    return "fp:" + h.hexdigest()


def sha256_listing(directory: Path) -> str:
    """sha256 of a directory's (name, size) listing: which images exist, not their pixels
    (hashing thousands of JPEGs per scene would cost more than the stage)."""
    h = hashlib.sha256()
    with os.scandir(directory) as it:
        for e in sorted(it, key=lambda e: e.name):
            if e.is_file():
                h.update(f"{e.name}\0{e.stat().st_size}\n".encode())
    return h.hexdigest()


def config_hash(config) -> str:
    """Hash of a config's fields, less those named in its ``hash_exclude`` (file paths, whose
    contents count through the input checksums instead, so outputs do not depend on where
    the inputs happen to live)."""
    d = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else config
    for k in getattr(config, "hash_exclude", ()):
        d.pop(k, None)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------------
# the run's lock
class RunLock:
    """An exclusive lock on an output directory (``OUT/.instrack.lock``, ``flock``), held for
    a whole run: a second run on the same OUT stops at once, naming the first one's pid, and
    never deletes the first one's temporary directories. The lock goes with the process, so
    a killed run leaves nothing to clean up."""

    NAME = ".instrack.lock"

    def __init__(self, out_root: Path):
        self.path = Path(out_root) / self.NAME
        self._fh = None

    def __enter__(self):
        import fcntl

        from .errors import EnvironmentProblem

        fh = open(self.path, "a+")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            fh.close()
            raise EnvironmentProblem(f"another instrack run holds this output directory "
                                     f"(pid {holder}); wait for it or use another --out",
                                     self.path)
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        self._fh = fh
        return self

    def __exit__(self, *exc):
        if self._fh is not None:
            self._fh.close()
            self._fh = None
