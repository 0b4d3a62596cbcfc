"""Timing from header stamps: rate, jitter, drops, gaps; resampling vs splitting; common grid."""

from __future__ import annotations

import numpy as np
import pytest

from virtual_gyro.core import allan, timing
from virtual_gyro.errors import UserError

T0 = 1_700_000_000_000_000_000


def _stamps(n, rate, rng=None, jitter=0.0, drop=None):
    k = np.arange(n)
    t = T0 + np.round(k * 1e9 / rate).astype(np.int64)
    if jitter:
        t = t + np.round(rng.standard_normal(n) * jitter * 1e9).astype(np.int64)
    if drop is not None:
        t = np.delete(t, drop)
    return t


def test_rate_and_jitter_from_stamps():
    # a 99.97 Hz clock (not the nominal 100) with 200 us rms stamping jitter: the least-squares
    # clock gives the rate to ~1e-7 relative and the jitter to ~1% (n = 100k residuals)
    rng = np.random.default_rng(0)
    st = _stamps(100_000, 99.97, rng, jitter=200e-6)
    rep = timing.analyze_stamps(st, '/a')
    assert abs(rep.rate_hz - 99.97) < 1e-4
    assert abs(rep.jitter_s / 200e-6 - 1) < 0.03
    assert rep.n_gaps == 0 and rep.action == 'none' and rep.segments == [(0, 100_000)]


def test_drops_are_counted_and_short_gaps_resampled():
    drop = np.array([100, 101, 5000, 7000, 7001, 7002])  # gaps of 2, 1 and 3 samples
    st = _stamps(10_000, 100.0, drop=drop)
    rep = timing.analyze_stamps(st, '/a')
    assert rep.n_gaps == 3 and rep.n_dropped == 6
    assert rep.action == 'resampled' and rep.n_filled == 6
    assert abs(rep.max_gap_s - 0.04) < 1e-9
    # the filled series is uniform and linear interpolation restores a ramp exactly
    ramp = np.arange(10_000, dtype=float)
    segs = timing.uniform_segments(rep, np.delete(ramp, drop)[:, None])
    assert len(segs) == 1 and len(segs[0]) == 10_000
    np.testing.assert_allclose(segs[0][:, 0], ramp)
    assert 'resampled' in rep.summary()


def test_long_gap_splits_into_segments():
    drop = np.arange(3000, 3500)  # 5 s missing
    st = _stamps(10_000, 100.0, drop=drop)
    rep = timing.analyze_stamps(st, '/a')
    assert rep.action == 'split' and rep.segments == [(0, 3000), (3500, 10_000)]
    segs = timing.uniform_segments(rep, np.ones((len(st), 2)))
    assert [len(s) for s in segs] == [3000, 6500]
    assert 'split into 2 segments' in rep.summary()
    # the Allan sums pool both segments
    ac = allan.allan_covariance(segs, 0.01, m=np.array([1]), )
    assert ac.count[0] == 2999 + 6499


def test_out_of_order_stamps_dropped_or_refused():
    st = _stamps(10_000, 100.0)
    bad = st.copy()
    bad[[10, 20]] = bad[[9, 19]]           # two duplicates
    bad[500], bad[501] = bad[501], bad[500]  # one swap
    rep = timing.analyze_stamps(bad, '/a')
    assert rep.n_out_of_order == 3 and rep.notes
    worse = st.copy()
    worse[::50] = st[0]  # 2% going back to the start
    with pytest.raises(UserError, match='not monotonic'):
        timing.analyze_stamps(worse, '/a')
    with pytest.raises(UserError, match='too short'):
        timing.analyze_stamps(st[:2], '/a')


def test_common_grid_identity_and_shift():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((1000, 1))
    # identical grids: the common grid returns the data unchanged
    out = timing.common_grid([[0.0], [0.0]], [[x], [x * 2]], [0.01, 0.01])
    assert len(out) == 1
    np.testing.assert_allclose(out[0][:, 0], x[:, 0], atol=1e-12)
    np.testing.assert_allclose(out[0][:, 1], 2 * x[:, 0], atol=1e-12)
    # a sensor half a sample late: averages of two neighbours (angle interpolation), on the
    # overlap only
    out = timing.common_grid([[0.0], [0.005]], [[x], [x]], [0.01, 0.01])
    y = out[0]
    assert len(y) == 999
    np.testing.assert_allclose(y[:, 1], 0.5 * (x[:-1, 0] + x[1:, 0]), atol=1e-12)
