"""What a trainer asks of a sample: K of its frames, at a long side of S pixels, only some fields.

A sample's members are decoded once per (member kind, size) and kept in one array per kind
(``FrameCache``); the items of its prompts are views over those arrays (`PromptItem`,
one prompt; `ClipItem`, up to M prompts of the same clip, SAM 2's multi-object
clips). The rules, one home each:

* **size**: the long side becomes ``size``, the other ``round(side * size / long side)``
  (`scaled_shape`). JPEG is decoded at the largest DCT reduction (1/2, 1/4, 1/8) that
  stays at least the target size, then area-resized (`decode_rgb_at`); every map
  (instance ids, valid, depth, pixel-to-face) and the mask prompt is sampled by nearest
  neighbour at the target's pixel centres (`resize_nearest`: object ids are never
  blended); the sensor depth keeps its own resolution. Points (pixel-centre coordinates)
  scale by the axis' factor; inclusive boxes to the pixels their scaled edges cover
  (`scale_prompt`).
* **frames**: the reference frame(s) plus K - refs others drawn without replacement by a
  generator seeded with (seed, epoch, the prompt's id), in the sample's order
  (`choose_frames`).
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from .codecs import decode_image_reduced, decode_p2f, decode_png_map, depth_to_m
from .errors import DataError
from .masks import decode_rle

#: what ``fields=`` may name, and the item attribute each fills
FIELDS = {"rgb": "rgb", "masks": "gt_masks", "instance": "instance", "valid": "valid",
          "depth": "depth_m", "depth_mm": "depth_mm", "sensor_depth": "lidar_mm",
          "pix2face": "pix2face"}
#: what an item holds when ``fields`` is not given: today's default transform
DEFAULT_FIELDS = ("rgb", "depth", "masks")
#: member kinds: suffix, stored dtype
_KINDS = {"rgb": ("jpg", np.uint8), "inst": ("inst.png", np.uint16),
          "valid": ("valid.png", np.bool_), "depth": ("depth.png", np.uint16),
          "p2f": ("p2f.zrle", np.int32)}
#: the member kinds each field decodes
_NEEDS = {"rgb": ("rgb",), "masks": ("inst",), "instance": ("inst",), "valid": ("valid",),
          "depth": ("depth",), "depth_mm": ("depth",), "sensor_depth": (), "pix2face": ("p2f",)}


def check_fields(fields) -> tuple | None:
    """``fields`` as a tuple (None stays None: everything, decoded on access)."""
    if fields is None:
        return None
    fields = (fields,) if isinstance(fields, str) else tuple(fields)
    bad = [f for f in fields if f not in FIELDS]
    if bad:
        raise ValueError(f"unknown field(s) {bad}: fields are {', '.join(FIELDS)}")
    return fields


def scaled_shape(h: int, w: int, size: int | None) -> tuple[int, int]:
    """(h, w) of a frame whose long side becomes ``size`` (None: as stored)."""
    if size is None:
        return h, w
    s = size / max(h, w)
    return max(1, round(h * s)), max(1, round(w * s))


def nearest_index(n_src: int, n_dst: int) -> np.ndarray:
    """The source index each of ``n_dst`` pixels samples: the one under its centre,
    ``floor((j + 1/2) * n_src / n_dst)`` in integers (a centre on an edge takes the pixel after
    it; OpenCV's INTER_NEAREST_EXACT takes the one before, from its fixed-point arithmetic)."""
    j = np.arange(n_dst, dtype=np.int64)
    return np.minimum((2 * j + 1) * n_src // (2 * n_dst), n_src - 1)


def resize_nearest(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``a`` (H, W[, C]) sampled by nearest neighbour at ``shape``'s pixel centres (values are
    copied, never blended: object ids and face ids stay ids)."""
    if a.shape[:2] == tuple(shape):
        return a
    rows, cols = nearest_index(a.shape[0], shape[0]), nearest_index(a.shape[1], shape[1])
    return a.take(rows, axis=0).take(cols, axis=1)


def decode_rgb_at(data: bytes, h: int, w: int, shape: tuple[int, int],
                  out: np.ndarray | None = None) -> np.ndarray:
    """A JPEG of (h, w) as (shape, 3) uint8 RGB (into ``out`` when given): decoded at the
    largest DCT reduction that keeps it at least ``shape``, then area-resized (linear when
    enlarged). ValueError when it does not decode or is not (h, w)."""
    import cv2

    resized = tuple(shape) != (h, w)  # as stored: decode_all names a wrong shape
    img = (decode_image_reduced(data, shape) if resized else
           cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR))
    if img is None:
        raise ValueError("not a JPEG")
    if resized and not any(img.shape[:2] == (math.ceil(h / f), math.ceil(w / f))
                           for f in (1, 2, 4, 8)):
        raise ValueError(f"it is not {w}x{h} (decoded: {img.shape[1]}x{img.shape[0]})")
    if img.shape[:2] != tuple(shape):
        shrink = img.shape[0] >= shape[0] and img.shape[1] >= shape[1]
        img = cv2.resize(img, (shape[1], shape[0]),
                         interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    if out is not None and out.shape == img.shape:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB, dst=out)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def stable_int(text: str) -> int:
    """A 64-bit integer of a string, the same in every process (``hash()`` is salted)."""
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "little")


def choose_frames(n: int, refs, k: int | None, seed: int, epoch: int, key: str) -> list[int]:
    """K of a sample's ``n`` frames, every index of ``refs`` among them, the others drawn
    without replacement by (seed, epoch, key); in the sample's order. ``k`` None or >= n:
    all; fewer than the references: the references."""
    refs = sorted(set(int(r) for r in refs))
    if k is None or k >= n:
        return list(range(n))
    others = np.setdiff1d(np.arange(n), refs)
    want = max(0, k - len(refs))
    rng = np.random.default_rng([seed, epoch, stable_int(key)])
    drawn = rng.choice(others, size=min(want, len(others)), replace=False)
    return sorted(refs + [int(i) for i in drawn])


def group_prompts(prompts: list, m: int, k: int | None, seed: int, epoch: int,
                  key: str) -> list[list]:
    """A sample's prompts dealt into clips of at most ``m``: shuffled by (seed, epoch, key),
    each placed in the first clip that has no prompt of its objects and room for its
    reference frame among K frames, else in a new clip. Every prompt in exactly one."""
    order = np.random.default_rng([seed, epoch, stable_int(key), 2]).permutation(len(prompts))
    clips: list[list] = []
    for i in order:
        p = prompts[int(i)]
        ids = set(p["object_ids"])
        for c in clips:
            refs = {q["ref_frame"] for q in c} | {p["ref_frame"]}
            if (len(c) < m and not ids & {o for q in c for o in q["object_ids"]}
                    and (k is None or len(refs) <= k)):
                c.append(p)
                break
        else:
            clips.append([p])
    return clips


def scale_prompt(p: dict, src: tuple[int, int], dst: tuple[int, int]) -> dict:
    """A prompt's record for a frame resized from ``src`` (h, w) to ``dst``: points (pixel-
    centre coordinates) times the axis' factor; an inclusive box to the pixels its scaled edges
    cover; ``scale`` [sx, sy] recorded. The record itself when the size is unchanged."""
    if tuple(src) == tuple(dst):
        return p
    sy, sx = dst[0] / src[0], dst[1] / src[1]
    out = dict(p, scale=[sx, sy])
    if "points" in p:
        out["points"] = [[x * sx, y * sy] for x, y in p["points"]]
    if "centre_point" in p:
        out["centre_point"] = [p["centre_point"][0] * sx, p["centre_point"][1] * sy]
    if "box" in p:
        x0, y0, x1, y1 = p["box"]
        out["box"] = [min(int(math.floor(x0 * sx)), dst[1] - 1),
                      min(int(math.floor(y0 * sy)), dst[0] - 1),
                      max(min(int(math.ceil((x1 + 1) * sx)) - 1, dst[1] - 1), 0),
                      max(min(int(math.ceil((y1 + 1) * sy)) - 1, dst[0] - 1), 0)]
    return out


class BufferPool:
    """Reused memory for the arrays a sample's items share: a buffer is handed out again only
    once nothing refers to it any more (no array, view or tensor made from it is alive: its
    reference count is the pool's own), so a reader in steady state writes into memory it
    already holds instead of faulting in hundreds of fresh megabytes a sample. At most
    ``max_bytes`` of idle buffers are kept. Every array made from it is fully overwritten
    before use (so the bytes never depend on a buffer's past)."""

    def __init__(self, max_bytes: int = 1 << 30):
        self.max_bytes = max_bytes
        self.buffers: list = []

    def __call__(self, shape, dtype) -> np.ndarray:
        import sys

        dtype = np.dtype(dtype)
        n = int(np.prod(shape)) * dtype.itemsize
        for k in range(len(self.buffers)):
            # 2: the list's reference and getrefcount's argument: nothing else holds it
            if n <= self.buffers[k].nbytes <= 2 * n and sys.getrefcount(self.buffers[k]) == 2:
                buf = self.buffers.pop(k)
                self.buffers.append(buf)  # most recently used last
                return buf[:n].view(dtype).reshape(shape)
        buf = np.empty(n, np.uint8)
        self.buffers.append(buf)
        idle = [k for k in range(len(self.buffers)) if sys.getrefcount(self.buffers[k]) == 2]
        extra = sum(self.buffers[k].nbytes for k in idle) - self.max_bytes
        drop = set()
        for k in idle:  # the least recently used idle ones go first
            if extra <= 0:
                break
            drop.add(k)
            extra -= self.buffers[k].nbytes
        self.buffers = [b for k, b in enumerate(self.buffers) if k not in drop]
        return buf[:n].view(dtype).reshape(shape)


#: the loader's pool in this process (each DataLoader worker has its own, after fork)
POOL = BufferPool()


class SharedAlloc:
    """A DataLoader worker's allocator for one sample's shared arrays: each made in shared
    memory as a torch tensor, so that sending the items that share it sends its handle, not
    its bytes (torch copies any other array into shared memory as it sends it)."""

    def __init__(self):
        self.tensors: dict = {}  # id(array) -> (array, its tensor)

    def __call__(self, shape, dtype) -> np.ndarray:
        import torch

        t = torch.from_numpy(np.empty(0, dtype))  # the torch dtype of a numpy one
        st = torch.UntypedStorage._new_shared(int(np.prod(shape)) * np.dtype(dtype).itemsize)
        t = torch.empty(0, dtype=t.dtype).set_(st, 0, tuple(shape))
        a = t.numpy()
        self.tensors[id(a)] = (a, t)
        return a

    def as_tensors(self, out: dict) -> None:
        """``out``'s arrays made here replaced by their tensors (in place)."""
        for name, v in out.items():
            hit = self.tensors.get(id(v)) if isinstance(v, np.ndarray) else None
            if hit is not None and hit[0] is v:
                out[name] = hit[1]


class FrameCache:
    """One sample's decoded members per (kind, size), each frame decoded on first use, once;
    the (K, ...) arrays its items ask for made once per frame selection (and, for masks, per
    object set) and shared by them. ``alloc(shape, dtype)`` makes those arrays (numpy's by
    default; a DataLoader worker's in shared memory, so that sending them copies nothing)."""

    def __init__(self, sample, alloc=None):
        import weakref

        # weak: a sample holds its cache, so a strong reference back would make a cycle that
        # keeps hundreds of decoded megabytes alive until the garbage collector happens by
        self._sample = weakref.ref(sample)
        self.alloc = alloc or POOL
        self._frames: dict = {}
        self._stacks: dict = {}

    @property
    def sample(self):
        return self._sample()

    def shape(self, i: int, size: int | None) -> tuple[int, int]:
        cam = self.sample.meta["frames"][i]["camera"]
        return scaled_shape(int(cam["height"]), int(cam["width"]), size)

    def _decode(self, kind: str, i: int, size, out=None):
        cam = self.sample.meta["frames"][i]["camera"]
        h, w = int(cam["height"]), int(cam["width"])
        shape = scaled_shape(h, w, size)
        if kind == "rgb":
            return self.sample.decode_member(i, "jpg",
                                             lambda b: decode_rgb_at(b, h, w, shape, out))
        if kind == "p2f":
            full = self.sample.decode_member(i, "p2f.zrle", decode_p2f)
        else:
            full = self.sample.decode_member(i, _KINDS[kind][0],
                                             lambda b: decode_png_map(b, np.uint8 if kind ==
                                                                      "valid" else np.uint16))
        if size is None:  # as stored (a wrong shape is decode_all's to name)
            return full >= 128 if kind == "valid" else full
        if full.shape != (h, w):
            raise DataError(f"sample {self.sample.key}: member f{i:03d}.{_KINDS[kind][0]} is "
                            f"{full.shape[1]}x{full.shape[0]}, the frame is {w}x{h}",
                            path=self.sample.shard)
        out = resize_nearest(full, shape)
        return out >= 128 if kind == "valid" else out

    def frame(self, kind: str, i: int, size=None) -> np.ndarray:
        """Frame ``i``'s member of ``kind`` at ``size`` (decoded once)."""
        key = (kind, i, size)
        if key not in self._frames:
            self._frames[key] = self._decode(kind, i, size)
        return self._frames[key]

    def _made(self, key, frames: list, dtype, extra: tuple, fill, alloc=None):
        """The array ``key`` over ``frames`` (of ``dtype``, each frame's shape + ``extra``),
        made once by ``fill(out)``."""
        if key not in self._stacks:
            shapes = {self.shape(i, key[-1]) for i in frames}
            if len(shapes) != 1:
                raise DataError(f"sample {self.sample.key}: its frames are not of one size "
                                f"({sorted(shapes)})", path=self.sample.shard)
            out = (alloc or self.alloc)((len(frames), *shapes.pop(), *extra), dtype)
            fill(out)
            self._stacks[key] = out
        return self._stacks[key]

    def _into(self, kind: str, i: int, size, slot: np.ndarray) -> None:
        """Frame ``i``'s member decoded into ``slot`` (which then is the frame, once)."""
        key = (kind, i, size)
        a = self._frames.get(key)
        if a is None:
            a = self._decode(kind, i, size, out=slot if kind == "rgb" else None)
        if not np.may_share_memory(a, slot):
            if a.shape != slot.shape:
                raise DataError(f"sample {self.sample.key}: member f{i:03d}."
                                f"{_KINDS[kind][0]} is {a.shape[1]}x{a.shape[0]}, the frame "
                                f"is {slot.shape[1]}x{slot.shape[0]}", path=self.sample.shard)
            slot[...] = a
        self._frames[key] = slot

    def stack(self, kind: str, frames: list, size=None, alloc=None) -> np.ndarray:
        """(K, h, w[, 3]) of ``frames`` (a sample's frames share a camera): each frame decoded
        straight into it, and the frame then a view of it. ``alloc``: for a stack only this
        cache reads (the pool's, not the items' allocator)."""
        def fill(out):
            for k, i in enumerate(frames):
                self._into(kind, i, size, out[k])

        extra = (3,) if kind == "rgb" else ()
        return self._made((kind, tuple(frames), size), list(frames), _KINDS[kind][1], extra,
                          fill, alloc)

    def masks(self, object_ids, frames: list, size=None) -> np.ndarray:
        """(K, h, w) bool union of ``inst == id`` over ``object_ids`` (shared by the prompts of
        the same objects)."""
        ids = sorted(int(i) for i in object_ids)

        def fill(out):
            inst = self.stack("inst", frames, size, POOL)
            if len(ids) == 1:
                np.equal(inst, ids[0], out=out)
            else:
                out[...] = np.isin(inst, np.asarray(ids, np.uint16))

        return self._made(("masks", tuple(ids), tuple(frames), size), list(frames), np.bool_,
                          (), fill)

    def depth_m(self, frames: list, size=None) -> np.ndarray:
        """(K, h, w) float32 metres (``depth_to_m`` of the stored millimetres)."""
        def fill(out):
            depth_to_m(self.stack("depth", frames, size, POOL), out=out)

        return self._made(("depth_m", tuple(frames), size), list(frames), np.float32, (),
                          fill)

    def kept(self) -> list:
        """The (K, ...) arrays made for the sample's items."""
        return list(self._stacks.values())


#: the member kind of each field that is a member as stored
_MEMBER_OF = {"rgb": "rgb", "instance": "inst", "valid": "valid", "depth_mm": "depth",
              "pix2face": "p2f"}


class _View:
    """The frames, size and fields an item holds of its sample."""

    def __init__(self, sample, refs, frames=None, size=None, fields=None):
        self.sample = sample
        self.size, self.fields = size, check_fields(fields)
        self.frames = list(range(sample.n_frames)) if frames is None else list(frames)
        missing = set(refs) - set(self.frames)
        if missing:
            raise ValueError(f"the frames {self.frames} do not hold the reference frame(s) "
                             f"{sorted(missing)}")
        self._cache: dict = {}

    def _allowed(self, field: str) -> None:
        if self.fields is not None and field not in self.fields:
            raise ValueError(f"field {field!r} was not asked for (fields={list(self.fields)})")

    def _frames_cache(self) -> FrameCache:
        return self.sample.frame_cache

    def stack(self, field: str) -> np.ndarray:
        """(K, ...) array of ``field`` ("rgb", "instance", "valid", "depth", "depth_mm",
        "pix2face", "masks"; "sensor_depth": (K, h, w) uint16 at the sensor's resolution, 0
        where a frame has none)."""
        self._allowed(field)
        if field not in self._cache:
            fc = self._frames_cache()
            kind = _MEMBER_OF.get(field)
            if kind is not None:
                if kind == "p2f" and not self.sample.has_pix2face:
                    return None
                v = fc.stack(kind, self.frames, self.size)
            elif field == "depth":
                v = fc.depth_m(self.frames, self.size)
            elif field == "sensor_depth":
                v = self._sensor_stack()
            else:
                v = self._masks()
            self._cache[field] = v
        return self._cache[field]

    def _sensor_stack(self) -> np.ndarray:
        maps = [self.sample.lidar_mm_frame(i) for i in self.frames]
        shape = next((m.shape for m in maps if m is not None), (0, 0))
        return np.stack([np.zeros(shape, np.uint16) if m is None else m for m in maps])

    def _list(self, field: str):
        """Per frame: the decoded frames themselves (no stack made), else the stack's rows."""
        kind = _MEMBER_OF.get(field)
        if kind is not None:  # (once a stack is made, its frames are views of it)
            self._allowed(field)
            if kind == "p2f" and not self.sample.has_pix2face:
                return None
            return [self._frames_cache().frame(kind, i, self.size) for i in self.frames]
        v = self.stack(field)
        return None if v is None else list(v)

    rgb = property(lambda self: self._list("rgb"), doc="per frame (h, w, 3) uint8")
    instance = property(lambda self: self._list("instance"), doc="per frame uint16 ids")
    valid = property(lambda self: self._list("valid"), doc="per frame bool")
    depth_m = property(lambda self: self._list("depth"), doc="per frame float32 metres")
    depth_mm = property(lambda self: self._list("depth_mm"), doc="per frame uint16 mm")
    pix2face = property(lambda self: self._list("pix2face"),
                        doc="per frame int32 face ids, None without p2f members")

    @property
    def lidar_mm(self) -> list:
        """Per frame the sensor depth at its own resolution (uint16 mm), None without."""
        self._allowed("sensor_depth")
        return [self.sample.lidar_mm_frame(i) for i in self.frames]

    @property
    def frame_shape(self) -> tuple[int, int]:
        return self._frames_cache().shape(self.frames[0], self.size)

    def _scaled(self, p: dict) -> dict:
        fc = self._frames_cache()
        i = p["ref_frame"]
        return scale_prompt(p, fc.shape(i, None), fc.shape(i, self.size))

    def _mask_of(self, p: dict) -> np.ndarray | None:
        m = p.get("mask")
        if m is None:
            return None
        return resize_nearest(decode_rle(m), self._frames_cache().shape(p["ref_frame"],
                                                                         self.size))



class PromptItem(_View):
    """One training item: a prompt of a clip and its ground truth in the frames it holds.

    ``frames``: the sample's frame indices it holds, in order (default all); ``ref_index``:
    where the prompt's reference frame is among them; ``prompt``: the record, its points and
    box scaled to ``size`` (``stored_prompt``: as stored). ``rgb``, ``gt_masks``, ``depth_m``,
    ... are lists over ``frames``; ``stack(field)`` the (K, ...) array (shared with the
    sample's other items where it holds all frames: copy before writing into it)."""

    def __init__(self, sample, prompt: dict, frames=None, size=None, fields=None):
        super().__init__(sample, [prompt["ref_frame"]], frames, size, fields)
        self.stored_prompt = prompt
        self.prompt = self._scaled(prompt)
        self.ref_index = self.frames.index(prompt["ref_frame"])

    def _masks(self) -> np.ndarray:
        return self._frames_cache().masks(self.prompt["object_ids"], self.frames, self.size)

    @property
    def gt_masks(self) -> list:
        return self._list("masks")

    def mask_prompt(self) -> np.ndarray | None:
        return self._mask_of(self.stored_prompt)


class ClipItem(_View):
    """Up to M prompts of one clip (SAM 2's multi-object clips): ``prompts`` (scaled as in
    `PromptItem`), ``ref_index`` per prompt, ``stack("masks")`` (M, K, h, w) bool,
    ``gt_masks`` a list per prompt of a list per frame."""

    def __init__(self, sample, prompts: list, frames=None, size=None, fields=None):
        super().__init__(sample, [p["ref_frame"] for p in prompts], frames, size, fields)
        self.stored_prompts = list(prompts)
        self.prompts = [self._scaled(p) for p in prompts]
        self.ref_index = [self.frames.index(p["ref_frame"]) for p in prompts]

    def _masks(self) -> np.ndarray:
        fc = self._frames_cache()
        return np.stack([fc.masks(p["object_ids"], self.frames, self.size)
                         for p in self.prompts])

    @property
    def gt_masks(self) -> list:
        return [list(m) for m in self.stack("masks")]

    def mask_prompts(self) -> list:
        return [self._mask_of(p) for p in self.stored_prompts]


def needed_kinds(fields) -> set:
    """The member kinds ``fields`` decode (None: every kind)."""
    if fields is None:
        return set(_KINDS)
    return {k for f in fields for k in _NEEDS[f]}
