"""The learned reference model: a click or a box becomes the object, and tracking corrects
what the geometry gets wrong.

Two small convolutional networks, both working on square crops (:mod:`instrack.bench.crops`)
so that an object fills the network's input whatever the frame's size:

* **the reference step** (``ref`` net), used for point and box prompts: from the reference
  frame's RGB and sensor depth and the prompt (a Gaussian bump at each click, or the box
  filled), the object's mask. A click is answered in two passes: the whole frame (where is
  the object), then a window around that first mask grown by half (its edges); a box in one
  pass on the box grown by 40%. Mask prompts are their own reference mask; text prompts get
  the oracle view's ground truth, as the weight-free models do.
* **the tracking step** (``track`` net): the reference mask is lifted to 3D with the sensor
  depth and reprojected into every frame (the ``lift`` model: :func:`lift_frames`); in a window
  around each reprojection, grown by half, the network sees the RGB, the sensor depth, the
  reprojected mask and the reference frame's colour model back-projected (P(object | colour),
  the appearance the object had where it was prompted), and predicts the object's mask. Its
  output adds a learned multiple of the reprojected mask, so the untrained network is
  ``lift``; it learns where the reprojection is wrong (sensor holes and noise, the pose jitter,
  occlusion, an object leaving the view) and where the edges are. A frame where nothing
  reprojects is empty.

Training data come from the shards' ground truth of every frame: for the reference step,
(frame, object) pairs of every object of the instance maps with clicks drawn as the prompts
stage draws them (:func:`instrack.stages.prompts.visual_prompt`: the same erosion, never on an
anonymized pixel) and tight boxes; for the tracking step, each prompted (object, reference
frame) of every training sample and one more reference frame per object drawn at random, the
reference mask the ground truth (perturbed half the time, as a predicted mask would be),
lifted with the same sensor depth the benchmark uses. Loss: BCE + Dice per crop. The
checkpoint records the scenes it was trained on, and ``bench run`` refuses a split that shares
one (:func:`check_disjoint`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError, require
from ..masks import tight_box
from . import crops as C
from .baselines import lift_frames

FORMAT = 2
"""checkpoint format (1: the single U-Net at a fixed small size, refused with a message)"""

IN_CHANNELS = 7  # both nets: RGB, log depth ratio, depth valid, and two prompt channels


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (stored in the checkpoint)."""

    epochs: int = 8
    """passes over the training crops"""
    ref_side: int = 64
    """crop side of the reference step, px"""
    track_side: int = 32
    """crop side of the tracking step, px (every reprojected frame is one crop: the cost of a
    prompt)"""
    widths: tuple = (16, 32, 48, 64)
    """channels per level of both networks (the first level at half the crop's side)"""
    batch: int = 32
    """crops per step"""
    lr: float = 3e-3
    """Adam learning rate (cosine decay to a tenth)"""
    seed: int = 0
    """initialisation, data draws and shuffling"""
    scenes: int = 0
    """train on the split's first N scenes in sorted order (0: all; learning curves)"""
    objects_per_frame: int = 3
    """reference step: (frame, object) pairs drawn per frame (each gives a whole-frame click
    crop, a window click crop and a box crop)"""
    track_frames: int = 16
    """tracking step: frames drawn per (object, reference frame), beside every frame where
    the reprojection is not empty but the object absent (where false positives are made)"""
    extra_refs: int = 2
    """tracking step: reference frames drawn at random per prompted object, beside the
    prompts' own"""
    max_steps: int = 0
    """stop each network after this many steps (0: no limit; tests)"""
    eval_crops: int = 256
    """the loss over this many fixed training crops of each network is measured before and
    after training (0: not measured)"""
    val_split: str = "val"
    """the split scored after every epoch for the validation curve (Overall S-mIoU of its
    first val_prompts prompts; refused when it shares a scene with the training split; empty:
    no curve)"""
    val_prompts: int = 120
    """prompts of val_split scored per epoch"""


def full_mask(part, shape) -> np.ndarray:
    m, y0, x0 = part
    out = np.zeros(shape, bool)
    out[y0:y0 + m.shape[0], x0:x0 + m.shape[1]] = m
    return out


# ---------------------------------------------------------------------------------------------
# the networks' inputs
def ref_window_click(shape, points, coarse: np.ndarray | None):
    """The click's window: the whole frame for the first pass (``coarse`` None), else around
    the first pass's mask and the clicks, grown by half."""
    if coarse is None:
        return C.whole_frame(shape)
    pts = np.asarray(points, np.float64)
    b = tight_box(coarse) if coarse.any() else None
    x0, y0 = pts.min(0)
    x1, y1 = pts.max(0)
    if b is not None:
        x0, y0, x1, y1 = min(x0, b[0]), min(y0, b[1]), max(x1, b[2]), max(y1, b[3])
    else:
        r = max(8, min(shape[:2]) // 8)
        x0, y0, x1, y1 = x0 - r, y0 - r, x1 + r, y1 + r
    return C.window_around((x0, y0, x1, y1), 1.5, shape, min_side=16)


BOX_GROW = 1.4
"""a box prompt's window: the box grown by this"""


def ref_inputs(rgb, depth, win, side: int, points=None, box=None) -> np.ndarray:
    """(7, side, side): the frame's channels, the clicks' bumps, the box filled."""
    x = np.zeros((IN_CHANNELS, side, side), np.float32)
    if points is not None and len(points):
        pts = np.asarray(points, np.float64)
        near = np.zeros(depth.shape, bool)
        r = max(2, min(depth.shape) // 60)
        for px, py in pts:
            ix, iy = int(min(depth.shape[1] - 1, px)), int(min(depth.shape[0] - 1, py))
            near[max(0, iy - r):iy + r + 1, max(0, ix - r):ix + r + 1] = True
        d0 = C.depth_ref(depth, near)
        x[5] = C.click_map(pts, win, side)
    else:
        x0, y0, x1, y1 = (int(v) for v in box)
        where = np.zeros(depth.shape, bool)
        where[y0:y1 + 1, x0:x1 + 1] = True
        d0 = C.depth_ref(depth, where)
        x[6] = C.box_map(box, win, side)
    x[:5] = C.frame_channels(rgb, depth, win, side, d0)
    return x


def track_window(part, shape):
    m, y0, x0 = part
    b = tight_box(m)
    return C.window_around((b[0] + x0, b[1] + y0, b[2] + x0, b[3] + y0), 1.5, shape,
                           min_side=16)


def track_inputs(rgb, depth, part, colour, side: int):
    """(window, (7, side, side)) of one tracked frame: the frame's channels (depth relative to
    the sensor depth under the reprojection), the reprojected mask, the colour model
    back-projected."""
    m, y0, x0 = part
    shape = depth.shape
    win = track_window(part, shape)
    sub = depth[y0:y0 + m.shape[0], x0:x0 + m.shape[1]]
    d = sub[m & (sub > 0)]
    d0 = float(np.median(d)) if d.size else C.depth_ref(depth, np.ones(shape, bool))
    x = np.empty((IN_CHANNELS, side, side), np.float32)
    x[:5] = C.frame_channels(rgb, depth, win, side, d0)
    x[5] = C.crop_part(m, y0, x0, win, side)
    x[6] = C.colour_map(x[:3], colour)
    return win, x


# ---------------------------------------------------------------------------------------------
# the network
def build_net(widths=(16, 32, 48, 64), prior_channel: int | None = None):
    """A U-Net on a crop: a stride-2 stem (the first level at half the side), ``widths``
    channels per level, decoded back to the crop's side; ``prior_channel``: the output adds a
    learned multiple of that input channel (as a +-1 map), initialised so that the untrained
    network returns it."""
    torch = require("torch", "pip install 'instrack[torch]'")
    nn = torch.nn

    def conv(a, b, stride=1):
        return nn.Sequential(nn.Conv2d(a, b, 3, stride=stride, padding=1, bias=False),
                             nn.GroupNorm(4, b), nn.ReLU(inplace=True))

    class CropUNet(nn.Module):
        def __init__(self):
            super().__init__()
            w = list(widths)
            self.full = conv(IN_CHANNELS, 8)
            self.enc = nn.ModuleList([nn.Sequential(conv(8 if i == 0 else w[i - 1], w[i], 2),
                                                    conv(w[i], w[i])) for i in range(len(w))])
            self.dec = nn.ModuleList([conv(w[i + 1] + w[i], w[i]) for i in range(len(w) - 1)])
            self.out = nn.Sequential(nn.Conv2d(w[0] + 8, 1, 3, padding=1))
            self.prior_channel = prior_channel
            if prior_channel is not None:
                self.prior = nn.Parameter(torch.tensor(3.0))
                nn.init.zeros_(self.out[-1].weight)
                nn.init.zeros_(self.out[-1].bias)

        def forward(self, x):
            f = nn.functional
            full = self.full(x)
            skips, h = [], full
            for e in self.enc:
                h = e(h)
                skips.append(h)
            for i in reversed(range(len(self.dec))):
                h = f.interpolate(h, size=skips[i].shape[2:], mode="bilinear",
                                  align_corners=False)
                h = self.dec[i](torch.cat([h, skips[i]], 1))
            h = f.interpolate(h, size=x.shape[2:], mode="bilinear", align_corners=False)
            y = self.out(torch.cat([h, full], 1))[:, 0]
            if self.prior_channel is not None:
                y = y + self.prior * (2 * x[:, self.prior_channel] - 1)
            return y

    return CropUNet()


def loss_fn(logits, y):
    """BCE + soft Dice, the Dice per crop (each crop's object weighs the same)."""
    import torch

    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, y)
    p = torch.sigmoid(logits)
    inter = (p * y).sum((1, 2))
    dice = 1 - (2 * inter + 1) / (p.sum((1, 2)) + y.sum((1, 2)) + 1)
    return bce + dice.mean()


# ---------------------------------------------------------------------------------------------
# predicting (one prompt or a sample's prompts at once)
class Nets:
    """The two networks in eval mode and their crop sides."""

    def __init__(self, ref, track, ref_side: int, track_side: int):
        import torch

        # channels-last: oneDNN's convolutions run about twice as fast on a CPU in that layout
        self.ref = ref.to(memory_format=torch.channels_last)
        self.track = track.to(memory_format=torch.channels_last)
        self.ref_side, self.track_side = ref_side, track_side

    def run(self, net, xs: list) -> np.ndarray:
        """Probabilities (N, side, side) of crops ``xs``, in chunks of 128, channels-last."""
        import torch

        if not xs:
            return np.zeros((0, 1, 1), np.float32)
        out = []
        with torch.no_grad():
            for i in range(0, len(xs), 128):
                x = torch.from_numpy(np.stack(xs[i:i + 128])).to(memory_format=torch.channels_last)
                out.append(torch.sigmoid(net(x)).contiguous().numpy())
        return np.concatenate(out)


def _components_holding(m: np.ndarray, points) -> np.ndarray:
    """The connected components of ``m`` that hold a click (all of ``m`` when none does)."""
    import cv2

    if not m.any():
        return m
    n, lab = cv2.connectedComponents(m.astype(np.uint8), connectivity=8)
    h, w = m.shape
    keep = {int(lab[min(h - 1, int(y)), min(w - 1, int(x))]) for x, y in points} - {0}
    return np.isin(lab, list(keep)) if keep else m


def _pasted(prob, win, shape) -> np.ndarray:
    out = np.zeros(shape, bool)
    p = C.paste(prob, win, shape)
    if p is not None:
        m, y0, x0 = p
        out[y0:y0 + m.shape[0], x0:x0 + m.shape[1]] = m
    return out


def reference_masks(nets: Nets, items: list, depths: list) -> list:
    """The reference-frame mask of each prompt item (one sample's): the learned reference step
    for point and box prompts (batched over the items), the mask itself for mask prompts, the
    oracle view for text."""
    from .prompting import reference_mask

    out: list = [None] * len(items)
    clicks, boxes = [], []
    for i, it in enumerate(items):
        p = it.prompt
        if p["type"] == "point":
            clicks.append((i, p["points"] + ([p["centre_point"]] if "centre_point" in p else [])))
        elif p["type"] == "box":
            boxes.append(i)
        else:
            out[i] = reference_mask(it, None)
    s = nets.ref_side
    for passes in (0, 1):
        xs, wins = [], []
        for i, pts in clicks:
            it = items[i]
            ref = it.prompt["ref_frame"]
            win = ref_window_click(depths[ref].shape, pts, out[i] if passes else None)
            wins.append(win)
            xs.append(ref_inputs(it.sample.rgb[ref], depths[ref], win, s, points=pts))
        for (i, pts), win, prob in zip(clicks, wins, nets.run(nets.ref, xs)):
            shape = depths[items[i].prompt["ref_frame"]].shape
            m = _components_holding(_pasted(prob, win, shape), pts)
            if passes == 0 or m.any():
                out[i] = m
    xs, wins = [], []
    for i in boxes:
        it = items[i]
        ref, box = it.prompt["ref_frame"], it.prompt["box"]
        win = C.window_around(box, BOX_GROW, depths[ref].shape, min_side=16)
        wins.append(win)
        xs.append(ref_inputs(it.sample.rgb[ref], depths[ref], win, s, box=box))
    for i, win, prob in zip(boxes, wins, nets.run(nets.ref, xs)):
        box = items[i].prompt["box"]
        shape = depths[items[i].prompt["ref_frame"]].shape
        inbox = np.zeros(shape, bool)
        inbox[box[1]:box[3] + 1, box[0]:box[2] + 1] = True
        m = _pasted(prob, win, shape) & inbox
        out[i] = m if m.any() else inbox
    for i, pts in clicks:
        if not out[i].any():  # nothing found: the clicks themselves
            m = np.zeros(out[i].shape, bool)
            for x, y in pts:
                m[min(m.shape[0] - 1, int(y)), min(m.shape[1] - 1, int(x))] = True
            out[i] = m
    return out


def track_rles(nets: Nets, sample, ref_masks: list, refs: list, depths: list) -> list:
    """COCO RLEs per frame for each (reference mask, reference frame) of one sample: the
    tracking step over every reprojected frame of every prompt in one batch."""
    from ..masks import encode_rle, encode_rle_crop

    frames = sample.meta["frames"]
    n = sample.n_frames
    jobs, xs = [], []
    outs = []
    for q, (m, ref) in enumerate(zip(ref_masks, refs)):
        parts = lift_frames(m, ref, depths, frames)
        colour = C.colour_model(sample.rgb[ref], m)
        row: list = [None] * n
        for k, part in enumerate(parts):
            if k == ref or part is None:
                continue
            win, x = track_inputs(sample.rgb[k], depths[k], part, colour, nets.track_side)
            jobs.append((q, k, win))
            xs.append(x)
        row[ref] = encode_rle(m)
        outs.append(row)
    shape = ref_masks[0].shape if ref_masks else (0, 0)
    for (q, k, win), prob in zip(jobs, nets.run(nets.track, xs)):
        p = C.paste(prob, win, shape)
        outs[q][k] = encode_rle_crop(p[0], p[1], p[2], shape) if p is not None else None
    empty = encode_rle_crop(np.zeros((0, 0), bool), 0, 0, shape)
    return [[r if r is not None else empty for r in row] for row in outs]


def predict_sample_rles(nets: Nets, items: list, depths: list) -> list:
    """The learned model on prompt items of one sample: COCO RLEs per frame per item. Prompts
    with the same reference mask on the same frame (a mask prompt and the text prompts of its
    object and frame; several expressions of one object) are tracked once."""
    if not items:
        return []
    with C.one_cv2_thread():
        return _predict(nets, items, depths)


def _predict(nets: Nets, items: list, depths: list) -> list:
    masks = reference_masks(nets, items, depths)
    refs = [int(it.prompt["ref_frame"]) for it in items]
    first: dict = {}
    which = []
    for i, (m, ref) in enumerate(zip(masks, refs)):
        key = (ref, m.shape, np.packbits(m).tobytes())
        which.append(first.setdefault(key, i))
    todo = sorted(set(which))
    rles = track_rles(nets, items[0].sample, [masks[i] for i in todo], [refs[i] for i in todo],
                      depths)
    by = dict(zip(todo, rles))
    return [by[w] for w in which]


# ---------------------------------------------------------------------------------------------
# checkpoints
_LOADED: dict = {}


def load(ckpt) -> tuple:
    """(:class:`Nets`, checkpoint document), cached per process."""
    import pickle

    torch = require("torch", "pip install 'instrack[torch]'")
    key = str(ckpt)
    if key not in _LOADED:
        try:
            doc = torch.load(key, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, KeyError, ValueError, EOFError,
                pickle.UnpicklingError) as exc:
            raise DataError(f"not an instrack checkpoint ({exc})", path=ckpt)
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise DataError("a checkpoint of an older instrack (the single small U-Net): "
                            "train it again with instrack bench train", path=ckpt)
        try:
            cfg = doc["config"]
            ref = build_net(tuple(cfg["widths"]))
            track = build_net(tuple(cfg["widths"]), prior_channel=5)
            ref.load_state_dict(doc["ref"])
            track.load_state_dict(doc["track"])
        except (RuntimeError, KeyError, ValueError, TypeError) as exc:
            raise DataError(f"not an instrack checkpoint ({exc})", path=ckpt)
        ref.eval()
        track.eval()
        _LOADED.clear()
        _LOADED[key] = (Nets(ref, track, cfg["ref_side"], cfg["track_side"]), doc)
    return _LOADED[key]


def split_scenes(dataset: Path, split: str) -> list[str]:
    """The scene ids of a split's samples (read from the shards' sample records)."""
    from ..data import InsTrack

    return sorted({s.meta["scene_id"] for s in InsTrack(dataset, split).samples()})


def check_disjoint(trained_on, dataset: Path, split: str, ckpt=None) -> None:
    """A DataError when the split shares a scene with the checkpoint's training scenes: a
    trained model is scored only on scenes it never saw."""
    shared = sorted(set(trained_on) & set(split_scenes(dataset, split)))
    if shared:
        more = f" and {len(shared) - 5} more" if len(shared) > 5 else ""
        raise DataError(f"the checkpoint was trained on {len(shared)} scene(s) of split "
                        f"{split} ({', '.join(shared[:5])}{more}): a trained model is scored "
                        "only on scenes it never trained on; score it on another split or "
                        "train it on scenes outside this one", path=ckpt)
