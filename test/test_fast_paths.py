"""The offline fast paths give exactly what the general code gives (fuse_bag's speed work).

Merging lock-step inputs without a sort, input screening from the stamps' steps, the writer's
record templates and in-place chunk filling, the built-in message definitions, and the table's
interpolation shortcut at the truth's own stamps.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.offline import _merge, merge_samples, screen_inputs
from virtual_gyro.core.series import ImuSeries, Vector3Series
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.io.bag import read_imu_bag, read_vector3_bag, write_imu_bag
from virtual_gyro.io.rosbag2.typeinfo import TYPE_INFO
from virtual_gyro.tools.report_rows import interp_truth


@pytest.fixture(scope='module')
def sim():
    cfg = SimulationConfig.from_dict({'duration_s': 20.0, 'sensor_count': 4})
    s = simulate_array(cfg, seed=3)
    return s, calibration_from_simulation(s)


def reference_merge(engine: FusionEngine, series) -> tuple[np.ndarray, ...]:
    """The plain sort by (body stamp, sensor), first of each duplicate kept."""
    s = np.concatenate([np.full(len(x), i, dtype=np.int64) for i, x in enumerate(series)])
    st = np.concatenate([x.stamp_ns for x in series]).astype(np.int64)
    g = np.concatenate([x.gyro for x in series])
    a = np.concatenate([x.accel for x in series])
    body = engine.body_stamp(s, st)
    o = np.lexsort((s, body))
    s, st, g, a, body = s[o], st[o], g[o], a[o], body[o]
    keep = np.ones(s.size, dtype=bool)
    keep[1:] = ~((body[1:] == body[:-1]) & (s[1:] == s[:-1]))
    return s[keep], st[keep], g[keep], a[keep], body[keep]


def variants(series):
    """Lock-step, jittered, shorter, out-of-order and duplicated versions of the inputs."""
    rng = np.random.default_rng(0)
    yield 'lockstep', list(series)
    yield 'jitter', [replace(x, stamp_ns=x.stamp_ns + 1000 * i * rng.integers(0, 3, len(x)))
                     for i, x in enumerate(series)]
    yield 'shorter', [x.slice(slice(0, len(x) - i)) for i, x in enumerate(series)]
    swapped = series[1].slice(np.r_[0:10, 11, 10, 12:len(series[1])])
    yield 'out_of_order', [series[0], swapped, *series[2:]]
    dup = series[2].slice(np.r_[0:50, 49, 50:len(series[2])])
    yield 'duplicate', [series[0], series[1], dup, series[3]]
    coarse = np.sort(series[1].stamp_ns // 20_000_000 * 20_000_000)     # pairs of equal stamps
    yield 'equal_stamps', [series[0], replace(series[1], stamp_ns=coarse), *series[2:]]


def test_merge_matches_the_plain_sort(sim) -> None:
    s, cal = sim
    for name, ser in variants(s.sensors):
        for offsets in (False, True):
            c = cal
            if offsets:
                c = replace(cal, sensors=[replace(x, time_offset_s=0.0002 * i)
                                          for i, x in enumerate(cal.sensors)])
            eng, ref_eng = FusionEngine(c, FusionParams()), FusionEngine(c, FusionParams())
            got, want = merge_samples(eng, ser), reference_merge(ref_eng, ser)
            for x, y in zip(got, want, strict=True):
                assert x.dtype == y.dtype and x.shape == y.shape, name
                np.testing.assert_array_equal(x, y, err_msg=name)
            dups = [c['duplicates'] for c in eng.input_counts]
            assert sum(dups) == sum(len(x) for x in ser) - want[0].size, name
            starts = _merge(eng, ser)[5]
            if starts is not None:
                np.testing.assert_array_equal(starts, np.r_[0, np.flatnonzero(np.diff(got[4]) != 0) + 1])
    assert _merge(FusionEngine(cal, FusionParams()), s.sensors)[5] is not None   # the lock-step path ran


def test_screening_counts(sim) -> None:
    s, cal = sim
    x = s.sensors[0]
    idx = np.r_[0:100, 101, 100, 102:len(x)]          # one out-of-order pair
    st = x.stamp_ns[idx].copy()
    st[5] = 0                                         # a zero stamp
    st[600:] -= 3_000_000_000                         # a restart (3 s back)
    bad = replace(x.slice(idx), stamp_ns=st)
    eng = FusionEngine(cal, FusionParams())
    segs = screen_inputs(eng, [bad, *s.sensors[1:]])
    c = eng.input_counts[0]
    assert (c['bad_stamps'], c['out_of_order'], c['restarts']) == (1, 1, 1)
    assert [len(p) for p in segs[0]] == [599, len(x) - 600]
    assert all(eng.input_counts[i] == dict.fromkeys(c, 0) for i in range(1, 4))
    slow = replace(s.sensors[1], stamp_ns=s.sensors[1].stamp_ns[0] + 2 * (s.sensors[1].stamp_ns
                                                                         - s.sensors[1].stamp_ns[0]))
    eng = FusionEngine(cal, FusionParams())
    screen_inputs(eng, [s.sensors[0], slow, *s.sensors[2:]])
    assert any('rate' in w and cal.sensors[1].name in w for w in eng.warnings)


def test_written_type_info_matches_rosbags() -> None:
    ts = get_typestore(Stores.ROS2_JAZZY)
    for t, (msgdef, h) in TYPE_INFO.items():
        assert msgdef == ts.generate_msgdef(t, ros_version=2)[0]
        assert h == ts.hash_rihs01(t)


@pytest.mark.parametrize('chunk', [1 << 21, 1 << 12])
def test_writer_templates_and_in_place_records(tmp_path, chunk) -> None:
    """Broadcast (constant) fields, topics in turn and interleaved at other rates read back exactly."""
    rng = np.random.default_rng(1)
    n = 1000
    stamp = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000
    fused = ImuSeries(topic='/f', frame_id='base_link', stamp_ns=stamp, gyro=rng.normal(size=(n, 3)),
                      accel=rng.normal(size=(n, 3)), gyro_cov=rng.normal(size=(n, 9)),
                      accel_cov=rng.normal(size=(n, 9)),
                      orientation=np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (n, 4)),
                      orientation_cov=np.broadcast_to(np.r_[-1.0, np.zeros(8)], (n, 9)))
    full = replace(fused, orientation=np.array(fused.orientation),
                   orientation_cov=np.array(fused.orientation_cov))
    vec = [Vector3Series(topic=f'/b{i}', frame_id=f'imu{i}', stamp_ns=stamp[::10],
                         vector=rng.normal(size=(n // 10, 3))) for i in range(3)]
    other = replace(full, topic='/g', frame_id='imu_link_long_name', stamp_ns=stamp + 1)
    write_imu_bag(tmp_path / 'a', [fused, other], vectors=vec, chunk_bytes=chunk)
    write_imu_bag(tmp_path / 'b', [full, other], vectors=vec, chunk_bytes=chunk, storage='sqlite3')
    for p in ('a', 'b'):
        imu, v3 = read_imu_bag(tmp_path / p), read_vector3_bag(tmp_path / p)
        for want in (full, other):
            got = imu[want.topic]
            assert got.frame_id == want.frame_id
            for f in ('stamp_ns', 'gyro', 'accel', 'orientation', 'orientation_cov', 'gyro_cov', 'accel_cov'):
                np.testing.assert_array_equal(getattr(got, f), getattr(want, f),
                                              err_msg=f'{p} {want.topic} {f}')
        for want in vec:
            np.testing.assert_array_equal(v3[want.topic].vector, want.vector)
            np.testing.assert_array_equal(v3[want.topic].stamp_ns, want.stamp_ns)


def test_interp_truth_shortcut(sim) -> None:
    s, _ = sim
    truth = s.truth
    t = (truth.stamp_ns - truth.stamp_ns[0]).astype(float)
    plain = np.stack([np.interp(t, t, truth.gyro[:, a]) for a in range(3)], axis=1)
    np.testing.assert_array_equal(interp_truth(truth, truth.stamp_ns), plain)
    q = truth.stamp_ns[:-1] + 3_000_000
    tq = (q - truth.stamp_ns[0]).astype(float)
    np.testing.assert_array_equal(interp_truth(truth, q),
                                  np.stack([np.interp(tq, t, truth.gyro[:, a]) for a in range(3)], axis=1))


@pytest.mark.parametrize('fork', [True, False])
def test_input_rows_in_a_child_are_the_same(sim, monkeypatch, fork) -> None:
    from virtual_gyro.tools.report_rows import input_rows, start_input_rows
    s, cal = sim
    if not fork:
        monkeypatch.setenv('VG_NO_FORK', '1')
    eng = FusionEngine(cal, FusionParams())
    got = start_input_rows(eng, s.sensors, s.truth, curve=True)()
    want = input_rows(eng, s.sensors, s.truth, curve=True)
    assert [r.name for r in got] == [r.name for r in want]
    for g, w in zip(got, want, strict=True):
        for k in w.adev:
            np.testing.assert_array_equal(g.adev[k], w.adev[k])      # (nan where too short)
        for k in w.bias_stability:
            np.testing.assert_array_equal(g.bias_stability[k], w.bias_stability[k])
        assert (g.rms_error, g.max_error) == (w.rms_error, w.max_error)
        np.testing.assert_array_equal(g.adev_curve, w.adev_curve)


@pytest.mark.parametrize('frame', ['', 'a', 'imu0', 'imu_lnk', 'imu_link', 'base_link', 'x' * 15, 'y' * 16,
                                   'z' * 31, 'w' * 40, 'é_unicode'])
def test_uniform_decode_matches_the_general_one(frame) -> None:
    from virtual_gyro.io import imu_cdr
    rng = np.random.default_rng(2)
    n = 50
    s = ImuSeries(topic='/t', frame_id=frame, stamp_ns=np.arange(n, dtype=np.int64) * 7_000_001 - 10**9,
                  gyro=rng.normal(size=(n, 3)), accel=rng.normal(size=(n, 3)))
    payloads = imu_cdr.encode_imu_batch(s)
    size = len(payloads[0])
    rows = np.frombuffer(b''.join(payloads), dtype=np.uint8).reshape(n, size).copy()
    variants = {'same': rows}
    other = rows.copy()
    if frame:
        other[7, 16] ^= 1                      # one row with another frame_id
        variants['other_frame'] = other
    nul = rows.copy()
    nul[3, 16 + len(frame.encode())] = 0x41    # a row whose NUL is not a NUL
    variants['no_nul'] = nul
    dt = imu_cdr.fixed_dtype(size)
    keep = ('gyro', 'accel')
    for name, r in variants.items():
        view = r.view(dt).reshape(n)
        want, ok_w = imu_cdr.decode_view(view, keep=keep)
        out = imu_cdr.Decoded(np.empty(n, np.int64), [], np.empty(n, np.intp),
                              {k: np.empty((n, 3)) for k in keep})
        got, ok_g = imu_cdr.decode_view(view, out=out)
        np.testing.assert_array_equal(ok_g, ok_w)
        np.testing.assert_array_equal(got.stamp_ns[ok_w], want.stamp_ns)
        names = [got.frame_ids[i] for i in got.frame_index[ok_w]]
        assert names == [want.frame_ids[i] for i in want.frame_index]
        for k in keep:
            np.testing.assert_array_equal(got.values[k][ok_w], want.values[k], err_msg=f'{frame} {name}')
