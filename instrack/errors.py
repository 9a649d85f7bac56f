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


#: OSError numbers that are the machine's problem, not the scene's
ENVIRONMENT_ERRNOS = frozenset({28, 13, 30, 122, 1})  # ENOSPC, EACCES, EROFS, EDQUOT, EPERM


class EnvironmentProblem(Exception):
    """The machine, not the data: disk full, permission denied, read-only file system, a lock
    held by another run. A batch run stops on it (exit 2) instead of skipping scenes."""

    def __init__(self, message: str, path: object = None):
        self.path = None if path is None else str(path)
        super().__init__(message if path is None else f"{path}: {message}")

    def __reduce__(self):
        return (EnvironmentProblem, (str(self), None))


def environment_problem(exc: OSError, fallback_path=None) -> EnvironmentProblem | None:
    """An :class:`EnvironmentProblem` for an OSError that is one, else None."""
    if exc.errno not in ENVIRONMENT_ERRNOS:
        return None
    path = exc.filename or fallback_path
    return EnvironmentProblem(exc.strerror or str(exc), path)
