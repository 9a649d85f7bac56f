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

    python benchmarks/loader.py --dataset out/train-demo/instrack [--stream | --stream-only]
"""

from __future__ import annotations

import argparse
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


def prompt_rate(root, split: str, workers: int, repeat: int) -> tuple[float, int]:
    """(prompts per second, prompts) through torch_prompts and a DataLoader, the best pass."""
    import torch

    from instrack.data import torch_prompts

    best, n = 0.0, 0
    for _ in range(repeat):
        loader = torch.utils.data.DataLoader(torch_prompts(root, split, seed=0),
                                             batch_size=None, num_workers=workers)
        t = time.perf_counter()
        n = 0
        for item in loader:
            item["rgb"].sum()  # noqa: B018 - touched, as a trainer would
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="nvs_sem_train")
    ap.add_argument("--stream", action="store_true", help="also the streaming comparison")
    ap.add_argument("--stream-only", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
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


if __name__ == "__main__":
    main()
