"""The learned reference model: geometry as memory, at toy scale.

Per frame the network sees the RGB, the sensor depth (with its holes), and the ``lift``
reprojection of the prompt's reference mask into that frame (the mask itself in the reference
frame; for box and point prompts the GrabCut reference mask of :mod:`instrack.bench.prompting`,
for text prompts the oracle view's ground truth, as the weight-free models get) and of that
mask dilated by a third of its size, all at the training resolution; it predicts the target's
mask in that frame. A small U-Net (about 30k
parameters) whose output adds a learned multiple of the reprojected mask: it starts as
``lift`` and learns where the reprojection is wrong (sensor holes, noise, jitter, occlusion).

Loss: BCE + Dice (over the batch's frames together) against the ground-truth masks of every
frame of the clip, the reference frame included. ``instrack bench train`` trains it from the
shards through :func:`instrack.data.torch_prompts` in a torch DataLoader; ``instrack bench run
--model learned --checkpoint CKPT`` predicts.
"""

from __future__ import annotations

import io
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError, require
from ..units import write_atomic
from .baselines import lift_project, lift_world, splat
from .prompting import reference_mask

IN_CHANNELS = 7  # RGB, sensor depth / 4 m, depth valid, reprojected reference mask and region


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (stored in the checkpoint)."""

    epochs: int = 4
    """passes over the training split"""
    resolution: int = 96
    """longer side of the frames the network sees, px"""
    frames: int = 8
    """frames of a clip per training prompt: the reference frame and others drawn at random
    (seeded per prompt); prediction sees every frame"""
    batch: int = 4
    """prompts per step (their frames together)"""
    lr: float = 2e-3
    """Adam learning rate"""
    seed: int = 0
    """initialisation and shuffling"""
    shuffle_buffer: int = 64
    """prompts shuffled together (a sample's prompts come in a row)"""
    max_steps: int | None = None
    """stop after this many steps (tests)"""
    eval_prompts: int = 64
    """the loss over the split's first N prompts (in order, all frames) is measured before and
    after training (0: not measured)"""


# ---------------------------------------------------------------------------------------------
# inputs
def _small(img: np.ndarray, size, nearest: bool = False) -> np.ndarray:
    import cv2

    return cv2.resize(img, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def _small_frame(fr: dict, size) -> dict:
    from ..camera import Camera

    return dict(fr, camera=Camera.from_json(fr["camera"]).scaled(*size).to_json())


def prompt_inputs(sample, prompt: dict, ref_mask: np.ndarray, depths: list,
                  resolution: int, keep: list | None = None) -> np.ndarray:
    """(N, 7, h, w) float32 for the frames ``keep`` (all when None): per frame RGB / 255,
    depth / 4 m, depth valid, the reference mask lifted with the sensor depth and reprojected
    into the frame, and the same for the mask dilated by a third of its size (where to look
    when the reference mask or the depth is wrong), at the small size."""
    h0, w0 = ref_mask.shape
    s = min(1.0, resolution / max(h0, w0))
    size = (max(8, round(w0 * s)), max(8, round(h0 * s)))
    keep = list(range(sample.n_frames)) if keep is None else keep
    frames = [_small_frame(f, size) for f in sample.meta["frames"]]
    ref = prompt["ref_frame"]
    d_small = {k: _small(depths[k], size, nearest=True) for k in {ref, *keep}}
    ref_small = _small(ref_mask.astype(np.float32), size) > 0.5
    region = _region(ref_small)
    lifted = [lift_world(m, ref, d_small, frames) for m in (ref_small, region)]
    x = np.zeros((len(keep), IN_CHANNELS, size[1], size[0]), np.float32)
    for i, k in enumerate(keep):
        x[i, :3] = _small(sample.rgb[k], size).transpose(2, 0, 1) / 255.0
        x[i, 3] = d_small[k] / 4.0
        x[i, 4] = d_small[k] > 0
        for c, m, lf in ((5, ref_small, lifted[0]), (6, region, lifted[1])):
            if k == ref:
                x[i, c] = m
            elif lf is not None:
                iv, iu, r = lift_project(*lf, frames[k], d_small[k])
                x[i, c] = splat(iv, iu, r, np.zeros((size[1], size[0]), np.uint8))
    return x


def _region(mask: np.ndarray) -> np.ndarray:
    """The mask dilated by a third of its size (the square root of its area)."""
    import cv2

    r = max(2, int(np.sqrt(np.count_nonzero(mask)) / 3))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(mask.astype(np.uint8), k).astype(bool)


def prompt_targets(item, shape, keep: list | None = None) -> np.ndarray:
    """(N, h, w) float32 ground truth of the frames ``keep`` at the small size (area share
    > 0.5)."""
    h, w = shape
    ids = np.asarray(item.prompt["object_ids"], dtype=np.uint16)
    keep = list(range(item.sample.n_frames)) if keep is None else keep
    return np.stack([_small(np.isin(item.sample.instance[k], ids).astype(np.float32), (w, h))
                     > 0.5 for k in keep]).astype(np.float32)


class TrainTransform:
    """``torch_prompts`` transform: a prompt item -> {"x", "y"} arrays (picklable for DataLoader
    workers; the sensor depth of a sample is made once for its consecutive prompts)."""

    def __init__(self, resolution: int, seed: int = 0, frames: int | None = None):
        self.resolution, self.seed, self.frames = resolution, seed, frames
        self._key, self._depths = None, None

    def __call__(self, item) -> dict:
        if item.sample.key != self._key:
            self._key = item.sample.key
            from .depth import sample_depths

            self._depths = sample_depths(item.sample, self.seed)
        ref = item.prompt["ref_frame"]
        ref_mask = reference_mask(item, item.sample.rgb[ref])
        n = item.sample.n_frames
        keep = None
        if self.frames and self.frames < n:
            from ..seeds import derive_rng

            rng = derive_rng(self.seed, item.prompt["prompt_id"], "train-frames")
            others = [k for k in range(n) if k != ref]
            keep = sorted([ref, *rng.choice(others, self.frames - 1, replace=False).tolist()])
        x = prompt_inputs(item.sample, item.prompt, ref_mask, self._depths, self.resolution,
                          keep)
        return {"x": x, "y": prompt_targets(item, x.shape[2:], keep),
                "prompt_id": item.prompt["prompt_id"]}


def collate(batch: list) -> dict:
    """Prompts of different clip lengths: their frames concatenated."""
    import torch

    return {"x": torch.from_numpy(np.concatenate([b["x"] for b in batch])),
            "y": torch.from_numpy(np.concatenate([b["y"] for b in batch])),
            "prompt_ids": [b["prompt_id"] for b in batch]}


def shuffled(items, size: int, rng: np.random.Generator):
    """A shuffle buffer over an item stream (seeded)."""
    buf = []
    for it in items:
        buf.append(it)
        if len(buf) >= size:
            yield buf.pop(int(rng.integers(len(buf))))
    while buf:
        yield buf.pop(int(rng.integers(len(buf))))


def _buffered(ds, size: int, seed: int):
    """``ds`` (a torch_prompts) behind a shuffle buffer, per DataLoader worker and epoch."""
    from torch.utils.data import IterableDataset, get_worker_info

    class Buffered(IterableDataset):
        def set_epoch(self, epoch: int) -> None:
            ds.set_epoch(epoch)

        def __iter__(self):
            info = get_worker_info()
            wid = info.id if info is not None else 0
            rng = np.random.default_rng([seed, ds.epoch, wid, 7])
            return shuffled(iter(ds), size, rng)

    return Buffered()


# ---------------------------------------------------------------------------------------------
# the network
def build_net():
    """A three-level U-Net, ``IN_CHANNELS`` -> 1 channels; the output adds a learned multiple of the
    reprojected mask channel (initialised so that the untrained net is ``lift``)."""
    torch = require("torch", "pip install 'instrack[torch]'")
    nn = torch.nn

    def block(a, b):
        return nn.Sequential(nn.Conv2d(a, b, 3, padding=1), nn.GroupNorm(4, b), nn.ReLU(),
                             nn.Conv2d(b, b, 3, padding=1), nn.GroupNorm(4, b), nn.ReLU())

    class TinyUNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.e1, self.e2, self.e3 = block(IN_CHANNELS, 8), block(8, 16), block(16, 32)
            self.d2, self.d1 = block(32 + 16, 16), block(16 + 8, 8)
            self.head = nn.Conv2d(8, 1, 1)
            self.prior = nn.Parameter(torch.tensor(4.0))
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)

        def forward(self, x):
            f = nn.functional
            h, w = x.shape[2:]
            e1 = self.e1(x)
            e2 = self.e2(f.max_pool2d(e1, 2, ceil_mode=True))
            e3 = self.e3(f.max_pool2d(e2, 2, ceil_mode=True))
            d2 = self.d2(torch.cat([f.interpolate(e3, size=e2.shape[2:], mode="bilinear",
                                                  align_corners=False), e2], 1))
            d1 = self.d1(torch.cat([f.interpolate(d2, size=(h, w), mode="bilinear",
                                                  align_corners=False), e1], 1))
            return self.head(d1)[:, 0] + self.prior * (2 * x[:, 5] - 1)

    return TinyUNet()


def loss_fn(logits, y):
    """BCE + Dice, the Dice over all frames of the batch together (a frame where the target
    is absent would otherwise cost nearly 1 for any soft mass)."""
    import torch

    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, y)
    p = torch.sigmoid(logits)
    dice = 1 - (2 * (p * y).sum() + 1) / (p.sum() + y.sum() + 1)
    return bce + dice


# ---------------------------------------------------------------------------------------------
# training
def train(dataset: Path, split: str, ckpt: Path, cfg: TrainConfig, workers: int = 0,
          progress: bool = True) -> dict:
    """Train from the split's shards; write the checkpoint (weights, config, seed, the
    training manifest's sha256, the losses) and ``<ckpt>.loss.png``. Same inputs, seed and
    worker count: identical checkpoints."""
    torch = require("torch", "pip install 'instrack[torch]'")
    from torch.utils.data import DataLoader

    from ..data import manifest_sha, resolve_split, torch_prompts

    split = resolve_split(dataset, split)
    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True)
    ds = _buffered(torch_prompts(dataset, split, shuffle=True, seed=cfg.seed,
                                transform=TrainTransform(cfg.resolution, cfg.seed,
                                                         cfg.frames)),
                   cfg.shuffle_buffer, cfg.seed)
    loader = DataLoader(ds, batch_size=cfg.batch, num_workers=workers, collate_fn=collate)
    net = build_net()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    before = _eval_loss(net, dataset, split, cfg)
    t0 = time.perf_counter()
    losses, n_prompts = _fit(net, opt, ds, loader, cfg, progress)
    if not losses:
        raise DataError(f"split {split} has no prompts to train on", path=dataset)
    seconds = time.perf_counter() - t0
    after = _eval_loss(net, dataset, split, cfg)
    doc = {"state_dict": net.state_dict(), "config": asdict(cfg), "seed": cfg.seed,
           "split": split, "manifest_sha256": manifest_sha(dataset, split), "losses": losses,
           "parameters": sum(p.numel() for p in net.parameters())}
    ckpt = Path(ckpt)
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()  # torch names the archive after the file: one name, same bytes
    torch.save(doc, buf)
    write_atomic(ckpt, buf.getvalue())
    _loss_plot(losses, cfg, ckpt.with_suffix(".loss.png"))
    return {"steps": len(losses), "prompts": n_prompts, "seconds": seconds,
            "first_loss": losses[0], "last_loss": losses[-1], "parameters": doc["parameters"],
            "eval_before": before, "eval_after": after}


def _eval_loss(net, dataset, split, cfg: TrainConfig) -> float | None:
    """Mean loss over the split's first ``cfg.eval_prompts`` prompts, every frame."""
    import torch

    from ..data import InsTrack

    if not cfg.eval_prompts:
        return None
    tf = TrainTransform(cfg.resolution, cfg.seed, None)
    net.eval()
    total = []
    with torch.no_grad():
        for k, item in enumerate(InsTrack(dataset, split).prompts()):
            if k >= cfg.eval_prompts:
                break
            b = collate([tf(item)])
            total.append(float(loss_fn(net(b["x"]), b["y"])))
    net.train()
    return float(np.mean(total))


def _fit(net, opt, ds, loader, cfg: TrainConfig, progress: bool) -> tuple[list, int]:
    """The training loop: (loss per step, prompts seen)."""
    from ..progress import progress as progress_bar

    losses, n_prompts = [], 0
    for epoch in range(cfg.epochs):
        ds.set_epoch(epoch)
        net.train()
        bar = progress_bar(loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch",
                           disable=not progress)
        for b in bar:
            loss = loss_fn(net(b["x"]), b["y"])
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            n_prompts += len(b["prompt_ids"])
            bar.set_postfix_str(f"loss={losses[-1]:.3f}")
            if cfg.max_steps is not None and len(losses) >= cfg.max_steps:
                return losses, n_prompts
    return losses, n_prompts


def _loss_plot(losses: list, cfg: TrainConfig, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3), dpi=110)
    ax.plot(losses, lw=0.8, alpha=0.5, label="step")
    k = max(1, len(losses) // 20)
    smooth = np.convolve(losses, np.ones(k) / k, mode="valid")
    ax.plot(np.arange(len(smooth)) + k - 1, smooth, lw=1.6, label=f"mean of {k}")
    ax.set_xlabel("step")
    ax.set_ylabel("BCE + Dice")
    ax.set_title(f"instrack learned model: {cfg.epochs} epochs at {cfg.resolution} px")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# predicting
_LOADED: dict = {}


def load(ckpt) -> tuple:
    """(network in eval mode, checkpoint document), cached per process."""
    import pickle

    torch = require("torch", "pip install 'instrack[torch]'")
    key = str(ckpt)
    if key not in _LOADED:
        try:
            doc = torch.load(key, map_location="cpu", weights_only=True)
            net = build_net()
            net.load_state_dict(doc["state_dict"])
        except (OSError, RuntimeError, KeyError, ValueError, EOFError,
                pickle.UnpicklingError) as exc:
            raise DataError(f"not an instrack checkpoint ({exc})", path=ckpt)
        net.eval()
        _LOADED.clear()
        _LOADED[key] = (net, doc)
    return _LOADED[key]


def predict_rles(ckpt, item, ref_mask: np.ndarray, depths: list) -> list:
    """The learned model's masks (COCO RLE per frame, full size) for one prompt."""
    import cv2
    import torch

    from ..masks import encode_rle

    net, doc = load(ckpt)
    x = prompt_inputs(item.sample, item.prompt, ref_mask, depths, doc["config"]["resolution"])
    with torch.no_grad():
        prob = torch.sigmoid(net(torch.from_numpy(x))).numpy()
    h, w = ref_mask.shape
    return [encode_rle(cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR) > 0.5)
            for p in prob]
