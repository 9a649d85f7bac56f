"""The fast path of ``instrack bench run``: every model on a sample's prompts at once.

What the trackers of :mod:`instrack.bench.baselines` compute, computed once where it is shared:

* a sample's frames are decoded once, its sensor depths (the shards' ``fNNN.lidar.png``
  members, upsampled) computed once, for every prompt and model;
* a prompt's reference mask (GrabCut for points and boxes) is computed once for every model;
* the flow fields of a sample are computed once (per ordered frame pair) for all its prompts;
* ``lift`` splats and closes on a crop around the reprojected points, ``flow`` warps on a
  window around the mask grown by how far the flow reaches (its full-frame maps made once per
  frame pair for all the sample's prompts), and both write the RLE from the crop: no
  full-frame pass per prompt and frame. The crops are exact (see
  :func:`lift_rles`, :func:`flow_rles`): ``copy`` and ``lift`` predictions are identical to
  the full-frame reference path (:mod:`instrack.bench.reference`), and so are ``flow``'s
  (``tests/test_bench.py`` and ``benchmarks/bench.py`` compare them);
* scoring works on RLEs (pycocotools' merge and area): no mask is decoded;
* ``--workers N`` spreads samples over N processes.
"""

from __future__ import annotations

import numpy as np

from ..errors import DataError
from ..masks import LabelRuns, encode_rle_crop
from .baselines import farneback, flow_gray, flow_maps, lift_frames, warp


def _crop_box(m: np.ndarray):
    """Half-open ``(y0, y1, x0, x1)`` of the mask's pixels (a crop, not the package's
    inclusive xyxy box: :func:`instrack.masks.tight_box`), None when empty."""
    ys = np.flatnonzero(m.any(axis=1))
    if ys.size == 0:
        return None
    xs = np.flatnonzero(m.any(axis=0))
    return int(ys[0]), int(ys[-1]) + 1, int(xs[0]), int(xs[-1]) + 1


class FlowReach:
    """How far the upsampled flow of one frame pair reaches, per tile of the frame: an exact
    bound that keeps the warp's crop tight when the flow is large elsewhere in the frame.

    The frame pixel at low-resolution position ``pos = (x + 0.5) * s - 0.5`` interpolates the
    low-resolution pixels floor(pos) and floor(pos) + 1 (clamped at the border), so its flow
    component is at most the largest one within 1 px of pos. Each tile of 8 x 8 low-resolution
    pixels holds the largest component (in frame pixels) within 2 px of the tile."""

    TILE = 8

    def __init__(self, flow: np.ndarray, shape):
        import cv2

        h, w = shape
        fh, fw = flow.shape[:2]
        sx, sy = fw / w, fh / h
        a = np.maximum(np.abs(flow[..., 0]) / sx, np.abs(flow[..., 1]) / sy).astype(np.float32)
        a = cv2.dilate(a, np.ones((5, 5), np.uint8), borderType=cv2.BORDER_REPLICATE)
        t = self.TILE
        ny, nx = -(-fh // t), -(-fw // t)
        pad = np.zeros((ny * t, nx * t), np.float32)
        pad[:fh, :fw] = a
        self.reach = pad.reshape(ny, t, nx, t).max(axis=(1, 3))
        self.xe = self._edges(nx, sx, w)
        self.ye = self._edges(ny, sy, h)
        self.max = float(self.reach.max()) if self.reach.size else 0.0

    @classmethod
    def _edges(cls, n: int, s: float, size: int) -> np.ndarray:
        """Frame pixel edges of the tiles: tile j holds pixels whose position lies in
        [j * TILE, (j + 1) * TILE) (up to rounding, which the 2 px dilation covers)."""
        e = [0] + [int(np.clip(np.floor((cls.TILE * j + 0.5) / s - 0.5), 0, size))
                   for j in range(1, n)] + [size]
        return np.maximum.accumulate(np.asarray(e))

    def region(self, y0: int, y1: int, x0: int, x1: int, shape):
        """(y0, y1, x0, x1): the support box [y0, y1) x [x0, x1) grown to every tile whose
        flow could reach within 2 px of it; every pixel outside samples background."""
        dx = np.maximum(0, np.maximum(x0 - (self.xe[1:] - 1), self.xe[:-1] - (x1 - 1)))
        dy = np.maximum(0, np.maximum(y0 - (self.ye[1:] - 1), self.ye[:-1] - (y1 - 1)))
        inc = (dx[None, :] <= self.reach + 2) & (dy[:, None] <= self.reach + 2)
        rows, cols = np.nonzero(inc)
        if rows.size == 0:
            return y0, y1, x0, x1
        return (min(y0, int(self.ye[rows.min()])), max(y1, int(self.ye[rows.max() + 1])),
                min(x0, int(self.xe[cols.min()])), max(x1, int(self.xe[cols.max() + 1])))


class SampleWork:
    """What every prompt of one sample shares."""

    def __init__(self, sample, depths, order: list):
        """``depths``: the sample's sensor depths, or a function making them (called once,
        when a model first needs them)."""
        self.sample, self._depths, self.order = sample, depths, order
        self.frames = sample.meta["frames"]
        self.n = sample.n_frames
        self._gray: dict = {}
        self._flow: dict = {}
        self._runs: dict = {}

    @property
    def depths(self) -> list:
        if callable(self._depths):
            self._depths = self._depths()
        return self._depths

    def flow(self, cur: int, prev: int):
        """(low-resolution flow cur -> prev, its :class:`FlowReach`)."""
        key = (cur, prev)
        if key not in self._flow:
            for j in key:
                if j not in self._gray:
                    self._gray[j] = flow_gray(self.sample.rgb[j])
            f = farneback(self._gray[cur], self._gray[prev])
            self._flow[key] = (f, FlowReach(f, self.sample.rgb[cur].shape[:2]))
        return self._flow[key]

    def runs(self, k: int) -> LabelRuns:
        if k not in self._runs:
            self._runs[k] = LabelRuns(self.sample.instance[k])
        return self._runs[k]

    def truth(self, k: int, object_ids) -> tuple[dict, int]:
        """(the prompt's ground truth in frame k over its valid pixels, as an RLE; its area),
        computed once for every model and directory scored."""
        from ..masks import rle_area, rle_intersect

        key = ("truth", k, tuple(object_ids))
        if key not in self._runs:
            g = self.runs(k).rle(object_ids)
            v = self.valid_rle(k)
            if v is not None:
                g = rle_intersect(g, v)
            self._runs[key] = (g, rle_area(g))
        return self._runs[key]

    def valid_rle(self, k: int) -> dict | None:
        """The frame's valid pixels as an RLE, None when every pixel is valid."""
        key = ("valid", k)
        if key not in self._runs:
            v = self.sample.valid[k]
            self._runs[key] = None if v.all() else LabelRuns(v.astype(np.uint8)).rle([1])
        return self._runs[key]


def lift_rles(ref_mask, ref_rle, ref: int, work: SampleWork) -> list[dict]:
    """``lift`` as :func:`instrack.bench.baselines.track_lift`, on crops
    (:func:`instrack.bench.baselines.lift_frames`), each written as an RLE from its crop."""
    shape = ref_mask.shape
    empty = encode_rle_crop(np.zeros((0, 0), bool), 0, 0, shape)
    parts = lift_frames(ref_mask, ref, work.depths, work.frames)
    return [ref_rle if k == ref else empty if part is None else
            encode_rle_crop(part[0], part[1], part[2], shape) for k, part in enumerate(parts)]


def flow_rles(refs: list, work: SampleWork) -> list[list[dict]]:
    """``flow`` as :func:`instrack.bench.baselines.track_flow` for every prompt of a sample at
    once (``refs``: [(reference mask, reference frame), ...]), on crops: one list of RLEs per
    prompt.

    The walk is pair-major: each ordered frame pair's full-frame maps
    (:func:`instrack.bench.baselines.flow_maps`) are made once and every prompt whose walk crosses
    that pair warps its previous mask through them (forward pairs in clip order, then backward
    ones: a prompt's mask in the previous frame is always ready). A frame pixel takes the
    previous mask at its source coordinates; the warp covers the previous mask's box grown to
    every tile of the frame whose flow could reach it (:class:`FlowReach`), so every pixel
    outside samples background; the previous mask sits in a frame-sized canvas, so the warped
    window holds exactly the full-frame warp's pixels."""
    if not refs:
        return []
    shape = refs[0][0].shape
    n, order = work.n, work.order
    state = []  # per prompt: {frame: (crop, (y, x)) or None}
    pos = []
    for ref_mask, ref in refs:
        box = _crop_box(ref_mask)
        state.append({ref: (ref_mask[box[0]:box[1], box[2]:box[3]], (box[0], box[2]))
                      if box else None})
        pos.append(order.index(ref))
    canvas = np.zeros(shape, np.uint8)
    steps = [(i, i + 1) for i in range(n - 1)] + [(i, i - 1) for i in range(n - 1, 0, -1)]
    for i, j in steps:  # from order[i] to order[j]
        prev, cur = order[i], order[j]
        forward = j > i
        walkers = [q for q in range(len(refs)) if (pos[q] <= i if forward else pos[q] >= i)]
        maps = None
        for q in walkers:
            st = state[q]
            st[cur] = None
            if st[prev] is None:
                continue
            crop, off = st[prev]
            flow, reach = work.flow(cur, prev)
            if maps is None:
                maps = flow_maps(flow, shape)
            y0, y1, x0, x1 = reach.region(off[0], off[0] + crop.shape[0], off[1],
                                          off[1] + crop.shape[1], shape)
            cy, cx = off[0] + crop.shape[0], off[1] + crop.shape[1]
            canvas[off[0]:cy, off[1]:cx] = crop * np.uint8(255)
            m = warp(canvas, maps[0][y0:y1, x0:x1], maps[1][y0:y1, x0:x1])
            canvas[off[0]:cy, off[1]:cx] = 0
            b = _crop_box(m)
            if b:
                st[cur] = (m[b[0]:b[1], b[2]:b[3]], (y0 + b[0], x0 + b[2]))
    empty = encode_rle_crop(np.zeros((0, 0), bool), 0, 0, shape)
    return [[encode_rle_crop(st[k][0], *st[k][1], shape) if st[k] is not None else empty
             for k in range(n)] for st in state]


# ---------------------------------------------------------------------------------------------
# one sample: predict what is not predicted yet, then score
def frame_order(sample, seed: int, shuffle: bool) -> list:
    from ..seeds import derive_rng

    order = list(range(sample.n_frames))
    if shuffle:
        derive_rng(seed, sample.key, "shuffle").shuffle(order)
    return order


def frame_thresholds(sample) -> list[int]:
    """Per frame of a sample its visibility threshold (``visible_min_px``, recorded by the
    shards); a DataError for samples made before it was recorded: they were drawn by another
    policy and cannot be scored by this benchmark."""
    try:
        return [int(f["visible_min_px"]) for f in sample.meta["frames"]]
    except KeyError:
        raise DataError(f"sample {sample.key}: made by an older instrack (its frames record no "
                        "visible_min_px): rebuild the dataset with instrack run --force; "
                        "results of older datasets are not comparable with this benchmark")


def score_rles(preds: list, work: SampleWork, prompt: dict, include_reference: bool = False):
    """The prompt's :class:`~instrack.bench.metrics.PromptScore` from RLEs, as
    :func:`instrack.bench.metrics.prompt_scores` computes it from masks (one definition:
    :func:`~instrack.bench.metrics.score_parts`), or None for a sample without frames."""
    from ..masks import rle_area, rle_intersect
    from .metrics import score_parts

    parts = []
    for k in range(work.n):
        p = preds[k]
        g, ga = work.truth(k, prompt["object_ids"])
        v = work.valid_rle(k)
        if v is not None:
            p = rle_intersect(p, v)
        pa = rle_area(p)
        inter = rle_area(rle_intersect(p, g)) if ga and pa else 0
        parts.append((ga, pa, inter))
    return score_parts(parts, frame_thresholds(work.sample), int(prompt["ref_frame"]),
                       include_reference)
