"""core.portable_math: the CPU-independent functions agree with numpy/scipy to a few ulp.

The tolerances are in units of the double spacing (ulp): a Taylor kernel of degree 21 on [−π/4, π/4]
has a truncation error < 1e-21, so what remains is the rounding of ~25 basic operations, a few ulp.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from virtual_gyro.core import portable_math as pm

EPS = np.finfo(float).eps


@pytest.fixture(scope='module')
def rng() -> np.random.Generator:
    return np.random.default_rng(20261218)


def test_sin_cos_within_a_few_ulp(rng) -> None:
    x = np.concatenate([np.linspace(-20.0, 20.0, 40001), rng.uniform(-2e5, 2e5, 20000),
                        [0.0, np.pi / 4, np.pi / 2, np.pi, 1e-300]])
    s, c = pm.sin_cos(x)
    assert np.max(np.abs(s - np.sin(x))) <= 4 * EPS
    assert np.max(np.abs(c - np.cos(x))) <= 4 * EPS
    small = x[np.abs(x) < 1e-3]
    assert np.all(np.abs(pm.sin(small) - np.sin(small)) <= 2 * np.spacing(np.abs(small)))


def test_exp_within_a_few_ulp(rng) -> None:
    x = np.concatenate([np.linspace(-700.0, 700.0, 20001), rng.normal(0.0, 0.5, 10000)])
    assert np.max(np.abs(pm.exp(x) / np.exp(x) - 1.0)) <= 4 * EPS


def test_cholesky_is_the_lapack_factor_and_handles_singular(rng) -> None:
    a = rng.standard_normal((16, 16))
    a = a @ a.T + 0.1 * np.eye(16)
    low = pm.psd_cholesky(a)
    assert np.allclose(low, np.linalg.cholesky(a), rtol=0, atol=1e-12 * np.max(a))
    rho = np.full((4, 4), 0.3) + 0.7 * np.eye(4)   # the threefold eigenvalue of the static4 fixture
    low = pm.psd_cholesky(rho)
    assert np.allclose(low @ low.T, rho, atol=4 * EPS) and np.all(np.triu(low, 1) == 0)
    ones = np.ones((3, 3))                        # ρ = 1: rank 1, the factor is one column
    low = pm.psd_cholesky(ones)
    assert np.array_equal(low @ low.T, ones) and np.count_nonzero(low) == 3


def test_times_transpose_is_the_product(rng) -> None:
    x, m = rng.standard_normal((1000, 5)), rng.standard_normal((4, 5))
    assert np.allclose(pm.times_transpose(x, m), x @ m.T, rtol=0, atol=16 * EPS)


def test_quaternions_match_scipy(rng) -> None:
    v = rng.standard_normal((500, 3)) * np.repeat([1.0, 1e-4], 250)[:, None]
    want = np.roll(Rotation.from_rotvec(v).as_quat(), 1, axis=1)   # scipy is [x, y, z, w]
    assert np.allclose(pm.quaternion_from_rotvec(v), want, rtol=0, atol=4 * EPS)
    p, q = pm.normalized(rng.standard_normal((500, 4))), pm.normalized(rng.standard_normal((500, 4)))
    ref = Rotation.from_quat(np.roll(p, -1, axis=1)) * Rotation.from_quat(np.roll(q, -1, axis=1))
    got = Rotation.from_quat(np.roll(pm.quaternion_product(p, q), -1, axis=1))
    assert np.max((got.inv() * ref).magnitude()) < 1e-14
    r = pm.quaternion_matrix(p[0])
    assert np.allclose(r, Rotation.from_quat(np.roll(p[0], -1)).as_matrix(), rtol=0, atol=4 * EPS)
