"""The reorder buffer of the live node (virtual_gyro.core.align): pure, no DDS.

Every expectation here is exact (integer stamps, counts, orders): no statistics involved.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from virtual_gyro.core.align import ACCEPTED, DUPLICATE, INVALID, JUMP, LATE, Aligner
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.offline import merge_samples
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.tools.simulate import load_config_file

ROOT = Path(__file__).resolve().parents[1]

MS = 1_000_000
G = (0.1, 0.2, 0.3)
A = (0.0, 0.0, 9.8)


def make(n=3, offsets=None, max_latency=50 * MS, timeout=200 * MS, jump=None):
    return Aligner(n, offsets or [0] * n, max_latency, timeout, jump)


def drain(al):
    out = []
    while (b := al.release()) is not None:
        out.append(b)
    return out


def test_epoch_released_the_moment_its_last_input_arrives():
    al = make(3)
    t = 1_000 * MS
    for k, i in enumerate((2, 0)):
        assert al.push(i, t, G, A, now_ns=k) == ACCEPTED
        b = al.release()
        # a sensor has not reported yet: nothing ≤ t may be released
        assert b is None or len(b) == 0
    assert al.push(1, t, G, A, now_ns=3) == ACCEPTED
    b = al.release()
    assert b is not None and b.watermark_ns == t
    assert b.sensor.tolist() == [0, 1, 2] and b.stamp_ns.tolist() == [t] * 3
    assert al.pending() == 0


def test_release_order_is_body_stamp_then_sensor_with_time_offsets():
    # sensor 1 runs 3 ms late on its header clock: body = header + 3 ms
    al = make(2, offsets=[0, 3 * MS])
    al.push(1, 7 * MS, G, A, 0)       # body 10 ms
    al.push(0, 10 * MS, G, A, 0)      # body 10 ms
    al.push(0, 12 * MS, G, A, 0)
    al.push(1, 9 * MS, G, A, 0)       # body 12 ms
    b = al.flush()
    assert b.sensor.tolist() == [0, 1, 0, 1]
    assert b.stamp_ns.tolist() == [10 * MS, 7 * MS, 12 * MS, 9 * MS]   # header stamps are kept


def test_late_message_is_dropped_and_counted():
    al = make(2, max_latency=20 * MS)
    for k in range(10):
        al.push(0, (100 + k * 10) * MS, G, A, k)      # sensor 1 says nothing
    b = al.release()
    # watermark is floored at newest - max_latency = 190 - 20 ms
    assert b.watermark_ns == 170 * MS and b.stamp_ns.max() == 170 * MS
    assert al.push(1, 165 * MS, G, A, 10) == LATE
    assert al.stats[1].late == 1 and al.stats[1].accepted == 0
    assert al.push(1, 175 * MS, G, A, 11) == ACCEPTED


def test_lost_messages_are_counted_from_stamp_gaps():
    al = Aligner(2, [0, 0], 50 * MS, 200 * MS, periods_ns=[10 * MS, 10 * MS])
    for k in (0, 1, 2, 5, 6, 9, 8, 10):       # 3, 4 and 7 never come; 9 arrives before 8
        al.push(0, (100 + 10 * k) * MS, G, A, k)
    assert al.stats[0].lost == 3
    # jittered stamps (±2 ms of a 10 ms period: gaps of 6-14 ms) are not losses
    for k, j in enumerate((0, 2, -2, 2, -2, 0)):
        al.push(1, (100 + 10 * k + j) * MS, G, A, k)
    assert al.stats[1].lost == 0


def test_duplicates_and_invalid_values_are_rejected():
    al = make(2)
    assert al.push(0, 5 * MS, G, A, 0) == ACCEPTED
    assert al.push(0, 5 * MS, G, A, 0) == DUPLICATE
    assert al.push(0, 9 * MS, G, A, 0) == ACCEPTED
    assert al.push(0, 5 * MS, G, A, 0) == DUPLICATE      # out of order but still buffered
    assert al.push(1, 5 * MS, (float('nan'), 0, 0), A, 0) == INVALID
    assert al.push(1, 0, G, A, 0) == INVALID
    s0, s1 = al.stats
    assert (s0.duplicate, s0.accepted, s1.invalid, s1.rejected) == (2, 2, 2, 2)


def test_backwards_jump_is_reported_not_buffered():
    al = make(1, jump=1_000 * MS)
    al.push(0, 5_000 * MS, G, A, 0)
    assert al.push(0, 3_900 * MS, G, A, 1) == JUMP
    assert al.events[-1][0] == 'jump' and al.stats[0].jumps == 1
    al.flush()
    al.reset()
    assert al.push(0, 3_900 * MS, G, A, 2) == ACCEPTED


def test_silent_sensor_is_excluded_then_taken_back():
    timeout = 200 * MS
    al = make(2, max_latency=10_000 * MS, timeout=timeout)  # huge latency: only the timeout frees it
    al.push(0, 10 * MS, G, A, now_ns=0)
    al.push(1, 10 * MS, G, A, now_ns=0)
    assert al.release().sensor.tolist() == [0, 1]
    # sensor 1 goes silent; sensor 0 keeps coming (now = arrival time on the node clock)
    for k in range(1, 30):
        al.push(0, (10 + 10 * k) * MS, G, A, now_ns=k * 10 * MS)
        b = al.release()
        if k * 10 * MS <= timeout:
            assert b is None           # still waiting for sensor 1
    assert al.stats[1].active is False and al.stats[1].exclusions == 1
    assert [e[:2] for e in al.events] == [('excluded', 1)]
    assert al.watermark() == 300 * MS   # not waiting for the excluded sensor
    # it comes back with a fresh stamp: active again, and waited for again
    assert al.push(1, 305 * MS, G, A, now_ns=300 * MS) == ACCEPTED
    assert al.stats[1].active and al.events[-1][:2] == ('returned', 1)
    al.push(0, 310 * MS, G, A, now_ns=300 * MS)
    assert al.release().watermark_ns == 305 * MS


def test_timeout_check_without_messages_flushes_everything():
    al = make(2, max_latency=10_000 * MS, timeout=100 * MS)
    al.push(0, 10 * MS, G, A, 0)
    al.push(0, 20 * MS, G, A, 0)
    b = al.release()
    assert b is None or len(b) == 0   # sensor 1 not heard of yet: wait for it
    al.check_timeouts(60 * MS)        # the node checks at least every timeout/2 ...
    assert al.active() == [True, True]
    al.check_timeouts(110 * MS)       # ... both silent for more than 100 ms: nobody to wait for
    b = al.release()
    assert b.stamp_ns.tolist() == [10 * MS, 20 * MS]


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_any_arrival_order_within_the_latency_gives_the_sorted_sequence(data):
    """Shuffle arrivals by up to max_latency: the concatenated releases equal the offline sort."""
    n = data.draw(st.integers(2, 5))
    m = data.draw(st.integers(1, 40))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    stamps = [int(x) for x in (1 + rng.integers(0, 5, size=(m, n)).cumsum(axis=0) * MS).ravel()]
    sensors = [i for _ in range(m) for i in range(n)]
    # unique (stamp, sensor) per sensor: cumulative sum of non-negative steps may repeat; drop repeats
    seen, samples = set(), []
    for s, i in zip(stamps, sensors, strict=True):
        if (s, i) not in seen:
            seen.add((s, i))
            samples.append((s, i))
    lat = 30 * MS
    # arrival time = stamp + a delay in [0, lat/2): never more than max_latency out of order
    # and each sensor's own messages arrive in order (one publisher per topic)
    arrival, prev = [], [0] * n
    for s, i in samples:
        prev[i] = max(prev[i], s + int(rng.integers(0, lat // 2)))
        arrival.append(prev[i])
    order = np.argsort(arrival, kind='stable')
    al = make(n, max_latency=lat, timeout=10**12)
    got = []
    for j in order:
        s, i = samples[j]
        assert al.push(i, s, (float(j), 0.0, 0.0), A, now_ns=arrival[j]) == ACCEPTED
        got += drain(al)
    if (b := al.flush()) is not None:
        got.append(b)
    seq = [(int(s), int(i)) for b in got for s, i in zip(b.stamp_ns, b.sensor, strict=True)]
    assert seq == sorted(samples)
    # payloads travel with their sample
    vals = [int(v) for b in got for v in b.gyro[:, 0]]
    assert [samples[v] for v in vals] == seq
    # watermarks never go back
    wm = [b.watermark_ns for b in got]
    assert wm == sorted(wm)


def test_excluded_sensor_in_step_with_the_others_is_taken_back():
    """The returning sensor's first message arrives after its epoch was released: it is late, but
    the sensor is waited for again from its next message (else it could never come back)."""
    al = make(2, max_latency=50 * MS, timeout=100 * MS)
    al.push(0, 10 * MS, G, A, 0)
    al.push(1, 10 * MS, G, A, 0)
    al.release()
    for k in range(2, 30):                  # sensor 1 silent for 280 ms
        al.push(0, k * 10 * MS, G, A, now_ns=k * 10 * MS)
        al.release()
    assert not al.stats[1].active
    # epoch 30: sensor 0 arrives first and is released at once, sensor 1 just after
    al.push(0, 300 * MS, G, A, now_ns=300 * MS)
    assert al.release().watermark_ns == 300 * MS
    assert al.push(1, 300 * MS, G, A, now_ns=300 * MS) == LATE
    assert al.stats[1].active
    al.push(0, 310 * MS, G, A, now_ns=310 * MS)
    b = al.release()
    assert b is None or len(b) == 0         # waiting for sensor 1 again
    al.push(1, 310 * MS, G, A, now_ns=310 * MS)
    assert al.release().sensor.tolist() == [0, 1]


def test_a_jump_of_the_clock_between_checks_excludes_nobody():
    """The first /clock of a sim-time run jumps the node clock from 0 to the bag's time."""
    al = make(2, timeout=100 * MS)
    al.push(0, 10 * MS, G, A, now_ns=0)
    al.push(1, 10 * MS, G, A, now_ns=0)
    al.check_timeouts(1_700_000_000 * 10**9)
    assert al.active() == [True, True] and not al.events
    al.check_timeouts(1_700_000_000 * 10**9 + 60 * MS)    # then silent for real
    assert al.active() == [True, True]
    al.check_timeouts(1_700_000_000 * 10**9 + 120 * MS)
    assert al.active() == [False, False]


@pytest.mark.parametrize('mode,hold', [('reference', False), ('reference', True), ('rate', False)])
def test_aligner_then_engine_equals_one_offline_call(mode, hold):
    """The live path without DDS: messages arrive per sensor in order, sensors interleaved with
    random delays (< max_latency); the aligner's batches fed to the engine with their watermarks
    give the numbers of one offline call on the sorted samples (the same arithmetic: 1e-12)."""
    cfg = SimulationConfig.from_dict(load_config_file(ROOT / 'config' / 'simulate_dynamic4.yaml'),
                                     duration_s=3.0)
    sim = simulate_array(cfg)
    cal = calibration_from_simulation(sim)
    params = FusionParams.from_dict({'output_mode': mode, 'output_rate_hz': 150.0})
    offline = FusionEngine(cal, params)
    s, st, g, a, _ = merge_samples(offline, sim.sensors)
    off = offline.process(s, st, g, a)

    live = FusionEngine(cal, params)
    al = Aligner(cal.n, [int(x) for x in live.offsets_ns], 30 * MS, 10**15, 10**12)
    rng = np.random.default_rng(7)
    # arrival = stamp + a random transport delay, kept in order per sensor
    arrival = st + rng.integers(0, 10 * MS, st.size)
    for i in range(cal.n):
        sel = np.flatnonzero(s == i)
        arrival[sel] = np.maximum.accumulate(arrival[sel[np.argsort(st[sel], kind='stable')]])
    out, calls = [], 0
    for j in np.argsort(arrival, kind='stable'):
        assert al.push(int(s[j]), int(st[j]), g[j], a[j], int(arrival[j])) == ACCEPTED
        if hold:      # the node's policy: release when the next reference sample can be emitted
            t = al.first_pending(params.reference_sensor)
            b = al.release(-1 if t is None else t, max_pending=64)
        else:
            b = al.release()
        if b is not None:
            calls += 1
            out.append(live.process(b.sensor, b.stamp_ns, b.gyro, b.accel, watermark_ns=b.watermark_ns))
    if (b := al.flush()) is not None:
        out.append(live.process(b.sensor, b.stamp_ns, b.gyro, b.accel, watermark_ns=b.watermark_ns))
    got = EstimateBatch.concat(out)
    assert np.array_equal(got.stamp_ns, off.stamp_ns)
    np.testing.assert_allclose(got.omega, off.omega, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.omega_cov, off.omega_cov, rtol=1e-12, atol=1e-24)
    np.testing.assert_allclose(got.biases, off.biases, rtol=0, atol=1e-12)
    if hold:    # about one engine call per reference sample, not one per sample
        assert calls <= 1.1 * len(sim.sensors[0])
