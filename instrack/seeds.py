"""Seeding: every random choice derives from (global seed, scene id, purpose), never run order."""

from __future__ import annotations

import hashlib

import numpy as np


def derive_rng(seed: int, *keys: object) -> np.random.Generator:
    """A generator seeded by ``seed`` and ``keys`` only (sha256 of their text form)."""
    text = ":".join([str(int(seed))] + [str(k) for k in keys])
    h = hashlib.sha256(text.encode()).digest()
    return np.random.default_rng(np.frombuffer(h[:16], dtype=np.uint32).tolist())
