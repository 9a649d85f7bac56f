"""The targets policy's geometry: samples built for the objects they prompt (see
:func:`target_samples`), the view distance the view-diverse policy shares, and what a sample
holds of a prompt's target (:func:`target_frames`). ``cfg`` is the prompts stage's
:class:`~instrack.stages.prompts.PromptsConfig` (this module does not import it: the stage
imports this one)."""

from __future__ import annotations

import numpy as np

from ..fpmath import angle_matrix_deg
from ..geometry import view_angles, view_geometry


#: view distance: degrees between viewing directions plus this many degrees per metre the
#: camera moved (a 1 m step counts as much as turning 45 degrees)
DEG_PER_M = 45.0


def farthest_views(start: list, pool: np.ndarray, count: int, dirs, centres) -> list:
    """``start`` grown to ``count`` frames by farthest-point sampling over ``pool`` (frame
    indices) in view distance; ties to the lower index."""
    chosen = list(start)
    if not len(pool):
        return chosen
    def distance(k):  # view distance of every pool frame to frame k
        return (view_angles(dirs[pool], dirs[k])
                + DEG_PER_M * np.linalg.norm(centres[pool] - centres[k], axis=1))

    near = np.full(len(pool), np.inf)
    for k in chosen:
        near = np.minimum(near, distance(k))
    while len(chosen) < count and np.isfinite(near).any() and near.max() > 0:
        j = int(np.argmax(near))
        k = int(pool[j])
        chosen.append(k)
        near = np.minimum(near, distance(k))
        near[j] = -np.inf
    return chosen


def frame_pixels(frames: list, targets) -> np.ndarray:
    """(n,) int64 pixels of the union of ``targets`` in each kept frame."""
    want = {int(t) for t in targets}
    return np.array([sum(v["pixels"] for v in f["visibility"] if int(v["object_id"]) in want)
                     for f in frames], np.int64)


def target_presence(frames: list, targets) -> tuple[np.ndarray, np.ndarray]:
    """(present, absent) bool per kept frame for a target set: present with at least the
    frame's ``visible_min_px`` pixels, absent with none (in between: a sliver, neither)."""
    px = frame_pixels(frames, targets)
    need = np.array([f["visible_min_px"] for f in frames], np.int64)
    return px >= need, px == 0


def target_sample(frames: list, targets, start: int, cfg, dirs, centres) -> list:
    """The frames of a sample built for ``targets`` (sorted kept-frame indices): from
    ``start`` (a frame where they are visible), farthest-point sampling in view distance over
    the frames where they are visible, up to ``clip_frames`` less the absent frames, then
    ``absent_share`` of the sample (rounded down; fewer when fewer frames show the targets, so
    the share holds) among the frames where they are absent, spread the same way."""
    present, absent = target_presence(frames, targets)
    pool = np.flatnonzero(present)
    n_abs = int(np.floor(cfg.absent_share * cfg.clip_frames + 1e-9))
    n_present = min(len(pool), cfg.clip_frames - n_abs)
    if n_present < cfg.clip_frames - n_abs:
        n_abs = int(np.floor(cfg.absent_share / max(1e-9, 1 - cfg.absent_share) * n_present
                             + 1e-9))
    chosen = farthest_views([int(start)], pool, n_present, dirs, centres)
    if n_abs:
        chosen = farthest_views(chosen, np.flatnonzero(absent), n_present + n_abs, dirs, centres)
    return sorted(chosen)


def joins(frames: list, clip: list, targets, cfg) -> bool:
    """Whether ``targets`` are visible in enough of a sample's frames to be prompted there
    (``join_share`` of them, and at least ``min(min_frames, length)``)."""
    present, _ = target_presence([frames[k] for k in clip], targets)
    n = int(present.sum())
    return n >= cfg.join_share * len(clip) and n >= min(cfg.min_frames, len(clip))


def target_samples(frames: list, refs: dict, text_targets: list, cfg):
    """Samples built for their targets. ``refs``: {object id: reference frame index} of the
    chosen objects, in the order they are served (seeded); ``text_targets``: target sets
    (tuples of object ids) of the scene's text records. Each target not yet served by a
    sample gets its own (:func:`target_sample`, from its reference frame; a text target from
    the frame where it is most visible); every later target visible in ``join_share`` of an
    existing sample's frames joins it instead. Returns (clips, {object id: clip}, {text
    target: clip}, [built-for list per clip])."""
    if not frames:
        return [], {}, {}, []
    dirs, centres = view_geometry(frames)
    clips: list[list[int]] = []
    built: list[list] = []
    obj_clip: dict = {}
    text_clip: dict = {}

    def place(targets):
        for c, clip in enumerate(clips):
            if joins(frames, clip, targets, cfg):
                return c
        return None

    for oid, ref in refs.items():
        c = place((oid,))
        if c is None:
            clips.append(target_sample(frames, (oid,), ref, cfg, dirs, centres))
            built.append([[oid]])
            c = len(clips) - 1
        obj_clip[oid] = c
    for t in text_targets:
        present, _ = target_presence(frames, t)
        if not present.any():
            continue  # the text stage says why (never visible in a kept frame)
        c = place(t)
        if c is None:
            start = int(np.argmax(frame_pixels(frames, t)))
            clips.append(target_sample(frames, t, start, cfg, dirs, centres))
            built.append([list(t)])
            c = len(clips) - 1
        text_clip[tuple(t)] = c
    return clips, obj_clip, text_clip, built


def target_frames(frames: list, clip: list, targets, ref: int) -> dict:
    """What a prompt's sample holds of its target: frames where it is present (at least the
    frame's visibility threshold), absent (no pixel) and below the threshold (a sliver: not
    scored), and its own view spread (the widest angle between two frames where it is
    present, degrees), recorded on every prompt."""
    present, absent = target_presence([frames[k] for k in clip], targets)
    idx = np.flatnonzero(present)
    spread = 0.0
    if len(idx) >= 2:
        d, _ = view_geometry([frames[clip[j]] for j in idx])
        spread = float(angle_matrix_deg(d).max())
    return {"frames_present": int(present.sum()), "frames_absent": int(absent.sum()),
            "frames_sliver": int(len(clip) - present.sum() - absent.sum()),
            "target_spread_deg": round(spread, 3)}
