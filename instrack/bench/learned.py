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

import io
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataError, require
from ..units import write_atomic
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
    """tracking step: frames drawn per (object, reference frame)"""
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


def _full(part, shape) -> np.ndarray:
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
    b = C.mask_box(coarse)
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
    b = C.mask_box(m)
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


# ---------------------------------------------------------------------------------------------
# training data
@dataclass
class Crops:
    """Training crops of one network: inputs (N, 7, s, s) float16, targets (N, s, s) bool."""

    x: list = field(default_factory=list)
    y: list = field(default_factory=list)

    def add(self, x, y):
        self.x.append(x.astype(np.float16))
        self.y.append(y)

    def extend(self, other: "Crops"):
        self.x += other.x
        self.y += other.y


def _target(gt: np.ndarray, win, side: int) -> np.ndarray:
    return C.crop(gt.astype(np.float32), win, side) > 0.5


def _perturb(m: np.ndarray, rng) -> np.ndarray:
    """A reference mask as a prediction might give it: grown or shrunk by a few pixels, or a
    blob cut off or added at its edge."""
    import cv2

    r = int(rng.integers(1, 4))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    u = m.astype(np.uint8)
    kind = int(rng.integers(3))
    if kind == 0:
        out = cv2.dilate(u, k)
    elif kind == 1:
        out = cv2.erode(u, k)
    else:
        ys, xs = np.nonzero(m)
        i = int(rng.integers(len(ys)))
        rad = max(2, int(np.sqrt(len(ys)) / 4))
        out = u.copy()
        cv2.circle(out, (int(xs[i]), int(ys[i])), rad, int(rng.integers(2)), -1)
    out = out.astype(bool)
    return out if out.sum() >= 5 else m


def sample_crops(sample, cfg: TrainConfig) -> tuple[Crops, Crops]:
    """(reference-step crops, tracking-step crops) of one training sample."""
    from ..seeds import derive_rng
    from ..stages.prompts import PromptsConfig, visual_prompt
    from .depth import sample_depths

    rng = derive_rng(cfg.seed, sample.key, "train-crops")
    depths = sample_depths(sample, cfg.seed)
    frames = sample.meta["frames"]
    pcfg = PromptsConfig()
    refc, trackc = Crops(), Crops()
    s = cfg.ref_side
    prompted = sorted({int(o) for p in sample.meta["prompts"] for o in p["object_ids"]})
    for k in range(sample.n_frames):
        inst, valid, rgb, d = sample.instance[k], sample.valid[k], sample.rgb[k], depths[k]
        min_px = max(pcfg.min_mask_px, int(frames[k].get("visible_min_px", 1)))
        ids, counts = np.unique(inst[inst > 0], return_counts=True)
        ids = [int(i) for i, c in zip(ids, counts) if c >= min_px]
        if not ids:
            continue
        pick = rng.permutation(len(ids))[:cfg.objects_per_frame]
        for j in sorted(pick.tolist()):
            gt = inst == ids[j]
            if np.count_nonzero(gt & valid) < pcfg.n_points:
                continue
            vp = visual_prompt(gt, pcfg, rng, valid)
            n_clicks = 1 if rng.random() < 0.8 else int(rng.integers(2, 6))
            pts = vp["points"][:n_clicks] + ([vp["centre_point"]] if n_clicks > 1 else [])
            win = C.whole_frame(gt.shape)
            refc.add(ref_inputs(rgb, d, win, s, points=pts), _target(gt, win, s))
            win = C.window_around(vp["box"], rng.uniform(1.15, 2.2), gt.shape, 16,
                                  tuple(rng.uniform(-0.18, 0.18, 2)))
            refc.add(ref_inputs(rgb, d, win, s, points=pts), _target(gt, win, s))
            grow = BOX_GROW if rng.random() < 0.5 else rng.uniform(1.25, 1.6)
            win = C.window_around(vp["box"], grow, gt.shape, 16)
            refc.add(ref_inputs(rgb, d, win, s, box=vp["box"]), _target(gt, win, s))
    # tracking: the prompts' (objects, reference frame) and more reference frames per object
    pairs = []
    for p in sample.meta["prompts"]:
        key = (tuple(sorted(int(o) for o in p["object_ids"])), int(p["ref_frame"]))
        if key not in pairs:
            pairs.append(key)
    for oid in prompted:
        seen = [k for k in range(sample.n_frames)
                if np.count_nonzero(sample.instance[k] == oid) >= pcfg.min_mask_px]
        for k in rng.permutation(seen)[:cfg.extra_refs].tolist() if seen else []:
            if ((oid,), k) not in pairs:
                pairs.append(((oid,), k))
    ts = cfg.track_side
    for ids, ref in pairs:
        gts = sample.gt_masks(ids)
        if np.count_nonzero(gts[ref]) < pcfg.min_mask_px:
            continue
        m = _perturb(gts[ref], rng) if rng.random() < 0.5 else gts[ref]
        parts = lift_frames(m, ref, depths, frames)
        colour = C.colour_model(sample.rgb[ref], m)
        todo = [k for k, part in enumerate(parts) if k != ref and part is not None]
        for k in sorted(rng.permutation(todo)[:cfg.track_frames].tolist()):
            win, x = track_inputs(sample.rgb[k], depths[k], parts[k], colour, ts)
            trackc.add(x, _target(gts[k], win, ts))
    return refc, trackc


def _sample_crops_job(sample, cfg):
    return sample_crops(sample, cfg)


def training_crops(dataset: Path, split: str, cfg: TrainConfig, workers: int, progress: bool):
    """(reference crops, tracking crops, scenes) of the split's training samples, in sample
    order whatever the worker count."""
    from functools import partial

    from ..data import InsTrack
    from ..executors import pool_map
    from ..progress import progress as progress_bar

    scenes = split_scenes(dataset, split)
    if cfg.scenes:
        scenes = scenes[:cfg.scenes]
    keep = set(scenes)
    samples = (s for s in InsTrack(dataset, split).samples() if s.meta["scene_id"] in keep)
    done = {}
    bar = progress_bar(desc="training crops", unit="sample", disable=not progress)
    for i, res in pool_map(partial(_sample_crops_job, cfg=cfg), samples, workers):
        done[i] = res
        bar.update(1)
    bar.close()
    refc, trackc = Crops(), Crops()
    for i in sorted(done):
        refc.extend(done[i][0])
        trackc.extend(done[i][1])
    return refc, trackc, scenes


# ---------------------------------------------------------------------------------------------
# training
def _fit(net, data: Crops, cfg: TrainConfig, gen, name: str, progress: bool,
         after_epoch=None) -> tuple[list, list]:
    """Adam with cosine decay over the crops (augmented by horizontal flips): (loss per step,
    mean loss per epoch)."""
    import math

    import torch

    from ..progress import progress as progress_bar

    x = torch.from_numpy(np.stack(data.x))
    y = torch.from_numpy(np.stack(data.y))
    n = len(x)
    steps_per_epoch = max(1, -(-n // cfg.batch))
    total = steps_per_epoch * cfg.epochs
    if cfg.max_steps:
        total = min(total, cfg.max_steps)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda t: 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, t / max(1, total)))))
    losses, per_epoch = [], []
    step = 0
    for epoch in range(cfg.epochs):
        net.train()
        order = torch.randperm(n, generator=gen)
        flips = torch.rand(n, generator=gen) < 0.5
        bar = progress_bar(range(steps_per_epoch), desc=f"{name} epoch {epoch + 1}/{cfg.epochs}",
                           unit="step", disable=not progress)
        ep = []
        for b in bar:
            idx = order[b * cfg.batch:(b + 1) * cfg.batch]
            xb, yb = x[idx].float(), y[idx].float()
            f = flips[idx]
            xb[f] = xb[f].flip(-1)
            yb[f] = yb[f].flip(-1)
            loss = loss_fn(net(xb), yb)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            ep.append(losses[-1])
            bar.set_postfix_str(f"loss={losses[-1]:.3f}")
            step += 1
            if step >= total:
                break
        per_epoch.append(float(np.mean(ep)))
        if after_epoch is not None:
            after_epoch(epoch)
        if step >= total:
            break
    net.eval()
    return losses, per_epoch


def _eval_loss(net, data: Crops, k: int) -> float | None:
    import torch

    if not k or not data.x:
        return None
    idx = np.linspace(0, len(data.x) - 1, min(k, len(data.x))).round().astype(int)
    x = torch.from_numpy(np.stack([data.x[i] for i in idx])).float()
    y = torch.from_numpy(np.stack([data.y[i] for i in idx])).float()
    was = net.training
    net.eval()
    with torch.no_grad():
        v = float(loss_fn(net(x), y))
    net.train(was)
    return v


class ValCurve:
    """Overall S-mIoU (headline rules) of a validation split's first prompts, for the
    per-epoch curve; ``lift`` on the same prompts beside it."""

    def __init__(self, dataset: Path, split: str, n_prompts: int, seed: int):
        from ..data import InsTrack
        from .depth import sample_depths

        self.groups = []  # (sample, items, depths)
        count = 0
        for s in InsTrack(dataset, split).samples():
            items = [it for it in _items(s) if it.prompt["type"] != "mask"]
            if not items:
                continue
            items = items[:n_prompts - count]
            self.groups.append((s, items, sample_depths(s, seed)))
            count += len(items)
            if count >= n_prompts:
                break
        self.n = count
        self.lift = self._score(None)

    def _score(self, nets) -> float:
        from ..masks import decode_rle
        from .metrics import prompt_scores
        from .prompting import reference_mask

        vals = []
        for s, items, depths in self.groups:
            if nets is None:
                masks = []
                for it in items:
                    ref = it.prompt["ref_frame"]
                    parts = lift_frames(reference_mask(it, s.rgb[ref]), ref, depths,
                                        s.meta["frames"])
                    shape = depths[ref].shape
                    masks.append([_full(p, shape) if p is not None else np.zeros(shape, bool)
                                  for p in parts])
            else:
                masks = [[decode_rle(x) for x in r]
                         for r in predict_sample_rles(nets, items, depths)]
            thr = [int(f["visible_min_px"]) for f in s.meta["frames"]]
            for it, m in zip(items, masks):
                sc = prompt_scores(m, it.gt_masks,
                                   it.prompt["ref_frame"], False, s.valid, thr)
                if sc is not None and sc.s_miou is not None:
                    vals.append(sc.s_miou)
        return 100 * float(np.mean(vals)) if vals else float("nan")

    def score(self, nets) -> float:
        return self._score(nets)


def _items(sample):
    from ..data import PromptItem

    return [PromptItem(sample, p) for p in sample.meta["prompts"]]


def train(dataset: Path, split: str, ckpt: Path, cfg: TrainConfig, workers: int = 0,
          progress: bool = True) -> dict:
    """Train both networks from the split's shards; write the checkpoint (weights, config,
    seed, the scenes trained on, the training manifest's sha256, the loss and validation
    curves) and ``<ckpt>.loss.png``. Same inputs, seed and worker count: identical
    checkpoints."""
    torch = require("torch", "pip install 'instrack[torch]'")

    from ..data import manifest_sha, resolve_split

    split = resolve_split(dataset, split)
    t0 = time.perf_counter()
    refc, trackc, scenes = training_crops(dataset, split, cfg, workers, progress)
    if not refc.x or not trackc.x:
        raise DataError(f"split {split} has no objects to train on", path=dataset)
    t_data = time.perf_counter() - t0
    val = None
    val_split = None
    if cfg.val_split:
        try:
            val_split = resolve_split(dataset, cfg.val_split)
        except DataError:
            val_split = None
    if val_split is not None and val_split != split:
        check_disjoint(scenes, dataset, val_split)
        val = ValCurve(dataset, val_split, cfg.val_prompts, cfg.seed)
    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True)
    # one thread: with two, oneDNN's convolutions split their sums by the threads' timing and
    # a loaded machine writes other bytes (seen: the same run twice, once beside a busy core)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(cfg.seed)
    ref = build_net(cfg.widths)
    track = build_net(cfg.widths, prior_channel=5)
    before = (_eval_loss(ref, refc, cfg.eval_crops), _eval_loss(track, trackc, cfg.eval_crops))
    t1 = time.perf_counter()
    ref_losses, ref_epochs = _fit(ref, refc, cfg, gen, "reference step", progress)
    curve = []

    def validate(epoch):
        import copy

        if val is not None:  # on copies: the training networks keep their layout
            nets = Nets(copy.deepcopy(ref).eval(), copy.deepcopy(track).eval(), cfg.ref_side,
                        cfg.track_side)
            curve.append(val.score(nets))
            if progress:
                print(f"  validation ({val.n} prompts of {val_split}): Overall S-mIoU "
                      f"{curve[-1]:.1f} (lift {val.lift:.1f})")

    track_losses, track_epochs = _fit(track, trackc, cfg, gen, "tracking step", progress,
                                      validate)
    seconds = time.perf_counter() - t1
    torch.set_num_threads(threads)
    after = (_eval_loss(ref, refc, cfg.eval_crops), _eval_loss(track, trackc, cfg.eval_crops))
    params = sum(p.numel() for net in (ref, track) for p in net.parameters())
    doc = {"format": FORMAT, "ref": ref.state_dict(), "track": track.state_dict(),
           "config": {**asdict(cfg), "widths": list(cfg.widths)}, "seed": cfg.seed,
           "split": split, "scenes": scenes, "manifest_sha256": manifest_sha(dataset, split),
           "losses": {"ref": ref_losses, "track": track_losses},
           "epoch_losses": {"ref": ref_epochs, "track": track_epochs},
           "validation": {"split": val_split, "prompts": val.n if val else 0,
                          "overall_s_miou": curve, "lift": val.lift if val else None},
           "crops": {"ref": len(refc.x), "track": len(trackc.x)}, "parameters": params}
    ckpt = Path(ckpt)
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()  # torch names the archive after the file: one name, same bytes
    torch.save(doc, buf)
    write_atomic(ckpt, buf.getvalue())
    _loss_plot(doc, cfg, ckpt.with_suffix(".loss.png"))
    return {"steps": len(ref_losses) + len(track_losses), "crops": doc["crops"],
            "scenes": scenes, "seconds": seconds, "data_seconds": t_data,
            "first_loss": (ref_losses[0], track_losses[0]),
            "last_loss": (ref_losses[-1], track_losses[-1]), "parameters": params,
            "eval_before": before, "eval_after": after, "validation": doc["validation"]}


def _loss_plot(doc: dict, cfg: TrainConfig, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2), dpi=110)
    ax = axes[0]
    for name, label in (("ref", "reference step"), ("track", "tracking step")):
        ls = doc["losses"][name]
        k = max(1, len(ls) // 30)
        smooth = np.convolve(ls, np.ones(k) / k, mode="valid")
        ax.plot(np.arange(len(smooth)) + k - 1, smooth, lw=1.4, label=f"{label} (mean of {k})")
    ax.set_xlabel("step")
    ax.set_ylabel("BCE + Dice")
    ax.set_title(f"training loss: {len(doc['scenes'])} scenes, {cfg.epochs} epochs")
    ax.legend(fontsize=8)
    ax = axes[1]
    v = doc["validation"]
    if v["overall_s_miou"]:
        ep = np.arange(1, len(v["overall_s_miou"]) + 1)
        ax.plot(ep, v["overall_s_miou"], "o-", label="learned")
        ax.axhline(v["lift"], color="grey", ls="--", label="lift (same prompts)")
        ax.set_title(f"validation: {v['prompts']} prompts of {v['split']}")
        ax.legend(fontsize=8)
    else:
        ax.set_title("no validation split")
    ax.set_xlabel("epoch (tracking step)")
    ax.set_ylabel("Overall S-mIoU")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
