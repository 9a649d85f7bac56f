"""Training-data throughput: samples per second from the shards to the learned model's
training crops (``instrack bench train``'s first phase: decoding, sensor depth, clicks and
boxes drawn as the prompts stage draws them, the ``lift`` reprojection, the crops), with 0 and
2 worker processes, beside the raw shard read (decoding every frame of every sample) in the
same process: the ratio says what the crops cost on top of reading.

Then streaming (``--stream``, or ``--stream-only``): prompts per second through
``torch_prompts`` and a DataLoader of 2 workers from the local directory and from the same
directory served over loopback HTTP (Python's ``ThreadingHTTPServer`` in this process), each
the better of ``--repeat`` passes, and their ratio (issue #48: streaming at least 80% of the
local rate).

Then the training shapes (``--shapes``, or ``--shapes-only``; issue #55): prompts per second
of ``InsTrack(...).prompts()`` (each item's rgb and masks touched) and of ``torch_prompts`` +
a DataLoader (0 and 2 workers, the default transform), at full size and at 8 frames x 512 px,
each beside its decode floor in the same process: every sample's JPEGs and instance PNGs
decoded once with OpenCV on one thread at that shape (JPEG at the reduced DCT scale, then
both resized), its prompts counted.

    python benchmarks/loader.py --dataset out/train-demo/instrack [--stream | --stream-only]
    python benchmarks/loader.py --dataset H/instrack --split val --shapes-only
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def read_rate(dataset: Path, split: str) -> float:
    from instrack.data import InsTrack

    n, t = 0, time.perf_counter()
    for s in InsTrack(dataset, split).samples():
        s.rgb, s.instance, s.valid, s.lidar_mm  # noqa: B018 - decoded
        n += 1
    return n / (time.perf_counter() - t)


def crop_rate(dataset: Path, split: str, workers: int) -> tuple[float, int]:
    from instrack.bench.learned import TrainConfig
    from instrack.bench.learned_train import training_crops

    t = time.perf_counter()
    refc, trackc, scenes = training_crops(dataset, split, TrainConfig(), workers, False)
    from instrack.data import InsTrack

    n = sum(1 for _ in InsTrack(dataset, split).samples())
    return n / (time.perf_counter() - t), len(refc.x) + len(trackc.x)


def touch(a) -> int:
    """Read a byte of every page of ``a`` (a numpy array or a tensor), as a trainer's first
    use would map it: a fixed cost that does not grow with a reduction's arithmetic."""
    import numpy as np

    a = a.numpy() if hasattr(a, "numpy") else a
    flat = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
    return int(flat[::4096].sum())


def prompt_rate(root, split: str, workers: int, repeat: int, **shape) -> tuple[float, int]:
    """(prompts per second, prompts) through torch_prompts and a DataLoader, the best pass."""
    import torch

    from instrack.data import torch_prompts

    best, n = 0.0, 0
    for _ in range(repeat):
        loader = torch.utils.data.DataLoader(torch_prompts(root, split, seed=0, **shape),
                                             batch_size=None, num_workers=workers)
        t = time.perf_counter()
        n = 0
        for item in loader:
            touch(item["rgb"])
            n += 1
        best = max(best, n / (time.perf_counter() - t))
    return best, n


def stream(dataset: Path, split: str, workers: int, repeat: int) -> None:
    import functools
    import http.server
    import threading

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    srv = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(Quiet, directory=str(dataset)))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{srv.server_address[1]}"
    try:
        local, n = prompt_rate(dataset, split, workers, repeat)
        remote, m = prompt_rate(url, split, workers, repeat)
    finally:
        srv.shutdown()
    assert n == m
    print(f"| source ({workers} DataLoader workers, {n} prompts) | prompts per second | "
          "ratio to local |")
    print("|---|---|---|")
    print(f"| local directory | {local:.1f} | 1.00 |")
    print(f"| loopback HTTP (Python's http.server) | {remote:.1f} | {remote / local:.2f} |")


def floor_rate(dataset, split: str, size: int | None) -> float:
    """Prompts per second when each sample's JPEGs and instance PNGs are decoded once with
    OpenCV (one thread), at ``size``'s long side (JPEG at the largest DCT reduction that stays
    above it, then area; the PNG resized nearest), and its prompts counted."""
    import cv2
    import numpy as np

    from instrack.shards import iter_tar_samples, shard_paths

    flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
             8: cv2.IMREAD_REDUCED_COLOR_8}
    n, t = 0, time.perf_counter()
    for path, _ in shard_paths(dataset, split):
        for _, members in iter_tar_samples(path):
            meta = json.loads(members["json"])
            for i, fr in enumerate(meta["frames"]):
                h, w = fr["camera"]["height"], fr["camera"]["width"]
                s = 1.0 if size is None else size / max(h, w)
                th, tw = round(h * s), round(w * s)
                red = next((f for f in (8, 4, 2) if h / f >= th and w / f >= tw), 1)
                img = cv2.imdecode(np.frombuffer(members[f"f{i:03d}.jpg"], np.uint8), flags[red])
                inst = cv2.imdecode(np.frombuffer(members[f"f{i:03d}.inst.png"], np.uint8),
                                    cv2.IMREAD_UNCHANGED)
                if size is not None:
                    img = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA)
                    inst = cv2.resize(inst, (tw, th), interpolation=cv2.INTER_NEAREST_EXACT)
                cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            n += len(meta["prompts"])
    return n / (time.perf_counter() - t)


def items_rate(dataset, split: str, **shape) -> float:
    """Prompts per second of ``InsTrack(...).prompts()``, each item's rgb and masks touched."""
    from instrack.data import InsTrack

    n, t = 0, time.perf_counter()
    for item in InsTrack(dataset, split, **shape).prompts():
        for a in item.rgb + item.gt_masks:  # touched, as a trainer would
            touch(a)
        n += 1
    return n / (time.perf_counter() - t)


def shapes(dataset, split: str, repeat: int) -> None:
    """The training-shapes table: each path beside its floor, in this process."""
    import cv2

    from instrack.data import resolve_split

    cv2.setNumThreads(1)
    split = resolve_split(dataset, split)
    small = dict(frames=8, size=512, fields=("rgb", "masks"))
    rows = []
    for label, shape, size in (("full size", {}, None), ("8 frames x 512 px", small, 512)):
        floor = max(floor_rate(dataset, split, size) for _ in range(repeat))
        rows.append((label, "decode floor", floor, floor))
        rows.append((label, "InsTrack.prompts()", max(items_rate(dataset, split, **shape)
                                                      for _ in range(repeat)), floor))
        for w in (0, 2):
            rate, _ = prompt_rate(dataset, split, w, repeat, **shape)
            rows.append((label, f"torch_prompts, default transform, {w} workers", rate, floor))
    print("| shape | path | prompts per second | ratio to its floor |")
    print("|---|---|---|---|")
    for label, path, rate, floor in rows:
        print(f"| {label} | {path} | {rate:.2f} | {rate / floor:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="nvs_sem_train")
    ap.add_argument("--stream", action="store_true", help="also the streaming comparison")
    ap.add_argument("--stream-only", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--shapes", action="store_true", help="also the training shapes' table")
    ap.add_argument("--shapes-only", action="store_true")
    a = ap.parse_args()
    if a.shapes_only:
        return shapes(a.dataset, a.split, a.repeat)
    if a.stream_only:
        return stream(a.dataset, a.split, a.workers, a.repeat)
    base = read_rate(a.dataset, a.split)
    print("| path | samples per second | crops | ratio to reading |")
    print("|---|---|---|---|")
    print(f"| read and decode only | {base:.2f} | - | 1.00 |")
    for w in (0, 2):
        rate, n = crop_rate(a.dataset, a.split, w)
        print(f"| training crops, {w} workers | {rate:.2f} | {n} | {rate / base:.2f} |")
    if a.stream:
        stream(a.dataset, a.split, a.workers, a.repeat)
    if a.shapes:
        shapes(a.dataset, a.split, a.repeat)


if __name__ == "__main__":
    main()
