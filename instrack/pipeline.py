"""Declarative pipelines: ``pipelines/<name>.toml`` lists stages and their config overrides."""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .resources import data_dir

PIPELINE_DIR = data_dir("pipelines")


@dataclass(frozen=True)
class Pipeline:
    """stages: per-scene stage names in order; final: split-level steps after them;
    configs: stage name -> config dataclass instance."""

    name: str
    stages: tuple
    final: tuple
    configs: dict = field(default_factory=dict)


def pipeline_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.is_file():
        return p
    q = PIPELINE_DIR / f"{name_or_path}.toml"
    if q.is_file():
        return q
    raise FileNotFoundError(f"no pipeline {name_or_path!r} (looked for {p} and {q})")


def load_pipeline(name_or_path: str = "default") -> Pipeline:
    from .pack import FINAL_STEPS
    from .stages import STAGES

    if name_or_path == "default" and not (PIPELINE_DIR / "default.toml").is_file():
        import logging

        logging.getLogger(__name__).warning(
            "%s not found (a broken install): running every registered stage in dependency "
            "order with its dataclass defaults", PIPELINE_DIR / "default.toml")
        cfgs = {s: step.config_cls() for s, step in {**STAGES, **FINAL_STEPS}.items()}
        return Pipeline("instrack", tuple(STAGES), tuple(FINAL_STEPS), cfgs)
    path = pipeline_path(name_or_path)
    try:
        d = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})")
    stages = tuple(d.get("stages", []))
    final = tuple(d.get("final", []))
    configs = {}
    for s in stages + final:
        step = STAGES.get(s) or FINAL_STEPS.get(s)
        if step is None:
            raise ValueError(f"{path}: unknown stage {s!r}")
        configs[s] = make_config(step.config_cls, d.get(s, {}), f"{path}: [{s}]")
    return Pipeline(d.get("name", path.stem), stages, final, configs)


def make_config(cls, overrides: dict, where: str = ""):
    names = {f.name for f in dataclasses.fields(cls)}
    bad = set(overrides) - names
    if bad:
        raise ValueError(f"{where}: unknown keys {sorted(bad)} (known: {sorted(names)})")
    vals = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    try:
        return cls(**vals)
    except TypeError as exc:  # a config's own check of its values
        raise ValueError(f"{where}: {exc}")
