"""The registry of what a pipeline can run: every module of this package that defines
``STAGE`` (a per-scene :class:`~instrack.runner.StageDef`) or ``FINAL`` (a split-level
:class:`~instrack.runner.FinalStep`) is found here by name.

Adding a stage is a module ``instrack/stages/<name>.py`` with its config dataclass, its
``run(ctx, out_dir)`` and ``inputs(ctx)``, and ``STAGE = StageDef(...)``, plus its name in the
pipeline file; the command line (``instrack <name>``, its config's options), the runner and
the packer take it from here.
"""

from __future__ import annotations

import importlib
import pkgutil

from ..runner import FinalStep, StageDef


def _discover() -> tuple[dict, dict]:
    stages, finals = {}, {}
    for m in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        mod = importlib.import_module(f"{__name__}.{m.name}")
        if isinstance(getattr(mod, "STAGE", None), StageDef):
            stages[mod.STAGE.name] = mod.STAGE
        if isinstance(getattr(mod, "FINAL", None), FinalStep):
            finals[mod.FINAL.name] = mod.FINAL
    return _dependency_order(stages), finals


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
STAGES: dict[str, StageDef]
#: split-level steps after the per-scene stages
FINAL_STEPS: dict[str, FinalStep]
STAGES, FINAL_STEPS = _discover()
