"""The per-scene stages, registered by name for the runner and the pipeline files."""

from __future__ import annotations

from ..runner import StageDef
from . import prompts, raster, subsample, text

STAGES: dict[str, StageDef] = {
    "subsample": StageDef("subsample", subsample.SubsampleConfig, (), subsample.run,
                          subsample.inputs),
    "raster": StageDef("raster", raster.RasterConfig, ("subsample",), raster.run, raster.inputs,
                       cpus=2),
    "prompts": StageDef("prompts", prompts.PromptsConfig, ("raster",), prompts.run,
                        prompts.inputs),
    "text": StageDef("text", text.TextConfig, ("raster", "prompts"), text.run, text.inputs),
}
