"""Loader throughput: prompts per second from the shards into a torch DataLoader, as
``instrack bench train`` feeds them (``torch_prompts`` with the learned model's transform:
decoding, sensor depth, reference mask, lift reprojection, resizing), with 0 and 2 workers.

    python benchmarks/loader.py --dataset out/train-demo/instrack
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def throughput(dataset: Path, split: str, workers: int, limit: int) -> float:
    from torch.utils.data import DataLoader

    from instrack.bench.learned import TrainConfig, TrainTransform, collate
    from instrack.data import torch_prompts

    cfg = TrainConfig()
    ds = torch_prompts(dataset, split, shuffle=True, transform=TrainTransform(
        cfg.resolution, cfg.seed, cfg.frames))
    loader = DataLoader(ds, batch_size=cfg.batch, num_workers=workers, collate_fn=collate)
    n, t = 0, time.perf_counter()
    for b in loader:
        n += len(b["prompt_ids"])
        if n >= limit:
            break
    return n / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="nvs_sem_train")
    ap.add_argument("--prompts", type=int, default=400)
    a = ap.parse_args()
    print("| DataLoader workers | prompts per second |")
    print("|---|---|")
    for w in (0, 2):
        print(f"| {w} | {throughput(a.dataset, a.split, w, a.prompts):.1f} |")


if __name__ == "__main__":
    main()
