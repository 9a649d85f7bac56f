"""The split-level shards step (packing, statistics, dataset card): :mod:`instrack.final`."""

from __future__ import annotations

from ..final import run_shards
from ..runner import FinalStep
from ..shards import ShardsConfig

FINAL = FinalStep("shards", ShardsConfig, run_shards)
