"""Error types. Bad input raises :class:`DataError`, never ``assert``."""

from __future__ import annotations


class DataError(Exception):
    """Bad or missing input, named by scene, file and (optionally) frame.

    The message is one line: ``scene <id>: <file>: [frame <f>: ]<what is wrong>``.
    """

    def __init__(self, message: str, *, scene: str | None = None, path: object = None,
                 frame: str | None = None):
        self.scene = scene
        self.path = None if path is None else str(path)
        self.frame = frame
        self.detail = message
        parts = []
        if scene is not None:
            parts.append(f"scene {scene}")
        if self.path is not None:
            parts.append(self.path)
        if frame is not None:
            parts.append(f"frame {frame}")
        parts.append(message)
        super().__init__(": ".join(parts))

    def __reduce__(self):  # keep keyword fields across process boundaries
        return (_rebuild, (self.detail, self.scene, self.path, self.frame))


def _rebuild(message, scene, path, frame):
    return DataError(message, scene=scene, path=path, frame=frame)


class MissingDependency(ImportError):
    """An optional heavy dependency is not installed; the message says how to install it."""


def require(module: str, hint: str):
    """Import ``module`` or raise :class:`MissingDependency` with an install hint."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingDependency(f"{module} is needed here: {hint} ({exc})") from exc
