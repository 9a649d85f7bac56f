"""The tracker interface: what any model plugged into the benchmark implements, and the one
registry of trackers (the built-in ones by name, any other by ``package.module:Name``).

A tracker gets one prompt of one sample at a time as a :class:`TrackInput` (the clip's frames
as decoded from the shards and as their JPEG bytes, cameras, poses, sensor depth, the prompt
record, and the reference-frame mask the prompt gives) and returns one (H, W) bool mask per
frame of the clip, in clip order::

    import numpy as np
    from instrack.bench.trackers import Tracker

    class Centre(Tracker):
        name = "centre"
        version = 1

        def track(self, inp):
            h, w = inp.rgb[0].shape[:2]
            m = np.zeros((h, w), bool)
            m[h // 4: 3 * h // 4, w // 4: 3 * w // 4] = True
            return [m] * inp.n_frames

``instrack bench run --model mypackage.trackers:Centre`` runs it: its predictions go through the
same writer, resume and scoring as the built-in models. A tracker class is made once per worker
process with :meth:`Tracker.from_options` (the command line's ``--checkpoint``, ``--device``,
...). A tracker that can do a whole sample at once faster (shared decodes, flow fields)
overrides :meth:`Tracker.predict_rles`, as the built-in ones do.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..errors import DataError
from ..masks import encode_rle


@dataclass
class TrackInput:
    """One prompt of one sample, as a tracker sees it.

    rgb: per frame (H, W, 3) uint8 RGB, decoded from the shard's JPEG; jpeg: those JPEG bytes
    as stored (for models that read image files). cameras: per frame a
    :class:`~instrack.camera.Camera` (intrinsics, OpenCV axes); cam_to_world: per frame (4, 4)
    float64 in the mesh frame (metres). depth: per frame (H, W) float32 sensor depth in metres
    (0 = none), upsampled from the shard's LiDAR (see :mod:`instrack.bench.depth`).
    prompt: the prompt record (``type`` point / box / mask / text, ``ref_frame``, ``points``
    as [[x, y], ...], ``box`` as inclusive [x0, y0, x1, y1], ``mask`` as COCO RLE, ``text``;
    ``schemas/sample.schema.json``). order: the frame order the run feeds (clip order unless
    ``--shuffle``). ``reference_mask``: the prompt's mask in its reference frame (the mask
    prompt itself; GrabCut from the box or clicks; for text, the oracle grounding).
    """

    sample: object
    prompt: dict
    work: object = field(repr=False)
    """the sample's shared :class:`~instrack.bench.engine.SampleWork` (depths made once)"""

    @property
    def depth(self) -> list:
        return self.work.depths

    @property
    def order(self) -> list:
        return self.work.order

    @property
    def n_frames(self) -> int:
        return self.sample.n_frames

    @property
    def ref_frame(self) -> int:
        return int(self.prompt["ref_frame"])

    @property
    def rgb(self) -> list:
        return self.sample.rgb

    @property
    def jpeg(self) -> list[bytes]:
        return [self.sample.members[f"f{k:03d}.jpg"] for k in range(self.n_frames)]

    @property
    def cameras(self) -> list:
        return self.sample.cameras

    @cached_property
    def cam_to_world(self) -> list:
        return [np.asarray(fr["cam_to_world"], np.float64) for fr in self.sample.meta["frames"]]

    @property
    def frame_ids(self) -> list[str]:
        return [fr["frame_id"] for fr in self.sample.meta["frames"]]

    @cached_property
    def item(self):
        from ..data import PromptItem

        return PromptItem(self.sample, self.prompt)

    @cached_property
    def reference_mask(self) -> np.ndarray:
        from .prompting import reference_mask

        return reference_mask(self.item, self.rgb[self.ref_frame])

    @cached_property
    def reference_rle(self) -> dict:
        return encode_rle(self.reference_mask)


class Tracker:
    """Base class of a tracker (see the module's example). Subclasses set ``name`` and
    ``version`` (recorded in the predictions' run.json: a resumed run with another version
    predicts again) and implement :meth:`track`."""

    name: str = ""
    version: int | str = 1
    needs: tuple = ()
    """options the tracker cannot run without (e.g. ``("checkpoint",)``): named in the error"""
    predicts_depth: bool = False
    """True for the built-in models, whose depth prediction is the sensor depth they use"""
    uses_reference_mask: bool = True
    """False for a model that makes its own reference mask from the prompt (``learned``):
    GrabCut is then not run for it"""

    @classmethod
    def from_options(cls, options: dict) -> "Tracker":
        """The tracker made from the command line's options (``checkpoint``, ``device``, ...;
        those it does not take are ignored). Default: ``cls()``."""
        return cls()

    def run_record(self) -> dict:
        """What run.json records of this tracker beyond its name and version."""
        return {}

    def check_split(self, dataset, split: str) -> None:
        """Raise a DataError when this tracker must not be scored on the split (a trained
        model on scenes it trained on). Default: any split."""

    def track(self, inp: TrackInput) -> list[np.ndarray]:
        """One (H, W) bool mask per frame of the clip, clip order."""
        raise NotImplementedError

    def predict_rles(self, inputs: list[TrackInput], work) -> list[list[dict]]:
        """COCO RLEs per frame for each input (``work``: the sample's shared
        :class:`~instrack.bench.engine.SampleWork`). Default: :meth:`track` per input, each
        mask checked (count, shape) and encoded."""
        out = []
        for inp in inputs:
            masks = self.track(inp)
            out.append(check_masks(masks, inp, self.name))
        return out


def check_masks(masks, inp: TrackInput, name: str) -> list[dict]:
    """``masks`` as COCO RLEs, or a DataError saying what is wrong with them."""
    pid = inp.prompt["prompt_id"]
    masks = list(masks)
    if len(masks) != inp.n_frames:
        raise DataError(f"tracker {name} returned {len(masks)} masks for prompt {pid} of a "
                        f"{inp.n_frames}-frame clip")
    out = []
    for k, m in enumerate(masks):
        m = np.asarray(m)
        h, w = inp.rgb[k].shape[:2]
        if m.shape != (h, w):
            raise DataError(f"tracker {name}: prompt {pid} frame {k}: mask is "
                            f"{'x'.join(map(str, m.shape))}, the frame is {h}x{w}")
        out.append(encode_rle(m.astype(bool)))
    return out


def predict_sample(todo: list, work, trackers: dict) -> list[dict]:
    """[{model: [COCO RLE per frame]}] for ``todo`` = [(prompt item, models), ...] of one
    sample (``trackers``: model -> :class:`~instrack.bench.trackers.Tracker`): each prompt's
    reference mask made once for all of its models, in prompt order; each model given all the
    prompts it has to predict at once (``flow`` walks them together: :func:`flow_rles`)."""
    inputs = [TrackInput(item.sample, item.prompt, work) for item, _ in todo]
    for inp, (_, models) in zip(inputs, todo):
        if any(trackers[m].uses_reference_mask for m in models):
            inp.reference_mask  # noqa: B018 - made in prompt order, once
    out: list[dict] = [{} for _ in todo]
    for m in dict.fromkeys(m for _, models in todo for m in models):
        idx = [i for i, (_, models) in enumerate(todo) if m in models]
        for i, rles in zip(idx, trackers[m].predict_rles([inputs[i] for i in idx], work)):
            out[i][m] = rles
    return out


# ---------------------------------------------------------------------------------------------
# the built-in trackers (their whole-sample fast paths are in .engine)
class Copy(Tracker):
    """The reference mask pasted into every frame (the floor)."""

    name = "copy"
    predicts_depth = True

    @property
    def version(self):
        from .baselines import VERSION

        return VERSION

    def reference(self):
        from .baselines import track_copy

        return track_copy

    def predict_rles(self, inputs, work):
        return [[inp.reference_rle] * work.n for inp in inputs]


class Flow(Copy):
    """Farneback optical flow, frame to frame outward from the reference frame."""

    name = "flow"

    def reference(self):
        from .baselines import track_flow

        return track_flow

    def predict_rles(self, inputs, work):
        from .engine import flow_rles

        return flow_rles([(inp.reference_mask, inp.ref_frame) for inp in inputs], work)


class Lift(Copy):
    """The reference mask lifted to 3D with the sensor depth and reprojected."""

    name = "lift"

    def reference(self):
        from .baselines import track_lift

        return track_lift

    def predict_rles(self, inputs, work):
        from .engine import lift_rles

        return [lift_rles(inp.reference_mask, inp.reference_rle, inp.ref_frame, work)
                for inp in inputs]


class Empty(Tracker):
    """A floor: nothing in any frame, the reference frame too (it knows nothing). Scores 0 on
    the headline by construction; its false-positive rate is 0."""

    name = "empty"
    version = 1

    def predict_rles(self, inputs, work):
        if not inputs:
            return []
        h, w = inputs[0].rgb[0].shape[:2]
        blank = encode_rle(np.zeros((h, w), bool))
        return [[blank] * work.n for _ in inputs]


class ReferenceOnly(Tracker):
    """A floor: the prompt's reference mask on its reference frame, nothing elsewhere (it
    knows only what the prompt gave). On the headline, which skips the reference frame, it
    scores as empty does; with --include-reference its reference frames count."""

    name = "reference-only"
    version = 1

    def predict_rles(self, inputs, work):
        out = []
        for inp in inputs:
            h, w = inp.rgb[0].shape[:2]
            blank = encode_rle(np.zeros((h, w), bool))
            rles = [blank] * work.n
            rles[inp.ref_frame] = inp.reference_rle
            out.append(rles)
        return out


class Learned(Copy):
    """The learned reference model of :mod:`instrack.bench.learned` (``--checkpoint``): its
    own reference step for clicks and boxes, then tracking that corrects ``lift``."""

    name = "learned"
    version = 2
    needs = ("checkpoint",)
    uses_reference_mask = False

    def __init__(self, checkpoint: str):
        from .learned import load

        self.checkpoint = str(checkpoint)
        self.nets, self.doc = load(self.checkpoint)  # a bad checkpoint stops here

    @classmethod
    def from_options(cls, options):
        return cls(options["checkpoint"])

    def run_record(self):
        from ..units import sha256_path

        return {"checkpoint_sha256": sha256_path(self.checkpoint),
                "checkpoint": self.checkpoint,
                "trained_on": {"split": self.doc["split"], "scenes": self.doc["scenes"],
                               "manifest_sha256": self.doc["manifest_sha256"]}}

    def check_split(self, dataset, split):
        from .learned import check_disjoint

        check_disjoint(self.doc["scenes"], dataset, split, self.checkpoint)

    def predict_rles(self, inputs, work):
        from .learned import predict_sample_rles

        return predict_sample_rles(self.nets, [inp.item for inp in inputs], work.depths)


#: the built-in trackers, by name: the one list of them
BUILTIN: dict[str, type[Tracker]] = {t.name: t for t in (Empty, ReferenceOnly, Copy, Flow,
                                                          Lift, Learned)}

#: the models that know nothing, run first by ``bench run`` (the floor of every table)
FLOORS = ("empty", "reference-only")


#: trackers in the package that need an extra (their module imported only when named)
OPTIONAL = {"sam2": "instrack.bench.sam2:SAM2"}


def tracker_class(spec: str) -> type[Tracker]:
    """A built-in tracker's class by name, or ``package.module:Name`` imported (a subclass of
    :class:`Tracker`); a DataError naming what is wrong otherwise."""
    if spec in BUILTIN:
        return BUILTIN[spec]
    spec = OPTIONAL.get(spec, spec)
    if ":" not in spec:
        raise DataError(f"unknown model {spec!r} (built in: {', '.join([*BUILTIN, *OPTIONAL])};"
                        " any other as package.module:Name)")
    module, _, attr = spec.partition(":")
    try:
        obj = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise DataError(f"model {spec!r} does not load: {type(exc).__name__}: {exc}")
    if isinstance(obj, type) and issubclass(obj, Tracker):
        return obj
    raise DataError(f"model {spec!r} is not a subclass of instrack.bench.trackers.Tracker")


def model_name(spec: str) -> str:
    """The name a model's predictions directory and table row go by: a built-in's name, an
    external tracker's ``name`` (else its class name)."""
    cls = tracker_class(spec)
    return cls.name or cls.__name__


_MADE: dict = {}


def make_tracker(spec: str, options: dict) -> Tracker:
    """The tracker of ``spec`` with ``options``, made once per process."""
    key = (spec, tuple(sorted((k, str(v)) for k, v in options.items())))
    if key not in _MADE:
        cls = tracker_class(spec)
        missing = [k for k in cls.needs if options.get(k) is None]
        if missing:
            raise DataError(f"model {spec} needs --{missing[0].replace('_', '-')}")
        _MADE[key] = cls.from_options(dict(options))
    return _MADE[key]
