"""Property-based tests (hypothesis): whatever the message order, gaps, duplicates, dropouts,
bad stamps or values, the engine never outputs NaN and its covariances stay PSD (issue 6).

Through the offline path (``fuse_all``) and the live path (``core.align.Aligner`` → engine).
Fixed ``max_examples``, no deadline: a few seconds each.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from virtual_gyro.core.align import JUMP, Aligner
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.offline import _Part, fuse_all
from virtual_gyro.core.simulator import SimulationConfig, simulate_array

N = 3
PERIOD = 10_000_000          # 100 Hz
T0 = 1_700_000_000_000_000_000
CAL = calibration_from_simulation(simulate_array(
    SimulationConfig.from_dict({'duration_s': 1.0}, sensor_count=N), seed=2))
SETTINGS = settings(max_examples=100, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

VALUE = st.sampled_from(['ok', 'ok', 'ok', 'ok', 'nan', 'inf', 'big', 'zero'])
MESSAGE = st.tuples(st.integers(0, N - 1),                       # sensor
                    st.integers(-3, 400),                        # stamp, in periods from T0
                    st.sampled_from([0, 0, 0, 1, 3_000_000]),    # jitter ns
                    VALUE,
                    st.booleans())                               # True: the stamp is ≤ 0
MESSAGES = st.lists(MESSAGE, min_size=0, max_size=250)


def values(kind: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    g = rng.normal(0.0, 1e-3, 3)
    a = np.array([0.0, 0.0, 9.8]) + rng.normal(0.0, 1e-2, 3)
    if kind == 'nan':
        g[rng.integers(3)] = np.nan
    elif kind == 'inf':
        a[rng.integers(3)] = -np.inf
    elif kind == 'big':
        g = g + 1e3
    elif kind == 'zero':
        g[:] = 0.0
    return g, a


def check(out, eng: FusionEngine) -> None:
    assert np.isfinite(out.omega).all() and np.isfinite(out.omega_cov).all()
    assert np.isfinite(out.accel).all() and np.isfinite(out.biases).all()
    for c in (out.omega_cov, out.accel_cov):
        if len(c):
            assert np.abs(c - c.transpose(0, 2, 1)).max() <= 1e-12 * max(1.0, np.abs(c).max())
            lam = np.linalg.eigvalsh(c)
            assert lam.min() >= -1e-12 * max(1.0, lam.max())
    lam = np.linalg.eigvalsh(eng.P)
    assert np.isfinite(eng.P).all() and lam.min() >= -1e-10 * lam.max()
    if len(out) > 1:
        # stamps increase except across a reset (restarted time)
        back = np.flatnonzero(np.diff(out.stamp_ns) <= 0)
        assert back.size <= eng.resets


def as_messages(msgs, seed: int = 0):
    rng = np.random.default_rng(seed)
    rows = []
    for sensor, k, jit, kind, bad in msgs:
        stamp = -abs(k) * PERIOD if bad else T0 + k * PERIOD + jit
        g, a = values(kind, rng)
        rows.append((sensor, stamp, g, a))
    return rows


@SETTINGS
@given(MESSAGES)
def test_offline_engine_any_input(msgs):
    """Per-sensor series in arbitrary (log) order with any stamps: fuse_all never NaNs or crashes."""
    rows = as_messages(msgs)
    series = []
    for i in range(N):
        r = [x for x in rows if x[0] == i]
        series.append(_Part(np.array([x[1] for x in r], dtype=np.int64).reshape(-1),
                            np.array([x[2] for x in r]).reshape(-1, 3),
                            np.array([x[3] for x in r]).reshape(-1, 3)))
    eng = FusionEngine(CAL, FusionParams())
    out = fuse_all(eng, series)
    check(out, eng)


@SETTINGS
@given(MESSAGES, st.integers(1, 3))
def test_live_aligner_engine_any_arrival_order(msgs, release_every):
    """Messages in any arrival order through the Aligner (its pure API) into the engine, the way
    the node does it (JUMP: flush, reset both, push again)."""
    rows = as_messages(msgs, seed=1)
    eng = FusionEngine(CAL, FusionParams())
    al = Aligner(N, list(eng.offsets_ns), max_latency_ns=50_000_000, sensor_timeout_ns=500_000_000)
    outs = []
    now = T0

    def feed(b):
        if b is not None and len(b):
            outs.append(eng.process(b.sensor, b.stamp_ns, b.gyro, b.accel, b.watermark_ns))

    for k, (sensor, stamp, g, a) in enumerate(rows):
        now += 2_000_000
        r = al.push(sensor, int(stamp), g.tolist(), a.tolist(), now)
        if r == JUMP:
            feed(al.flush())
            for o in outs:
                check(o, eng)
            outs.clear()
            eng.reset()
            al.reset()
            al.push(sensor, int(stamp), g.tolist(), a.tolist(), now)
        if k % release_every == 0:
            al.check_timeouts(now)
            feed(al.release())
    feed(al.flush())
    for o in outs:
        check(o, eng)


@SETTINGS
@given(st.lists(st.tuples(st.integers(0, N - 1), st.integers(0, 299), st.sampled_from(
    ['spike', 'stuck', 'step', 'nan'])), max_size=20))
def test_fault_patterns_never_break_the_filter(faults):
    """A synchronous 3-second record with random faults in random sensors: finite, PSD output,
    one estimate per reference sample."""
    rng = np.random.default_rng(3)
    M = 300
    st_ = T0 + np.arange(M, dtype=np.int64) * PERIOD
    g = rng.normal(0.0, 1e-3, (N, M, 3))
    for i, k, kind in faults:
        if kind == 'spike':
            g[i, k] += 1.0
        elif kind == 'stuck':
            g[i, k:k + 20] = g[i, k]
        elif kind == 'step':
            g[i, k:] += 0.01
        else:
            g[i, k] = np.nan
    a = np.tile([0.0, 0.0, 9.8], (M, 1))
    eng = FusionEngine(CAL, FusionParams(gyro_range_rad_s=0.5))
    out = fuse_all(eng, [_Part(st_, g[i], a) for i in range(N)])
    check(out, eng)
    assert len(out) == M
