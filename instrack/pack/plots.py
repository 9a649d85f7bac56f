"""Statistics plots of a packed run, rendered from its typed statistics (``stats.json``, counted
once at pack time): frames and prompted objects per scene, visibility, prompts by type and
source, the samples' viewpoint spread. ``instrack show --stats`` and the site's statistics page
draw them; neither opens a shard."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .stats import AREA_BINS, RunStats

#: the files :func:`stats_plots` writes
STATS_PLOTS = ("per_scene.png", "visibility.png", "prompts.png", "spread.png")


def dataset_plots(dataset: Path, out: Path) -> list[Path]:
    """:func:`stats_plots` of an output root's ``stats.json`` (a DataError when unreadable)."""
    return stats_plots(RunStats.of_dataset(dataset), out)


def _sum(dicts) -> dict:
    out: dict = {}
    for d in dicts:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return out


def stats_plots(stats: RunStats, out: Path) -> list[Path]:
    """PNG plots of every split of ``stats`` into ``out``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out / name)
        plt.close(fig)
        paths.append(out / name)

    frames = _sum(st.clip_frames for _, st in stats)
    objects = {s: pr for _, st in stats for s, pr in st.prompted_objects.items()}
    scenes = sorted(frames)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.6), dpi=100)
    for a, values, colour, title, unit in (
            (ax[0], [frames[s] for s in scenes], "tab:blue", "frames in clips per scene", "frames"),
            (ax[1], [objects.get(s, 0) for s in scenes], "tab:green",
             "prompted objects per scene", "objects")):
        a.bar(range(len(scenes)), values, color=colour)
        a.set_title(title)
        _scene_axis(a, scenes)
        a.set_ylabel(unit)
    save(fig, "per_scene.png")
    _visibility(plt, stats, save)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3), dpi=100)
    for a, counts, colour, title in (
            (ax[0], _sum(st.prompts_by_type for _, st in stats), "tab:red", "prompts by type"),
            (ax[1], _sum(st.prompts_by_source for _, st in stats), "tab:gray",
             "prompts by source")):
        a.bar(list(counts), list(counts.values()), color=colour)
        a.set_title(title)
        a.set_ylabel("prompts")
    save(fig, "prompts.png")
    _spread(plt, stats, save)
    return paths


def _visibility(plt, stats: RunStats, save) -> None:
    n = max((len(st.object_frames) for _, st in stats), default=0)
    obj = np.zeros(max(n, 1), np.int64)
    area = np.zeros(len(AREA_BINS) - 1, np.int64)
    for _, st in stats:
        obj[:len(st.object_frames)] += st.object_frames
        if st.mask_area_log10:
            area += st.mask_area_log10
    fig, ax = plt.subplots(1, 2, figsize=(9, 3), dpi=100)
    ax[0].bar(range(len(obj)), obj, width=1.0, color="tab:orange")
    ax[0].set_title("frames of a clip an object is visible in")
    ax[0].set_xlabel("frames (of the clip) it is visible in")
    ax[0].set_ylabel("(object, clip) pairs")
    width = AREA_BINS[1] - AREA_BINS[0]
    ax[1].bar(np.asarray(AREA_BINS[:-1]) + width / 2, area, width=width, color="tab:purple")
    ax[1].set_title("mask area")
    ax[1].set_xlabel("log10 pixels")
    ax[1].set_ylabel("masks (object, frame)")
    used = np.nonzero(area)[0]
    if used.size:  # the bins the data fills, a bin either side: not 10^0 to 10^8 half empty
        ax[1].set_xlim(AREA_BINS[max(used[0] - 1, 0)], AREA_BINS[min(used[-1] + 2,
                                                                     len(AREA_BINS) - 1)])
    save(fig, "visibility.png")


def _scene_axis(a, scenes: list) -> None:
    """An x axis of scene ids (every k-th when there are more than 24), not bar positions."""
    step = max(1, -(-len(scenes) // 24))
    ticks = list(range(0, len(scenes), step))
    a.set_xticks(ticks, [scenes[i] for i in ticks], rotation=60, ha="right", fontsize=7)
    a.set_xlabel("scene")


def _spread(plt, stats: RunStats, save) -> None:
    """Histograms of the samples' viewpoint spread for every sample-composition policy (the
    run's and the others, on the same kept frames)."""
    splits = [(sp, st) for sp, st in stats if st.spread]
    fig, ax = plt.subplots(1, len(splits) or 1, figsize=(4.5 * max(1, len(splits)), 3), dpi=100,
                           squeeze=False)
    for a, (sp, st) in zip(ax[0], splits):
        for k, (policy, sm) in enumerate(sorted(st.spread.items())):
            if sm.get("samples"):
                width = 180 / len(sm["angle_hist"])  # stats.schema.json: 0 to 180 degrees
                centres = width * (np.arange(len(sm["angle_hist"])) + 0.5)
                a.bar(centres + (k - 0.5) * width * 0.4, sm["angle_hist"], width=width * 0.4,
                      label=policy)
        a.set_title(f"{sp}: widest angle between two views")
        a.set_xlabel("degrees")
        a.set_ylabel("samples")
        a.legend(fontsize=8)
    save(fig, "spread.png")
