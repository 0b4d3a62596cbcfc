"""The live pipeline (virtual_gyro.core.live_pipeline): the reorder buffer, the committed pass and the
publish-ahead step, fed in arrival order; pure, no DDS.

Tolerances: the publish-ahead step runs the filter's own arithmetic (the same H, R, transition and
update functions), so where it sees the same samples as the committed pass its estimates agree to
rounding (1e-12 rad/s is ~1e4 ulp of the rates here); where the samples differ, one sample more or
less moves the estimate by ~1e-6 rad/s, and a 1 rad/s spike let through by ~2e-3 rad/s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.faults import inject_fault
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.live_pipeline import LivePipeline, LiveSettings, fuse_receive_order
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.offline import merge_samples
from virtual_gyro.core.series import ImuSeries
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.tools.simulate import load_config_file

ROOT = Path(__file__).resolve().parents[1]
MS = 1_000_000
#: no stale-sensor exclusion on these arrival clocks
NO_TIMEOUT = LiveSettings(max_latency_s=0.05, sensor_timeout_s=1e6)


@pytest.fixture(scope='module')
def dyn():
    """3 s of the dynamic 4-gyro array (100 and 125 Hz, asynchronous, jittered) and its calibration."""
    cfg = SimulationConfig.from_dict(load_config_file(ROOT / 'config' / 'simulate_dynamic4.yaml'),
                                     duration_s=3.0)
    sim = simulate_array(cfg)
    return sim, calibration_from_simulation(sim)




def offline(cal, params, series) -> tuple[FusionEngine, EstimateBatch]:
    eng = FusionEngine(cal, params)
    s, st, g, a, _ = merge_samples(eng, series)
    return eng, eng.process(s, st, g, a)


def run(cal, params, series, arrival_of, settings=NO_TIMEOUT, max_pending=None, memo=True, threaded=False):
    """The pipeline fed in the order of ``arrival_of(sensor, body)`` (arrival ns; ties by sensor);
    returns the pipeline, the published estimates and, per estimate, how many messages had arrived.
    ``memo`` False: the publish-ahead replay computes every covariance step (core/replay_memo.py).
    ``threaded``: the committed pass in its thread, never lent a turn (it runs only when the caller
    takes up its checkpoint: the longest lag behind the replays)."""
    pipe = LivePipeline(FusionEngine(cal, params), settings, threaded=threaded)
    if max_pending is not None:
        pipe.max_pending = max_pending
    if not memo:
        pipe._committer.memo = None
    s, st, g, a, body = merge_samples(pipe.engine, series)
    arr = arrival_of(s, body)
    order = np.lexsort((s, arr))
    outs, arrived = [], []
    for k, j in enumerate(order.tolist()):
        for o in (pipe.push(int(s[j]), int(st[j]), g[j], a[j], int(arr[j])), pipe.settle()):
            if o is not None:
                outs.append(o)
                arrived += [k + 1] * len(o)
    if (o := pipe.flush()) is not None:
        outs.append(o)
        arrived += [len(order)] * len(o)
    pipe.close()
    return pipe, EstimateBatch.concat(outs), (s, st, g, a, body, arr, order, np.array(arrived))


def assert_same(got: EstimateBatch, want: EstimateBatch, where: str) -> None:
    assert np.array_equal(got.stamp_ns, want.stamp_ns), f'{where}: output times differ'
    np.testing.assert_allclose(got.omega, want.omega, rtol=0, atol=1e-12, err_msg=where)
    np.testing.assert_allclose(got.omega_cov, want.omega_cov, rtol=1e-10, atol=1e-24, err_msg=where)
    np.testing.assert_allclose(got.biases, want.biases, rtol=0, atol=1e-12, err_msg=where)
    np.testing.assert_allclose(got.accel, want.accel, rtol=0, atol=1e-12, err_msg=where)


def assert_near_fast_path(got: EstimateBatch, want: EstimateBatch) -> None:
    """The same output times and the committed estimates to the fast path's accuracy (see
    test_ahead_from_fast_path_checkpoints_equals_the_committed_estimate)."""
    assert np.array_equal(got.stamp_ns, want.stamp_ns)
    np.testing.assert_allclose(got.omega, want.omega, rtol=0, atol=1e-10)
    np.testing.assert_allclose(got.omega_cov, want.omega_cov, rtol=1e-7, atol=0)    # (< fast_path_tol)
    np.testing.assert_allclose(got.biases, want.biases, rtol=0, atol=1e-9)


def in_order(ref: int, ref_first: bool = False):
    """Arrival in body-stamp order, the reference sensor last among equal stamps (``ref_first``: first,
    the 16 x 400 Hz bench's order: its output is published before its siblings arrive)."""
    def arrival_of(s, body):
        tie = np.where(s == ref, 0, s + 1) if ref_first else np.where(s == ref, 63, s)
        return (body - body.min()) * 64 + tie
    return arrival_of


@pytest.mark.parametrize('mode', ['reference', 'rate'])
def test_ahead_over_in_order_input_equals_the_committed_estimate(dyn, mode):
    """Every output published ahead of the committed pass, from its checkpoint, equals the
    committed (offline, stamp-order) estimate at the same time: the same filter on the same samples."""
    sim, cal = dyn
    params = FusionParams.from_dict({'output_mode': mode, 'output_rate_hz': 150.0})
    _, off = offline(cal, params, sim.sensors)
    pipe, got, _ = run(cal, params, sim.sensors, in_order(0))
    assert pipe.published_ahead >= 0.95 * len(off), (pipe.published_ahead, len(off))
    assert_same(got, off, mode)


def test_defaults_equal_the_committed(dyn):
    """With the defaults (adaptive bandwidth, estimated stamp jitter) the replay forks the level and
    jitter estimators at its checkpoint and runs them on its own samples (core/replay_tracks.py):
    every output published ahead, inputs in stamp order, equals the committed estimate to rounding,
    across the bandwidth switches too (with the level frozen at the checkpoint they differed by up
    to 8e-4 rad/s there)."""
    sim, cal = dyn
    params = FusionParams()
    eng, off = offline(cal, params, sim.sensors)
    assert eng.adapter.state.changes >= 2, 'no bandwidth switch: the test shows nothing'
    for ref in (0, 3):
        pipe, got, _ = run(cal, params, sim.sensors, in_order(ref))
        assert pipe.published_ahead > 0.9 * len(got)
        assert_same(got, off, f'reference last {ref}')


STRONG = {'random_walk_deg_per_h_per_sqrt_h': 3000.0, 'bias_instability': 0.0, 'rate_ramp': 0.0}
FAST_PATH_ARRAYS = {   # strong drift: P converges in seconds and the fast path takes over
    'synchronous pair': {'duration_s': 20.0, 'sensor_count': 3, 'profile': 'dynamic', 'sensors': [
        {'rate_hz': 100.0, 'gyro': STRONG},
        {'rate_hz': 100.0, 'gyro': STRONG, 'rotation': [0.5, 0.5, 0.5, 0.5]},
        {'rate_hz': 200.0, 'phase_s': 0.0025, 'gyro': STRONG}]},
    'mixed rates': {'duration_s': 20.0, 'sensor_count': 3, 'profile': 'dynamic', 'sensors': [
        {'rate_hz': 100.0, 'gyro': STRONG},
        {'rate_hz': 200.0, 'phase_s': 0.0025, 'gyro': STRONG, 'rotation': [0.5, 0.5, 0.5, 0.5]},
        {'rate_hz': 50.0, 'phase_s': 0.004, 'gyro': STRONG}]},
}


@pytest.mark.parametrize('array', list(FAST_PATH_ARRAYS))
def test_ahead_from_fast_path_checkpoints_equals_the_committed_estimate(array):
    """Arrays whose committed pass runs on the frozen periodic gains: the publish-ahead step from
    those checkpoints (on the same gains where the epochs follow their pattern, else the exact
    update; the pair's samples in one stacked update) gives the committed estimates, to the fast
    path's own accuracy: its gains are those of a P within fast_path_tol = 1e-5 (relative) of the
    fixed point, so an exact replay over the epochs since the checkpoint departs from them by
    ~1e-12 rad/s on ν and ~1e-9 relative on P (measured), ~1e-10 on the biases (core/filter.py);
    the fast path is tested against the exact filter to 1e-9 (test_filter.py)."""
    sim = simulate_array(SimulationConfig.from_dict(FAST_PATH_ARRAYS[array]), seed=2)
    cal = calibration_from_simulation(sim)
    params = FusionParams()
    eng, off = offline(cal, params, sim.sensors)
    assert eng.fast_epochs > 0.25 * (eng.fast_epochs + eng.exact_epochs), 'the fast path is in use'
    pipe, got, _ = run(cal, params, sim.sensors, in_order(0))
    assert pipe.engine.fast_epochs == eng.fast_epochs
    assert pipe.published_ahead >= 0.95 * len(off)
    assert_near_fast_path(got, off)
    _, plain, _ = run(cal, params, sim.sensors, in_order(0), memo=False)
    assert_same(got, plain, f'{array}: memoized against computed steps')


def test_take_ups_of_fast_path_checkpoints_keep_the_replays_epochs():
    """Four gyros stamped alike, as one board's drivers publish them: once the committed pass runs
    on its frozen periodic gains (after ~3 s with this drift), the replays run on the same gains,
    so at a take-up the replay's epoch there is the same phase with P the same bits and x within
    fast_path_tol·σ of the checkpoint's (the committed pass's affine scan rounds otherwise), and
    its epochs are kept. Before, each take-up on the fast path replayed the 0.4-s lag again (21 of
    63 kept: a burst of 160 epochs at once, p99 latency 5 ms in the 16 x 400 Hz node). The outputs
    equal the committed estimates as in the test above."""
    sensors = [{'rate_hz': 400.0, 'gyro': STRONG} for _ in range(4)]
    sim = simulate_array(SimulationConfig.from_dict(
        {'duration_s': 10.0, 'sensor_count': 4, 'profile': 'dynamic', 'sensors': sensors}), seed=2)
    cal = calibration_from_simulation(sim)
    params = FusionParams()
    eng, off = offline(cal, params, sim.sensors)
    assert eng.fast_epochs > 0.5 * (eng.fast_epochs + eng.exact_epochs), 'the fast path is in use'
    pipe, got, _ = run(cal, params, sim.sensors, in_order(0))
    assert pipe.rebased >= 0.9 * (pipe.taken_up - 1), (pipe.rebased, pipe.taken_up)
    assert pipe.published_ahead >= 0.95 * len(off)
    assert_near_fast_path(got, off)


@pytest.mark.parametrize('threaded', [False, True])
def test_committed_pass_takes_the_replays_steps_before_the_fast_path(threaded):
    """Sensors sharing stamps (the 16 x 400 Hz bench's case), on the exact path: each epoch's full
    update is computed once, by the replay that publishes the next output ahead, and the committed
    pass looks its covariance side up (the same key: core/replay_memo.step_key) instead of computing it
    again; the numbers are those of the computed steps. Also where the committed pass lags the
    replays by a batch and the checkpoint lag (in its thread, run only when its checkpoint is taken
    up: 2 x (40 + 64) steps to keep; a memo of 128 steps missed most of them)."""
    cfg = SimulationConfig.from_dict({'duration_s': 2.0, 'sensor_count': 4, 'profile': 'static',
                                      'sensors': [{'rate_hz': 200.0}] * 4})
    sim = simulate_array(cfg, seed=3)
    cal = calibration_from_simulation(sim)
    params = FusionParams.from_dict({'output_mode': 'rate', 'output_rate_hz': 200.0})
    pipe, got, _ = run(cal, params, sim.sensors, in_order(0), threaded=threaded)
    eng, memo = pipe.engine, pipe._committer.memo
    assert eng.fast_epochs == 0 and eng.exact_epochs > 300, (eng.fast_epochs, eng.exact_epochs)
    # the replay misses each epoch's one-sample and full steps once; the committed pass hits the full one
    assert memo.hits >= 0.9 * eng.exact_epochs, (memo.hits, memo.misses, eng.exact_epochs)
    _, plain, _ = run(cal, params, sim.sensors, in_order(0), memo=False)
    assert_same(got, plain, 'memoized against computed steps')


@pytest.mark.parametrize('dropped', [False, True])
def test_the_reference_samples_epoch_alone_is_not_memoized_until_it_is_kept(dropped):
    """Sensors sharing stamps, the reference's sample first: its epoch alone is published, then cut
    when its siblings come, so its covariance step is not copied into the memo (LaterPut): one step
    per epoch is kept there, not two. Where every sibling at that stamp is lost (``dropped``: every
    10th), the epoch stays; the next replay step puts its step into the memo then, and the memo's
    chain of tokens goes on (without it, every later step would miss: the committed pass would
    compute them all again). The numbers are those of the computed steps either way."""
    cfg = SimulationConfig.from_dict({'duration_s': 2.0, 'sensor_count': 4, 'profile': 'static',
                                      'sensors': [{'rate_hz': 200.0}] * 4})
    sim = simulate_array(cfg, seed=4)
    cal = calibration_from_simulation(sim)
    series = sim.sensors
    if dropped:
        keep = np.arange(len(series[1])) % 10 != 5
        series = [series[0]] + [ImuSeries(topic=s.topic, frame_id=s.frame_id, stamp_ns=s.stamp_ns[keep],
                                          gyro=s.gyro[keep], accel=s.accel[keep]) for s in series[1:]]
    params = FusionParams()
    pipe, got, _ = run(cal, params, series, in_order(0, ref_first=True))
    eng, memo = pipe.engine, pipe._committer.memo
    assert eng.fast_epochs == 0 and pipe.published_ahead >= 0.95 * len(got), (eng.fast_epochs, len(got))
    kept = len(memo.steps)
    if not dropped:        # (a lost stamp costs a few more: the next reference epoch is not provisional)
        assert kept <= 1.15 * eng.exact_epochs, (kept, eng.exact_epochs)
    assert memo.hits >= 0.85 * eng.exact_epochs, (memo.hits, memo.misses, eng.exact_epochs)
    _, plain, _ = run(cal, params, series, in_order(0, ref_first=True), memo=False)
    assert_same(got, plain, 'memoized against computed steps')


def test_a_late_slow_sensor_sample_is_counted_and_enters_later_outputs(dyn):
    """imu2 arrives 25 ms after its stamps (< max_latency_s), the others within 1 ms: outputs go out
    without waiting for it; its samples are not dropped but counted (samples_used) by the committed
    pass, whose end state is the offline one; each published value is the filter's estimate from the
    samples that had arrived when it was published (checked against the offline filter on them)."""
    sim, cal = dyn
    params = FusionParams()
    eng_off, _ = offline(cal, params, sim.sensors)
    rng = np.random.default_rng(5)

    def arrival_of(s, body):
        return body + np.where(s == 2, 25 * MS, rng.integers(0, MS, s.size))
    pipe, got, (s, st, g, a, body, arr, order, arrived) = run(cal, params, sim.sensors, arrival_of)
    eng = pipe.engine
    assert [x.late for x in pipe.aligner.stats] == [0, 0, 0, 0]
    np.testing.assert_array_equal(eng.samples_used, [len(x) for x in sim.sensors])
    np.testing.assert_array_equal(eng.samples_used, eng_off.samples_used)
    np.testing.assert_allclose(eng.x, eng_off.x, rtol=0, atol=1e-12)
    assert pipe.published_ahead >= 0.95 * len(got)
    assert np.all(np.diff(got.stamp_ns) > 0) and np.isfinite(got.omega).all()
    # the published value at t: the filter over the samples arrived by then with stamps <= t
    for k in np.linspace(10, len(got) - 1, 8).astype(int):
        t = got.stamp_ns[k]
        seen = np.sort(order[:arrived[k]])             # merge order is (body, sensor) order
        seen = seen[body[seen] <= t]
        missing = int(np.sum((s == 2) & (body <= t)) - np.sum(s[seen] == 2))
        assert missing > 0, 'imu2 samples stamped before t were still on their way'
        e = FusionEngine(cal, params)
        ref = e.process(s[seen], st[seen], g[seen], a[seen])
        j = int(np.flatnonzero(ref.stamp_ns == t)[0])
        np.testing.assert_allclose(got.omega[k], ref.omega[j], rtol=0, atol=1e-12, err_msg=f'output {k}')
        np.testing.assert_allclose(got.omega_cov[k], ref.omega_cov[j], rtol=1e-10, atol=0)


@pytest.mark.parametrize('mode', ['reference', 'rate'])
def test_results_do_not_depend_on_how_arrivals_are_batched(dyn, mode):
    """The same arrivals pushed one by one, fed in uneven chunks, committed at every move of the
    watermark (instead of every 50 ms), or committed in a background thread publish the same
    estimates."""
    sim, cal = dyn
    params = FusionParams.from_dict({'output_mode': mode, 'output_rate_hz': 150.0})
    rng = np.random.default_rng(2)

    def arrival_of(s, body):
        return body + np.where(s == 3, 18 * MS, 0) + rng.integers(0, 3 * MS, s.size)
    pipe, one_by_one, (s, st, g, a, body, arr, order, _) = run(cal, params, sim.sensors, arrival_of)
    chunked = LivePipeline(FusionEngine(cal, params), NO_TIMEOUT)
    cuts = np.unique(np.r_[0, np.sort(rng.integers(0, order.size, 40)), order.size])
    parts = [chunked.feed(s[order[i:j]], st[order[i:j]], g[order[i:j]], a[order[i:j]], arr[order[i:j]])
             for i, j in zip(cuts[:-1], cuts[1:], strict=True)]
    if (f := chunked.flush()) is not None:
        parts.append(f)
    chunks = EstimateBatch.concat(parts)
    assert np.array_equal(chunks.stamp_ns, one_by_one.stamp_ns)
    assert np.array_equal(chunks.omega, one_by_one.omega) and np.array_equal(chunks.biases, one_by_one.biases)
    _, eager, _ = run(cal, params, sim.sensors, lambda s_, b_: arr, max_pending=0)
    assert_same(eager, one_by_one, 'committed at every watermark move')
    # the committed pass in a background thread (the node's): the checkpoints in use follow the
    # order of events, not the thread's progress, so the numbers are the same bit for bit
    threaded = LivePipeline(FusionEngine(cal, params), NO_TIMEOUT, threaded=True)
    got = threaded.feed(s[order], st[order], g[order], a[order], arr[order])
    if (f := threaded.flush()) is not None:
        got = EstimateBatch.concat([got, f])
    threaded.close()
    for f_ in ('stamp_ns', 'omega', 'omega_cov', 'biases', 'accel'):
        assert np.array_equal(getattr(got, f_), getattr(one_by_one, f_)), f'threaded: {f_} differs'
    # and fuse_receive_order (fuse_bag --order receive) is the same pipeline in log-time order
    series = [x.slice(slice(None)) for x in sim.sensors]
    for i, x in enumerate(series):
        x.recv_ns = arr[np.flatnonzero(s == i)[np.argsort(st[s == i], kind='stable')]]
    rec = fuse_receive_order(FusionEngine(cal, params), series, NO_TIMEOUT)
    assert np.array_equal(rec.stamp_ns, one_by_one.stamp_ns) and np.array_equal(rec.omega, one_by_one.omega)


def test_a_wild_sample_never_reaches_a_published_output(dyn):
    """A 1 rad/s spike on imu1, pending when the next outputs go out ahead of the committed pass: the
    χ² gate keeps it out of them and the fault detector rejects it in the committed pass, so every
    output is the one of the input without that sample (to rounding; let through, the spike moves
    the outputs after it by up to ~2e-3 rad/s)."""
    sim, cal = dyn
    params = FusionParams()
    without = [x.slice(slice(None)) for x in sim.sensors]
    without[1] = without[1].slice(np.r_[0:150, 151:len(without[1])])
    clean = run(cal, params, without, in_order(0))[1]
    wild = [x.slice(slice(None)) for x in sim.sensors]
    wild[1].gyro = wild[1].gyro.copy()
    wild[1].gyro[150, 0] += 1.0
    pipe, got, _ = run(cal, params, wild, in_order(0))
    assert pipe.engine.faults.rejected[1] == 1
    assert np.array_equal(got.stamp_ns, clean.stamp_ns)
    np.testing.assert_allclose(got.omega, clean.omega, rtol=0, atol=1e-9)


def test_saturated_and_excluded_sensor_stay_out_ahead_as_in_the_committed_pass(dyn):
    """imu3 saturates (x held at +gyro_range) from 1 s on: its readings are skipped ahead as the
    detector rejects them, then the sensor is excluded; the published estimates are the
    committed ones throughout, none non-finite. (A readmission is decided in the committed pass:
    ahead of it the sensor counts as excluded until then.)"""
    sim, cal = dyn
    params = FusionParams.from_dict({'gyro_range_rad_s': 2.0})
    bad = [x.slice(slice(None)) for x in sim.sensors]
    bad[3].gyro = inject_fault(bad[3].gyro, bad[3].stamp_ns, 'saturation', 1.0, 9.0, 1e-3, gyro_range=2.0)
    eng, off = offline(cal, params, bad)
    assert eng.faults.exclusions[3] >= 1
    pipe, got, _ = run(cal, params, bad, in_order(0))
    assert pipe.engine.faults.exclusions[3] == eng.faults.exclusions[3]
    assert_same(got, off, 'saturated imu3')
    assert np.isfinite(got.omega).all() and np.isfinite(got.omega_cov).all()


def test_invalid_and_jumping_input_publishes_nothing_non_finite(dyn):
    """NaN readings and zero stamps are dropped by the reorder buffer; a backwards jump of the stamps
    flushes, resets the filter (reported through on_reset) and starts a new timeline."""
    sim, cal = dyn
    resets = []
    pipe = LivePipeline(FusionEngine(cal, FusionParams()), NO_TIMEOUT,
                        on_reset=lambda i, t: resets.append((i, t)))
    s, st, g, a, body = merge_samples(pipe.engine, sim.sensors)
    g = g.copy()
    g[100:110] = np.nan
    st = st.copy()
    st[200] = 0
    half = s.size // 2
    out1 = pipe.feed(s[:half], st[:half], g[:half], a[:half], body[:half])
    back = int(20e9)
    out2 = pipe.feed(s[half:], st[half:] - back, g[half:], a[half:], body[half:])
    assert len(resets) == 1 and resets[0][0] == int(s[half]) and 'jumped back' in resets[0][1]
    assert sum(x.invalid for x in pipe.aligner.stats) == 11
    for o in (out1, out2):
        assert len(o) and np.isfinite(o.omega).all() and np.isfinite(o.omega_cov).all()
        assert np.all(np.diff(o.stamp_ns) > 0)
    assert out2.stamp_ns[0] < out1.stamp_ns[-1] - back // 2


def test_ahead_in_motion_with_a_residual_gain_term_equals_the_committed():
    """A calibration with ``gain_residual`` (core/gain_residual.py): in motion the committed pass adds
    the residual gain error, which depends on ν̂, to R; the replay adds it too (and memoizes no such
    step), so what is published ahead, inputs in stamp order, is the committed estimate to rounding."""
    from test_gain_residual import _off_gains, _sim
    sim = _sim()
    sensors = [s.slice(s.stamp_ns < s.stamp_ns[0] + int(4e9)) for s in sim.sensors]
    cal = _off_gains(sim, kappa=True)
    params = FusionParams()
    eng, off = offline(cal, params, sensors)
    assert eng.gain_residual is not None
    pipe, got, _ = run(cal, params, sensors, in_order(0))
    assert pipe.published_ahead > 0.9 * len(got)
    assert_same(got, off, 'in motion, residual gain term')


def test_committed_thread_runs_only_in_the_turns_lent_to_it(dyn):
    """The committed pass's thread runs only while the caller lends it the turn (it then never
    contends with the caller for the GIL): not at all between the lends, a slice per ``lend`` (given
    back at a pause point), and until the job is done when the caller needs its result."""
    import time

    from virtual_gyro.core.align import Batch
    from virtual_gyro.core.live_commit import Committer
    sim, cal = dyn
    eng = FusionEngine(cal, FusionParams())
    s, st, g, a, _ = merge_samples(eng, sim.sensors)
    half = s.size // 2
    batches = [Batch(s[k], st[k], g[k], a[k], int(st[k][-1])) for k in (slice(0, half), slice(half, None))]
    com = Committer(eng, threaded=True)
    try:
        seq = com.submit(batches[0])
        time.sleep(0.3)                       # (the batch takes ~50 ms when the worker runs)
        assert seq not in com._done and eng.t_last is None, 'the worker ran without the turn'
        t0 = time.perf_counter()
        com.lend(1e-3)
        took = time.perf_counter() - t0
        assert seq not in com._done and com.pending, f'one slice of 1 ms finished the batch ({took:.3f} s)'
        res = com.result(seq)                 # the turn until it is done
        assert res.estimates is not None and len(res.estimates) > 0 and not com.pending
        com.result(com.submit(batches[1]))
    finally:
        com.close()
    assert eng.t_last == int(eng.body_stamp(s[-1:], st[-1:])[0])


def test_a_sample_that_defines_no_output_is_replayed_on_arrival(dyn):
    """Asynchronous sensors: a non-reference sample is replayed when it arrives (no other sensor's
    sample is due at its stamp), so the reference sample's step has only its own epoch left; with
    shared stamps (a synchronous pair) the epoch waits for its last sample. The outputs stay those of
    the committed pass (the tests above)."""
    sim, cal = dyn
    pipe = LivePipeline(FusionEngine(cal, FusionParams()), NO_TIMEOUT)
    s, st, g, a, body = merge_samples(pipe.engine, sim.sensors)
    order = np.lexsort((s, in_order(0)(s, body)))
    closed = replayed = 0
    for j in order.tolist():
        pipe.push(int(s[j]), int(st[j]), g[j], a[j], int(body[j]))
        pipe.settle()
        rep = pipe._replay
        if rep is None or s[j] == 0:
            continue
        if not pipe.aligner.sibling_expected(int(s[j]), int(body[j])):
            closed += 1
            replayed += rep.end_ns >= int(body[j])
    assert closed > 0.5 * (s != 0).sum(), closed
    assert replayed >= 0.95 * closed, (replayed, closed)
    al = pipe.aligner          # a sensor with a sample due at the same stamp: not closed
    last = al.newest(1)
    assert al.sibling_expected(0, last + al.periods_ns[1])


@pytest.mark.parametrize('case', ['healthy', 'saturated imu3'])
def test_taking_up_a_checkpoint_keeps_the_replays_epochs_bit_for_bit(dyn, monkeypatch, case):
    """A newer checkpoint of the committed pass is taken up with the replay's own epochs after it
    (``AheadReplay.rebase``) where its epoch there holds the checkpoint's state: at almost every
    take-up on healthy input, not at every one where the detector excludes a sensor. The outputs
    are the same bits as with a replay run again from every checkpoint, the accelerometer mean to
    rounding (imu2 arrives 8 ms late, so the replays hold epochs past each checkpoint)."""
    from virtual_gyro.core.ahead import AheadReplay
    sim, cal = dyn
    params = FusionParams.from_dict({'gyro_range_rad_s': 2.0})
    data = [x.slice(slice(None)) for x in sim.sensors]
    if case != 'healthy':
        data[3].gyro = inject_fault(data[3].gyro, data[3].stamp_ns, 'saturation', 1.0, 9.0, 1e-3,
                                    gyro_range=2.0)

    def late2(s, body):
        return body + np.where(s == 2, 8 * MS, 0)
    pipe, got, _ = run(cal, params, data, late2)
    ups = pipe.taken_up                     # (the first one has no replay to keep)
    monkeypatch.setattr(AheadReplay, 'rebase', lambda self, ckpt: None)
    again, want, _ = run(cal, params, data, late2)
    assert again.rebased == 0 and pipe.published_ahead == again.published_ahead > 0.9 * len(got)
    if case == 'healthy':
        assert pipe.rebased >= 0.9 * (ups - 1), (pipe.rebased, ups)
    else:
        assert pipe.engine.faults.exclusions[3] >= 1 and pipe.rebased < ups - 1, (pipe.rebased, ups)
    for f in ('stamp_ns', 'omega', 'omega_cov', 'biases', 'accel'):
        a, b = getattr(got, f), getattr(want, f)
        # (the accelerometer mean to rounding: the kept epochs carry the replay's body-frame samples)
        tol = 1e-12 * np.abs(b) if f == 'accel' else 0
        bad = np.flatnonzero((np.abs(a - b) > tol).reshape(len(a), -1).any(axis=1))
        assert not bad.size, f'{case}: {f} differs at {bad.size} outputs, first at t = {got.stamp_ns[bad[0]]}'


def test_committed_thread_keeps_up_while_no_output_is_published(dyn):
    """The reference sensor falls silent: no output is published, so no output period bounds the
    committed pass's turns; its thread still gets them after the messages once more than two batches
    wait, so the batches of the other sensors do not pile up."""
    sim, cal = dyn
    pipe = LivePipeline(FusionEngine(cal, FusionParams()), NO_TIMEOUT, threaded=True)
    try:
        s, st, g, a, body = merge_samples(pipe.engine, sim.sensors)
        t_quiet = body[0] + int(1e9)
        most = 0
        for j in np.flatnonzero((s != 0) | (body < t_quiet)).tolist():
            pipe.push(int(s[j]), int(st[j]), g[j], a[j], int(body[j]))
            pipe.settle()
            pipe.lend()
            most = max(most, pipe._committer.pending)
        assert pipe.published_ahead > 0 and most <= 3, f'{most} batches waited for the committed pass'
    finally:
        pipe.close()
