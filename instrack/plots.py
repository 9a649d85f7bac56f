"""Statistics plots of a whole dataset (``instrack show --stats``, the site's statistics
page): kept frames and objects per scene, prompts by type and source, visibility, spread."""

from __future__ import annotations

from pathlib import Path

import numpy as np


#: the files :func:`stats_plots` writes (spread.png only when the run has ``stats.json``)
STATS_PLOTS = ("per_scene.png", "visibility.png", "prompts.png", "spread.png")


def stats_plots(dataset: Path, out: Path) -> list[Path]:
    """PNG plots of the dataset (all splits with a manifest)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .data import InsTrack

    out.mkdir(parents=True, exist_ok=True)
    per_scene_kept, per_scene_objs, obj_frames, areas = {}, {}, [], []
    by_type, by_source = {}, {}
    for m in sorted((Path(dataset) / "shards").glob("*.json")):
        sp = m.stem
        for s in InsTrack(dataset, sp).samples():
            sid = s.meta["scene_id"]
            per_scene_kept[sid] = per_scene_kept.get(sid, 0) + s.n_frames
            per_scene_objs.setdefault(sid, set()).update(
                p["object_ids"][0] for p in s.meta["prompts"] if p["type"] != "text")
            for o in s.meta["objects"]:
                obj_frames.append(sum(v > 0 for v in o["visible_px"]))
                areas += [v for v in o["visible_px"] if v > 0]
            for p in s.meta["prompts"]:
                by_type[p["type"]] = by_type.get(p["type"], 0) + 1
                by_source[p["source"]] = by_source.get(p["source"], 0) + 1
    paths = []

    def save(fig, name):
        fig.tight_layout()
        p = out / name
        fig.savefig(p)
        plt.close(fig)
        paths.append(p)

    scenes = sorted(per_scene_kept)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3), dpi=100)
    ax[0].bar(range(len(scenes)), [per_scene_kept[s] for s in scenes], color="tab:blue")
    ax[0].set_title("frames in clips per scene")
    ax[0].set_xlabel("scene")
    ax[1].bar(range(len(scenes)), [len(per_scene_objs[s]) for s in scenes], color="tab:green")
    ax[1].set_title("prompted objects per scene")
    ax[1].set_xlabel("scene")
    save(fig, "per_scene.png")
    fig, ax = plt.subplots(1, 2, figsize=(9, 3), dpi=100)
    ax[0].hist(obj_frames, bins=range(0, max(obj_frames + [1]) + 2), color="tab:orange")
    ax[0].set_title("frames of a clip an object is visible in")
    if areas:
        ax[1].hist(np.log10(areas), bins=30, color="tab:purple")
    ax[1].set_title("mask area (log10 pixels)")
    save(fig, "visibility.png")
    fig, ax = plt.subplots(1, 2, figsize=(9, 3), dpi=100)
    ax[0].bar(list(by_type), list(by_type.values()), color="tab:red")
    ax[0].set_title("prompts by type")
    ax[1].bar(list(by_source), list(by_source.values()), color="tab:gray")
    ax[1].set_title("prompts by source")
    save(fig, "prompts.png")
    spread_plot(dataset, save)
    return paths


def spread_plot(dataset: Path, save) -> None:
    """Histograms of the samples' viewpoint spread for both sample-composition policies, from
    ``stats.json`` (the run's policy and the other, on the same kept frames)."""
    import json

    import matplotlib.pyplot as plt

    path = Path(dataset) / "stats.json"
    if not path.is_file():
        return
    splits = {sp: st for sp, st in json.loads(path.read_text()).items() if "spread" in st}
    fig, ax = plt.subplots(1, len(splits) or 1, figsize=(4.5 * max(1, len(splits)), 3), dpi=100,
                           squeeze=False)
    for a, (sp, st) in zip(ax[0], splits.items()):
        for k, (policy, sm) in enumerate(sorted(st["spread"].items())):
            if sm.get("samples"):
                width = 180 / len(sm["angle_hist"])  # stats.schema.json: 0 to 180 degrees
                centres = width * (np.arange(len(sm["angle_hist"])) + 0.5)
                a.bar(centres + (k - 0.5) * width * 0.4, sm["angle_hist"], width=width * 0.4,
                      label=policy)
        a.set_title(f"{sp}: widest angle between two views")
        a.set_xlabel("degrees")
        a.legend(fontsize=8)
    save(fig, "spread.png")
