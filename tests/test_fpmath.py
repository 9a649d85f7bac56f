"""instrack.fpmath: CPU-independent transcendental functions and products."""

from __future__ import annotations

import math

import numpy as np
import pytest

from instrack import fpmath


def test_functions_are_the_c_library_element_by_element():
    x = np.random.default_rng(0).uniform(-7, 7, (13, 5))
    for f, ref in ((fpmath.sin, math.sin), (fpmath.cos, math.cos)):
        got = f(x)
        assert got.shape == x.shape and got.dtype == np.float64
        assert all(got.flat[i] == ref(x.flat[i]) for i in range(x.size))
    y = np.random.default_rng(1).uniform(-7, 7, (13, 5))
    assert all(fpmath.arctan2(y, x).flat[i] == math.atan2(y.flat[i], x.flat[i])
               for i in range(x.size))
    assert all(fpmath.hypot(x, y).flat[i] == math.hypot(x.flat[i], y.flat[i])
               for i in range(x.size))
    # arccos clips rounding overshoot instead of returning NaN
    assert fpmath.arccos(np.array([1.0 + 1e-15, -1.0 - 1e-15])).tolist() == [0.0, math.pi]
    assert isinstance(fpmath.sin(0.5), float) and fpmath.sin(0.5) == math.sin(0.5)


def test_matmul_sums_in_a_fixed_order():
    a = np.random.default_rng(2).normal(size=(7, 4))
    b = np.random.default_rng(3).normal(size=(4, 3))
    assert np.allclose(fpmath.matmul(a, b), a @ b, rtol=0, atol=1e-12)
    assert np.allclose(fpmath.matmul(a, b[:, 0]), a @ b[:, 0], rtol=0, atol=1e-12)
    # left to right: (1e16 + 1) - 1e16 is 0 in float64; another order would give 1
    assert fpmath.matmul(np.array([[1e16, 1.0, -1e16]]), np.ones((3, 1)))[0, 0] == 0.0
    assert fpmath.dot_rows(np.array([[1e16, 1.0, -1e16]]), np.ones(3))[0] == 0.0


def test_angles_between_directions():
    d = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0]])
    m = fpmath.angle_matrix_deg(d)
    assert m[0, 1] == pytest.approx(90) and m[0, 2] == pytest.approx(180) and m[1, 1] == 0
