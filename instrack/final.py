"""Split-level steps that run after the per-scene stages: shards, statistics, dataset card."""

from __future__ import annotations

import logging
import sys
from pathlib import Path


log = logging.getLogger(__name__)


def run_shards(run, splits: dict, summary, quiet: bool = False, stages=()) -> dict:
    from .dataset import build_splits, write_card
    from .units import write_json_atomic

    bars = {}

    def progress(sp, k, n):
        if quiet:
            return
        if sp not in bars:
            from .progress import progress as progress_bar

            bars[sp] = progress_bar(total=n, desc=f"shards {sp}", unit="scene")
        bars[sp].update(1)
        if k == n:
            bars[sp].close()

    stats = build_splits(run, splits, run.configs["shards"], summary, progress, stages)
    out = Path(run.out_root)
    write_json_atomic(out / "stats.json", stats)
    write_card(run, stats, out / "README.md")
    from .show import link_plots_in_card, pose_fit_figures

    figs = pose_fit_figures(run, stats, out / "plots")
    if figs:
        link_plots_in_card(out / "README.md", figs, "Pose fit pictures")
    return stats


def run_final(names, run, splits: dict, summary, args, stages=()) -> int:
    """Run the split-level steps ``names`` (after the per-scene stages); ``stages``: the
    pipeline's per-scene stages, every one of which a scene must have complete and current
    for this run to be packed."""
    status = 0
    for name in names:
        from .stages import FINAL_STEPS

        stats = FINAL_STEPS[name].run(run, splits, summary, getattr(args, "quiet", False),
                                      stages)
        if name == "shards":
            failed = summary.failed_scenes()
            left_out = {s: why for st in stats.values() for s, why in st.get("skipped", {}).items()
                        if s not in failed}
            for s, why in sorted(left_out.items()):  # reported by no stage of this run
                print(f"not packed {s}: {why}", file=sys.stderr)
            status = 1 if left_out else status
            for sp, st in stats.items():
                if "samples" in st:
                    print(f"{sp}: {st['scenes']} scenes, {st['samples']} samples, "
                          f"{st['point']} point / {st['box']} box / {st['mask']} mask / "
                          f"{st['text']} text prompts -> {Path(run.out_root) / 'shards' / sp}")
            card = (Path(run.out_root) / "README.md").read_text().split("\n## ")
            table = next((c for c in card if c.startswith("Statistics")), "")
            print("\n## " + table.strip())
            print(f"\ndataset card: {Path(run.out_root) / 'README.md'}", file=sys.stdout)
    return status
