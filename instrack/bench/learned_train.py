"""Training the learned reference model (:mod:`instrack.bench.learned`) from a split's shards:
the training crops of both networks, the loop, the validation curve, the checkpoint.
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
from .learned import (BOX_GROW, FORMAT, Nets, TrainConfig, full_mask, build_net, check_disjoint,
                      loss_fn, predict_sample_rles, ref_inputs, split_scenes, track_inputs)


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

    def sha256(self) -> str:
        """The crops' bytes (inputs and targets, in order): what a checkpoint was trained on."""
        import hashlib

        h = hashlib.sha256()
        for x, y in zip(self.x, self.y):
            h.update(x.tobytes())
            h.update(y.tobytes())
        return h.hexdigest()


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
    """(reference-step crops, tracking-step crops) of one training sample (one seeded
    generator per sample, drawn in this order: the reference step's pairs, then the tracking
    step's)."""
    from ..seeds import derive_rng
    from .depth import sample_depths

    rng = derive_rng(cfg.seed, sample.key, "train-crops")
    with C.one_cv2_thread():
        depths = sample_depths(sample, cfg.seed)
        return _ref_crops(sample, depths, rng, cfg), _track_crops(sample, depths, rng, cfg)


def _ref_crops(sample, depths, rng, cfg: TrainConfig) -> Crops:
    """Per frame up to ``objects_per_frame`` objects of the instance map: a whole-frame click
    crop, a window click crop and a box crop each, the clicks drawn as the prompts stage draws
    them."""
    from ..stages.prompts import PromptsConfig, visual_prompt

    frames, pcfg, s = sample.meta["frames"], PromptsConfig(), cfg.ref_side
    refc = Crops()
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
            # not the centre point: cv2's precise distance transform gave it one pixel apart
            # in two runs of one process (the crops must be the same bytes every run)
            pts = vp["points"][:n_clicks]
            win = C.whole_frame(gt.shape)
            refc.add(ref_inputs(rgb, d, win, s, points=pts), _target(gt, win, s))
            win = C.window_around(vp["box"], rng.uniform(1.15, 2.2), gt.shape, 16,
                                  tuple(rng.uniform(-0.18, 0.18, 2)))
            refc.add(ref_inputs(rgb, d, win, s, points=pts), _target(gt, win, s))
            grow = BOX_GROW if rng.random() < 0.5 else rng.uniform(1.25, 1.6)
            win = C.window_around(vp["box"], grow, gt.shape, 16)
            refc.add(ref_inputs(rgb, d, win, s, box=vp["box"]), _target(gt, win, s))
    return refc


def _track_pairs(sample, rng, cfg: TrainConfig, min_px: int) -> list:
    """The prompts' (objects, reference frame) and ``extra_refs`` more reference frames per
    prompted object."""
    pairs = []
    for p in sample.meta["prompts"]:
        key = (tuple(sorted(int(o) for o in p["object_ids"])), int(p["ref_frame"]))
        if key not in pairs:
            pairs.append(key)
    for oid in sorted({int(o) for p in sample.meta["prompts"] for o in p["object_ids"]}):
        seen = [k for k in range(sample.n_frames)
                if np.count_nonzero(sample.instance[k] == oid) >= min_px]
        for k in rng.permutation(seen)[:cfg.extra_refs].tolist() if seen else []:
            if ((oid,), k) not in pairs:
                pairs.append(((oid,), k))
    return pairs


def _track_crops(sample, depths, rng, cfg: TrainConfig) -> Crops:
    """Per (objects, reference frame) the reference mask (the ground truth, perturbed half the
    time) lifted into the frames, up to ``track_frames`` of them and every one where the
    reprojection is not empty but the object absent."""
    from ..stages.prompts import PromptsConfig

    frames, min_px, ts = sample.meta["frames"], PromptsConfig().min_mask_px, cfg.track_side
    trackc = Crops()
    for ids, ref in _track_pairs(sample, rng, cfg, min_px):
        gts = sample.gt_masks(ids)
        if np.count_nonzero(gts[ref]) < min_px:
            continue
        m = _perturb(gts[ref], rng) if rng.random() < 0.5 else gts[ref]
        parts = lift_frames(m, ref, depths, frames)
        colour = C.colour_model(sample.rgb[ref], m)
        todo = [k for k, part in enumerate(parts) if k != ref and part is not None]
        # a reprojection where the object is absent (or a sliver) is where a false positive
        # is made: every such frame is kept, the others drawn
        gone = [k for k in todo if np.count_nonzero(gts[k]) <
                max(1, int(frames[k].get("visible_min_px", 1)))]
        rest = [k for k in todo if k not in gone]
        for k in sorted(gone + rng.permutation(rest)[:cfg.track_frames].tolist()):
            win, x = track_inputs(sample.rgb[k], depths[k], parts[k], colour, ts)
            trackc.add(x, _target(gts[k], win, ts))
    return trackc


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
def _fit(net, data: Crops, cfg: TrainConfig, gen, name: str, progress: bool, *,
         after_epoch=None, dihedral: bool = False) -> tuple[list, list]:
    """Adam with cosine decay over the crops, augmented by horizontal flips and, with
    ``dihedral``, quarter turns: (loss per step, mean loss per epoch)."""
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
        turns = torch.randint(0, 4, (n,), generator=gen) if dihedral else None
        bar = progress_bar(range(steps_per_epoch), desc=f"{name} epoch {epoch + 1}/{cfg.epochs}",
                           unit="step", disable=not progress)
        ep = []
        for b in bar:
            idx = order[b * cfg.batch:(b + 1) * cfg.batch]
            xb, yb = x[idx].float(), y[idx].float()
            f = flips[idx]
            xb[f] = xb[f].flip(-1)
            yb[f] = yb[f].flip(-1)
            if turns is not None:  # quarter turns: no "down" to learn (the floor under it)
                for q in (1, 2, 3):
                    t = turns[idx] == q
                    xb[t] = torch.rot90(xb[t], q, (-2, -1))
                    yb[t] = torch.rot90(yb[t], q, (-2, -1))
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
                    masks.append([full_mask(p, shape) if p is not None else np.zeros(shape, bool)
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
    val, val_split = _validation(dataset, split, scenes, cfg)
    threads, gen = _deterministic(torch, cfg.seed)
    ref = build_net(cfg.widths)
    track = build_net(cfg.widths, prior_channel=5)
    before = (_eval_loss(ref, refc, cfg.eval_crops), _eval_loss(track, trackc, cfg.eval_crops))
    t1 = time.perf_counter()
    ref_losses, ref_epochs = _fit(ref, refc, cfg, gen, "reference step", progress,
                                  dihedral=True)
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
                                      after_epoch=validate)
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
           "crops": {"ref": len(refc.x), "track": len(trackc.x)},
           "crops_sha256": {"ref": refc.sha256(), "track": trackc.sha256()}, "parameters": params}
    _save(doc, Path(ckpt), cfg)
    return {"steps": len(ref_losses) + len(track_losses), "crops": doc["crops"],
            "scenes": scenes, "seconds": seconds, "data_seconds": t_data,
            "first_loss": (ref_losses[0], track_losses[0]),
            "last_loss": (ref_losses[-1], track_losses[-1]), "parameters": params,
            "eval_before": before, "eval_after": after, "validation": doc["validation"]}


def _deterministic(torch, seed: int):
    """Seeded, deterministic, on one thread: with two, oneDNN's convolutions split their sums
    by the threads' timing and a loaded machine writes other bytes (seen: the same run twice,
    once beside a busy core). (the thread count to restore, the shuffling generator)"""
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    return threads, torch.Generator().manual_seed(seed)


def _validation(dataset: Path, split: str, scenes: list, cfg: TrainConfig):
    """(the per-epoch :class:`ValCurve`, its split), or (None, None) without a validation split
    other than the training one; a DataError when it shares a scene with the training."""
    from ..data import resolve_split

    if not cfg.val_split:
        return None, None
    try:
        val_split = resolve_split(dataset, cfg.val_split)
    except DataError:
        return None, None
    if val_split == split:
        return None, None
    check_disjoint(scenes, dataset, val_split)
    return ValCurve(dataset, val_split, cfg.val_prompts, cfg.seed), val_split


def _save(doc: dict, ckpt: Path, cfg: TrainConfig) -> None:
    """The checkpoint, written atomically, and its loss and validation curves beside it."""
    import torch

    ckpt.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()  # torch names the archive after the file: one name, same bytes
    torch.save(doc, buf)
    write_atomic(ckpt, buf.getvalue())
    _loss_plot(doc, cfg, ckpt.with_suffix(".loss.png"))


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
