"""Transcendental functions and products whose results do not depend on the CPU.

numpy picks the code of ``np.sin``, ``np.cos``, ``np.arccos``, ``np.arctan2`` and ``np.hypot``
on float64 arrays by the CPU at run time (SVML-based AVX-512 loops where the CPU has them,
the C library elsewhere), and ``@`` goes to an OpenBLAS kernel chosen per CPU: their results
may differ in the last bit between an AVX-512 and an AVX2 machine, and a last bit can move a
frame choice or a rounded figure. The functions here compute element by element with Python's
``math`` (the C library, whose x86-64 variants are chosen by FMA, which every AVX2 CPU has)
and the products in a fixed order, so a pipeline output is the same on every machine the
project supports (docs/reproducibility.md). They take and return float64
arrays (a scalar for a scalar).
"""

from __future__ import annotations

import math

import numpy as np


def _map(f, *xs):
    arrs = np.broadcast_arrays(*[np.asarray(x, dtype=np.float64) for x in xs])
    shape = arrs[0].shape
    flat = [a.ravel().tolist() for a in arrs]
    out = np.fromiter(map(f, *flat), np.float64, count=arrs[0].size).reshape(shape)
    return float(out) if not shape else out


def sin(x):
    return _map(math.sin, x)


def cos(x):
    return _map(math.cos, x)


def arccos(x):
    return _map(math.acos, np.clip(np.asarray(x, np.float64), -1.0, 1.0))


def arctan2(y, x):
    return _map(math.atan2, y, x)


def hypot(x, y):
    return _map(math.hypot, x, y)


def dot_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (N, 3) arrays, or of (N, 3) with one (3,) vector, summed in a
    fixed order (no BLAS kernel), in the inputs' own precision."""
    a = np.asarray(a)
    b = np.asarray(b)
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def angle_matrix_deg(d: np.ndarray) -> np.ndarray:
    """(N, N) degrees between every pair of (N, 3) unit vectors."""
    d = np.asarray(d, np.float64)
    g = (d[:, None, 0] * d[None, :, 0] + d[:, None, 1] * d[None, :, 1]
         + d[:, None, 2] * d[None, :, 2])
    return np.degrees(arccos(g))


def matmul(a, b) -> np.ndarray:
    """``a @ b`` for 2-D float64 arrays (or a matrix times a vector), summed over the inner
    index in a fixed order by elementwise products (no BLAS kernel, no fused multiply-add)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    vec = b.ndim == 1
    bm = b[:, None] if vec else b
    out = a[:, 0:1] * bm[0:1, :]
    for k in range(1, a.shape[1]):
        out = out + a[:, k:k + 1] * bm[k:k + 1, :]
    return out[:, 0] if vec else out
