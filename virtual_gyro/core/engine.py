"""The fusion engine shared by ``fuse_bag`` (offline) and ``fusion_node`` (live). Pure numpy.

Samples are processed in (body stamp, sensor) order, each at its own stamp: predict P += Qc·Δt
(Φ = I; with the optional angular-acceleration state x = Φx, P = ΦPΦᵀ + Q_d), then update with
that sample (paper eqs. 9-11; see :mod:`virtual_gyro.core.model`).
Samples sharing one body stamp form one stacked ("batch") update, which is the same estimate as
updating them one after the other. Once the measurement pattern repeats and P has converged, the
engine switches to the frozen periodic gains (:mod:`virtual_gyro.core.filter`), an
exact-to-rounding replacement; it switches back to the exact filter wherever the pattern changes
(a dropout, a new rate phase, jitter). The switch depends only on the sequence of (Δt, sensors),
so feeding the same samples in one call or message by message gives the same numbers.

One :meth:`FusionEngine.process` call: the order check (late, duplicate, NaN samples dropped),
the fault screening (:mod:`virtual_gyro.core.faults`), the epochs, the filter through them, and
the estimates at the pending output times (:class:`~virtual_gyro.core.estimates.EstimateBatch`,
whose docstring says what is published). Health: :meth:`FusionEngine.health_record`.

Calibrated turn-on biases (``gyro.bias``) are subtracted before the filter as they are. A static
calibration recording's mean also contains the Earth rate (up to 15 °/h); it is subtracted with
the rest, so keep the array's orientation or take that into account.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from virtual_gyro.core import calibration_defaults as defaults
from virtual_gyro.core.accel_mean import AccelMean
from virtual_gyro.core.bandwidth import BandwidthSelector
from virtual_gyro.core.calibration import Calibration, conservative_calibration, pool_noise_estimates
from virtual_gyro.core.consistency import ConsistencyMonitor
from virtual_gyro.core.detector_protocol import Detector, Screener, ScreenInput
from virtual_gyro.core.engine_health import EngineHealth, FilterHealth, SensorHealth
from virtual_gyro.core.engine_outputs import EngineOutputs
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.fault_setup import make_fault_detector
from virtual_gyro.core.faults import EXCLUDED, SUSPECT
from virtual_gyro.core.faults.detector import no_pause
from virtual_gyro.core.filter import (
    ConvergenceMonitor,
    Periodic,
    inverse_blocks,
    predict,
    run_periodic,
    update_with_inverse,
)
from virtual_gyro.core.fixed_lag import FixedLag
from virtual_gyro.core.fusion_params import DEFAULT_ACCEL_NOISE_DENSITY, FusionParams
from virtual_gyro.core.gain_residual import GainResidual, gain_noise
from virtual_gyro.core.model import Model, build_model, default_common_mode_bias_stddev, epoch_noise
from virtual_gyro.core.replay_memo import StepMemo, step_key
from virtual_gyro.core.restarts import regrow_bias, restart_rows
from virtual_gyro.core.sample_order import OrderState, Samples, order_check, rotate_samples, screened_rows
from virtual_gyro.core.stamp_jitter import StampJitter
from virtual_gyro.core.white_match import NoiseChange, WhiteNoiseMatch, noise_matrices


class EpochRecord(NamedTuple):
    """One call's posteriors for the offline smoother (:attr:`FusionEngine.recorder`)."""

    stamp_ns: np.ndarray      # (E,) epoch body stamps
    level: np.ndarray         # (E,) the bandwidth level in force at each epoch (core/bandwidth.py)
    x: np.ndarray             # (E, dim) state after each epoch
    P: list[np.ndarray]       # covariance after each epoch (shared references on the fast path)


class _Epochs(NamedTuple):
    """A call's epochs: runs of equal body stamp (single samples unless ``batch_synchronous``)."""

    starts: np.ndarray        # (E,) index of the first sample
    stamp: np.ndarray         # (E,) body stamp
    mask: np.ndarray          # (E,) bit i set: sensor i updates
    size: np.ndarray          # (E,) samples
    dt: np.ndarray            # (E,) ns since the previous epoch (0 for the very first)


class _Inflation(NamedTuple):
    """A call's covariance inflation of an unisolated fault (see core/faults.py)."""

    body: np.ndarray          # (M,) stamps of the screened samples
    inf: np.ndarray           # (M, 3) the detector's inflation from each sample on
    before: np.ndarray        # (3,) the inflation in force before the call


class FusionEngine(EngineOutputs):
    """Asynchronous sequential Kalman fusion of N gyros (see the module docstring)."""

    #: entries of each matrix cache (transition per Δt, H/R per sensor pattern): each holds
    #: (3N)² floats (18 kB at N = 16), so a lossy or jittered input must not grow them unbounded
    CACHE_ENTRIES = 64

    def __init__(self, calibration: Calibration, params: FusionParams) -> None:
        params.validate()
        params.check_calibration(calibration)
        calibration = conservative_calibration(params.apply(calibration))   # unresolved: the bound
        if params.pool_noise_estimates:
            calibration = pool_noise_estimates(calibration)
        calibration, no_drift = defaults.with_default_drift(calibration)
        self.cal = calibration
        self.params = params
        self.bias_prior = defaults.turn_on_bias_stddev(calibration, params.initial_bias_stddev)   # σ₀ (N,)
        self.model: Model = build_model(
            calibration, params.omega_density(), mode=params.model_mode,
            initial_bias_stddev=float(self.bias_prior.max()),
            initial_rate_stddev=params.initial_rate_stddev,
            fold_bias_instability=params.fold_bias_instability, rate_model=params.rate_model,
            drive_density=(params.drive_density() if params.drive_density() is not None
                           else params.drive_range()[1]),
            initial_accel_stddev=params.initial_accel_stddev)
        m = self.model
        #: the adaptive bandwidth (core/bandwidth.py): with motion states and no fixed drive density
        self.adapter = (BandwidthSelector(
            np.einsum('naa->na', m.R), m.rot, np.array([s.rate_hz for s in calibration.sensors], float),
            m.order, *params.drive_range(), m.drive_density, params.omega_density(),
            params.bandwidth_step_s, params.bandwidth_time_constant_s)
            if m.accel_state and params.drive_density() is None else None)
        #: each sensor's header-stamp jitter (core/stamp_jitter.py): with motion states only
        jit = StampJitter(np.array([s.rate_hz for s in calibration.sensors], float), params.stamp_jitter_s)
        self.jitter = jit if m.accel_state and jit.active else None
        #: output_delay_s: the fixed-lag smoother's window (core/fixed_lag.py), None without delay
        self.lag = (FixedLag(int(round(params.output_delay_s * 1e9)), calibration.n)
                    if params.output_delay_s > 0 else None)
        self._plist: list[np.ndarray] = []
        #: the live filter's memo of covariance steps (core/replay_memo.py; None offline)
        self.step_memo: StepMemo | None = None
        self._pause: Callable[[], None] = no_pause
        #: R's identity in the memo's keys (R changes: white_match)
        self.r_token: int | None = hash(m.R.tobytes())
        self._level_before = 0
        #: N_a (rad/s/√Hz): the array's white noise density, (Σ_i N_i⁻²)^(-1/2) averaged over the axes
        nd2 = np.einsum('naa->na', m.R) / np.array([s.rate_hz for s in calibration.sensors], float)[:, None]
        self._white_density = float(np.mean((1.0 / nd2).sum(axis=0) ** -0.5))
        self._trans: dict[int, tuple] = {}
        n = calibration.n
        self.offsets_ns = np.array([int(round(s.time_offset_s * 1e9)) for s in calibration.sensors],
                                   dtype=np.int64)
        self.gyro_bias = np.array([s.gyro.bias for s in calibration.sensors])
        #: G_i⁻¹ of each gyro's relative gain (calibration v2), None when all are the identity
        self.gain_inverse = (np.array([np.linalg.inv(s.gain) for s in calibration.sensors])
                             if any(s.has_gain for s in calibration.sensors) else None)
        sg = gain_noise(calibration)
        #: the residual gain error in motion (core/gain_residual.py), None without gain_residual
        self.gain_residual = GainResidual(sg, np.einsum('naa->na', m.R)) if sg is not None else None
        self.accel_bias = np.array([s.accel.bias for s in calibration.sensors])
        self.accel = AccelMean(calibration, m.rot, params.accel_noise_density or DEFAULT_ACCEL_NOISE_DENSITY)
        self.sigma_c = (params.common_mode_bias_stddev if params.common_mode_bias_stddev is not None
                        else default_common_mode_bias_stddev(calibration, m))
        self.bias_full = m.bias_map.reshape(n, 3, m.dim)
        #: the model and its stacked H, R per sensor mask (key -1: every sensor), replaced as one
        #: when R changes (white_match)
        self._hr_cache: tuple[Model, dict[int, tuple]] = (self.model, {})
        #: offline smoothing: when a list, process() appends an EpochRecord per call
        self.recorder: list[EpochRecord] | None = None
        self.faults: Detector = make_fault_detector(calibration, params, m, self.bias_prior, no_drift)
        #: a calibration without drift terms (hand-written): its N matched to the data (core/white_match.py)
        self.white_match = (WhiteNoiseMatch(np.array([s.gyro.noise_density for s in calibration.sensors]),
                                            m.rot, np.array([s.rate_hz for s in calibration.sensors]))
                            if no_drift and n >= 3 else None)
        self._R0 = m.R
        self.consistency = ConsistencyMonitor([s.name for s in calibration.sensors], self.warn)
        self.resets = 0
        self.warnings: list[str] = []
        if no_drift:
            self.warn(defaults.default_drift_warning(calibration, no_drift))
        #: offline input screening counts per sensor (fuse_all; never reset)
        self.input_counts = [dict.fromkeys(('bad_stamps', 'out_of_order', 'duplicates', 'restarts'), 0)
                             for _ in range(n)]
        self.reset()

    # ------------------------------------------------------------------ contract

    @property
    def n(self) -> int:
        return self.cal.n

    def body_stamp(self, sensor: np.ndarray, stamp_ns: np.ndarray) -> np.ndarray:
        """Header stamp + the sensor's calibrated time offset, int64 ns."""
        return np.asarray(stamp_ns, dtype=np.int64) + self.offsets_ns[np.asarray(sensor, dtype=np.int64)]

    def reset(self, counters: bool = True) -> None:
        """Back to the prior. ``counters=False`` (a time restart) keeps the health counters."""
        if not counters:
            kept = (self.samples_used.copy(), self.dropped.copy(), self.nonfinite.copy(),
                    self.exact_epochs, self.fast_epochs)
            det = self.faults
            kept_faults = (det.exclusions.copy(), det.rejected.copy(), det.saturated.copy())
            self.reset()
            self.samples_used, self.dropped, self.nonfinite, self.exact_epochs, self.fast_epochs = kept
            det.exclusions, det.rejected, det.saturated = kept_faults
            return
        n = self.n
        self.x = np.zeros(self.model.dim)
        self.P = self.model.P0.copy()
        self.p_token: int | None = None       # P's token in the step memo (None: unknown)
        self.t_last: int | None = None        # body stamp of the last epoch
        self.first_stamp: int | None = None   # body stamp of the first epoch
        self.last_emitted: int | None = None
        self.accel.reset()
        self.monitor = ConvergenceMonitor(tol=self.params.fast_path_tol)
        self.periodic: Periodic | None = None
        self.phase = 0
        self.samples_used = np.zeros(n, dtype=np.int64)
        self.dropped = np.zeros(n, dtype=np.int64)
        self.last_stamp = np.full(n, -1, dtype=np.int64)
        self.nis_sum = np.zeros(n)
        self.nis_cnt = np.zeros(n, dtype=np.int64)
        self.nonfinite = np.zeros(n, dtype=np.int64)
        self.inflation = np.zeros(3)
        self.faults.reset()
        self.consistency.reset()
        if self.white_match is not None:
            self.white_match.reset()
            self._set_white(self._R0)
        if self.adapter is not None:
            self.adapter.reset()
        if self.lag is not None:
            self.lag.reset()
        if self.jitter is not None:
            self.jitter.reset()
        self.level = self._level()
        self.exact_epochs = 0
        self.fast_epochs = 0
        self.next_grid: int | None = None

    def warn(self, text: str) -> None:
        """Record a warning (health()['filter']['warnings'], the last 10; duplicates once)."""
        if text not in self.warnings:
            self.warnings.append(text)
            del self.warnings[:-10]

    def health_record(self) -> EngineHealth:
        """Per-sensor counters and mean NIS (≈ 1 when consistent); filter P trace, σ_ω, fast path."""
        return EngineHealth(sensors=[self._sensor_health(i) for i in range(self.n)],
                            filter=self._filter_health())

    def health(self) -> dict:
        """:meth:`health_record` as a mapping (fuse_bag's report, the node's /diagnostics values)."""
        return self.health_record().as_dict()

    def order_state(self) -> OrderState:
        """A copy of what the order check of the next call compares with."""
        return OrderState(self.t_last, self.last_emitted, self.last_stamp.copy())

    def screen_input(self, sensor: np.ndarray, body: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                     since: OrderState) -> ScreenInput:
        """What :meth:`process` shows the fault detector for these samples (body stamps, sorted)
        when the filter is at ``since``: for screening them elsewhere (core/screen_ahead.py)."""
        x = Samples(sensor, body, self.gain_corrected(sensor, gyro), accel)
        keep, fin = order_check(x, since)
        x, fin = screened_rows(x, keep, fin, since.t_last)
        return self._screen_input(x, fin)

    def process(self, sensor: np.ndarray, stamp_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                watermark_ns: int | None = None, screener: Screener | None = None) -> EstimateBatch:
        """Feed samples sorted by (body stamp, sensor); emit every output time ≤ the watermark.

        ``screener`` decides the samples in place of the engine's fault detector (fuse_all's
        screening ahead); one that raises leaves the filter and its counters as they were."""
        x = self._samples(sensor, stamp_ns, gyro, accel)
        self._reset_on_time_jump(x.body)
        self._restart_biases(x)
        t_prev = self.t_last
        pause = self.pause
        pause()
        x, ref_t, infl = self._select(x, screener)
        pause()
        self.samples_used += np.bincount(x.sensor, minlength=self.n)
        y = x.gyro - self.gyro_bias[x.sensor]
        acc_body = rotate_samples(self.model.rot, x.sensor, x.accel - self.accel_bias[x.sensor])
        ep = self._epochs(x)
        self._level_before = self.level
        pause()
        levels = self._levels(x, y, ep)
        pause()
        jv = self.jitter.variance(x.sensor, x.body) if self.jitter is not None else None
        pause()
        mv = self.gain_residual.moving(x.sensor, y, ep.starts) if self.gain_residual is not None else None
        wm = (self.white_match.push(x.sensor, x.body, rotate_samples(self.model.rot, x.sensor, y))
              if self.white_match is not None else [])
        if self.step_memo is not None and self.p_token is None:
            self.p_token = self.step_memo.token_of(self.P)
        pause()
        Xr, Pr = self._filter_epochs(ep, y, levels, jv, mv, wm)
        pause()
        if self.lag is not None:
            self.lag.push(ep.stamp, levels if levels is not None else np.zeros(ep.stamp.size, np.int64),
                          Xr[1:], self._plist, x.sensor, x.body, acc_body)
        return self._emit(watermark_ns, t_prev, x.sensor, ep, Xr, Pr, acc_body, ref_t, infl, levels)

    @property
    def pause(self) -> Callable[[], None]:
        """Called between the steps of :meth:`process` (every epoch, every stage, the fault
        screening's stages): the live committed pass's thread gives the caller the turn back there
        once its slice is over (core/live_commit.py; default
        :func:`~virtual_gyro.core.faults.detector.no_pause`)."""
        return self._pause

    @pause.setter
    def pause(self, fn: Callable[[], None]) -> None:
        self._pause = fn
        if hasattr(self.faults, 'pause'):
            self.faults.pause = fn

    @property
    def drive_density(self) -> float:
        """The motion drive density in force: the adaptive level's, else the model's fixed value."""
        return self.adapter.density(self.level) if self.adapter is not None else self.model.drive_density

    def _level(self) -> int:
        return self.adapter.start if self.adapter is not None else 0

    def transition_ns(self, dt_ns: int, level: int | None = None) -> tuple:
        """(Φ, Q_d) over ``dt_ns`` (Φ None: the identity) at a bandwidth level (default the one in
        force), cached per (Δt, level)."""
        level = self.level if level is None else level
        key = (dt_ns, level)
        tr = self._trans.get(key)
        if tr is None:
            if len(self._trans) > self.CACHE_ENTRIES:   # jittered stamps: every Δt is new
                self._trans.clear()
            q = self.adapter.density(level) if self.adapter is not None else None
            tr = self._trans[key] = self.model.transition(dt_ns * 1e-9, q)
        return tr

    # ------------------------------------------------------------------ health

    def _sensor_health(self, i: int) -> SensorHealth:
        s = self.cal.sensors[i]
        nis = float(self.nis_sum[i] / (3 * self.nis_cnt[i])) if self.nis_cnt[i] else float('nan')
        return SensorHealth(name=s.name, topic=s.topic, samples_used=int(self.samples_used[i]),
                            dropped=int(self.dropped[i]), last_stamp_ns=int(self.last_stamp[i]), nis=nis,
                            nonfinite=int(self.nonfinite[i]), **self.input_counts[i], **self.faults.health(i),
                            **self.consistency.health(i))

    def _filter_health(self) -> FilterHealth:
        m = self.model
        det = self.faults
        names = [s.name for s in self.cal.sensors]
        Pw = self.P[m.omega, m.omega]
        return FilterHealth(
            p_trace=float(np.trace(self.P)), omega_stddev=np.sqrt(np.diag(Pw)).tolist(),
            common_mode_bias_stddev=float(self.sigma_c), steady_state=self.periodic is not None,
            period_epochs=self.periodic.p if self.periodic else 0,
            exact_epochs=int(self.exact_epochs), fast_epochs=int(self.fast_epochs),
            model_mode=m.mode, weights_from=m.weights_from,
            fault_detection=bool(det.cfg.enabled), fault_isolation=bool(det.isolating()),
            unisolated_fault=det.unisolated, unisolated_alarms=int(det.unisolated_alarms),
            excluded_sensors=[names[i] for i in range(self.n) if det.status[i] == EXCLUDED],
            suspect_sensors=[names[i] for i in range(self.n) if det.status[i] == SUSPECT],
            resets=int(self.resets), consistency=self.consistency.array.kind,
            consistency_nis=self.consistency.array.nis,
            consistency_warnings=list(self.consistency.warned), warnings=list(self.warnings[-10:]),
            fault_events=[f'{t} {names[i]}: {w}' for t, i, w in det.events[-10:]])

    # ------------------------------------------------------------------ samples

    def _samples(self, sensor, stamp_ns, gyro, accel) -> Samples:
        """The call's samples as arrays, with body stamps; the sensor indices checked."""
        sensor = np.asarray(sensor, dtype=np.int64).reshape(-1)
        body = self.body_stamp(sensor, stamp_ns).reshape(-1)
        if sensor.size and (sensor.min() < 0 or sensor.max() >= self.n):
            raise ValueError(f'sensor index out of range 0..{self.n - 1}')
        gyro = self.gain_corrected(sensor, np.asarray(gyro, dtype=float).reshape(-1, 3))
        return Samples(sensor, body, gyro, np.asarray(accel, dtype=float).reshape(-1, 3))

    def gain_corrected(self, sensor: np.ndarray, gyro: np.ndarray) -> np.ndarray:
        """y' = G⁻¹·(y − b) + b, the relative gain undone about the calibrated bias (core.array_gains):
        y' = R(q)ᵀ·ω + b + noise, as the filter's H assumes. Without gains: the samples as given."""
        if self.gain_inverse is None:
            return gyro
        b = self.gyro_bias[sensor]
        return np.einsum('kab,kb->ka', self.gain_inverse[sensor], gyro - b) + b

    def _restart_biases(self, x: Samples) -> None:
        """A sensor back after a stream gap (core/restarts.py): its bias prior again, at the call's start."""
        for i in sorted(set(x.sensor[restart_rows(x.sensor, x.body, self.last_stamp)].tolist())):
            self.P = regrow_bias(self.P, self.model.T, i, float(self.bias_prior[i]))
            self.p_token = None
            self.periodic = None
            self.monitor.reset()

    def _reset_on_time_jump(self, body: np.ndarray) -> None:
        """A first stamp ``reset_on_backwards_s`` before the last epoch (a restarted bag or sim time)
        resets the filter, keeping the counters."""
        if (self.t_last is not None and body.size
                and int(body[0]) < self.t_last - int(round(self.params.reset_on_backwards_s * 1e9))):
            self.warn(f'time jumped back {(self.t_last - int(body[0])) * 1e-9:.3f} s '
                      f'(restarted bag or sim time): filter reset')
            self.resets += 1
            self.reset(counters=False)

    def _select(self, x: Samples, screener: Screener | None
                ) -> tuple[Samples, np.ndarray, _Inflation | None]:
        """The samples that update the filter: order-checked, then accepted by the fault detection
        (when enabled). Also the reference sensor's sample times (an estimate at each, also at a
        NaN or rejected sample: extrapolated) and the call's covariance inflation."""
        ref = self.params.reference_sensor
        keep, fin = order_check(x, OrderState(self.t_last, self.last_emitted, self.last_stamp))
        if not (self.faults.cfg.enabled and x.sensor.size):
            self._count_drops(x.sensor, keep, fin)
            if not keep.all():
                x = x.take(keep)
            self._note_stamps(x)
            return x, x.body[x.sensor == ref], None
        xs, fin_s = screened_rows(x, keep, fin, self.t_last)
        ok, inf = (self.faults if screener is None else screener).screen(*self._screen_input(xs, fin_s))
        self._count_drops(x.sensor, keep, fin)       # after the screening: a failing screener leaves no trace
        infl = self._inflation(xs.body, inf)
        ref_t = xs.body[xs.sensor == ref]
        ok &= fin_s
        if not fin_s.all():
            xs, ok = xs.take(fin_s), ok[fin_s]
        self._note_stamps(xs)
        if not ok.all():
            xs = xs.take(ok)
        return xs, ref_t, infl

    def _screen_input(self, x: Samples, fin: np.ndarray) -> ScreenInput:
        """The detector's arguments: z = R_i (y − b_i) in the body frame; NaN/Inf rows flagged bad."""
        z = rotate_samples(self.model.rot, x.sensor, x.gyro - self.gyro_bias[x.sensor])
        return ScreenInput(x.sensor, x.body, x.gyro, z, ~fin)

    def _count_drops(self, sensor: np.ndarray, keep: np.ndarray, fin: np.ndarray) -> None:
        if not fin.all():
            np.add.at(self.nonfinite, sensor[~fin], 1)
        if not keep.all():
            np.add.at(self.dropped, sensor[~keep], 1)

    def _note_stamps(self, x: Samples) -> None:
        """Each sensor's last order-checked stamp (also of a sample the detector rejected)."""
        if x.sensor.size:
            self.last_stamp[x.sensor] = np.maximum(self.last_stamp[x.sensor], x.body)

    def _inflation(self, body: np.ndarray, inf: np.ndarray) -> _Inflation | None:
        """This call's inflation (None if there is none, nor any before); the last one carries over."""
        rec = _Inflation(body, inf, self.inflation.copy()) if inf.any() or self.inflation.any() else None
        if inf.size:
            self.inflation = inf[-1].copy()
        return rec

    # ------------------------------------------------------------------ filter

    def _epochs(self, x: Samples) -> _Epochs:
        M = x.sensor.size
        brk = np.flatnonzero(np.diff(x.body) != 0) + 1 if self.params.batch_synchronous else np.arange(1, M)
        starts = np.concatenate([[0], brk]).astype(np.int64) if M else np.zeros(0, np.int64)
        E = starts.size
        stamp = x.body[starts]
        mask = np.bitwise_or.reduceat(np.left_shift(1, x.sensor), starts) if E else np.zeros(0, np.int64)
        size = np.diff(np.append(starts, M))
        prev = np.empty(E, dtype=np.int64)
        if E:
            prev[0] = self.t_last if self.t_last is not None else stamp[0]
            prev[1:] = stamp[:-1]
        return _Epochs(starts, stamp, mask, size, stamp - prev)

    def _levels(self, x: Samples, y: np.ndarray, ep: _Epochs) -> np.ndarray | None:
        """The bandwidth level in force at each epoch (core/bandwidth.py), None when fixed."""
        if self.adapter is None:
            return None
        return self.adapter.levels_at(x.sensor, x.body, rotate_samples(self.model.rot, x.sensor, y), ep.stamp)

    def _filter_epochs(self, ep: _Epochs, y: np.ndarray, levels: np.ndarray | None = None,
                       jitter_var: np.ndarray | None = None, moving: np.ndarray | None = None,
                       white: list[NoiseChange] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Predict and update through the epochs, on the frozen periodic gains where the pattern
        repeats (not at the ``moving`` epochs, with a residual gain term), with the matched white
        noise from each change's epoch on. Returns the records: the state and the out-block of P
        before the call (row 0) and after each epoch."""
        E = ep.starts.size
        om = self.model.out
        no = om.stop - om.start
        Xr = np.empty((E + 1, self.model.dim))
        Pr = np.empty((E + 1, no, no))
        Xr[0] = self.x
        Pr[0] = self.P[om, om]
        Plist: list[np.ndarray] = []
        starts_l, size_l, mask_l = ep.starts.tolist(), ep.size.tolist(), ep.mask.tolist()
        dt_l, stamp_l = ep.dt.tolist(), ep.stamp.tolist()
        fast = self.params.fast_path and self.n < 63
        jit = (np.maximum.reduceat(jitter_var, ep.starts) > 0 if jitter_var is not None and E
               else None)                      # epochs with a stamp-jitter term: exact filter
        exact = moving if jit is None else (jit if moving is None else jit | moving)
        mv = moving.tolist() if moving is not None else [False] * E
        keep_p = self.recorder is not None or self.lag is not None
        lv = levels.tolist() if levels is not None else None
        self._white = np.full((E, self.n, 3), np.nan)      # whitened innovations (core/consistency.py)
        changes = list(white or [])
        at = np.searchsorted(ep.stamp, [c.stamp_ns for c in changes]).tolist() + [E]
        pause = self.pause
        e = 0
        while e < E:
            pause()
            while e >= at[0]:
                self._set_white(noise_matrices(changes.pop(0).noise_density, self.cal))
                at.pop(0)
            if lv is not None and lv[e] != self.level:     # a new bandwidth: new gains
                self.level = lv[e]
                self.periodic = None
                self.monitor.reset()
            if self.periodic is not None:
                run = min(self._run_length(e, ep.dt, ep.mask, levels, exact), at[0] - e)
                if run:
                    self._periodic_run(e, run, ep.starts, y, Xr, Pr, Plist)
                    e += run
                    self.t_last = int(ep.stamp[e - 1])
                    continue
                self.periodic = None
                self.monitor.reset()
            s0, sz = starts_l[e], size_l[e]
            jv = jitter_var[s0:s0 + sz] if jit is not None and jit[e] else None
            self._exact_epoch(mask_l[e], dt_l[e], y[s0:s0 + sz].reshape(-1), sz, fast, jv, mv[e], e)
            Xr[e + 1] = self.x
            Pr[e + 1] = self.P[om, om]
            if keep_p:
                Plist.append(self.P)
            self.t_last = stamp_l[e]
            e += 1
        if self.recorder is not None and E:
            lvl = levels.copy() if levels is not None else np.zeros(E, np.int64)
            self.recorder.append(EpochRecord(ep.stamp.copy(), lvl, Xr[1:].copy(), Plist))
        self._plist = Plist
        self.consistency.push(ep.stamp, self._white, Xr[1:, self.model.omega])     # warns via self.warn
        if E and self.first_stamp is None:
            self.first_stamp = int(ep.stamp[0])
        return Xr, Pr

    def _periodic_run(self, e: int, run: int, starts: np.ndarray, y: np.ndarray, Xr: np.ndarray,
                      Pr: np.ndarray, Plist: list[np.ndarray]) -> None:
        """Epochs [e, e + run) on the frozen periodic gains (:func:`~.filter.run_periodic`)."""
        per = self.periodic
        om = self.model.out
        X, ns, nc = run_periodic(per, self.x, self.phase, y, starts[e:e + run], self.n,
                                 self._white[e:e + run])
        Xr[e + 1:e + 1 + run] = X
        p = per.p
        Pww = np.stack([P[om, om] for P in per.P_post])   # out block
        if p == 1:
            Pr[e + 1:e + 1 + run] = Pww[0]
        else:
            Pr[e + 1:e + 1 + run] = Pww[(self.phase + np.arange(run)) % p]
        self.nis_sum += ns
        self.nis_cnt += nc
        if self.recorder is not None or self.lag is not None:
            Plist.extend(per.P_post[(self.phase + r) % p] for r in range(run))
        self.phase = (self.phase + run) % p
        self.x = X[-1].copy()
        self.P = per.P_post[(self.phase - 1) % p].copy()
        self.p_token = None
        self.fast_epochs += run

    def _exact_epoch(self, mask: int, dt_ns: int, y: np.ndarray, sz: int, fast: bool,
                     jitter_var: np.ndarray | None = None, moving: bool = False, e: int = 0) -> None:
        """One epoch of the exact filter: predict over Δt, the stacked update with its ``sz``
        samples ``y`` (their stamp jitter σ_t² and, ``moving``, the residual gain error in the
        noise), the NIS, and the convergence check that enters the fast path (not with either
        term: R then varies with the state). Its covariance side from the step memo when a replay
        computed it from the same P (core/replay_memo.py; live only)."""
        H, R, sens = self._hr(mask)
        Phi, Qd = self.transition_ns(dt_ns) if dt_ns else (None, None)
        if self.step_memo is not None and jitter_var is None and not moving and self.p_token is not None:
            key = step_key(self.p_token, dt_ns, self.level, mask, self.r_token)
            u = self.step_memo.update(key, self.x, self.P, Phi, Qd, H, R, y, self.model.out)
            self.x, self.P, K, nu, blocks, self.p_token = u
        else:
            if dt_ns:
                self.x, self.P = predict(self.x, self.P, Phi, Qd, self.model.out)
            if jitter_var is not None:
                R = self.jitter_noise(R, sens, jitter_var, self.x, self.P)
                fast = False
            if moving:
                om = self.model.omega
                R, fast = self.gain_residual.add(R, sens, self.x[om], self.P[om, om]), False
            self.x, self.P, K, nu, S, Sinv = update_with_inverse(self.x, self.P, H, R, y, inverse=sz == 1)
            blocks = Sinv[None] if sz == 1 else inverse_blocks(S, sz)
            self.p_token = None
        self._count_nis(sens, nu, blocks)
        self._white[e, list(sens)] = np.einsum('ka,kab->kb', nu.reshape(-1, 3), np.linalg.cholesky(blocks))
        self.exact_epochs += 1
        if fast:
            per = self.monitor.push((dt_ns, mask), (sens, K, H, blocks, self.P, Phi), self.P)
            if per is not None:
                self.periodic = per
                self.phase = 0

    def _set_white(self, R: np.ndarray) -> None:
        """The measurement noise R in force from the next epoch: new gains (the caches, the fast path)."""
        # the step memo's steps and a replay's epochs hold for one R (core/ahead.py): the token is
        # None while it changes, then the new R's
        self.r_token = None
        self.model = replace(self.model, R=R)
        self._hr_cache = (self.model, {})
        self.r_token = hash(R.tobytes())
        self.periodic = None
        self.monitor.reset()

    def jitter_noise(self, R: np.ndarray, sens: tuple[int, ...], var: np.ndarray, x: np.ndarray,
                     P: np.ndarray) -> np.ndarray:
        """R + σ_t²·R_iᵀ(α̂α̂ᵀ + P_αα)R_i per sample (core/stamp_jitter.py), at the prior (x, P):
        a stamp error δt is a rate error α·δt."""
        al = self.model.alpha
        A = np.outer(x[al], x[al]) + P[al, al]
        R = R.copy()
        for p, i in enumerate(sens):
            v = var[p]
            if v:
                r = self.model.rot[i]
                R[3 * p:3 * p + 3, 3 * p:3 * p + 3] += v * (r.T @ A @ r)
        return R

    def _count_nis(self, sens: tuple[int, ...], nu: np.ndarray, blocks: np.ndarray) -> None:
        """Add each sensor's NIS νᵢᵀ Sᵢᵢ⁻¹ νᵢ (``blocks``: the inverse S blocks (sz, 3, 3))."""
        if len(sens) == 1:
            i0 = sens[0]
            self.nis_sum[i0] += float(nu @ blocks[0] @ nu)
            self.nis_cnt[i0] += 1
            return
        v = nu.reshape(-1, 3)
        idx = list(sens)
        self.nis_sum[idx] += np.einsum('ka,kab,kb->k', v, blocks, v)
        self.nis_cnt[idx] += 1

    def _hr(self, mask: int) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
        """Stacked H, block-diagonal R and the sensors (ascending) of an epoch's sensor mask."""
        m, cache = self._hr_cache
        hr = cache.get(mask)
        if hr is None:
            every = cache.get(-1)
            if every is None:     # every sensor; an epoch's matrices are its rows
                R_all = epoch_noise(m, self.cal, tuple(range(self.n)), self.params.use_white_correlation)
                every = (m.H.reshape(3 * self.n, -1), R_all)
            H_all, R_all = every
            sensors = tuple(i for i in range(self.n) if (mask >> i) & 1)
            rows = (3 * np.array(sensors)[:, None] + np.arange(3)).reshape(-1)
            if len(cache) > self.CACHE_ENTRIES:      # lossy links: many patterns
                cache.clear()
            cache[-1] = every
            hr = cache[mask] = (H_all[rows], R_all[np.ix_(rows, rows)], sensors)
        return hr

    def _run_length(self, e: int, ep_dt: np.ndarray, ep_mask: np.ndarray,
                    levels: np.ndarray | None = None, jit: np.ndarray | None = None) -> int:
        """Epochs from ``e`` on that follow the periodic pattern (its (Δt, mask) per phase) at the
        bandwidth level in force."""
        per = self.periodic
        p = per.p
        ph = (self.phase + np.arange(ep_dt.size - e)) % p
        kdt = np.array([k[0] for k in per.keys], dtype=np.int64)
        kmask = np.array([k[1] for k in per.keys], dtype=np.int64)
        ok = (ep_dt[e:] == kdt[ph]) & (ep_mask[e:] == kmask[ph])
        if levels is not None:
            ok &= levels[e:] == self.level
        if jit is not None:
            ok &= ~jit[e:]
        bad = np.flatnonzero(~ok)
        return int(bad[0]) if bad.size else int(ok.size)
