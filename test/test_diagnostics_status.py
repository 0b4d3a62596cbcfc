"""fusion_node's /diagnostics statuses built from plain records, without rclpy or DDS."""

from __future__ import annotations

import numpy as np

from virtual_gyro.core.align import SensorStats
from virtual_gyro.core.engine_health import EngineHealth, FilterHealth, SensorHealth
from virtual_gyro.nodes.diagnostics import (
    ERROR,
    OK,
    STALE,
    WARN,
    Counters,
    NodeState,
    build_statuses,
    key_values,
)

NAME = '/fusion_node'


def node_state(n: int = 3, **kw) -> NodeState:
    base = dict(node_name=NAME, names=[f'imu{i}' for i in range(n)],
                topics=[f'/imu{i}/data' for i in range(n)], frame_id='base_link', outputs=0, pending=0,
                resets=0, unpublishable=0, processing_ns=[],
                executor='events', common_mode_bias=None)
    return NodeState(**{**base, **kw})


def seen(accepted: int = 100, **kw) -> SensorStats:
    return SensorStats(received=accepted, accepted=accepted, seen=True, **kw)


def sensor_health(i: int, **kw) -> SensorHealth:
    base = dict(name=f'imu{i}', topic=f'/imu{i}/data', samples_used=0, dropped=0, last_stamp_ns=-1, nis=1.0,
                nonfinite=0, bad_stamps=0, out_of_order=0, duplicates=0, restarts=0, fault='ok',
                fault_reason='', excluded_since_ns=-1, exclusions=0, rejected_samples=0, saturated_samples=0)
    return SensorHealth(**{**base, **kw})


def health(n: int, sensors: dict[int, dict] | None = None, **filter_kw) -> EngineHealth:
    """A healthy engine of n sensors; ``sensors`` {i: fields} and ``filter_kw`` change some fields."""
    base = dict(p_trace=0.0, omega_stddev=[0.0] * 3, common_mode_bias_stddev=0.0, steady_state=False,
                period_epochs=0, exact_epochs=0, fast_epochs=0, model_mode='reduced', weights_from='white',
                fault_detection=True, fault_isolation=True, unisolated_fault='', unisolated_alarms=0,
                excluded_sensors=[], suspect_sensors=[], resets=0, warnings=[], fault_events=[])
    per = sensors or {}
    return EngineHealth([sensor_health(i, **per.get(i, {})) for i in range(n)],
                        FilterHealth(**{**base, **filter_kw}))


def values(status) -> dict[str, str]:
    return dict(status.values)


def test_first_report_has_no_rates_and_names_every_status():
    stats = [seen(), seen(), seen()]
    rep = build_statuses(node_state(outputs=50), stats, health(3), 5_000_000_000, Counters.start(3))
    assert [s.name for s in rep.statuses] == [f'{NAME}: {k}' for k in ('imu0', 'imu1', 'imu2', 'filter')]
    assert [s.hardware_id for s in rep.statuses] == ['/imu0/data', '/imu1/data', '/imu2/data', 'base_link']
    assert all(s.level == OK for s in rep.statuses)
    assert rep.statuses[-1].message == 'OK: 3/3 sensors'
    assert values(rep.statuses[0])['rate_hz'] == '0.00'           # dt = 0 on the first report
    assert values(rep.statuses[-1])['output_rate_hz'] == '0.00'
    assert rep.counters == Counters(5_000_000_000, (100,) * 3, (0,) * 3, (0,) * 3, 50)


def test_rates_and_window_counts_are_differences_over_dt():
    stats = [seen(300), seen(200, late=2, duplicate=1), seen(250, lost=7)]
    prev = Counters(1_000_000_000, (100, 100, 100), (0, 0, 0), (0, 0, 2), 40)
    rep = build_statuses(node_state(outputs=240), stats, health(3), 3_000_000_000, prev)     # dt = 2 s
    s0, s1, s2, f = rep.statuses
    assert values(s0)['rate_hz'] == '100.00' and s0.level == OK
    assert s1.level == WARN
    assert s1.message == 'rejected samples in the last 2.0 s: 3 (in all 2 late, 1 duplicate, 0 invalid)'
    assert s2.level == WARN
    assert s2.message == 'lost before the node in the last 2.0 s: 5 messages (gaps in the stamps; 7 in all)'
    assert values(f)['output_rate_hz'] == '100.00' and values(f)['lost_messages'] == '7'
    # the next report compares with these counters: nothing new, all OK
    again = build_statuses(node_state(outputs=240), stats, health(3), 4_000_000_000, rep.counters)
    assert [s.level for s in again.statuses] == [OK] * 4


def test_clock_going_back_gives_no_rate():
    prev = Counters(9_000_000_000, (0,), (0,), (0,), 0)
    rep = build_statuses(node_state(1, outputs=10), [seen(10)], health(1), 1_000_000_000, prev)
    assert values(rep.statuses[0])['rate_hz'] == '0.00'


def test_stale_unseen_and_the_filter_verdicts():
    stats = [SensorStats(active=False, seen=True, last_arrival_ns=1_250_000_000),
             SensorStats(),                       # nothing yet
             seen(), seen()]
    engine = health(4, {2: {'fault': 'excluded', 'fault_reason': 'drift', 'nis': 12.5},
                        3: {'fault': 'suspect'}}, excluded_sensors=['imu2'], p_trace=0.25)
    rep = build_statuses(node_state(4), stats, engine, 2_000_000_000, Counters.start(4))
    s0, s1, s2, s3, f = rep.statuses
    assert (s0.level, s0.message) == (STALE, 'stale: excluded, no message for 0.75 s')
    assert values(s0)['active'] == 'False' and 'filter_name' not in values(s0)
    assert (s1.level, s1.message) == (WARN, 'no message yet')
    assert (s2.level, s2.message) == (ERROR, 'excluded by the filter: drift')
    assert values(s2)['filter_nis'] == '12.5'
    assert (s3.level, s3.message) == (WARN, 'suspect: inconsistent with the others')
    assert (f.level, f.message) == (WARN, 'fault: imu2 excluded by the filter')
    assert values(f)['active_sensors'] == '3' and values(f)['p_trace'] == '0.25'


def test_a_calibration_misfit_is_a_warn_naming_the_term():
    """core/consistency.py: a sustained misfit turns the sensor WARN with the likely term, the
    filter WARN with the one line said; a noise smaller than calibrated stays OK (health only)."""
    line = 'calibration does not fit sensor imu1: drift larger than calibrated: ...'
    engine = health(3, {1: {'consistency': 'drift', 'consistency_nis': 1.3},
                        2: {'consistency': 'low'}}, consistency_warnings=[line])
    rep = build_statuses(node_state(3), [seen(), seen(), seen()], engine, 1, Counters.start(3))
    s0, s1, s2, f = rep.statuses
    assert s0.level == 0 and s2.level == 0, (s0.message, s2.message)
    assert s1.level == WARN
    assert s1.message.startswith('calibration does not fit: drift larger than calibrated'), s1.message
    assert values(s1)['filter_consistency'] == 'drift' and values(s2)['filter_consistency'] == 'low'
    assert (f.level, f.message) == (WARN, line)


def test_filter_levels_in_order():
    def filt(stats, engine=None, **kw):
        rep = build_statuses(node_state(len(stats), **kw), stats, engine or health(len(stats)), 1,
                             Counters.start(len(stats)))
        return rep.statuses[-1]
    off = SensorStats(active=False)
    assert (filt([off, off]).level, filt([off, off]).message) == (STALE, 'no active sensor')
    assert filt([seen(), off]).message == 'only 1 active sensor'
    f = filt([seen(), seen()], health(2, unisolated_fault='chi2'))
    assert (f.level, f.message) == (WARN, 'a fault is detected but cannot be isolated')
    f = filt([seen(), seen()], unpublishable=4)
    assert (f.level, f.message) == (WARN, '4 unpublishable estimates dropped')
    assert values(f)['unpublishable_dropped'] == '4'


def test_node_values_of_the_filter_status():
    state = node_state(2, outputs=7, pending=3, resets=1, processing_ns=[1_000_000] * 99 + [5_000_000],
                       executor='single_threaded (input overrun)',
                       common_mode_bias=np.array([1e-3, -2e-4, 0.0]))
    f = build_statuses(state, [seen(), seen()], health(2, resets=1), 1, Counters.start(2)).statuses[-1]
    kv = values(f)
    assert kv['outputs'] == '7' and kv['pending_samples'] == '3' and kv['resets'] == '1'
    assert kv['executor'] == 'single_threaded (input overrun)'
    assert kv['common_mode_bias'] == '[0.001, -0.0002, 0]'
    assert kv['processing_p99_ms'] == f'{np.percentile([1e6] * 99 + [5e6], 99) * 1e-6:.3f}'
    plain = build_statuses(node_state(2), [seen(), seen()], health(2), 1, Counters.start(2)).statuses[-1]
    assert values(plain)['common_mode_bias'] == 'none'


def test_key_values_formats():
    kv = key_values({'f': 0.1234567891, 'i': 3, 'b': True, 'v': [1.0, 2.5, 3.0], 'a': np.array([1e-9, 2.0]),
                     'names': ['a b', 'c'], 's': 'x'})
    assert kv == [('f', '0.123457'), ('i', '3'), ('b', 'True'), ('v', '[1, 2.5, 3]'), ('a', '[1e-09, 2]'),
                  ('names', 'a b; c'), ('s', 'x')]
