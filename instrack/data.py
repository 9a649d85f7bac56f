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
from functools import cached_property
from pathlib import Path

import numpy as np

# decode_p2f is public here too: ``fNNN.p2f.zrle`` -> (H, W) int32
from .codecs import decode_p2f, depth_to_m  # noqa: F401
from .errors import DataError
from .masks import decode_rle
from .codecs import decode_png_map
from .shards import (decode_jpg, iter_tar_samples, shard_paths,
                     verify_split)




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

    def _decode(self, i: int, suffix: str, fn):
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
    def rgb(self) -> list:
        return [self._decode(i, "jpg", decode_jpg) for i in range(self.n_frames)]

    @cached_property
    def depth_mm(self) -> list:
        """(H, W) uint16 millimetres per frame, as stored (0 = invalid)."""
        return [self._decode(i, "depth.png", decode_png16) for i in range(self.n_frames)]

    @cached_property
    def depth_m(self) -> list:
        return [depth_to_m(d) for d in self.depth_mm]

    @cached_property
    def lidar_mm(self) -> list:
        """Per frame the sensor depth, (h, w) uint16 mm at the sensor's resolution, or None."""
        return [self._decode(i, "lidar.png", decode_png16) if fr.get("lidar") else None
                for i, fr in enumerate(self.meta["frames"])]

    @cached_property
    def lidar_m(self) -> list:
        return [None if d is None else depth_to_m(d) for d in self.lidar_mm]

    @cached_property
    def instance(self) -> list:
        return [self._decode(i, "inst.png", decode_png16) for i in range(self.n_frames)]

    @cached_property
    def valid(self) -> list:
        return [self._decode(i, "valid.png", decode_png8) >= 128 for i in range(self.n_frames)]

    @cached_property
    def pix2face(self):
        if "f000.p2f.zrle" in self.members:
            return [self._decode(i, "p2f.zrle", decode_p2f) for i in range(self.n_frames)]
        return None

    def decode_all(self) -> None:
        """Decode every member once (``instrack verify --deep``); DataError on the first bad."""
        for attr in ("rgb", "depth_m", "instance", "valid", "pix2face", "lidar_mm"):
            getattr(self, attr)
        for k, fr in enumerate(self.meta["frames"]):
            want = (fr["camera"]["height"], fr["camera"]["width"])
            for name, arr in (("jpg", self.rgb[k]), ("depth.png", self.depth_m[k]),
                              ("inst.png", self.instance[k]), ("valid.png", self.valid[k])):
                if arr.shape[:2] != want:
                    raise DataError(f"sample {self.key}: member f{k:03d}.{name} is "
                                    f"{arr.shape[1]}x{arr.shape[0]}, the frame is "
                                    f"{want[1]}x{want[0]}", path=self.shard)

    def gt_masks(self, object_ids) -> list:
        """Per frame, the (H, W) bool union of ``inst == id`` over ``object_ids``."""
        ids = np.asarray(list(object_ids), dtype=np.uint16)
        return [np.isin(m, ids) for m in self.instance]


@dataclass
class PromptItem:
    """One training item: a prompt of a clip and its ground truth in every frame."""

    sample: Sample
    prompt: dict

    @property
    def rgb(self) -> list:
        return self.sample.rgb

    @property
    def depth_m(self) -> list:
        return self.sample.depth_m

    @cached_property
    def gt_masks(self) -> list:
        return self.sample.gt_masks(self.prompt["object_ids"])

    def mask_prompt(self) -> np.ndarray | None:
        m = self.prompt.get("mask")
        return None if m is None else decode_rle(m)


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
    """

    def __init__(self, root, split: str, *, shuffle: bool = False, seed: int = 0,
                 rank: int = 0, world_size: int = 1, types: tuple | None = None,
                 handler=None, verify: bool = False, retries: int = 3, timeout: float = 60.0,
                 backoff: float = 0.5, cache_dir=None, cache_bytes: int | None = None,
                 storage_options=None):
        from .remote import Location

        self.location = Location(root, retries=retries, timeout=timeout, backoff=backoff,
                                 cache_dir=cache_dir, cache_bytes=cache_bytes,
                                 storage_options=storage_options)
        self.root = self.location.root  # a Path, or the URL
        self.verify_shards = verify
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
            try:
                for key, members in self._read_shard(path):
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
            yield from batch

    def _read_shard(self, path):
        """The shard's samples: the file read in place, or a URL streamed (with ``verify``, read
        whole and checked against the manifest's sha256 first)."""
        entry = self._entries[path]
        if not self.location.url and not self.verify_shards:
            yield from iter_tar_samples(path)
            return
        rel = f"shards/{entry['url']}"
        with self.location.open_shard(rel, entry["filesize"],
                                      entry["sha256"] if self.verify_shards else None) as f:
            yield from iter_tar_samples(path, stream=f)

    def _sample(self, key, members, path, stride, index) -> Sample | None:
        """This consumer's sample of the tar's next one (None: another consumer's, or bad
        under the error policy)."""
        take = stride is None or index[0] % stride[1] == stride[0]
        index[0] += 1
        if not take:
            return None
        try:
            if "json" not in members:
                raise DataError(f"sample {key} has no json member", path=path)
            try:
                meta = json.loads(members["json"])
            except json.JSONDecodeError as exc:
                raise DataError(f"sample {key}: json member is not valid ({exc})", path=path)
            s = Sample(key, meta, members, path)
            if self.handler is not None:
                s.decode_all()
            return s
        except DataError as exc:
            self._handle(exc)
            return None

    def prompts(self, epoch: int = 0, rank: int | None = None, world: int | None = None,
                skip: int = 0):
        """Yield one :class:`PromptItem` per prompt of this consumer's samples. ``skip``: the
        number of this consumer's prompts of this epoch already consumed (a resumed epoch:
        the order is a function of the seed, the epoch and the consumer, so the rest follows);
        the samples they came from are read but not decoded."""
        k = 0
        for s in self.samples(epoch, rank, world):
            for p in s.meta["prompts"]:
                if self.types is None or p["type"] in self.types:
                    k += 1
                    if k > skip:
                        yield PromptItem(s, p)


def _torch_dataset_base():
    try:
        from torch.utils.data import IterableDataset
    except ImportError as exc:  # pragma: no cover - depends on the environment
        from .errors import MissingDependency

        raise MissingDependency("torch_prompts needs torch: pip install 'instrack[torch]'") from exc
    return IterableDataset


def torch_prompts(root, split: str, *, shuffle: bool = True, seed: int = 0, rank: int | None = None,
                 world_size: int | None = None, transform=None, types=None, handler=None,
                 resume: dict | None = None, **location):
    """A torch ``IterableDataset`` of prompt items (``transform(item)`` -> what to yield;
    default: a dict of numpy arrays). Ranks come from torch.distributed when initialised
    unless given; DataLoader workers are detected inside ``__iter__``. Call
    ``set_epoch(e)`` between epochs to reshuffle. ``handler``: the per-sample error policy
    of :class:`InsTrack`; ``location``: its ``verify``, ``retries``, ``timeout``,
    ``cache_dir``, ``cache_bytes``, ``storage_options`` (a URL ``root``).

    Resuming an interrupted epoch: a dict item carries ``consumer`` (rank x workers + worker)
    and ``position`` (how many of that consumer's prompts it completes); give ``resume`` the
    last ``{consumer: position}`` seen and the epoch goes on from there, each prompt once."""
    base = _torch_dataset_base()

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
            ds = InsTrack(root, split, shuffle=shuffle, seed=seed, types=types,
                          handler=handler, **location)
            fn = transform or default_transform
            me = r * nw + wid
            done = (resume or {}).get(me, 0)
            for k, item in enumerate(ds.prompts(self.epoch, rank=me, world=w * nw, skip=done),
                                     start=done + 1):
                out = fn(item)
                if isinstance(out, dict):
                    out["consumer"], out["position"] = me, k
                yield out

    return _torch_prompts()


def default_transform(item: PromptItem) -> dict:
    """numpy arrays: rgb (N, H, W, 3) uint8, depth (N, H, W) float32 m, masks (N, H, W) bool,
    plus the prompt's id, type and fields."""
    p = item.prompt
    out = {"key": item.sample.key, "prompt_id": p["prompt_id"], "type": p["type"],
           "rgb": np.stack(item.rgb), "depth_m": np.stack(item.depth_m),
           "gt_masks": np.stack(item.gt_masks), "ref_frame": p["ref_frame"]}
    if "points" in p:
        out["points"] = np.asarray(p["points"], np.float32)
    if "box" in p:
        out["box"] = np.asarray(p["box"], np.int64)
    if "text" in p:
        out["text"] = p["text"]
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
