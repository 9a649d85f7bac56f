"""Split-level steps that run after the per-scene stages (filled in by later modules)."""

from __future__ import annotations

#: name -> (config class, function(run_context, pipeline, splits, summary) -> dict)
FINAL_STEPS: dict = {}
