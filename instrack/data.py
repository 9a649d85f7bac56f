"""Loading InsTrack shards for training: samples, one item per prompt, sharding over workers.

::

    from instrack.data import InsTrack
    ds = InsTrack("out/instrack", "nvs_sem_train", shuffle=True, seed=0)
    for item in ds.prompts(epoch=0):      # one item per prompt
        item.prompt, item.rgb[i], item.gt_masks[i], item.depth_m[i]

``torch_prompts`` wraps it as a ``torch.utils.data.IterableDataset`` that splits the work over
DataLoader workers and distributed ranks (each prompt exactly once per epoch). Reading never
trusts a tar (see :func:`instrack.shards.iter_tar_samples`) and unpickles nothing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property, partial
from pathlib import Path

import numpy as np

# decode_p2f is public here too: ``fNNN.p2f.zrle`` -> (H, W) int32
from .codecs import decode_p2f, depth_to_m  # noqa: F401
from .errors import DataError
from .codecs import decode_png_map
from .shards import iter_tar_samples, shard_paths, verify_split
from .views import (ClipItem, PromptItem, SharedAlloc, check_fields, choose_frames,
                    group_prompts)




def wds_decoders(depth: str = "mm") -> list:
    """webdataset decode handlers for instrack's members, to put before a stock image spec::

        webdataset.WebDataset(urls).decode(*wds_decoders(), "rgb8")

    ``fNNN.inst.png`` -> (H, W) uint16 object ids; ``fNNN.depth.png`` and ``fNNN.lidar.png``
    (the sensor's depth, 256x192 for the iPhone) -> uint16 mm, or float32 metres with
    ``depth="m"``; ``fNNN.valid.png`` -> (H, W) bool; ``fNNN.p2f.zrle`` ->
    (H, W) int32 pixel-to-face. Stock specs ("rgb8", "pil", "l", "torch") turn the 16-bit maps
    into 8-bit or 0-1 floats: object ids above 255 come out wrong without these handlers.
    """
    if depth not in ("mm", "m"):
        raise ValueError(f"depth must be 'mm' or 'm', not {depth!r}")

    def handler(key: str, data: bytes):
        if key.endswith(".inst.png"):
            return decode_png16(data)
        if key.endswith(".depth.png") or key.endswith(".lidar.png"):
            d = decode_png16(data)
            return d if depth == "mm" else depth_to_m(d)
        if key.endswith(".valid.png"):
            return decode_png8(data) >= 128
        if key.endswith(".p2f.zrle"):
            return decode_p2f(data)
        return None

    return [handler]


def decode_png16(data: bytes) -> np.ndarray:
    """A 2-D uint16 PNG (instance ids, depth mm); anything else is a ValueError."""
    return decode_png_map(data, np.uint16)


def decode_png8(data: bytes) -> np.ndarray:
    """A 2-D uint8 PNG (the valid masks); anything else is a ValueError."""
    return decode_png_map(data, np.uint8)


@dataclass
class Sample:
    """One clip. ``meta`` is the sample's json; frames decode on first access.

    rgb: list of (H, W, 3) uint8; depth_m: list of (H, W) float32 metres (0 = invalid);
    instance: list of (H, W) uint16 object ids (0 = background); valid: list of (H, W) bool,
    False on anonymized pixels and outside the source image (scoring ignores them);
    pix2face: list of (H, W) int32 (-1 = none) or None when the shards have no p2f members;
    lidar_mm / lidar_m: per frame the sensor's depth at its own resolution (192, 256) as uint16
    mm / float32 metres (0 = invalid), None for a frame without (``meta["sensor_depth"]`` says
    where it came from and whether simulated faults were added at pack time).
    """

    key: str
    meta: dict
    members: dict
    shard: Path | None = None
    """the shard the sample was read from (named in every decode error)"""

    @cached_property
    def cameras(self) -> list:
        """Per frame its :class:`instrack.camera.Camera` (from the json's ``camera`` record)."""
        from .camera import Camera

        return [Camera.from_json(f["camera"]) for f in self.meta["frames"]]

    @property
    def n_frames(self) -> int:
        return len(self.meta["frames"])

    def decode_member(self, i: int, suffix: str, fn):
        """Decode member ``fNNN.<suffix>``; a missing or undecodable member is a DataError
        naming the shard, the sample and the member."""
        name = f"f{i:03d}.{suffix}"
        if name not in self.members:
            raise DataError(f"sample {self.key} has no member {name}", path=self.shard)
        try:
            return fn(self.members[name])
        except (ValueError, OSError) as exc:
            raise DataError(f"sample {self.key}: member {name} does not decode ({exc})",
                            path=self.shard)

    @cached_property
    def frame_cache(self):
        """The sample's decoded members per kind and size (:class:`instrack.views.FrameCache`):
        each decoded once, whatever asks."""
        from .views import FrameCache

        return FrameCache(self)

    def _frames(self, kind: str) -> list:
        return [self.frame_cache.frame(kind, i) for i in range(self.n_frames)]

    @property
    def has_pix2face(self) -> bool:
        return "f000.p2f.zrle" in self.members

    @cached_property
    def rgb(self) -> list:
        return self._frames("rgb")

    @cached_property
    def depth_mm(self) -> list:
        """(H, W) uint16 millimetres per frame, as stored (0 = invalid)."""
        return self._frames("depth")

    @cached_property
    def depth_m(self) -> list:
        return [depth_to_m(d) for d in self.depth_mm]

    def lidar_mm_frame(self, i: int):
        """Frame ``i``'s sensor depth, (h, w) uint16 mm at the sensor's resolution, or None."""
        if not self.meta["frames"][i].get("lidar"):
            return None
        cache = self.__dict__.setdefault("_lidar", {})
        if i not in cache:
            cache[i] = self.decode_member(i, "lidar.png", decode_png16)
        return cache[i]

    @cached_property
    def lidar_mm(self) -> list:
        """Per frame the sensor depth, (h, w) uint16 mm at the sensor's resolution, or None."""
        return [self.lidar_mm_frame(i) for i in range(self.n_frames)]

    @cached_property
    def lidar_m(self) -> list:
        return [None if d is None else depth_to_m(d) for d in self.lidar_mm]

    @cached_property
    def instance(self) -> list:
        return self._frames("inst")

    @cached_property
    def valid(self) -> list:
        return self._frames("valid")

    @cached_property
    def pix2face(self):
        return self._frames("p2f") if self.has_pix2face else None

    def decode_all(self, fields=None, size: int | None = None) -> None:
        """Decode every member once (``instrack verify --deep``), or only what ``fields``
        need at ``size``; DataError on the first bad."""
        from .views import needed_kinds

        kinds = needed_kinds(fields)
        if size is not None:
            for kind in sorted(kinds):
                if kind != "p2f" or self.has_pix2face:
                    for i in range(self.n_frames):
                        self.frame_cache.frame(kind, i, size)
            if fields is None or "sensor_depth" in fields:
                self.lidar_mm  # noqa: B018 - decoded
            return
        attrs = {"rgb": "rgb", "depth": "depth_mm", "inst": "instance", "valid": "valid",
                 "p2f": "pix2face"}
        for kind in sorted(kinds):
            getattr(self, attrs[kind])
        if fields is None or "sensor_depth" in fields:
            self.lidar_mm  # noqa: B018 - decoded
        for k, fr in enumerate(self.meta["frames"]):
            want = (fr["camera"]["height"], fr["camera"]["width"])
            for kind, suffix in (("rgb", "jpg"), ("depth", "depth.png"), ("inst", "inst.png"),
                                 ("valid", "valid.png")):
                arr = getattr(self, attrs[kind])[k] if kind in kinds else None
                if arr is not None and arr.shape[:2] != want:
                    raise DataError(f"sample {self.key}: member f{k:03d}.{suffix} is "
                                    f"{arr.shape[1]}x{arr.shape[0]}, the frame is "
                                    f"{want[1]}x{want[0]}", path=self.shard)

    def gt_masks(self, object_ids) -> list:
        """Per frame, the (H, W) bool union of ``inst == id`` over ``object_ids``."""
        ids = np.asarray(list(object_ids), dtype=np.uint16)
        return [np.isin(m, ids) for m in self.instance]


class InsTrack:
    """A split of an InsTrack output directory.

    rank / world_size: this consumer's place among all consumers (distributed ranks x
    DataLoader workers). With at least as many shards as consumers, whole shards are dealt
    round-robin; otherwise every consumer reads every shard and keeps every n-th sample.
    Either way each sample, and so each prompt, goes to exactly one consumer.

    handler: what a bad sample does (a member that does not decode, an invalid json, a shard
    cut short), as webdataset's ``handler=``: None (default) raises the DataError naming the
    shard, the sample and the member; ``"warn"`` warns, counts it in ``skipped`` (its message
    in ``errors``) and goes on with the next sample (the rest of the shard after a broken tar
    stream); a callable ``handler(exc) -> bool`` is told and goes on when it returns True.
    With a handler every sample is decoded as it is read, so a bad member skips its sample
    instead of surfacing later in the caller's code.

    root: a directory, or its URL (``http(s)://``, ``s3://``, any fsspec URL: see
    :mod:`instrack.remote`). ``verify``: read each shard whole and check its sha256 against
    the manifest before any of its samples (else shards stream). ``retries``, ``timeout``
    (seconds per socket operation), ``backoff`` (seconds, doubled per retry): a network's
    faults; ``cache_dir`` / ``cache_bytes``: keep whole checked shards on disk (``verify``),
    evicting the least recently used; ``storage_options``: fsspec's, for other schemes.

    Training shapes (:mod:`instrack.views`): ``frames=K`` gives each item K of its sample's
    frames, the reference among them, drawn by (seed, epoch, prompt id); ``size=S`` resizes
    the long side to S (JPEG decoded at a reduced scale, maps by nearest neighbour, points and
    boxes scaled); ``fields`` (of "rgb", "masks", "instance", "valid", "depth", "depth_mm",
    "sensor_depth", "pix2face") decodes only those; ``prompts_per_item=M`` yields one
    :class:`ClipItem` of up to M prompts of distinct objects per clip instead of one
    :class:`PromptItem` per prompt. A sample's members are decoded once for all its items.
    """

    def __init__(self, root, split: str, *, shuffle: bool = False, seed: int = 0,
                 rank: int = 0, world_size: int = 1, types: tuple | None = None,
                 handler=None, frames: int | None = None, size: int | None = None,
                 fields=None, prompts_per_item: int | None = None, verify: bool = False,
                 retries: int = 3, timeout: float = 60.0, backoff: float = 0.5,
                 cache_dir=None, cache_bytes: int | None = None, storage_options=None):
        from .remote import Location

        self.verify_shards = verify
        self.location = Location(root, retries=retries, timeout=timeout, backoff=backoff,
                                 cache_dir=cache_dir, cache_bytes=cache_bytes,
                                 storage_options=storage_options)
        self.root = self.location.root  # a Path, or the URL
        self.check_shapes(frames, size, fields, prompts_per_item)
        #: makes each sample's allocator of shared arrays (None: numpy's)
        self.allocator = None
        self.n_frames, self.size = frames, size
        self.fields, self.prompts_per_item = check_fields(fields), prompts_per_item
        self.split = split = resolve_split(self.location, split)  # val / train: ScanNet++'s
        self.shards = shard_paths(self.location, split)
        self._entries = dict(self.shards)  # shard path -> its manifest entry
        self.shuffle, self.seed = shuffle, seed
        self.rank, self.world_size = rank, world_size
        self.types = types
        if handler not in (None, "warn") and not callable(handler):
            raise ValueError(f"handler must be None, 'warn' or a callable, not {handler!r}")
        self.handler = handler
        self.skipped = 0
        self.errors: list = []

    @staticmethod
    def check_shapes(frames=None, size=None, fields=None, prompts_per_item=None) -> None:
        """ValueError for training shapes that cannot be: not positive integers, unknown
        fields."""
        for name, v in (("frames", frames), ("size", size),
                        ("prompts_per_item", prompts_per_item)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer))
                                  or v < 1):
                raise ValueError(f"{name} must be a positive integer or None, not {v!r}")
        check_fields(fields)

    def _handle(self, exc: DataError) -> None:
        """Apply the error policy to one bad sample: raise, or count it and go on."""
        if self.handler is None:
            raise exc
        self.skipped += 1
        self.errors.append(str(exc))
        if self.handler == "warn":
            import warnings

            warnings.warn(f"skipped: {exc}", stacklevel=3)
        elif not self.handler(exc):
            raise exc

    def __len__(self) -> int:
        return sum(s["nsamples"] for _, s in self.shards)

    def verify(self) -> None:
        """Raise DataError if any shard's size or sha256 differs from the manifest."""
        problems = verify_split(self.location, self.split)
        if problems:
            raise DataError("; ".join(problems))

    def _plan(self, epoch: int, rank: int, world: int):
        order = list(range(len(self.shards)))
        rng = np.random.default_rng([self.seed, epoch])
        if self.shuffle:
            rng.shuffle(order)
        if len(order) >= world:
            return [self.shards[k][0] for k in order[rank::world]], None
        return [self.shards[k][0] for k in order], (rank, world)

    def samples(self, epoch: int = 0, rank: int | None = None, world: int | None = None):
        """Yield this consumer's samples (shuffled within a buffer of each shard when asked)."""
        rank = self.rank if rank is None else rank
        world = self.world_size if world is None else world
        paths, stride = self._plan(epoch, rank, world)
        rng = np.random.default_rng([self.seed, epoch, rank, 1])
        expected = {p: s["nsamples"] for p, s in self.shards}
        index = [0]
        for path in paths:
            batch, n_read = [], 0
            take = None if stride is None else partial(_is_mine, index[0], stride)
            try:
                for key, members in self._read_shard(path, take):
                    n_read += 1
                    s = self._sample(key, members, path, stride, index)
                    if s is not None and not self.shuffle:
                        yield s  # in shard order: as it is read (a stream's sample at once)
                    elif s is not None:
                        batch.append(s)
                if n_read != expected[path]:  # e.g. a shard cut exactly at a sample boundary
                    raise DataError(f"shard holds {n_read} samples, the manifest says "
                                    f"{expected[path]} (truncated or replaced: instrack verify)",
                                    path=path)
            except DataError as exc:  # the tar stream itself: the rest of this shard is lost
                self._handle(exc)
            if self.shuffle:
                rng.shuffle(batch)
            batch.reverse()
            while batch:  # let go of each sample (and what it decoded) once it is yielded
                yield batch.pop()

    def _read_shard(self, path, take=None):
        """The shard's samples: the file read in place, or a URL streamed (with ``verify``, read
        whole and checked against the manifest's sha256 first); ``take``: as
        :func:`instrack.shards.iter_tar_samples`'."""
        entry = self._entries[path]
        if not self.location.url and not self.verify_shards:
            yield from iter_tar_samples(path, take=take)
            return
        rel = f"shards/{entry['url']}"
        with self.location.open_shard(rel, entry["filesize"],
                                      entry["sha256"] if self.verify_shards else None) as f:
            yield from iter_tar_samples(path, stream=f, take=take)

    def _sample(self, key, members, path, stride, index) -> Sample | None:
        """This consumer's sample of the tar's next one (None: another consumer's, or bad
        under the error policy)."""
        take = stride is None or index[0] % stride[1] == stride[0]
        index[0] += 1
        if not take or members is None:
            return None
        try:
            if "json" not in members:
                raise DataError(f"sample {key} has no json member", path=path)
            try:
                meta = json.loads(members["json"])
            except json.JSONDecodeError as exc:
                raise DataError(f"sample {key}: json member is not valid ({exc})", path=path)
            s = Sample(key, meta, members, path)
            if self.allocator is not None:
                from .views import FrameCache

                s.frame_cache = FrameCache(s, self.allocator())
            if self.handler is not None:
                s.decode_all(self.fields, self.size)
            return s
        except DataError as exc:
            self._handle(exc)
            return None

    def prompts(self, epoch: int = 0, rank: int | None = None, world: int | None = None,
                skip: int = 0):
        """Yield one :class:`PromptItem` per prompt of this consumer's samples (with
        ``prompts_per_item``, one :class:`ClipItem` per group of them). ``skip``: the number
        of this consumer's items of this epoch already consumed (a resumed epoch: the order,
        and each item's frames, are a function of the seed, the epoch and the consumer, so
        the rest follows); the samples they came from are read but not decoded."""
        k = 0
        for s in self.samples(epoch, rank, world):
            ps = [p for p in s.meta["prompts"] if self.types is None or p["type"] in self.types]
            if self.prompts_per_item is not None:
                groups = group_prompts(ps, self.prompts_per_item, self.n_frames, self.seed,
                                       epoch, s.key)
            else:
                groups = [[p] for p in ps]
            for g in groups:
                k += 1
                if k > skip:
                    yield self.item(s, g, epoch)

    def item(self, sample: Sample, prompts: list, epoch: int = 0):
        """The item of ``prompts`` (one, or a clip's group) at this dataset's frames, size and
        fields."""
        frames = choose_frames(sample.n_frames, [p["ref_frame"] for p in prompts],
                               self.n_frames, self.seed, epoch, prompts[0]["prompt_id"])
        if self.prompts_per_item is None:
            return PromptItem(sample, prompts[0], frames, self.size, self.fields)
        return ClipItem(sample, prompts, frames, self.size, self.fields)


def _is_mine(start: int, stride: tuple, i: int) -> bool:
    """Whether a shard's i-th sample (the split's ``start + i``-th) is this consumer's when
    samples are dealt ``stride`` = (rank, world): another's is passed over unread."""
    return (start + i) % stride[1] == stride[0]


def _torch_dataset_base():
    try:
        from torch.utils.data import IterableDataset
    except ImportError as exc:  # pragma: no cover - depends on the environment
        from .errors import MissingDependency

        raise MissingDependency("torch_prompts needs torch: pip install 'instrack[torch]'") from exc
    return IterableDataset


def torch_prompts(root, split: str, *, shuffle: bool = True, seed: int = 0, rank: int | None = None,
                 world_size: int | None = None, transform=None, types=None, handler=None,
                 resume: dict | None = None, frames: int | None = None, size: int | None = None,
                 fields=None, prompts_per_item: int | None = None, **location):
    """A torch ``IterableDataset`` of prompt items (``transform(item)`` -> what to yield;
    default: :func:`default_transform`, a dict of numpy arrays). Ranks come from
    torch.distributed when initialised unless given; DataLoader workers are detected inside
    ``__iter__``. Call ``set_epoch(e)`` between epochs to reshuffle (and redraw each item's
    frames). ``frames``, ``size``, ``fields``, ``prompts_per_item``: the training shapes of
    :class:`InsTrack`; ``handler``: its per-sample error policy; ``location``: its ``verify``,
    ``retries``, ``timeout``, ``cache_dir``, ``cache_bytes``, ``storage_options`` (a URL
    ``root``). From a DataLoader worker, the arrays a sample's items share go to the trainer
    through shared memory once per sample, not once per item.

    Resuming an interrupted epoch: a dict item carries ``consumer`` (rank x workers + worker)
    and ``position`` (how many of that consumer's items it completes); give ``resume`` the
    last ``{consumer: position}`` seen and the epoch goes on from there, each prompt once."""
    base = _torch_dataset_base()
    shapes = dict(frames=frames, size=size, fields=fields, prompts_per_item=prompts_per_item)
    InsTrack.check_shapes(**shapes)

    class _torch_prompts(base):
        def __init__(self):
            super().__init__()
            self.epoch = 0

        def set_epoch(self, epoch: int) -> None:
            self.epoch = epoch

        def __iter__(self):
            import torch.distributed as dist
            from torch.utils.data import get_worker_info

            r, w = rank, world_size
            if r is None or w is None:
                if dist.is_available() and dist.is_initialized():
                    r, w = dist.get_rank(), dist.get_world_size()
                else:
                    r, w = 0, 1
            info = get_worker_info()
            wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
            # (OpenCV's thread count is left alone: setting it in a forked worker after the
            # parent's pool ran deadlocks)
            ds = InsTrack(root, split, shuffle=shuffle, seed=seed, types=types,
                          handler=handler, **shapes, **location)
            if info is not None:
                ds.allocator = SharedAlloc
            fn = transform or default_transform
            me = r * nw + wid
            done = (resume or {}).get(me, 0)
            for k, item in enumerate(ds.prompts(self.epoch, rank=me, world=w * nw, skip=done),
                                     start=done + 1):
                out = fn(item)
                if isinstance(out, dict):
                    out["consumer"], out["position"] = me, k
                    if info is not None:
                        item.sample.frame_cache.alloc.as_tensors(out)
                yield out

    return _torch_prompts()


#: default_transform's key for each field
OUT_KEYS = {"rgb": "rgb", "depth": "depth_m", "masks": "gt_masks", "instance": "instance",
            "valid": "valid", "depth_mm": "depth_mm", "sensor_depth": "lidar_mm",
            "pix2face": "pix2face"}


def _prompt_fields(p: dict, ref_index: int, item) -> dict:
    out = {"prompt_id": p["prompt_id"], "type": p["type"], "ref_frame": ref_index}
    if "points" in p:
        out["points"] = np.asarray(p["points"], np.float32)
    if "box" in p:
        out["box"] = np.asarray(p["box"], np.int64)
    if "text" in p:
        out["text"] = p["text"]
    if p.get("mask") is not None:
        out["mask"] = item._mask_of(p)
    return out


def default_transform(item) -> dict:
    """numpy arrays of the item's ``fields`` (default rgb, depth, masks) over its K frames:
    rgb (K, H, W, 3) uint8, depth_m (K, H, W) float32 m, gt_masks (K, H, W) bool (a
    :class:`ClipItem`'s (M, K, H, W)), instance (K, H, W) uint16 ids, valid (K, H, W) bool,
    depth_mm (K, H, W) uint16, lidar_mm (K, h, w) uint16 at the sensor's resolution with
    lidar_present (K,) bool, pix2face (K, H, W) int32; frames (K,) the sample's frame indices;
    the prompt's id, type, ref_frame (its reference's position among the K), points (float32,
    pixel-centre coordinates), box (inclusive int64), text, mask ((H, W) bool, a mask prompt)
    at the item's size: for a ClipItem, a list ``prompts`` of those per prompt."""
    from .views import DEFAULT_FIELDS

    out = {"key": item.sample.key, "frames": np.asarray(item.frames, np.int64)}
    for f in item.fields or DEFAULT_FIELDS:
        v = item.stack(f)
        if v is not None:
            out[OUT_KEYS[f]] = v
        if f == "sensor_depth":
            out["lidar_present"] = np.array([bool(item.sample.meta["frames"][i].get("lidar"))
                                             for i in item.frames])
    if isinstance(item, ClipItem):
        out["prompts"] = [_prompt_fields(p, r, item)
                          for p, r in zip(item.prompts, item.ref_index)]
    else:
        out.update(_prompt_fields(item.prompt, item.ref_index, item))
    return out


#: the short split names every command and the loader take: the one alias table
SPLIT_ALIASES = {"val": "nvs_sem_val", "train": "nvs_sem_train"}


def resolve_split(root, split: str) -> str:
    """``val`` / ``train`` also name the ScanNet++ split files' manifests; an unknown split is
    a DataError naming the splits there are (a URL's are not listed: it names the ones
    tried)."""
    from .remote import as_location

    loc = as_location(root)
    tried = [split] + ([SPLIT_ALIASES[split]] if split in SPLIT_ALIASES else [])
    for name in tried:
        if loc.url:
            if loc.exists(f"shards/{name}.json"):
                return name
        elif (loc.root / "shards" / f"{name}.json").is_file():
            return name
    shards = loc.join("shards")
    if loc.url:
        raise DataError(f"no split {split!r} in the dataset (no manifest "
                        f"{' or '.join(f'{n}.json' for n in tried)})", path=shards)
    there = sorted(p.stem for p in shards.glob("*.json")) if shards.is_dir() else []
    raise DataError(f"no split {split!r} in the dataset (there: {', '.join(there) or 'none'})",
                    path=shards)


def manifest_sha(dataset: Path, split: str) -> str:
    """sha256 of a split's manifest: which shards a checkpoint or a score was made from."""
    import hashlib

    from .remote import as_location

    return hashlib.sha256(as_location(dataset).read_bytes(f"shards/{split}.json")).hexdigest()
