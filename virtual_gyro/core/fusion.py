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

Published quantities (see the README's "What the covariance means"):

- ``omega``: ν = ω + c, the virtual gyro's rate. c, the minimum-variance common-mode bias of the
  array, is unobservable without an external reference (reduced model) and is part of the output.
- ``omega_cov`` = P_νν + σ_c²·I, σ_c = ``common_mode_bias_stddev`` (default: the virtual gyro's
  predicted bias instability from the calibration). robot_localization has no gyro-bias state and
  takes each message as an independent measurement: keep the default there. Use 0 for a
  downstream estimator with its own gyro-bias state (an INS/VIO filter), which then estimates c.
- ``accel``: inverse-variance weighted mean of the latest accelerometer sample of each sensor,
  rotated to the body frame, calibrated bias removed; lever-arm effects are ignored.
- ``biases``: per sensor, in its own frame, its calibrated turn-on bias plus its estimated
  deviation from the common mode: y_i - R_iᵀ·omega ≈ biases[i] + noise.

Calibrated turn-on biases (``gyro.bias``) are subtracted before the filter as they are. A static
calibration recording's mean also contains the Earth rate (up to 15 °/h); it is subtracted with
the rest, so keep the array's orientation or take that into account.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from fractions import Fraction

import numpy as np

from virtual_gyro.core.calibration import Calibration, pool_noise_estimates
from virtual_gyro.core.filter import ConvergenceMonitor, Periodic, run_periodic, update_with_inverse
from virtual_gyro.core.model import Model, build_model, default_common_mode_bias_stddev, epoch_noise
from virtual_gyro.core.units import split_unit_key, to_si
from virtual_gyro.errors import UserError

#: used for a sensor whose calibration gives no accelerometer noise density (a typical MEMS value)
DEFAULT_ACCEL_NOISE_DENSITY = 2e-3  # m/s²/√Hz (≈ 200 µg/√Hz)


@dataclass(frozen=True)
class FusionParams:
    """Fusion parameters (SI). The same names in the params YAML, ``fuse_bag --params`` and the node.

    - ``omega_noise_density`` (rad/s²/√Hz): ω process noise, an angular-acceleration noise density.
      Larger: wider bandwidth, less lag, less smoothing (see :mod:`virtual_gyro.core.predict`).
    - ``output_mode``: 'reference' (one estimate per sample of ``reference_sensor``) or 'rate'
      (estimates on the grid k/``output_rate_hz`` of the body clock).
    - ``common_mode_bias_stddev`` (rad/s): the allowance for the unobservable common-mode bias in
      the published covariance; None = derived from the calibration.
    - ``model_mode``: 'reduced' (observable state, default) or 'paper' (the paper's un-reduced state;
      its covariance grows without bound along the common mode).
    - ``initial_bias_stddev`` (rad/s), ``initial_rate_stddev`` (rad/s): the prior of P.
    - ``fold_bias_instability``: fold B and rate ramp into the bias random walk (model.py).
    - ``accel_noise_density`` (m/s²/√Hz): used where the calibration has none; None = 2e-3.
    - ``fast_path``: use the frozen periodic gains once converged (tolerance ``fast_path_tol``).
    - ``batch_synchronous``: samples with the same body stamp form one stacked update.
    - ``use_white_correlation``: in stacked updates, use the calibration's white-noise
      cross-correlation ``gyro_white_correlation`` between samples at the same stamp (the paper's R
      is diagonal). Sequential (non-batch) updates always treat samples as independent.
    - ``pool_noise_estimates``: shrink the identified noise terms toward the array's common value
      as far as the fits' 95 % intervals explain their spread
      (:func:`~virtual_gyro.core.calibration.pool_noise_estimates`).
    - ``rate_model``: 'random_walk' (the paper's ω, default) or 'acceleration' (an angular
      acceleration state α, driven by ``jerk_noise_density`` in rad/s³/√Hz, prior
      ``initial_accel_stddev`` rad/s²): it extrapolates older samples of slower sensors.
    - ``time_offsets_s`` (s, one per sensor) and ``rotations`` ([w, x, y, z] per sensor, flattened,
      4N numbers): override the calibration's time offsets and mountings; empty = the calibration's.
    - ``smooth_omega_noise_density`` (rad/s²/√Hz): the ω process noise of the offline RTS
      smoother (``fuse_bag --smooth``). Non-causal, so a smaller value smooths without lag.
    - Fault detection and isolation (:mod:`virtual_gyro.core.faults`): ``fault_detection``;
      ``fault_false_alarm_probability`` (per sample and test; the χ²(3) threshold);
      ``fault_window_samples`` (the bias-test window W, samples of the sensor);
      ``fault_baseline_s`` (s, the residual baseline); ``fault_spike_count`` (spikes within W that
      exclude); ``fault_stuck_samples`` (identical readings that exclude; 0 = from the calibrated
      quantization, ≥ 10); ``fault_saturation_samples``; ``fault_readmit_samples`` and
      ``fault_readmit_probability`` (hysteresis); ``fault_max_angular_accel`` (rad/s², the motion
      allowance between asynchronous samples); ``fault_scale_factor_tolerance`` (the residual allowed
      per rad/s of rate: scale-factor and axis differences, 0.02 = 2%) and
      ``fault_timing_tolerance_s`` (s, the residual allowed per rad/s² of angular acceleration: lag
      and bandwidth differences), so that motion is not a fault; ``gyro_range_rad_s`` (rad/s,
      readings at ± range are saturated; None = no check); ``reset_on_backwards_s`` (s: a stamp
      this far before the last one resets the filter, a restarted bag or sim time).
    """

    omega_noise_density: float = 0.1
    output_mode: str = 'reference'
    reference_sensor: int = 0
    output_rate_hz: float = 100.0
    common_mode_bias_stddev: float | None = None
    model_mode: str = 'reduced'
    initial_bias_stddev: float = 0.01
    initial_rate_stddev: float = 1.0
    fold_bias_instability: bool = True
    accel_noise_density: float | None = None
    fast_path: bool = True
    fast_path_tol: float = 1e-5
    batch_synchronous: bool = True
    smooth_omega_noise_density: float = 0.01
    use_white_correlation: bool = True
    pool_noise_estimates: bool = True
    rate_model: str = 'random_walk'
    jerk_noise_density: float = 1.0
    initial_accel_stddev: float = 10.0
    time_offsets_s: tuple[float, ...] = ()
    rotations: tuple[float, ...] = ()
    fault_detection: bool = True
    fault_false_alarm_probability: float = 1e-9
    fault_window_samples: int = 100
    fault_baseline_s: float = 60.0
    fault_spike_count: int = 3
    fault_stuck_samples: int = 0
    fault_saturation_samples: int = 5
    fault_readmit_samples: int = 200
    fault_readmit_probability: float = 0.01
    fault_max_angular_accel: float = 10.0
    fault_scale_factor_tolerance: float = 0.02
    fault_timing_tolerance_s: float = 0.002
    gyro_range_rad_s: float | None = None
    reset_on_backwards_s: float = 1.0

    @classmethod
    def from_dict(cls, d: Mapping, source: str = 'params') -> FusionParams:
        """Validate a mapping; keys may carry a unit suffix (``_deg_per_h``). Errors name the key."""
        if d is None:
            return cls()
        if not isinstance(d, Mapping):
            raise UserError(f'{source}: expected a mapping of fusion parameters')
        names = {f.name: f for f in fields(cls)}
        vals: dict = {}
        for key, value in d.items():
            base, unit = split_unit_key(str(key))
            if base not in names:
                base, unit = str(key), None
            if base not in names:
                raise UserError(f'{source}: key {key}: unknown parameter (known: {", ".join(names)})')
            if unit is not None and value is not None:
                try:
                    value = to_si(float(value), unit)
                except (TypeError, ValueError):
                    raise UserError(f'{source}: key {key}: expected a number, got {value!r}') from None
            vals[base] = value
        out = cls(**{k: _coerce(k, v, names[k].type, source) for k, v in vals.items()})
        out.validate(source)
        return out

    #: fields that must be finite and > 0 (None allowed where the field is optional)
    _POSITIVE = ('omega_noise_density', 'output_rate_hz', 'initial_bias_stddev', 'initial_rate_stddev',
                 'accel_noise_density', 'smooth_omega_noise_density', 'jerk_noise_density',
                 'initial_accel_stddev', 'fault_baseline_s', 'fault_max_angular_accel',
                 'reset_on_backwards_s', 'gyro_range_rad_s')

    def validate(self, source: str = 'params') -> None:
        def bad(key: str, why: str) -> UserError:
            return UserError(f'{source}: key {key}: {why}')
        for k in self._POSITIVE:
            v = getattr(self, k)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise bad(k, f'must be > 0, got {v!r}')
        if self.output_mode not in ('reference', 'rate'):
            raise bad('output_mode', f"expected 'reference' or 'rate', got {self.output_mode!r}")
        if self.reference_sensor < 0:
            raise bad('reference_sensor', f'must be >= 0, got {self.reference_sensor}')
        if self.common_mode_bias_stddev is not None and not (
                math.isfinite(self.common_mode_bias_stddev) and self.common_mode_bias_stddev >= 0):
            raise bad('common_mode_bias_stddev', f'must be >= 0, got {self.common_mode_bias_stddev!r}')
        if self.model_mode not in ('reduced', 'paper'):
            raise bad('model_mode', f"expected 'reduced' or 'paper', got {self.model_mode!r}")
        if self.rate_model not in ('random_walk', 'acceleration'):
            raise bad('rate_model', f"expected 'random_walk' or 'acceleration', got {self.rate_model!r}")
        if not (self.fast_path_tol > 0):
            raise bad('fast_path_tol', f'must be > 0, got {self.fast_path_tol!r}')
        for k in ('fault_false_alarm_probability', 'fault_readmit_probability'):
            v = getattr(self, k)
            if not (0 < v < 1):
                raise bad(k, f'must be in (0, 1), got {v!r}')
        for k in ('fault_window_samples', 'fault_spike_count', 'fault_saturation_samples',
                  'fault_readmit_samples'):
            if getattr(self, k) < 1:
                raise bad(k, f'must be >= 1, got {getattr(self, k)!r}')
        for k in ('fault_scale_factor_tolerance', 'fault_timing_tolerance_s'):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise bad(k, f'must be >= 0, got {v!r}')
        if self.fault_stuck_samples < 0 or self.fault_stuck_samples == 1:
            raise bad('fault_stuck_samples', f'must be 0 (auto) or >= 2, got {self.fault_stuck_samples!r}')

    def check_calibration(self, cal: Calibration, source: str = 'params') -> None:
        """Raise if the parameters do not fit the calibration (e.g. the reference sensor index)."""
        if cal.n < 2:
            raise UserError(f'calibration: key sensors: fusion needs at least 2 sensors, got {cal.n}')
        if self.reference_sensor >= cal.n:
            raise UserError(f'{source}: key reference_sensor: {self.reference_sensor} but the '
                            f'calibration has {cal.n} sensors')
        if self.time_offsets_s and len(self.time_offsets_s) != cal.n:
            raise UserError(f'{source}: key time_offsets_s: {len(self.time_offsets_s)} values for '
                            f'{cal.n} sensors')
        if self.rotations:
            if len(self.rotations) != 4 * cal.n:
                raise UserError(f'{source}: key rotations: {len(self.rotations)} values, expected '
                                f'4 per sensor [w, x, y, z] = {4 * cal.n}')
            q = np.asarray(self.rotations, dtype=float).reshape(cal.n, 4)
            bad = np.flatnonzero(np.abs(np.linalg.norm(q, axis=1) - 1.0) > 1e-3)
            if bad.size:
                raise UserError(f'{source}: key rotations: quaternion of sensor {int(bad[0])} is not '
                                f'unit norm')

    def apply(self, cal: Calibration) -> Calibration:
        """The calibration with this params file's time offsets and mountings, if any."""
        if not (self.time_offsets_s or self.rotations):
            return cal
        from dataclasses import replace
        sensors = list(cal.sensors)
        for i, s in enumerate(sensors):
            kw = {}
            if self.time_offsets_s:
                kw['time_offset_s'] = float(self.time_offsets_s[i])
            if self.rotations:
                q = np.asarray(self.rotations[4 * i:4 * i + 4], dtype=float)
                kw['rotation'] = q / np.linalg.norm(q)
            sensors[i] = replace(s, **kw)
        return replace(cal, sensors=sensors)


def _coerce(key: str, value, typ, source: str):
    t = str(typ)
    try:
        if t.startswith('bool'):
            if not isinstance(value, bool):
                raise TypeError
            return value
        if t.startswith('int'):
            if isinstance(value, bool) or int(value) != value:
                raise TypeError
            return int(value)
        if t.startswith('str'):
            if not isinstance(value, str):
                raise TypeError
            return value
        if t.startswith('tuple'):
            if isinstance(value, (str, bytes)) or not hasattr(value, '__iter__'):
                raise TypeError
            vals = tuple(float(v) for v in value)
            if not all(math.isfinite(v) for v in vals):
                raise ValueError
            return vals
        if 'None' in t and value is None:
            return None
        if isinstance(value, bool):
            raise TypeError
        return float(value)
    except (TypeError, ValueError):
        raise UserError(f'{source}: key {key}: expected {t.replace(" | None", " or null")}, '
                        f'got {value!r}') from None


@dataclass
class EstimateBatch:
    """K estimates: body-clock stamps, ν (rad/s), its covariance, accel, per-sensor biases."""

    stamp_ns: np.ndarray    # (K,) int64
    omega: np.ndarray       # (K, 3) rad/s, body frame
    omega_cov: np.ndarray   # (K, 3, 3)
    accel: np.ndarray       # (K, 3) m/s², body frame
    accel_cov: np.ndarray   # (K, 3, 3)
    biases: np.ndarray      # (K, N, 3) rad/s, each sensor's own frame (see the module docstring)

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    @staticmethod
    def empty(n: int) -> EstimateBatch:
        return EstimateBatch(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)),
                             np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, n, 3)))

    @staticmethod
    def concat(batches: Sequence[EstimateBatch]) -> EstimateBatch:
        batches = list(batches)
        if not batches:
            raise ValueError('concat needs at least one batch')
        return EstimateBatch(*[np.concatenate([getattr(b, f.name) for b in batches])
                               for f in fields(EstimateBatch)])


class FusionEngine:
    """Asynchronous sequential Kalman fusion of N gyros (see the module docstring)."""

    #: entries of each matrix cache (transition per Δt, H/R per sensor pattern): each holds
    #: (3N)² floats (18 kB at N = 16), so a lossy or jittered input must not grow them unbounded
    CACHE_ENTRIES = 64

    def __init__(self, calibration: Calibration, params: FusionParams) -> None:
        params.validate()
        params.check_calibration(calibration)
        calibration = params.apply(calibration)
        if params.pool_noise_estimates:
            calibration = pool_noise_estimates(calibration)
        self.cal = calibration
        self.params = params
        self.model: Model = build_model(
            calibration, params.omega_noise_density, mode=params.model_mode,
            initial_bias_stddev=params.initial_bias_stddev,
            initial_rate_stddev=params.initial_rate_stddev,
            fold_bias_instability=params.fold_bias_instability, rate_model=params.rate_model,
            jerk_noise_density=params.jerk_noise_density, initial_accel_stddev=params.initial_accel_stddev)
        m = self.model
        self._trans: dict[int, tuple] = {}
        n = calibration.n
        self.offsets_ns = np.array([int(round(s.time_offset_s * 1e9)) for s in calibration.sensors],
                                   dtype=np.int64)
        self.gyro_bias = np.array([s.gyro.bias for s in calibration.sensors])
        self.accel_bias = np.array([s.accel.bias for s in calibration.sensors])
        dens = params.accel_noise_density or DEFAULT_ACCEL_NOISE_DENSITY
        self.accel_info = np.empty((n, 3, 3))
        self._acc_w: dict[bytes, tuple] = {}
        for i, s in enumerate(calibration.sensors):
            nd = np.where(s.accel.noise_density > 0, s.accel.noise_density, dens)
            cov = m.rot[i] @ np.diag(nd ** 2 * s.rate_hz) @ m.rot[i].T
            self.accel_info[i] = np.linalg.inv(cov)
        self.sigma_c = (params.common_mode_bias_stddev if params.common_mode_bias_stddev is not None
                        else default_common_mode_bias_stddev(calibration, m))
        self.bias_full = m.bias_map.reshape(n, 3, m.dim)
        self._H: dict[int, tuple] = {}
        self._HR_all: tuple[np.ndarray, np.ndarray] | None = None
        #: offline smoothing: when a list, process() appends (epoch stamps, posteriors, P references)
        self.recorder: list | None = None
        self.faults = _make_detector(calibration, params, m)
        self.resets = 0
        self.warnings: list[str] = []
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
            keep = {k: np.copy(getattr(self, k)) for k in ('samples_used', 'dropped', 'nonfinite')}
            keep.update(exact_epochs=self.exact_epochs, fast_epochs=self.fast_epochs)
            fk = {k: getattr(self.faults, k).copy() for k in ('exclusions', 'rejected', 'saturated')}
            self.reset()
            for k, v in keep.items():
                setattr(self, k, v)
            for k, v in fk.items():
                setattr(self.faults, k, v)
            return
        n = self.n
        self.x = np.zeros(self.model.dim)
        self.P = self.model.P0.copy()
        self.t_last: int | None = None        # body stamp of the last epoch
        self.last_emitted: int | None = None
        self.accel_last = np.zeros((n, 3))
        self.accel_seen = np.zeros(n, dtype=bool)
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
        self.exact_epochs = 0
        self.fast_epochs = 0
        self.next_grid: int | None = None

    def warn(self, text: str) -> None:
        """Record a warning (health()['filter']['warnings'], the last 10; duplicates once)."""
        if text not in self.warnings:
            self.warnings.append(text)
            del self.warnings[:-10]

    def health(self) -> dict:
        """Per-sensor counters and mean NIS (≈ 1 when consistent); filter P trace, σ_ω, fast path."""
        m = self.model
        sensors = []
        for i, s in enumerate(self.cal.sensors):
            sensors.append({'name': s.name, 'topic': s.topic, 'samples_used': int(self.samples_used[i]),
                            'dropped': int(self.dropped[i]),
                            'last_stamp_ns': int(self.last_stamp[i]),
                            'nis': float(self.nis_sum[i] / (3 * self.nis_cnt[i])) if self.nis_cnt[i]
                            else float('nan'), 'nonfinite': int(self.nonfinite[i]),
                            **self.input_counts[i],
                            **self.faults.health(i)})
        Pw = self.P[m.omega, m.omega]
        return {'sensors': sensors, 'filter': {
            'p_trace': float(np.trace(self.P)), 'omega_stddev': np.sqrt(np.diag(Pw)).tolist(),
            'common_mode_bias_stddev': float(self.sigma_c), 'steady_state': self.periodic is not None,
            'period_epochs': self.periodic.p if self.periodic else 0,
            'exact_epochs': int(self.exact_epochs), 'fast_epochs': int(self.fast_epochs),
            'model_mode': m.mode, 'weights_from': m.weights_from,
            'fault_detection': bool(self.faults.cfg.enabled),
            'fault_isolation': bool(self.faults.isolating()),
            'unisolated_fault': self.faults.unisolated,
            'unisolated_alarms': int(self.faults.unisolated_alarms),
            'excluded_sensors': [s.name for i, s in enumerate(self.cal.sensors)
                                 if self.faults.status[i] == 1],
            'suspect_sensors': [s.name for i, s in enumerate(self.cal.sensors)
                                if self.faults.status[i] == 2],
            'resets': int(self.resets), 'warnings': list(self.warnings[-10:]),
            'fault_events': [f'{t} {self.cal.sensors[i].name}: {w}' for t, i, w in self.faults.events[-10:]]}}

    # ------------------------------------------------------------------ processing

    def _transition(self, dt_ns: int) -> tuple:
        tr = self._trans.get(dt_ns)
        if tr is None:
            if len(self._trans) > self.CACHE_ENTRIES:   # jittered stamps: every Δt is new
                self._trans.clear()
            tr = self._trans[dt_ns] = self.model.transition(dt_ns * 1e-9)
        return tr

    def _hr(self, mask: int) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
        """Stacked H, block-diagonal R and the sensors (ascending) of an epoch's sensor mask."""
        hr = self._H.get(mask)
        if hr is None:
            if self._HR_all is None:     # every sensor; an epoch's matrices are its rows
                m = self.model
                R_all = epoch_noise(m, self.cal, tuple(range(self.n)), self.params.use_white_correlation)
                self._HR_all = (m.H.reshape(3 * self.n, -1), R_all)
            H_all, R_all = self._HR_all
            sensors = tuple(i for i in range(self.n) if (mask >> i) & 1)
            rows = (3 * np.array(sensors)[:, None] + np.arange(3)).reshape(-1)
            if len(self._H) > self.CACHE_ENTRIES:      # lossy links: many patterns
                self._H.clear()
            hr = self._H[mask] = (H_all[rows], R_all[np.ix_(rows, rows)], sensors)
        return hr

    def process(self, sensor: np.ndarray, stamp_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                watermark_ns: int | None = None) -> EstimateBatch:
        """Feed samples sorted by (body stamp, sensor); emit every output time ≤ the watermark."""
        sensor = np.asarray(sensor, dtype=np.int64).reshape(-1)
        body = self.body_stamp(sensor, stamp_ns).reshape(-1)
        gyro = np.asarray(gyro, dtype=float).reshape(-1, 3)
        accel = np.asarray(accel, dtype=float).reshape(-1, 3)
        if sensor.size and (sensor.min() < 0 or sensor.max() >= self.n):
            raise ValueError(f'sensor index out of range 0..{self.n - 1}')
        if (self.t_last is not None and body.size
                and int(body[0]) < self.t_last - int(round(self.params.reset_on_backwards_s * 1e9))):
            self.warn(f'time jumped back {(self.t_last - int(body[0])) * 1e-9:.3f} s '
                      f'(restarted bag or sim time): filter reset')
            self.resets += 1
            self.reset(counters=False)
        t_prev = self.t_last
        keep, fin = self._order_filter(sensor, body, gyro, accel)
        infl = None
        if self.faults.cfg.enabled and sensor.size:
            sensor, body, gyro, accel, fin, ok, inf = self._detect(sensor, body, gyro, accel, keep, fin)
            if inf.any() or self.inflation.any():
                infl = (body, inf, self.inflation.copy())
            if inf.size:
                self.inflation = inf[-1].copy()
            # an estimate at every reference sample time, also a NaN or rejected one (extrapolated)
            ref_t = body[sensor == self.params.reference_sensor]
            keep = fin
            ok &= fin
        else:
            ok = keep
            ref_t = None
        if not keep.all():
            sensor, body, gyro, accel = sensor[keep], body[keep], gyro[keep], accel[keep]
            ok = ok[keep]
        if sensor.size:
            self.last_stamp[sensor] = np.maximum(self.last_stamp[sensor], body)
        if ref_t is None:
            ref_t = body[sensor == self.params.reference_sensor]
        if not ok.all():
            sensor, body, gyro, accel = sensor[ok], body[ok], gyro[ok], accel[ok]
        self.samples_used += np.bincount(sensor, minlength=self.n)
        y = gyro - self.gyro_bias[sensor]
        acc_body = _rotate(self.model.rot, sensor, accel - self.accel_bias[sensor])

        # epochs: runs of equal body stamp (or single samples)
        M = sensor.size
        if M:
            if self.params.batch_synchronous:
                brk = np.flatnonzero(np.diff(body) != 0) + 1
            else:
                brk = np.arange(1, M)
            starts = np.concatenate([[0], brk]).astype(np.int64)
        else:
            starts = np.zeros(0, np.int64)
        E = starts.size
        ep_stamp = body[starts]
        ep_mask = np.bitwise_or.reduceat(np.left_shift(1, sensor), starts) if E else np.zeros(0, np.int64)
        ep_size = np.diff(np.append(starts, M))
        prev = np.empty(E, dtype=np.int64)
        if E:
            prev[0] = self.t_last if self.t_last is not None else ep_stamp[0]
            prev[1:] = ep_stamp[:-1]
        ep_dt = ep_stamp - prev

        # records: index 0 = the state before this call (if any), then one per epoch
        d = self.model.dim
        Xr = np.empty((E + 1, d))
        om = self.model.out
        no = om.stop - om.start
        Pr = np.empty((E + 1, no, no))
        Xr[0] = self.x
        Pr[0] = self.P[om, om]
        Plist: list[np.ndarray] = []
        starts_l, size_l, mask_l, dt_l = starts.tolist(), ep_size.tolist(), ep_mask.tolist(), ep_dt.tolist()
        stamp_l = ep_stamp.tolist()
        fast = self.params.fast_path and self.n < 63
        e = 0
        while e < E:
            if self.periodic is not None:
                run = self._run_length(e, ep_dt, ep_mask)
                if run:
                    X, ns, nc = run_periodic(self.periodic, self.x, self.phase, y, starts[e:e + run], self.n)
                    Xr[e + 1:e + 1 + run] = X
                    p = self.periodic.p
                    Pww = np.stack([P[om, om] for P in self.periodic.P_post])   # out block
                    if p == 1:
                        Pr[e + 1:e + 1 + run] = Pww[0]
                    else:
                        Pr[e + 1:e + 1 + run] = Pww[(self.phase + np.arange(run)) % p]
                    self.nis_sum += ns
                    self.nis_cnt += nc
                    if self.recorder is not None:
                        Plist.extend(self.periodic.P_post[(self.phase + r) % p] for r in range(run))
                    self.phase = (self.phase + run) % p
                    self.x = X[-1].copy()
                    self.P = self.periodic.P_post[(self.phase - 1) % p].copy()
                    self.fast_epochs += run
                    e += run
                    self.t_last = int(ep_stamp[e - 1])
                    continue
                self.periodic = None
                self.monitor.reset()
            # exact epoch
            s0, sz, mask, dt_ns = starts_l[e], size_l[e], mask_l[e], dt_l[e]
            H, R, sens = self._hr(mask)
            Phi = None
            if dt_ns:
                Phi, Qd = self._transition(dt_ns)
                if Phi is None:
                    self.P = self.P + Qd
                else:
                    self.x = Phi @ self.x
                    self.P = Phi @ self.P @ Phi.T + Qd
            self.x, self.P, K, nu, S, Sinv = update_with_inverse(self.x, self.P, H, R,
                                                                 y[s0:s0 + sz].reshape(-1), inverse=sz == 1)
            if sz == 1:
                blocks = Sinv[None]
                i0 = sens[0]
                self.nis_sum[i0] += float(nu @ Sinv @ nu)
                self.nis_cnt[i0] += 1
            else:
                ar = np.arange(sz)
                blocks = np.linalg.inv(S.reshape(sz, 3, sz, 3)[ar, :, ar, :])
                v = nu.reshape(-1, 3)
                idx = list(sens)
                self.nis_sum[idx] += np.einsum('ka,kab,kb->k', v, blocks, v)
                self.nis_cnt[idx] += 1
            Xr[e + 1] = self.x
            Pr[e + 1] = self.P[om, om]
            if self.recorder is not None:
                Plist.append(self.P)
            self.t_last = stamp_l[e]
            self.exact_epochs += 1
            if fast:
                per = self.monitor.push((dt_ns, mask), (sens, K, H, blocks, self.P, Phi), self.P)
                if per is not None:
                    self.periodic = per
                    self.phase = 0
            e += 1
        if self.recorder is not None and E:
            self.recorder.append((ep_stamp.copy(), Xr[1:].copy(), Plist))
        return self._emit(watermark_ns, t_prev, sensor, starts, ep_stamp, ep_mask, Xr, Pr, acc_body,
                          ref_t, infl)

    def _accel_weights(self, pattern: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Inverse-variance weights of the body-frame accelerometers in ``pattern`` (cached): the
        covariance C = (Σ Λ_i)⁻¹, the sensors used, and W (3·n_used, 3) with acc = lat @ W."""
        key = pattern.tobytes()
        hit = self._acc_w.get(key)
        if hit is None:
            info = self.accel_info[pattern]
            C = np.linalg.inv(info.sum(axis=0))
            Wt = np.einsum('ab,ibc->iac', C, info)            # (n_used, 3, 3)
            hit = self._acc_w[key] = (C, np.flatnonzero(pattern), Wt.transpose(1, 0, 2).reshape(3, -1).T)
        return hit

    def _extrapolate(self, X: np.ndarray, Pout: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ν and its covariance predicted dt seconds past the records (X full state, Pout the
        out-block of P): Φ = I, or with the acceleration state ν + dt·α."""
        m = self.model
        om = m.omega
        q = m.Qc[om, om]
        if not m.accel_state:
            cov = Pout.copy()
            if np.any(dt):
                cov += q[None] * dt[:, None, None]
            return X[:, om], cov
        d = dt[:, None, None]
        w = X[:, om] + dt[:, None] * X[:, m.alpha]
        Pnn, Pna, Pan, Paa = Pout[:, :3, :3], Pout[:, :3, 3:], Pout[:, 3:, :3], Pout[:, 3:, 3:]
        qj = m.jerk_density ** 2
        cov = Pnn + d * (Pna + Pan) + d ** 2 * Paa + q[None] * d + qj * d ** 3 / 3 * np.eye(3)[None]
        return w, cov

    def _order_filter(self, sensor, body, gyro, accel) -> tuple[np.ndarray, np.ndarray]:
        """Drop late samples (before the last processed stamp or an emitted output), duplicates, NaN;
        returns (keep, the finite rows)."""
        M = sensor.size
        fin = _finite_rows(gyro, accel)
        keep = fin.copy()
        if not keep.all():
            np.add.at(self.nonfinite, sensor[~keep], 1)
        keep &= body > 0     # a zero or negative stamp (an unset header): dropped, in 'dropped'
        if M:
            order_ok = np.ones(M, dtype=bool)
            order_ok[1:] = (body[1:] > body[:-1]) | ((body[1:] == body[:-1]) & (sensor[1:] > sensor[:-1]))
            if not order_ok.all():
                raise ValueError('samples must be sorted by (body stamp, sensor) without duplicates; '
                                 'sort them with FusionEngine.body_stamp first')
            lo = self.t_last
            if lo is not None:
                keep &= body >= lo
                # a sensor already updated at the last epoch's stamp cannot be updated there again
                keep &= ~((body == lo) & self._in_last_epoch(sensor))
            if self.last_emitted is not None:
                keep &= body > self.last_emitted
        if not keep.all():
            np.add.at(self.dropped, sensor[~keep], 1)
        return keep, fin

    def _detect(self, sensor, body, gyro, accel, keep, fin) -> tuple:
        """Fault detection and isolation of order-checked samples (``keep``; ``fin``: the finite
        rows): the samples the detector sees, their finiteness, its accept mask and covariance
        inflation.

        Rejected samples never enter the filter; NaN/Inf samples (dropped by the order check) are
        shown to the detector too (in a row, they exclude)."""
        seen = keep | (~fin & ((body > self.t_last) if self.t_last is not None else True))
        if not seen.all():
            sensor, body, gyro, accel, fin = sensor[seen], body[seen], gyro[seen], accel[seen], fin[seen]
        zb = _rotate(self.model.rot, sensor, gyro - self.gyro_bias[sensor])
        ok, inf = self.faults.screen(sensor, body, gyro, zb, bad=~fin)
        return sensor, body, gyro, accel, fin, ok, inf

    def _in_last_epoch(self, sensor: np.ndarray) -> np.ndarray:
        return self.last_stamp[sensor] == self.t_last

    def _run_length(self, e: int, ep_dt: np.ndarray, ep_mask: np.ndarray) -> int:
        per = self.periodic
        p = per.p
        ph = (self.phase + np.arange(ep_dt.size - e)) % p
        kdt = np.array([k[0] for k in per.keys], dtype=np.int64)
        kmask = np.array([k[1] for k in per.keys], dtype=np.int64)
        ok = (ep_dt[e:] == kdt[ph]) & (ep_mask[e:] == kmask[ph])
        bad = np.flatnonzero(~ok)
        return int(bad[0]) if bad.size else int(ok.size)

    def _emit(self, watermark_ns, t_prev, sensor, starts, ep_stamp, ep_mask, Xr, Pr, acc_body,
              ref_t=None, infl=None) -> EstimateBatch:
        """Outputs at every pending time ≤ watermark, from the records (state after each epoch).

        Reference mode: at every (order-checked) sample time of the reference sensor, also when
        the fault detector rejected that sample (the estimate is then extrapolated)."""
        n = self.n
        E = starts.size
        if self.t_last is None:
            return EstimateBatch.empty(n)
        wm = self.t_last if watermark_ns is None else max(int(watermark_ns), self.t_last)
        if watermark_ns is None and ref_t is not None and ref_t.size:
            wm = max(wm, int(ref_t[-1]))
        if self.params.output_mode == 'reference':
            ref = self.params.reference_sensor
            out_t = ep_stamp[(ep_mask >> ref) & 1 == 1] if ref_t is None else ref_t
            if self.last_emitted is not None:
                out_t = out_t[out_t > self.last_emitted]
            if t_prev is None:
                out_t = out_t[out_t >= (ep_stamp[0] if E else self.t_last)]
        else:
            # grid k·period in exact integer arithmetic: period = num/den ns (den ≤ 1000)
            per = Fraction(10 ** 9) / Fraction(self.params.output_rate_hz).limit_denominator(10 ** 6)
            per = per.limit_denominator(1000)
            num, den = per.numerator, per.denominator
            if self.next_grid is None:
                self.next_grid = -((-int(ep_stamp[0]) * den) // num)       # ceil(t0 / period)
            k1 = (wm * den) // num
            ks = np.arange(self.next_grid, k1 + 1, dtype=np.int64)
            out_t = (ks // den) * num + ((ks % den) * num) // den
            if ks.size:
                self.next_grid = int(ks[-1]) + 1
        out_t = out_t[out_t <= wm]
        K = out_t.size
        # accel carry state -> per-epoch latest sample of each sensor
        acc_prev, seen_prev = self.accel_last.copy(), self.accel_seen.copy()
        rec = np.searchsorted(ep_stamp, out_t, side='right')   # record index: 0 = before this call
        # latest accelerometer sample of each sensor as of each record (forward fill)
        lat = np.empty((K, n, 3))
        have = np.empty((K, n), dtype=bool)
        full = (1 << n) - 1
        sync = bool(K and E and sensor.size == n * E and np.all(ep_mask == full) and rec.min() >= 1)
        if sync:   # every epoch holds every sensor: the latest samples are the epoch's own
            lat[:] = acc_body.reshape(E, n, 3)[rec - 1]
            have[:] = True
        if sync and E == 1:   # one epoch of every sensor, in sensor order
            self.accel_last[:] = acc_body
            self.accel_seen[:] = True
        elif sensor.size:   # each sensor's last sample
            u, first_rev = np.unique(sensor[::-1], return_index=True)
            self.accel_last[u] = acc_body[sensor.size - 1 - first_rev]
            self.accel_seen[u] = True
        if K and not sync:
            ep_of_sample = np.repeat(np.arange(E), np.diff(np.append(starts, sensor.size)))
        for i in range(n if K and not sync else 0):
            sel = np.flatnonzero(sensor == i)
            idx = np.full(E + 1, -1, dtype=np.int64)
            idx[ep_of_sample[sel] + 1] = sel
            np.maximum.accumulate(idx, out=idx)
            li = idx[rec]
            okp = li >= 0
            lat[:, i] = np.where(okp[:, None], acc_body[np.maximum(li, 0)] if sel.size else 0.0,
                                 acc_prev[i])
            have[:, i] = okp | seen_prev[i]
        if K == 0:
            return EstimateBatch.empty(n)
        rec_stamp = np.concatenate([[t_prev if t_prev is not None else 0], ep_stamp]).astype(np.int64)
        dtp = (out_t - rec_stamp[rec]) * 1e-9
        Xo = Xr[rec]
        omega, cov = self._extrapolate(Xo, Pr[rec], dtp)
        if self.sigma_c:
            cov += (self.sigma_c ** 2) * _EYE3
        if infl is not None:     # an unisolated fault (2 active sensors): see core/faults.py
            b_s, inf, inf0 = infl
            li = np.searchsorted(b_s, out_t, side='right') - 1
            add = np.where((li >= 0)[:, None], inf[np.maximum(li, 0)], inf0[None])
            cov += add[:, :, None] * _EYE3
        biases = (Xo @ self.bias_full.reshape(3 * n, -1).T).reshape(K, n, 3) + self.gyro_bias[None]
        acc = np.zeros((K, 3))
        acov = np.zeros((K, 3, 3))
        patterns = [np.ones(n, dtype=bool)] if have.all() else np.unique(have, axis=0)
        for pattern in patterns:
            rows = np.flatnonzero((have == pattern).all(axis=1))
            if not pattern.any():
                acov[rows] = np.eye(3) * 1e6    # no accelerometer sample yet: unknown
                continue
            C, used, Wf = self._accel_weights(pattern)
            if rows.size == K and used.size == n:
                acc = lat.reshape(K, -1) @ Wf
            else:
                acc[rows] = lat[rows][:, used].reshape(rows.size, -1) @ Wf
            acov[rows] = C
        self.last_emitted = int(out_t[-1])
        return EstimateBatch(stamp_ns=out_t.astype(np.int64), omega=omega.copy(), omega_cov=cov,
                             accel=acc, accel_cov=acov, biases=biases)


_EYE3 = np.eye(3)


def _rotate(rot: np.ndarray, sensor: np.ndarray, v: np.ndarray) -> np.ndarray:
    """rot[sensor[k]] @ v[k] for every sample: one einsum for a few samples (a live epoch), one
    matrix product per sensor for many (an offline block)."""
    n = rot.shape[0]
    if sensor.size <= 4 * n:
        return np.einsum('kab,kb->ka', rot[sensor], v)
    ident = [bool((rot[i] == _EYE3).all()) for i in range(n)]
    if all(ident):          # an array mounted alike (the usual board): nothing to turn
        return v.copy()
    out = np.empty_like(v)
    for i in range(n):
        sel = sensor == i
        out[sel] = v[sel] if ident[i] else v[sel] @ rot[i].T
    return out


def merge_samples(engine: FusionEngine, series: Sequence) -> tuple[np.ndarray, ...]:
    """Concatenate N ImuSeries (sensor i = series[i]) and sort by (body stamp, sensor).

    Returns (sensor, header stamp, gyro, accel, body stamp), ready for :meth:`FusionEngine.process`.
    Duplicate (body stamp, sensor) samples are kept once (the first in log order).
    """
    return _merge(engine, series)[:5]


def _merge(engine: FusionEngine, series: Sequence) -> tuple:
    """:func:`merge_samples` plus the sample index of every epoch start when known (else None).

    Inputs stamped in lock step (the same strictly increasing body stamps on every sensor, as a
    synchronously sampled array gives) are interleaved without a sort; anything else takes the
    sort by (body stamp, sensor) below. Both give the same arrays.
    """
    n = engine.n
    if len(series) != n:
        raise ValueError(f'expected {n} series, got {len(series)}')
    sts = [np.asarray(x.stamp_ns, dtype=np.int64) for x in series]
    bodies = [st + engine.offsets_ns[i] for i, st in enumerate(sts)]   # = engine.body_stamp
    sync = _lockstep(bodies)
    if sync:
        L = bodies[0].size
        s = np.tile(np.arange(n, dtype=np.int64), L)
        st = np.stack(sts, axis=1).reshape(-1)
        g, a = _interleave([x.gyro for x in series]), _interleave([x.accel for x in series])
        body = np.repeat(bodies[0], n)
        return s, st, g, a, body, np.arange(0, L * n, n)
    s = np.concatenate([np.full(len(x), i, dtype=np.int64) for i, x in enumerate(series)])
    st = np.concatenate(sts)
    body = np.concatenate(bodies)
    if body.size and n < 64 and int(body.max()) - int(body.min()) < (1 << 56):
        key = body - body.min()
        key <<= 6
        key |= s
        o = np.argsort(key, kind='stable')   # each series is mostly sorted: timsort merges the runs
        del key
    else:
        o = np.lexsort((s, body))
    g = np.concatenate([x.gyro for x in series])
    a = np.concatenate([x.accel for x in series])
    s, st, body = s[o], st[o], body[o]
    g, a = np.take(g, o, axis=0), np.take(a, o, axis=0)
    if s.size > 1:
        dup = np.zeros(s.size, dtype=bool)
        dup[1:] = (body[1:] == body[:-1]) & (s[1:] == s[:-1])
        if dup.any():
            for i in np.unique(s[dup]):
                engine.input_counts[int(i)]['duplicates'] += int(np.sum(s[dup] == i))
            keep = ~dup
            s, st, g, a, body = s[keep], st[keep], g[keep], a[keep], body[keep]
    return s, st, g, a, body, None


def _finite_rows(gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """Rows where every gyro and accel value is finite (column-wise: numpy's reductions along a
    short last axis are several times slower)."""
    f = np.isfinite(gyro) & np.isfinite(accel)
    return f[:, 0] & f[:, 1] & f[:, 2]


def _interleave(rows: Sequence[np.ndarray]) -> np.ndarray:
    """Row k of every array, in turn: ``np.stack(rows, axis=1).reshape(-1, C)``, copying whole rows."""
    v = [np.asarray(r) for r in rows]
    dt = np.result_type(*v)
    c = v[0].shape[1]
    if all(r.dtype == dt and r.ndim == 2 and r.shape[1] == c and r.flags.c_contiguous for r in v):
        row = np.dtype([('r', dt, (c,))])      # one item per row: a row is copied as one block
        return np.stack([r.view(row).reshape(-1) for r in v], axis=1).view(dt).reshape(-1, c)
    out = np.empty((v[0].shape[0], len(v), c), dtype=dt)
    for i, r in enumerate(v):
        out[:, i] = r
    return out.reshape(-1, c)


def _lockstep(bodies: Sequence[np.ndarray]) -> bool:
    """True if every sensor has the same strictly increasing body stamps (and there are some)."""
    b0 = bodies[0]
    if b0.size == 0 or any(b.size != b0.size for b in bodies):
        return False
    if not (b0[1:] > b0[:-1]).all():
        return False
    return all(np.array_equal(b, b0) for b in bodies[1:])


@dataclass
class _Part:
    """A slice of one input series (stamps, gyro, accel) for :func:`fuse_all`."""

    stamp_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


def screen_inputs(engine: FusionEngine, series: Sequence) -> list[list[_Part]]:
    """Offline input checks, in log order, counted in ``engine.input_counts`` per sensor:

    - zero or negative stamps: dropped ('bad_stamps');
    - a stamp more than ``reset_on_backwards_s`` before the previous one (a restarted bag or sim
      time): the series is cut there into segments; segment k of every series is fused after
      segment k-1, and the engine resets with a warning ('restarts');
    - smaller backwards steps (out-of-order messages): sorted ('out_of_order');
    - a rate that differs from the calibration's by > 10 % (median over a segment's first or
      second half): a warning (the measurement noise assumes the calibrated rate).
    Returns the segments of each series.
    """
    thr = int(round(engine.params.reset_on_backwards_s * 1e9))
    segs: list[list[_Part]] = []
    for i, x in enumerate(series):
        st = np.asarray(x.stamp_ns, dtype=np.int64)
        g, a = np.asarray(x.gyro, float), np.asarray(x.accel, float)
        good = st > 0
        c = engine.input_counts[i]
        bad = st.size - int(np.count_nonzero(good))
        c['bad_stamps'] += bad
        if bad:
            st, g, a = st[good], g[good], a[good]
        d = np.diff(st)
        back = d < 0
        if back.any():
            cut = np.flatnonzero(d < -thr) + 1
            c['restarts'] += int(cut.size)
            c['out_of_order'] += int(np.count_nonzero(back & (d >= -thr)))
        else:
            cut = np.zeros(0, np.int64)
        bounds = np.r_[0, cut, st.size]
        parts = [_Part(st[b0:b1], g[b0:b1], a[b0:b1]) for b0, b1 in zip(bounds[:-1], bounds[1:], strict=True)]
        segs.append(parts)
        rate = engine.cal.sensors[i].rate_hz
        name = engine.cal.sensors[i].name
        for b0, b1, p in zip(bounds[:-1].tolist(), bounds[1:].tolist(), parts, strict=True):
            h = len(p) // 2
            for q0, q1 in ((b0, b0 + h), (b0 + h, b1)):
                dd = _sorted_steps(st, d, back, q0, q1)
                dd = dd[dd > 0]
                if dd.size >= 10:
                    r = 1e9 / _median(dd)
                    if abs(r / rate - 1) > 0.1:
                        engine.warn(f'sensor {name}: rate {r:.4g} Hz in part of the input, the '
                                    f'calibration says {rate:.4g} Hz (noise model assumes the latter)')
                        break
    return segs


def _sorted_steps(st: np.ndarray, d: np.ndarray, back: np.ndarray, q0: int, q1: int) -> np.ndarray:
    """``np.diff(np.sort(st[q0:q1]))``; the steps ``d = np.diff(st)`` as they are if that part is sorted."""
    if q1 - q0 < 2:
        return d[:0]
    if not back[q0:q1 - 1].any():
        return d[q0:q1 - 1]
    return np.diff(np.sort(st[q0:q1]))


def _median(v: np.ndarray) -> float:
    """``float(np.median(v))`` (a constant ``v``, the usual steady rate, without the partition)."""
    lo, hi = v.min(), v.max()
    if lo == hi:
        return float(np.median(v[:1]))
    return float(np.median(v))


def fuse_all(engine: FusionEngine, series: Sequence, chunk_epochs: int = 200_000,
             progress=None, screen_ahead: bool = False) -> EstimateBatch:
    """Offline: feed all samples in order, in chunks cut between epochs; ``progress(done, total)``.

    The inputs are screened first (:func:`screen_inputs`): a restarted series is fused segment
    by segment (the engine resets at each restart; the output's stamps then jump back too).

    ``screen_ahead``: on a long record, the fault screening runs one chunk ahead in a forked
    child (:mod:`~virtual_gyro.core.screen_ahead`), with the same decisions and end state."""
    segs = screen_inputs(engine, series)
    k = max(len(p) for p in segs) if segs else 0
    if k > 1:
        outs = [_fuse_sorted(engine, [p[j] if j < len(p) else _Part(np.zeros(0, np.int64), np.zeros((0, 3)),
                                                                     np.zeros((0, 3))) for p in segs],
                             chunk_epochs, progress) for j in range(k)]
        return EstimateBatch.concat(outs)
    return _fuse_sorted(engine, [p[0] for p in segs], chunk_epochs, progress, screen_ahead)


#: fewest samples for which :func:`fuse_all`'s ``screen_ahead`` forks (below, a fork costs more)
SCREEN_AHEAD_MIN_SAMPLES = 200_000
#: epochs per chunk when screening ahead: the filter waits for the child's first chunk only
SCREEN_AHEAD_CHUNK_EPOCHS = 20_000


def _fuse_sorted(engine: FusionEngine, series: Sequence, chunk_epochs: int, progress,
                 screen_ahead: bool = False) -> EstimateBatch:
    s, st, g, a, body, starts = _merge(engine, series)
    M = s.size
    if M == 0:
        return EstimateBatch.empty(engine.n)
    ahead = screen_ahead and engine.faults.cfg.enabled and M >= SCREEN_AHEAD_MIN_SAMPLES
    if ahead:
        chunk_epochs = min(chunk_epochs, SCREEN_AHEAD_CHUNK_EPOCHS)
    cuts = np.flatnonzero(np.diff(body) != 0) + 1 if starts is None else starts[1:]
    bounds = np.r_[0, cuts[chunk_epochs - 1::chunk_epochs], M]
    bounds = np.unique(bounds)
    if ahead:
        from virtual_gyro.core import screen_ahead as sa
        before = copy.deepcopy(engine)
        remote = None
        try:
            remote = sa.start(engine, s, g, a, body, bounds)
            engine.faults = remote
            out = _fuse_chunks(engine, s, st, g, a, bounds, progress)
            engine.faults = remote.finish()
            return out
        except sa.ScreenAheadFailed as e:
            if remote is not None:
                remote.close()
            vars(engine).clear()
            vars(engine).update(vars(before))
            engine.warn(f'{e}; fusing in one process')
    return _fuse_chunks(engine, s, st, g, a, bounds, progress)


def _fuse_chunks(engine: FusionEngine, s, st, g, a, bounds: np.ndarray, progress) -> EstimateBatch:
    M = s.size
    parts = []
    for i, j in zip(bounds[:-1], bounds[1:], strict=True):
        parts.append(engine.process(s[i:j], st[i:j], g[i:j], a[i:j]))
        if progress is not None:
            progress(int(j), int(M))
    return EstimateBatch.concat(parts)


def smooth_all(cal: Calibration, params: FusionParams, series: Sequence) -> EstimateBatch:
    """Offline Rauch-Tung-Striebel smoothing of the whole record; same output times.

    The model uses ``params.smooth_omega_noise_density`` for ω (the smoother has no lag to fear).

    Runs the causal filter with a recorder, then the backward pass over the epochs:
    P⁻_{k+1} = Φ P_k Φᵀ + Q_d, C_k = P_k Φᵀ (P⁻_{k+1})⁻¹, x̂_k = x_k + C_k (x̂_{k+1} - Φ x_k),
    P̂_k = P_k + C_k (P̂_{k+1} - P⁻_{k+1}) C_kᵀ (Φ = I for the random-walk rate model).
    In the steady state P_k repeats per phase, so C_k is computed once per (phase, Δ). Output
    between epochs (rate mode) uses the same formula for the intermediate time.
    """
    from dataclasses import replace
    eng = FusionEngine(cal, replace(params, omega_noise_density=params.smooth_omega_noise_density))
    eng.recorder = []
    causal = fuse_all(eng, series)
    if not eng.recorder or len(causal) == 0:
        return causal
    stamps = np.concatenate([r[0] for r in eng.recorder])
    X = np.concatenate([r[1] for r in eng.recorder])
    Ps = [P for r in eng.recorder for P in r[2]]
    E = stamps.size
    m = eng.model
    om = m.omega
    eye = np.eye(m.dim)
    Xs = X.copy()
    Pss = np.empty((E, 3, 3))
    Pcur = Ps[-1]
    Pss[-1] = Pcur[om, om]
    cache: dict = {}
    for k in range(E - 2, -1, -1):
        dt_ns = int(stamps[k + 1] - stamps[k])
        key = (id(Ps[k]), dt_ns)
        cp = cache.get(key)
        if cp is None:
            Phi, Qd = eng._transition(dt_ns) if dt_ns else (None, np.zeros_like(m.Qc))
            Phi = eye if Phi is None else Phi
            Pp = Phi @ Ps[k] @ Phi.T + Qd
            C = np.linalg.solve(Pp, Phi @ Ps[k]).T          # P_k Φᵀ (P⁻_{k+1})⁻¹
            cp = (C, Pp, Phi)
            if len(cache) > 4096:
                cache.clear()
            cache[key] = cp
        C, Pp, Phi = cp
        Xs[k] = X[k] + C @ (Xs[k + 1] - Phi @ X[k])
        Pcur = Ps[k] + C @ (Pcur - Pp) @ C.T
        Pss[k] = Pcur[om, om]
    # outputs at the causal output times
    e = np.searchsorted(stamps, causal.stamp_ns, side='right') - 1
    omega = Xs[e][:, om].copy()
    cov = Pss[e].copy()
    d1 = (causal.stamp_ns - stamps[e]) * 1e-9
    for k in np.flatnonzero((d1 > 0) & (e < E - 1)):
        j = e[k]
        t1 = int(causal.stamp_ns[k] - stamps[j])
        t2 = int(stamps[j + 1] - causal.stamp_ns[k])
        P1, Q1 = m.transition(t1 * 1e-9)
        P2, Q2 = m.transition(t2 * 1e-9)
        P1 = eye if P1 is None else P1
        P2 = eye if P2 is None else P2
        xt_prior = P1 @ X[j]
        Pt = P1 @ Ps[j] @ P1.T + Q1
        C = np.linalg.solve(P2 @ Pt @ P2.T + Q2, P2 @ Pt).T
        xt = xt_prior + C @ (Xs[j + 1] - P2 @ xt_prior)
        omega[k] = xt[om]
        # bounded by the larger neighbouring smoothed covariance plus the random walk of ν meanwhile
        cov[k] = np.maximum(Pss[j], Pss[j + 1]) + Q1[om, om] if t1 <= t2 else \
            np.maximum(Pss[j], Pss[j + 1]) + Q2[om, om]
    cov = cov + (eng.sigma_c ** 2) * np.eye(3)[None]
    biases = (Xs[e] @ eng.bias_full.reshape(3 * eng.n, -1).T).reshape(len(e), eng.n, 3) + eng.gyro_bias[None]
    return EstimateBatch(stamp_ns=causal.stamp_ns, omega=omega, omega_cov=cov, accel=causal.accel,
                         accel_cov=causal.accel_cov, biases=biases)


def _make_detector(cal: Calibration, params: FusionParams, model: Model):
    """The :class:`~virtual_gyro.core.faults.FaultDetector` of these parameters and calibration."""
    from virtual_gyro.core.faults import FLICKER, FaultConfig, FaultDetector
    cfg = FaultConfig(
        enabled=params.fault_detection, false_alarm_probability=params.fault_false_alarm_probability,
        window_samples=params.fault_window_samples, baseline_s=params.fault_baseline_s,
        spike_count=params.fault_spike_count, stuck_samples=params.fault_stuck_samples,
        saturation_samples=params.fault_saturation_samples,
        readmit_samples=params.fault_readmit_samples,
        readmit_probability=params.fault_readmit_probability,
        max_angular_accel=params.fault_max_angular_accel,
        scale_factor_tolerance=params.fault_scale_factor_tolerance,
        timing_tolerance_s=params.fault_timing_tolerance_s, gyro_range=params.gyro_range_rad_s)
    tb = params.fault_baseline_s
    B = np.array([s.gyro.bias_instability for s in cal.sensors])
    Rr = np.array([s.gyro.rate_ramp for s in cal.sensors])
    drift = (model.K_eff ** 2 * tb + 2 * FLICKER * B ** 2 + (Rr * tb) ** 2).max(axis=1)
    rate = np.array([s.rate_hz for s in cal.sensors], float)
    white = np.sqrt(np.einsum('naa->na', model.R) / rate[:, None])   # N_w: N and Q (build_model)
    return FaultDetector(model.rot, white, rate, drift,
                         np.array([s.gyro.quantization for s in cal.sensors]), cfg)
