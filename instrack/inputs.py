"""Reading input files: a missing file or one that is not what it should be (UTF-8 text, JSON)
is a :class:`~instrack.errors.DataError` naming the scene and the file.
"""

from __future__ import annotations

import json
from pathlib import Path

from .errors import DataError


def read_text(path: Path, scene) -> str:
    """A text file's content; missing or not UTF-8 text is a DataError naming it."""
    if not Path(path).is_file():
        raise DataError("file not found", scene=scene, path=path)
    try:
        return Path(path).read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"not UTF-8 text ({exc.reason} at byte {exc.start})", scene=scene,
                        path=path)


def load_json(path: Path, scene: str):
    if not path.is_file():
        raise DataError("file not found", scene=scene, path=path)
    try:
        with open(path, "rb") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"not valid JSON ({exc})", scene=scene, path=path)
