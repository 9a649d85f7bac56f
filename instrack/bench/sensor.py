"""Sensor depth for the benchmark's fast path and training: LiDAR read forward per scene.

:class:`LidarStreams` keeps one forward reader of a scene's depth.bin per process, so that
consecutive samples of a scene do not decode the stream from its start;
:func:`sample_depths` is the sensor depth of every frame of a sample through it
(:func:`instrack.bench.models.sensor_depth` makes each frame's).
"""

from __future__ import annotations

from pathlib import Path

from . import models as M


class LidarStreams:
    """Per process: the LiDAR depth of each scene read forward from depth.bin (or the PNGs),
    so that consecutive samples of a scene do not read the stream from its start."""

    def __init__(self, dataset_root):
        self.root = Path(dataset_root) if dataset_root is not None else None
        self.scene, self.it, self.pos = None, None, -1

    def frames(self, sample) -> dict | None:
        from ..scannetpp import ScenePaths, depth_form, frame_number, read_lidar_depth

        if self.root is None or sample.meta["camera"] != "iphone":
            return None
        sid = sample.meta["scene_id"]
        paths = ScenePaths(self.root, sid)
        ids = [f["frame_id"] for f in sample.meta["frames"]]
        nums = {frame_number(f): f for f in ids}
        if depth_form(paths) != "bin" or None in nums:
            return read_lidar_depth(paths, ids)
        if sid != self.scene or min(nums) <= self.pos:
            from ..streams import iter_depth_bin

            self.scene, self.pos = sid, -1
            self.it = iter_depth_bin(paths.iphone_depth_bin, None, sid)
        out = {}
        for n, d in self.it:
            self.pos = n
            if n in nums:
                out[nums[n]] = d
            if n >= max(nums):
                break
        return out


_LIDAR: dict = {}


def _lidar_for(dataset_root) -> LidarStreams:
    key = str(dataset_root)
    if key not in _LIDAR:
        _LIDAR.clear()
        _LIDAR[key] = LidarStreams(dataset_root)
    return _LIDAR[key]


def sample_depths(sample, dataset_root, seed: int, faults: bool = False) -> list:
    lidar = _lidar_for(dataset_root).frames(sample)
    return [M.sensor_depth(sample, k, dataset_root, seed, lidar or {}, faults)
            for k in range(sample.n_frames)]
