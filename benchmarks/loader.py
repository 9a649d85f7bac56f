"""Training-data throughput: samples per second from the shards to the learned model's
training crops (``instrack bench train``'s first phase: decoding, sensor depth, clicks and
boxes drawn as the prompts stage draws them, the ``lift`` reprojection, the crops), with 0 and
2 worker processes, beside the raw shard read (decoding every frame of every sample) in the
same process: the ratio says what the crops cost on top of reading.

    python benchmarks/loader.py --dataset out/train-demo/instrack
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="nvs_sem_train")
    a = ap.parse_args()
    base = read_rate(a.dataset, a.split)
    print("| path | samples per second | crops | ratio to reading |")
    print("|---|---|---|---|")
    print(f"| read and decode only | {base:.2f} | - | 1.00 |")
    for w in (0, 2):
        rate, n = crop_rate(a.dataset, a.split, w)
        print(f"| training crops, {w} workers | {rate:.2f} | {n} | {rate / base:.2f} |")


if __name__ == "__main__":
    main()
