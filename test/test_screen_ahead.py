"""fuse_all's screening ahead in a forked child (fuse_bag's second core) changes nothing.

The child's decisions, events and counters must be exactly those of a one-process run over the
same chunks, with faults of several kinds in the record, and a child that dies must be noticed.
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import fields, replace

import numpy as np
import pytest

from virtual_gyro.core import screen_ahead as sa
from virtual_gyro.core.detector_protocol import Detector, Screener
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.faults import DetectorState, inject_fault
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.offline import (
    SCREEN_AHEAD_CHUNK_EPOCHS,
    SCREEN_AHEAD_MIN_SAMPLES,
    _merge,
    fuse_all,
    screen_inputs,
)
from virtual_gyro.core.simulator import SimulationConfig, simulate_array

RATE = 200.0


@pytest.fixture(scope='module')
def faulty_array():
    """4 gyros × 200 Hz × 280 s (224 k samples): a bias step, spikes and NaN on three of them."""
    cfg = SimulationConfig.from_dict({'duration_s': 280.0}, sensor_count=4, rate_hz=RATE)
    sim = simulate_array(cfg, seed=8)
    cal = calibration_from_simulation(sim)
    ser = list(sim.sensors)
    for i, kind, t0, t1 in ((2, 'bias_step', 30.0, 60.0), (1, 'spike_burst', 100.0, 130.0),
                            (3, 'nan', 200.0, 201.0)):
        sig = float(cal.sensors[i].gyro.noise_density[0] * np.sqrt(RATE))
        s = ser[i]
        ser[i] = replace(s, gyro=inject_fault(s.gyro, s.stamp_ns, kind, t0, t1, sig, rate_hz=RATE))
    assert sum(len(s) for s in ser) >= SCREEN_AHEAD_MIN_SAMPLES
    return cal, ser


@pytest.mark.skipif(not hasattr(os, 'fork'), reason='no fork on this platform')
def test_screen_ahead_equals_one_process(faulty_array) -> None:
    cal, ser = faulty_array
    one = FusionEngine(cal, FusionParams())
    want = fuse_all(one, ser, chunk_epochs=SCREEN_AHEAD_CHUNK_EPOCHS)
    two = FusionEngine(cal, FusionParams())
    got = fuse_all(two, ser, screen_ahead=True)
    assert isinstance(two.faults, type(one.faults))           # the real detector is back
    assert not any('one process' in w for w in two.warnings)  # the child's decisions were used
    kinds = {w.split(' (')[0] for _, _, w in one.faults.events}
    assert {'spike rejected', 'excluded', 'readmitted'} <= kinds, kinds
    assert two.faults.events == one.faults.events
    assert two.health() == one.health()
    _assert_same_state(two.faults.export_state(), one.faults.export_state())
    np.testing.assert_array_equal(got.stamp_ns, want.stamp_ns)
    np.testing.assert_array_equal(got.omega, want.omega)
    np.testing.assert_array_equal(got.omega_cov, want.omega_cov)
    np.testing.assert_array_equal(got.biases, want.biases)


def _assert_same_state(got: DetectorState, want: DetectorState) -> None:
    for f in fields(DetectorState):
        a, b = getattr(got, f.name), getattr(want, f.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        elif f.name == 'spike_hist':
            assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True)), f.name
        else:
            assert a == b, f.name


def test_the_state_record_holds_everything_screen_changes(faulty_array) -> None:
    """Every attribute of the detector is either its configuration (set once by ``__init__``) or
    a field of DetectorState (or the block path's working size, which decides no sample); an imported
    state is a copy, and screening on from it repeats the original's decisions."""
    cal, ser = faulty_array
    eng = FusionEngine(cal, FusionParams())
    det = eng.faults
    config = {'cfg', 'n', 'rot', 'cov', 'info', 'rate', 'drift_var', 'thr', 'thr_readmit', 'nb', 'stuck_k',
              '_cache', 'sigma0', 'prior_var', 'lam', 'n_conv', 'v_conv', 'pause', '_block_size'}
    assert set(vars(det)) - config == {f.name for f in fields(DetectorState)}
    s, _st, g, a, body, starts = _merge(eng, [p[0] for p in screen_inputs(eng, ser)])
    since = eng.order_state()
    half, end = int(starts[len(starts) // 2]), int(starts[3 * len(starts) // 4])   # 140 s, 210 s: the NaN
    det.screen(*eng.screen_input(s[:half], body[:half], g[:half], a[:half], since))
    saved = det.export_state()
    ok1, inf1 = det.screen(*eng.screen_input(s[half:end], body[half:end], g[half:end], a[half:end], since))
    after = det.export_state()
    assert len(after.events) > len(saved.events)     # the NaN exclusion and its readmission
    det.reset()
    det.import_state(saved)
    assert det.status is not saved.status and det.ring is not saved.ring
    ok2, inf2 = det.screen(*eng.screen_input(s[half:end], body[half:end], g[half:end], a[half:end], since))
    np.testing.assert_array_equal(ok2, ok1)
    np.testing.assert_array_equal(inf2, inf1)
    _assert_same_state(det.export_state(), after)


@pytest.mark.skipif(not hasattr(os, 'fork'), reason='no fork on this platform')
def test_a_dead_screening_child_is_noticed(faulty_array) -> None:
    cal, ser = faulty_array
    eng = FusionEngine(cal, FusionParams())
    s, _st, g, a, body, starts = _merge(eng, [p[0] for p in screen_inputs(eng, ser)])
    bounds = np.r_[0, starts[1000::1000], s.size]
    remote = sa.start(eng, s, g, a, body, bounds)
    os.kill(remote.child.pid, signal.SIGKILL)
    remote.child.join()
    with pytest.raises(sa.ScreenAheadFailed, match='ended early'):
        for i, j in zip(bounds[:-1], bounds[1:], strict=True):   # what was sent before the kill, then EOF
            remote.screen(s[i:j], body[i:j], g[i:j], None, np.zeros(j - i, dtype=bool))
    remote.close()


@pytest.mark.skipif(not hasattr(os, 'fork'), reason='no fork on this platform')
@pytest.mark.parametrize('fail_at', ['second chunk', 'end state'])
def test_a_failure_midway_changes_nothing(faulty_array, monkeypatch, fail_at) -> None:
    """The child's decisions fail after the filter used some: the engine's own detector catches up
    on those chunks and the rest is fused in one process, with the one-process numbers."""
    cal, ser = faulty_array
    one = FusionEngine(cal, FusionParams())
    want = fuse_all(one, ser, chunk_epochs=SCREEN_AHEAD_CHUNK_EPOCHS)
    calls = []
    screen = sa.Remote.screen

    def failing_screen(self, *args):
        calls.append(1)
        if len(calls) == 2:
            raise sa.ScreenAheadFailed('test: decided on other samples')
        return screen(self, *args)

    def failing_end(self):
        raise sa.ScreenAheadFailed('test: no end state')

    if fail_at == 'second chunk':
        monkeypatch.setattr(sa.Remote, 'screen', failing_screen)
    else:
        monkeypatch.setattr(sa.Remote, 'final_state', failing_end)
    two = FusionEngine(cal, FusionParams())
    got = fuse_all(two, ser, screen_ahead=True)
    assert any(w.startswith('test: ') and w.endswith('; fusing in one process') for w in two.warnings)
    assert two.faults.events == one.faults.events
    h1, h2 = one.health(), two.health()
    h2['filter']['warnings'] = [w for w in h2['filter']['warnings'] if not w.startswith('test: ')]
    assert h2 == h1
    for f in ('stamp_ns', 'omega', 'omega_cov', 'accel', 'accel_cov', 'biases'):
        np.testing.assert_array_equal(getattr(got, f), getattr(want, f))


def test_the_detector_and_the_remote_follow_the_protocols(faulty_array) -> None:
    cal, _ = faulty_array
    assert isinstance(FusionEngine(cal, FusionParams()).faults, Detector)
    assert isinstance(sa.Remote(None, None), Screener)


def _chunks(eng: FusionEngine, ser, every: int) -> tuple[list[sa.Chunk], tuple]:
    s, _st, g, a, body, starts = _merge(eng, [p[0] for p in screen_inputs(eng, ser)])
    bounds = np.r_[0, starts[every::every], s.size]
    cuts = zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True)
    return [sa.Chunk(s[i:j], g[i:j], a[i:j], body[i:j]) for i, j in cuts], (s, g, a, body, bounds)


@pytest.mark.skipif(not hasattr(os, 'fork'), reason='no fork on this platform')
@pytest.mark.parametrize('slot_bytes', [0, 1 << 20])
def test_pieces_reach_this_side_whole_and_in_order(faulty_array, slot_bytes) -> None:
    """start_pieces: each payload arrives whole, in order, before its chunk's decisions (shared
    slots, the pipe, and a payload larger than a slot), the decisions those of start()."""
    cal, ser = faulty_array
    eng = FusionEngine(cal, FusionParams())
    chunks, whole = _chunks(eng, ser, 3000)
    big = np.arange(200_000.0)                       # 1.6 MB: more than a slot, by the pipe

    def pieces(engine, send):
        for k, c in enumerate(chunks):
            send({'k': k, 'gyro': c.gyro, 'big': big if k == 1 else None})
            yield c
        send(None)

    remote = sa.start_pieces(eng, pieces, slot_bytes)
    ref = sa.start(FusionEngine(cal, FusionParams()), *whole)
    mine = FusionEngine(cal, FusionParams())
    since = mine.order_state()
    got = remote.payloads()
    for k, c in enumerate(chunks):
        p = next(got)
        assert p['k'] == k and (p['big'] is None) == (k != 1)
        np.testing.assert_array_equal(p['gyro'], c.gyro)
        if k == 1:
            np.testing.assert_array_equal(p['big'], big)
        inp = mine.screen_input(c.sensor, c.body, c.gyro, c.accel, since)
        ok, inf = remote.screen(*inp)
        ok_ref, inf_ref = ref.screen(*inp)
        np.testing.assert_array_equal(ok, ok_ref)
        np.testing.assert_array_equal(inf, inf_ref)
    assert next(got, 'ended') == 'ended'
    _assert_same_state(remote.final_state(), ref.final_state())
    remote.close()
    ref.close()
    assert remote.child.exitcode == 0


@pytest.mark.skipif(not hasattr(os, 'fork'), reason='no fork on this platform')
def test_a_child_ahead_ends_when_this_side_stops(faulty_array) -> None:
    """The child waits for a free slot; when this side stops reading it ends at once."""
    cal, ser = faulty_array
    eng = FusionEngine(cal, FusionParams())
    chunks, _ = _chunks(eng, ser, 1000)

    def pieces(engine, send):
        for c in chunks:
            send({'gyro': c.gyro})
            yield c
        send(None)

    remote = sa.start_pieces(eng, pieces, 1 << 20)
    next(remote.payloads())
    t0 = time.monotonic()
    remote.close()
    assert time.monotonic() - t0 < 2.0 and remote.child.exitcode == 0
