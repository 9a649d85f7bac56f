"""instrack.pack: the split statistics are counted once, at pack time, and equal a recount from
the shards; the plots and the site's statistics are rendered from them without opening a tar."""

from __future__ import annotations

import tarfile

import numpy as np
import pytest

from instrack.data import InsTrack
from instrack.pack.plots import STATS_PLOTS, dataset_plots
from instrack.pack.stats import AREA_BINS, AREA_STEP, RunStats


def _recount(out, split):
    frames, objects, types, sources = {}, [], {}, {}
    area = [0] * (len(AREA_BINS) - 1)
    for s in InsTrack(out, split).samples():
        sid = s.meta["scene_id"]
        frames[sid] = frames.get(sid, 0) + s.n_frames
        for o in s.meta["objects"]:
            k = int(np.count_nonzero(o["visible_px"]))
            objects += [0] * (k + 1 - len(objects))
            objects[k] += 1
            for v in o["visible_px"]:
                if v:
                    area[min(len(area) - 1, int(np.log10(v) / AREA_STEP))] += 1
        for p in s.meta["prompts"]:
            types[p["type"]] = types.get(p["type"], 0) + 1
            sources[p["source"]] = sources.get(p["source"], 0) + 1
    return frames, objects, area, types, sources


def test_pack_time_statistics_equal_a_recount_from_the_shards(pipeline_out):
    stats = RunStats.read(pipeline_out / "stats.json")
    for sp, st in stats:
        frames, objects, area, types, sources = _recount(pipeline_out, sp)
        assert st.clip_frames == frames and st.object_frames == objects
        assert st.mask_area_log10 == area and sum(area) > 0
        assert st.prompts_by_type == types and st.prompts_by_source == sources
        assert sum(types.values()) == st.prompts  # point + box + mask + text
        assert sum(st.prompted_objects.values()) == st.objects


def test_plots_open_no_shard(pipeline_out, tmp_path, monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("a shard was opened")

    monkeypatch.setattr(tarfile, "open", refuse)
    paths = dataset_plots(pipeline_out, tmp_path / "plots")
    assert sorted(p.name for p in paths) == sorted(STATS_PLOTS)
    assert all(p.stat().st_size > 5000 for p in paths)


def test_the_plots_axes_name_what_they_count(pipeline_out, tmp_path, monkeypatch):
    """The per-scene plots are labelled with the scene ids, every plot names its axes, and the
    mask-area histogram spans the bins the data fills (a bin either side), not 10^0 to 10^8."""
    import matplotlib.pyplot as plt

    figures = []
    monkeypatch.setattr(plt, "close", figures.append)  # keep them to look at
    stats = RunStats.read(pipeline_out / "stats.json")
    dataset_plots(pipeline_out, tmp_path / "plots")
    per_scene, visibility = figures[0], figures[1]
    scenes = sorted({s for _, st in stats for s in st.clip_frames})
    for ax in per_scene.axes:
        assert [t.get_text() for t in ax.get_xticklabels()] == scenes
        assert ax.get_xlabel() == "scene" and ax.get_ylabel()
    for fig in figures:
        assert all(ax.get_ylabel() for ax in fig.axes), fig.axes
    area = np.sum([st.mask_area_log10 for _, st in stats], axis=0)
    used = np.nonzero(area)[0]
    lo, hi = visibility.axes[1].get_xlim()
    assert lo == AREA_BINS[max(used[0] - 1, 0)] and hi == AREA_BINS[used[-1] + 2]
    assert visibility.axes[1].get_xlabel() == "log10 pixels"
    monkeypatch.undo()
    for f in figures:
        plt.close(f)


def test_plots_of_a_dataset_without_statistics_are_a_clear_error(tmp_path):
    from instrack.errors import DataError

    with pytest.raises(DataError, match="stats.json"):
        dataset_plots(tmp_path, tmp_path / "plots")
