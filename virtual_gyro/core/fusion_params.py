"""Fusion parameters: :class:`FusionParams`, their parsing from YAML mappings and their validation.

The same names in the params YAML, ``fuse_bag --params`` and the node's ROS parameters; a key may
carry a unit suffix (e.g. ``_deg_per_h``, :mod:`virtual_gyro.core.units`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from virtual_gyro.core.calibration import Calibration
from virtual_gyro.core.units import split_unit_key, to_si
from virtual_gyro.errors import UserError

if TYPE_CHECKING:
    from virtual_gyro.core.faults import FaultConfig

#: used for a sensor whose calibration gives no accelerometer noise density (a typical MEMS value)
DEFAULT_ACCEL_NOISE_DENSITY = 2e-3  # m/s²/√Hz (≈ 200 µg/√Hz)


#: rad/s²/√Hz: ``omega_noise_density`` when not given, per rate model
DEFAULT_OMEGA_NOISE = {'random_walk': 0.1, 'acceleration': 1e-3, 'jerk': 1e-3}
#: the adaptive bandwidth's ladder of the drive density (core/bandwidth.py) when
#: ``motion_noise_range`` is empty: jerk (rad/s³/√Hz) for 'acceleration', snap (rad/s⁴/√Hz) for 'jerk'
DEFAULT_MOTION_NOISE_RANGE = {'acceleration': (1e-3, 1e3), 'jerk': (1e-2, 1e4)}


@dataclass(frozen=True)
class FusionParams:
    """Fusion parameters (SI). The same names in the params YAML, ``fuse_bag --params`` and the node.

    - ``omega_noise_density`` (rad/s²/√Hz): ν's own random walk, an angular-acceleration noise
      density; None = :data:`DEFAULT_OMEGA_NOISE` of the rate model (:meth:`omega_density`). With
      ``random_walk`` it sets the bandwidth (larger: less lag, less smoothing; core/predict.py).
    - ``output_mode``: 'reference' (one estimate per sample of ``reference_sensor``) or 'rate'
      (estimates on the grid k/``output_rate_hz`` of the body clock).
    - ``common_mode_bias_stddev`` (rad/s): the allowance for the unobservable common-mode bias in
      the published covariance; None = derived from the calibration.
    - ``model_mode``: 'reduced' (observable state, default) or 'paper' (the paper's un-reduced state;
      its covariance grows without bound along the common mode).
    - ``initial_bias_stddev`` (rad/s; in a file or the node best as ``initial_bias_stddev_deg_per_s``):
      the turn-on bias prior σ₀, each sensor's offset that the calibrated bias does not remove (a
      new power-up); the filter's bias prior and the fault screening's baseline prior. None = from
      the calibration (the spread of its biases; 3 °/s without biases: core/calibration_defaults.py).
      ``initial_rate_stddev`` (rad/s): the prior of ν.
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
    - ``rate_model`` (core/motion.py): 'jerk' (default: α and the jerk j after ν, j driven by
      ``snap_noise_density`` rad/s⁴/√Hz), 'acceleration' (α, driven by ``jerk_noise_density``
      rad/s³/√Hz) or 'random_walk' (the paper's ω). The motion states predict older samples of
      slower sensors forward; prior of α ``initial_accel_stddev`` rad/s².
    - ``snap_noise_density`` / ``jerk_noise_density``: None (default) = the adaptive bandwidth
      (core/bandwidth.py) over the ladder ``motion_noise_range`` [min, max] (empty: the rate model's
      :data:`DEFAULT_MOTION_NOISE_RANGE`), scored over ``bandwidth_time_constant_s`` (s) and decided
      on a grid of ``bandwidth_step_s`` (s); a number fixes the drive density.
    - ``stamp_jitter_s`` (s): every sensor's header-stamp jitter, whose rate error α·δt enters the
      measurement noise; None = estimated from each sensor's stamps (core/stamp_jitter.py).
    - ``output_delay_s`` (s): publish the estimate for t − delay with every sample up to t, a
      fixed-lag smoother (core/fixed_lag.py); 0 = the causal filter.
    - ``time_offsets_s`` (s, one per sensor) and ``rotations`` ([w, x, y, z] per sensor, flattened,
      4N numbers): override the calibration's time offsets and mountings; empty = the calibration's.
    - ``smooth_omega_noise_density`` (rad/s²/√Hz): the ω process noise of the offline RTS
      smoother (``fuse_bag --smooth``) with ``random_walk``; the motion models smooth with the
      filter's own model and bandwidth levels.
    - Fault detection and isolation (:mod:`virtual_gyro.core.faults`): ``fault_detection``;
      ``fault_false_alarm_probability`` (per sample and test; the χ²(3) threshold);
      ``fault_window_samples`` (the bias-test window W, samples of the sensor);
      ``fault_baseline_s`` (s, the residual baseline); ``fault_spike_count`` (spikes within W that
      exclude); ``fault_stuck_samples`` (identical readings that exclude; 0 = from the calibrated
      quantization, ≥ 10); ``fault_saturation_samples``; ``fault_readmit_samples`` and
      ``fault_readmit_probability`` (hysteresis); ``fault_max_angular_accel`` (rad/s², the motion
      allowance between asynchronous samples); ``fault_scale_factor_tolerance`` (the residual allowed
      per rad/s of rate: scale-factor and axis differences, 0.02 = 2%; with a calibrated
      ``gain_residual`` it is derived from that instead, core/gain_residual.py) and
      ``fault_timing_tolerance_s`` (s, the residual allowed per rad/s² of angular acceleration: lag
      and bandwidth differences), so that motion is not a fault; ``gyro_range_rad_s`` (rad/s,
      readings at ± range are saturated; None = no check); ``reset_on_backwards_s`` (s: a stamp
      this far before the last one resets the filter, a restarted bag or sim time).
    """

    omega_noise_density: float | None = None
    output_mode: str = 'reference'
    reference_sensor: int = 0
    output_rate_hz: float = 100.0
    common_mode_bias_stddev: float | None = None
    model_mode: str = 'reduced'
    initial_bias_stddev: float | None = None
    initial_rate_stddev: float = 1.0
    fold_bias_instability: bool = True
    accel_noise_density: float | None = None
    fast_path: bool = True
    fast_path_tol: float = 1e-5
    batch_synchronous: bool = True
    smooth_omega_noise_density: float = 0.01
    use_white_correlation: bool = True
    pool_noise_estimates: bool = True
    rate_model: str = 'jerk'
    jerk_noise_density: float | None = None
    snap_noise_density: float | None = None
    motion_noise_range: tuple[float, ...] = ()
    bandwidth_time_constant_s: float = 0.2
    bandwidth_step_s: float = 0.01
    stamp_jitter_s: float | None = None
    output_delay_s: float = 0.0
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

    def omega_density(self) -> float:
        """``omega_noise_density`` in force: the value given, else the rate model's default
        (0.1 for the random walk, 1e-3 beside the angular-acceleration state)."""
        if self.omega_noise_density is not None:
            return self.omega_noise_density
        return DEFAULT_OMEGA_NOISE[self.rate_model]

    def drive_density(self) -> float | None:
        """The fixed density driving the highest motion state (``jerk_noise_density`` for
        'acceleration', ``snap_noise_density`` for 'jerk'); None when it adapts."""
        return {'acceleration': self.jerk_noise_density, 'jerk': self.snap_noise_density}.get(self.rate_model)

    def drive_range(self) -> tuple[float, float]:
        """(min, max) of the adaptive ladder of the drive density."""
        if self.motion_noise_range:
            return float(self.motion_noise_range[0]), float(self.motion_noise_range[1])
        return DEFAULT_MOTION_NOISE_RANGE.get(self.rate_model, (1.0, 1.0))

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
                 'initial_accel_stddev', 'snap_noise_density', 'bandwidth_time_constant_s',
                 'bandwidth_step_s', 'fault_baseline_s', 'fault_max_angular_accel',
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
        if self.rate_model not in ('random_walk', 'acceleration', 'jerk'):
            raise bad('rate_model', f"expected 'random_walk', 'acceleration' or 'jerk', "
                                    f"got {self.rate_model!r}")
        r = self.motion_noise_range
        if r and not (len(r) == 2 and 0 < r[0] <= r[1] and math.isfinite(r[1])):
            raise bad('motion_noise_range', f'expected [min, max] with 0 < min <= max, got {list(r)!r}')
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
        for k in ('fault_scale_factor_tolerance', 'fault_timing_tolerance_s', 'stamp_jitter_s',
                  'output_delay_s'):
            v = getattr(self, k)
            if v is not None and not (math.isfinite(v) and v >= 0):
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

    def fault_config(self) -> FaultConfig:
        """The fault detector's configuration: the ``fault_*`` fields and ``gyro_range_rad_s``."""
        from virtual_gyro.core.faults import FaultConfig
        return FaultConfig(
            enabled=self.fault_detection, false_alarm_probability=self.fault_false_alarm_probability,
            window_samples=self.fault_window_samples, baseline_s=self.fault_baseline_s,
            spike_count=self.fault_spike_count, stuck_samples=self.fault_stuck_samples,
            saturation_samples=self.fault_saturation_samples,
            readmit_samples=self.fault_readmit_samples,
            readmit_probability=self.fault_readmit_probability,
            max_angular_accel=self.fault_max_angular_accel,
            scale_factor_tolerance=self.fault_scale_factor_tolerance,
            timing_tolerance_s=self.fault_timing_tolerance_s, gyro_range=self.gyro_range_rad_s)




def _coerce(key: str, value, typ, source: str):
    """``value`` as the field's type (``typ``, its annotation); a UserError naming the key otherwise."""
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
        if 'None' in t and (value is None or value == 'auto'):
            return None
        if isinstance(value, bool):
            raise TypeError
        return float(value)
    except (TypeError, ValueError):
        raise UserError(f'{source}: key {key}: expected {t.replace(" | None", " or null")}, '
                        f'got {value!r}') from None
