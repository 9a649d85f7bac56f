"""SAM 2 as a benchmark tracker (``bench run --model sam2``): Meta's video predictor over a
sample's frames, the prompt added at its reference frame, propagated forward and backward.

* frames: the shard's JPEGs as they are, written once per sample as ``00000.jpg ...`` (the
  layout SAM 2's video loader reads); SAM 2 resizes them to its ``image_size`` square;
* the prompt at the reference frame (which can be anywhere in the clip): clicks (and a
  clip-scope prompt's centre point) as positive points, the box (inclusive pixel box ->
  SAM 2's corner coordinates ``[x0, y0, x1 + 1, y1 + 1]``), the mask (``add_new_mask``); a
  text prompt uses the oracle reference mask as the other reference trackers do. Clicks and
  boxes are given in the frame's pixel coordinates (SAM 2 normalises them by the frame's size);
* propagation from the reference frame to the clip's end, then from it back to the start: every
  frame gets a mask (SAM 2's logits > 0, at the frame's resolution);
* one pass of the image encoder per sample: SAM 2 keeps the features of only the last frame it
  encoded, so tracking each prompt alone encoded every frame about twice per prompt (forward
  and back). Here every frame's features are computed once, when the sample is loaded, into
  the video state's feature cache, which SAM 2 reads before it would encode (and which
  ``reset_state`` keeps); each prompt is then tracked alone in that state, so its masks are
  the ones it gets tracked on its own (``tests/test_trackers.py`` compares them). Samples of
  more than ``max_cached_frames`` frames fall back to SAM 2's own one-frame cache;
* each distinct input tracked once: prompts that give SAM 2 the same input (a text prompt's
  oracle reference mask is the mask prompt's of that view) share one tracking
  (:func:`input_key`);
* the arithmetic (``--sam2-dtype``): float32 by default on every host, so a run's masks never
  depend on the CPU; ``auto`` (opt-in) takes bfloat16 where the device runs it natively
  (:func:`native_bfloat16`: a CUDA device that supports it, a CPU with AVX512_BF16 or AMX) and
  float32 elsewhere; the choice is logged and recorded in ``run.json`` and the report.
  On a CPU without native bfloat16 (AVX2: most servers and laptops) bfloat16 is emulated:
  measured 5 to 16 times slower a prompt than float32 on AVX2 hosts (docs/benchmark.md, "SAM 2"), so
  ``auto`` never takes it there; ``--sam2-dtype bfloat16`` forces it anyway, with a warning
  giving the expected slowdown. In bfloat16 the model runs under ``torch.autocast``, as Meta's
  README runs the video predictor, and on a CPU its memory attention (most of the tracking
  time) is fused (:mod:`instrack.bench.sam2_fused`; a GPU has flash attention); float32 is
  SAM 2's own arithmetic, unchanged. The two precisions' masks agree closely but not bit for
  bit, so a
  run's masks depend on the precision it records.

Configs are the package's own names (``sam2.1_hiera_t``, ``_s``, ``_b+``, ``_l``; ``sam2_hiera_*``
for SAM 2.0); ``--checkpoint FILE`` is the matching ``.pt`` Meta publishes. Without a checkpoint
the model is built with random weights, only with ``--random-weights`` (a wiring check, no
quality). ``sam2`` is an extra: ``pip install 'instrack[sam2]'``.
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np

from .. import docs_ref
from ..errors import DataError, require
from .trackers import Tracker

log = logging.getLogger(__name__)


def config_file(name: str) -> str:
    """The hydra config path of a SAM 2 config name (``sam2.1_hiera_t`` ->
    ``configs/sam2.1/sam2.1_hiera_t.yaml``); a path ending in .yaml is taken as it is."""
    if name.endswith(".yaml"):
        return name
    folder = "sam2.1" if name.startswith("sam2.1") else "sam2"
    return f"configs/{folder}/{name}.yaml"


def prompt_inputs(prompt: dict) -> dict:
    """The SAM 2 inputs of a visual prompt: ``points`` (N, 2) float32 pixel coordinates with
    ``labels`` (all positive), or ``box`` [x0, y0, x1, y1] in SAM 2's corner coordinates, or
    ``mask`` (the RLE decoded)."""
    if prompt["type"] == "point":
        pts = list(prompt["points"]) + ([prompt["centre_point"]] if "centre_point" in prompt
                                        else [])
        return {"points": np.asarray(pts, np.float32),
                "labels": np.ones(len(pts), np.int32)}
    if prompt["type"] == "box":
        x0, y0, x1, y1 = prompt["box"]
        return {"box": np.asarray([x0, y0, x1 + 1, y1 + 1], np.float32)}
    raise ValueError(f"no point or box in a {prompt['type']} prompt")


def input_key(inp) -> tuple:
    """What SAM 2 is given for a prompt: its reference frame and its clicks, box or mask (a text
    prompt's is the oracle reference mask, so it is the mask prompt's of the same view). Two
    prompts with one key get the same masks: the tracker tracks one of them."""
    import hashlib

    if inp.prompt["type"] in ("point", "box"):
        parts = [np.ascontiguousarray(a).tobytes() for a in prompt_inputs(inp.prompt).values()]
        kind = inp.prompt["type"]
    else:
        mask = np.ascontiguousarray(inp.reference_mask, bool)
        parts, kind = [np.packbits(mask).tobytes(), str(mask.shape).encode()], "mask"
    return inp.ref_frame, kind, hashlib.sha256(b"|".join(parts)).hexdigest()


#: ``--sam2-dtype``: float32 (the default, on every host), bfloat16, or auto (bfloat16 where the
#: device has it natively, else float32: the one choice that depends on the host)
DTYPES = ("auto", "bfloat16", "float32")

#: bfloat16 emulated against float32, a prompt (an AVX2 host: docs/benchmark.md, "SAM 2")
EMULATED_SLOWDOWN = "5 to 16 times"


def resolve_dtype(dtype: str, device: str) -> str:
    """The precision ``--sam2-dtype`` means on ``device``: ``auto`` is bfloat16 where it is
    native there, float32 elsewhere."""
    if dtype != "auto":
        return dtype
    return "bfloat16" if native_bfloat16(device) else "float32"


def native_bfloat16(device: str) -> bool:
    """Whether ``device`` runs bfloat16 matmuls natively: a CUDA device that supports it, or a
    CPU with AVX512_BF16 or AMX (PyTorch's own CPU feature checks); elsewhere bfloat16 is
    emulated and no faster than float32."""
    torch = require("torch", "pip install 'instrack[sam2]'")
    if device.startswith("cuda"):
        return bool(torch.cuda.is_bf16_supported())
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(torch.cpu, c, lambda: False)()) for c in checks)


class SAM2(Tracker):
    """SAM 2's video predictor (see the module docstring)."""

    name = "sam2"
    version = 2
    #: frames whose image features one sample keeps at once (a paper-sized sample has 24; about
    #: 0.17 GB a frame at SAM 2's 1024 px input: docs/benchmark.md, "SAM 2"); longer samples use
    #: SAM 2's one-frame cache
    max_cached_frames = 32

    def __init__(self, config: str = "sam2.1_hiera_t", checkpoint: str | None = None,
                 device: str = "auto", image_size: int | None = None, dtype: str = "float32"):
        if dtype not in DTYPES:
            raise DataError(f"--sam2-dtype: one of {', '.join(DTYPES)}, not {dtype!r}")
        self.config, self.checkpoint = config, checkpoint
        self.device, self.image_size, self.requested_dtype = device, image_size, dtype
        self._dtype = None
        self._predictor = None

    @property
    def dtype(self) -> str:
        """The precision the model runs in (``auto`` resolved on this device)."""
        if self._dtype is None:
            self._dtype = resolve_dtype(self.requested_dtype, self.torch_device)
        return self._dtype

    @classmethod
    def from_options(cls, options: dict) -> "SAM2":
        ck = options.get("checkpoint")
        if ck is None and str(options.get("random_weights", "")).lower() not in ("1", "true"):
            raise DataError("sam2 needs --checkpoint FILE (Meta's released weights: "
                            f"{docs_ref('benchmark', 'sam-2')}), or --random-weights to check "
                            "the wiring without them")
        size = options.get("sam2_image_size")
        return cls(options.get("sam2_config", "sam2.1_hiera_t"), ck,
                   options.get("device", "auto"), int(size) if size else None,
                   options.get("sam2_dtype", "float32"))

    def run_record(self) -> dict:
        from ..units import sha256_path

        return {"checkpoint_sha256": sha256_path(self.checkpoint) if self.checkpoint else None,
                "sam2_config": self.config, "sam2_image_size": self.image_size,
                "sam2_dtype": self.dtype, "sam2_dtype_requested": self.requested_dtype,
                "random_weights": self.checkpoint is None}

    @property
    def torch_device(self) -> str:
        if self.device != "auto":
            return self.device
        torch = require("torch", "pip install 'instrack[sam2]'")
        return "cuda" if torch.cuda.is_available() else "cpu"

    def precision(self):
        """The context SAM 2 runs in: ``torch.autocast`` to bfloat16 (as Meta's README runs the
        video predictor), or nothing for float32."""
        import contextlib

        torch = require("torch", "pip install 'instrack[sam2]'")
        if self.dtype == "float32":
            return contextlib.nullcontext()
        return torch.autocast(self.torch_device.split(":")[0], dtype=torch.bfloat16)

    @property
    def predictor(self):
        if self._predictor is None:
            torch = require("torch", "pip install 'instrack[sam2]'")
            build = require("sam2.build_sam", "pip install 'instrack[sam2]'")
            device = self.torch_device
            extra = [f"++model.image_size={self.image_size}"] if self.image_size else []
            video = require("sam2.sam2_video_predictor", "pip install 'instrack[sam2]'")
            video.tqdm = lambda it, **_: it  # no progress bar per prompt and direction
            if self.checkpoint is None:
                torch.manual_seed(0)  # random weights, the same in every process
            self._predictor = build.build_sam2_video_predictor(
                config_file(self.config), self.checkpoint, device=device,
                hydra_overrides_extra=extra)
            if self.dtype == "bfloat16" and not native_bfloat16(device):
                log.warning("sam2: this %s has no native bfloat16: --sam2-dtype bfloat16 is "
                            "emulated, expected %s slower a prompt than float32 (the default; "
                            "auto takes float32 here too)", device, EMULATED_SLOWDOWN)
            else:
                log.info("sam2: %s on this %s (--sam2-dtype %s)", self.dtype, device,
                         self.requested_dtype)
            if device == "cpu":
                from .sam2_fused import install, keep_freed_memory

                keep_freed_memory()
                if self.dtype == "bfloat16":  # (CUDA has flash attention)
                    install(self._predictor, torch.bfloat16)
        return self._predictor

    def predict_rles(self, inputs, work):
        from .trackers import check_masks

        return self._each(inputs, lambda masks, inp: check_masks(masks, inp, self.name))

    def track(self, inp):
        return self._each([inp], lambda masks, inp: masks)[0]

    def _each(self, inputs, finish) -> list:
        """``finish(masks, input)`` of every input: the sample's frames written and loaded once,
        each distinct SAM 2 input tracked once (:func:`input_key`), and its masks finished as
        soon as they are tracked (a sample's full-resolution masks are never all held)."""
        if not inputs:
            return []
        with tempfile.TemporaryDirectory(prefix="instrack-sam2-") as tmp, self.precision():
            for k, data in enumerate(inputs[0].jpeg):
                (Path(tmp) / f"{k:05d}.jpg").write_bytes(data)
            state = self.predictor.init_state(tmp, offload_video_to_cpu=True)
            self.encode_all(state)
            keys, done = [input_key(inp) for inp in inputs], {}
            for key, inp in zip(keys, inputs):
                if key not in done:
                    done[key] = finish(self.track_in(state, inp), inp)
            return [done[key] for key in keys]

    def encode_all(self, state) -> int:
        """Every frame's image features into the state's feature cache, each frame encoded
        once (the calls SAM 2 makes on a cache miss, so the features are the same); the frames
        encoded, 0 when the sample is longer than :attr:`max_cached_frames`."""
        n = int(state["num_frames"])
        if n > self.max_cached_frames:
            return 0
        torch = require("torch", "pip install 'instrack[sam2]'")
        p = self.predictor
        cache = dict(state["cached_features"])  # init_state already encoded frame 0
        done = 0
        with torch.inference_mode():
            for k in range(n):
                if k not in cache:
                    image = state["images"][k].to(state["device"]).float().unsqueeze(0)
                    cache[k] = (image, p.forward_image(image))
                    done += 1
        state["cached_features"] = cache
        return done

    def track_in(self, state, inp) -> list[np.ndarray]:
        """One prompt over an initialised video state: its masks, clip order."""
        torch = require("torch", "pip install 'instrack[sam2]'")
        p = self.predictor
        p.reset_state(state)
        ref = inp.ref_frame
        with torch.inference_mode():
            if inp.prompt["type"] in ("point", "box"):
                p.add_new_points_or_box(state, ref, 1, **prompt_inputs(inp.prompt))
            else:  # the mask prompt; a text prompt's oracle reference view
                p.add_new_mask(state, ref, 1, inp.reference_mask)
            h, w = inp.rgb[ref].shape[:2]
            masks: list = [None] * inp.n_frames
            for reverse in (False, True):
                for k, _, logits in p.propagate_in_video(state, start_frame_idx=ref,
                                                         reverse=reverse):
                    masks[k] = (logits[0, 0] > 0).cpu().numpy()
        empty = np.zeros((h, w), bool)
        return [m if m is not None else empty for m in masks]
