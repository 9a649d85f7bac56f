"""The registry of the per-scene stages a pipeline can run: every module of this package that
defines ``STAGE`` (a :class:`~instrack.runner.StageDef`) is found here by name. Split-level
steps (packing) are registered in :data:`instrack.pack.FINAL_STEPS`, outside this package:
they read the stages' records.

Adding a stage is a module ``instrack/stages/<name>.py`` with its config dataclass, its
``run(ctx, out_dir)`` and ``inputs(ctx)``, and ``STAGE = StageDef(...)``, plus its name in the
pipeline file; the command line (``instrack <name>``, its config's options), the runner and
the packer take it from here.
"""

from __future__ import annotations

import importlib
import pkgutil

from ..runner import StageDef


def _discover() -> dict:
    stages = {}
    for m in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        mod = importlib.import_module(f"{__name__}.{m.name}")
        if isinstance(getattr(mod, "STAGE", None), StageDef):
            stages[mod.STAGE.name] = mod.STAGE
    return _dependency_order(stages)


def _dependency_order(stages: dict) -> dict:
    """Stages sorted so that each comes after the stages it depends on (then by name)."""
    out: dict = {}
    todo = dict(stages)
    while todo:
        ready = sorted(n for n, s in todo.items() if all(d in out for d in s.depends))
        if not ready:
            raise RuntimeError(f"stages with unknown or circular dependencies: {sorted(todo)}")
        for n in ready:
            out[n] = todo.pop(n)
    return out


#: per-scene stages, in dependency order
STAGES: dict[str, StageDef] = _discover()
