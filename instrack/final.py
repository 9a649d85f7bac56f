"""Split-level steps that run after the per-scene stages: shards, statistics, dataset card."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from .shards import ShardsConfig

log = logging.getLogger(__name__)


def run_shards(run, splits: dict, summary) -> dict:
    from .dataset import build_splits, write_card
    from .runner import write_json_atomic

    stats = build_splits(run, splits, run.configs["shards"], summary)
    out = Path(run.out_root)
    write_json_atomic(out / "stats.json", stats)
    write_card(run, stats, out / "README.md")
    return stats


#: name -> (config class, function(run, splits, summary) -> stats)
FINAL_STEPS: dict = {"shards": (ShardsConfig, run_shards)}


def run_final(pl, run, splits: dict, summary, args) -> int:
    for name in pl.final:
        _, fn = FINAL_STEPS[name]
        stats = fn(run, splits, summary)
        if name == "shards":
            for sp, st in stats.items():
                if "samples" in st:
                    print(f"{sp}: {st['scenes']} scenes, {st['samples']} samples, "
                          f"{st['point']} point / {st['box']} box / {st['mask']} mask / "
                          f"{st['text']} text prompts -> {Path(run.out_root) / 'shards' / sp}")
            card = (Path(run.out_root) / "README.md").read_text().split("\n## ")
            table = next((c for c in card if c.startswith("Statistics")), "")
            print("\n## " + table.strip())
            print(f"\ndataset card: {Path(run.out_root) / 'README.md'}", file=sys.stdout)
    return 0
