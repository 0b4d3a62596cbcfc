"""The simulated arrays of bench/motion.py (issue 15) and the metric helpers, pure numpy.

Scenarios (noise terms of config/simulate_dynamic4.yaml: N 0.36 °/√h, B 7.5 °/h, K 27 °/h/√h,
R 34 °/h², turn-on bias 0.05 °/s, LSB 2⁻¹⁴ rad/s; motion: its six sinusoids, 3-30 °/s at 0.05-2 Hz):

- ``S1`` mixed: 4 gyros at 50, 100, 100, 200 Hz, random mountings, sampling phases and clock
  offsets (from the seed), header stamps jittered uniformly within ±1 ms, 1 % drops, in motion.
  The simulator's ``jitter_s`` is the std of a *Gaussian* stamping error, so the uniform ±1 ms
  (std 0.58 ms) is added here to the header stamps of a run simulated without jitter.
- ``S2`` equal rates: 4 gyros at 100 Hz from separate drivers (random phases, offsets, mountings),
  Gaussian stamp jitter of std 0.2 ms (the simulator's ``jitter_s``), 0.2 % drops, the same motion.
- ``S3`` still: the paper's Table-1 array (config/simulate_table1.yaml: 16 gyros at 100 Hz, static).
- ``S4`` still → motion → still: S1's array; 20 s still, 20 s of S1's motion (raised-cosine
  ramps of 1 s at both ends), 20 s still. The truth is a tabulated profile (1 kHz, the simulator's
  ``file`` profile kind, built in memory).

The calibration is the simulation's truth (``calibration_from_simulation``: the exact noise terms,
mountings, clock offsets and turn-on biases). The truth rate is the profile itself evaluated at
any stamp (no interpolation of a truth topic).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'bench'))

import methods as M  # noqa: E402
import results as R  # noqa: E402

from virtual_gyro.core.calibration import Calibration  # noqa: E402
from virtual_gyro.core.model import calibration_from_simulation  # noqa: E402
from virtual_gyro.core.series import ImuSeries  # noqa: E402
from virtual_gyro.core.simulation_config import ProfileConfig  # noqa: E402
from virtual_gyro.core.simulator import SimulatedArray, SimulationConfig, simulate_array  # noqa: E402

SCENARIOS = ('S1', 'S2', 'S3', 'S4')
#: the fixed seed of each scenario (``--seed`` replaces all of them)
SEEDS = {'S1': 151, 'S2': 152, 'S3': 153, 'S4': 154}
#: s of simulated data per scenario (the whole bench runs in about 2 min on one core)
DURATIONS = {'S1': 60.0, 'S2': 60.0, 'S3': 300.0, 'S4': 60.0}
TITLES = {'S1': '4 gyros at 50/100/100/200 Hz, random mountings, ±1 ms jitter, 1 % drops, motion',
          'S2': '4 gyros at 100 Hz, asynchronous phases, 0.2 ms jitter, 0.2 % drops, motion',
          'S3': '16 still gyros at 100 Hz (Table 1)',
          'S4': 'S1\'s array: 20 s still, 20 s motion, 20 s still'}
#: s: the start of every record left out of the metrics (the filter's bias states settle)
WARMUP_S = 5.0
#: s: the end of every record left out (the interpolated mean needs a sample after each stamp)
END_MARGIN_S = 0.1
S1_RATES = (50.0, 100.0, 100.0, 200.0)
S1_JITTER_BOUND_S = 1e-3
S4_STILL_S, S4_MOTION_S, S4_RAMP_S = 20.0, 20.0, 1.0
#: s: half-step of the central difference giving the truth's dω/dt
_DIFF_H = 1e-4


@dataclass
class Scenario:
    """One simulated array, its true calibration, and the truth as a function of the body stamp."""

    name: str
    seed: int
    sim: SimulatedArray
    cal: Calibration
    series: list[ImuSeries]
    ref: int = 0
    #: motion envelope in [0, 1] at run times (s); None = the whole run moves (or is still: S3)
    envelope: Callable[[np.ndarray], np.ndarray] | None = None

    @property
    def start_ns(self) -> int:
        return int(round(self.sim.config.start_time_s * 1e9))

    def run_time(self, stamp_ns: np.ndarray) -> np.ndarray:
        """Seconds from the run start (the int64 difference first: no loss of ns)."""
        return (np.asarray(stamp_ns, np.int64) - self.start_ns) * 1e-9

    def truth(self, stamp_ns: np.ndarray) -> np.ndarray:
        """ω (K, 3) rad/s of the body at the body-clock stamps."""
        return self.sim.config.profile.omega(self.run_time(stamp_ns))

    def truth_rate(self, stamp_ns: np.ndarray) -> np.ndarray:
        """dω/dt (K, 3) rad/s² at the stamps: the central difference ±0.1 ms of the profile."""
        t = self.run_time(stamp_ns)
        prof = self.sim.config.profile
        return (prof.omega(t + _DIFF_H) - prof.omega(t - _DIFF_H)) / (2.0 * _DIFF_H)

    def keep(self, stamp_ns: np.ndarray) -> np.ndarray:
        """Stamps inside the evaluated window [WARMUP_S, duration - END_MARGIN_S]."""
        t = self.run_time(stamp_ns)
        return (t >= WARMUP_S) & (t <= self.sim.config.duration_s - END_MARGIN_S)

    def moving(self, stamp_ns: np.ndarray) -> np.ndarray:
        """True where the body moves (S3: never; S1, S2: always; S4: envelope > 0)."""
        if self.envelope is None:
            return np.full(np.shape(stamp_ns), self.sim.config.profile.kind != 'static')
        return self.envelope(self.run_time(stamp_ns)) > 0.0


# ---------------------------------------------------------------------------- metric helpers

def rms(e: np.ndarray) -> float:
    """√(mean e²) over samples and axes (nan for no sample)."""
    e = np.asarray(e, float)
    return float(np.sqrt(np.mean(e * e))) if e.size else math.nan


def lsq_lag_s(err: np.ndarray, wdot: np.ndarray) -> float:
    """The least-squares delay d of an output behind the truth, from e ≈ -d·dω/dt:
    d = -⟨e, ω̇⟩ / ⟨ω̇, ω̇⟩ over samples and axes (s; nan without motion)."""
    den = float(np.sum(wdot * wdot))
    return float(-np.sum(err * wdot) / den) if den > 0 else math.nan


def sigma_exceed_fraction(err: np.ndarray, cov: np.ndarray, k: float = 3.0) -> float:
    """Fraction of samples and axes with |e_a| > k·√cov_aa (cov (K, 3, 3)); Gaussian k = 3: 0.27 %."""
    if not len(err):
        return math.nan
    sd = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
    return float(np.mean(np.abs(err) > k * sd))


def interpolated_mean(cal: Calibration, series: Sequence[ImuSeries], out_ns: np.ndarray) -> np.ndarray:
    """The non-causal reference: (1/N) Σ_i lerp_i(t), lerp_i the linear interpolation of sensor i's
    R_i (y_i - b_i) (body frame, true calibrated bias) between its body stamps, at ``out_ns``."""
    out_ns = np.asarray(out_ns, np.int64)
    rates = M.body_rates(cal, series)
    t0 = min(int(b[0]) for b, _ in rates)
    q = (out_ns - t0).astype(float)
    acc = np.zeros((out_ns.size, 3))
    for body, yb in rates:
        x = (body - t0).astype(float)
        acc += np.stack([np.interp(q, x, yb[:, a]) for a in range(3)], axis=1)
    return acc / len(rates)


# ---------------------------------------------------------------------------- the arrays

def _dynamic4() -> dict:
    from virtual_gyro.tools.simulate import load_config_file
    return load_config_file(ROOT / 'config' / 'simulate_dynamic4.yaml')


def _random_rotation(rng: np.random.Generator) -> list[float]:
    """A uniformly distributed unit quaternion [w, x, y, z] (normalized Gaussian 4-vector), w ≥ 0."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    return (q if q[0] >= 0 else -q).tolist()


def _layout(rng: np.random.Generator, rates: Sequence[float]) -> list[dict]:
    """Per sensor: its rate, a random mounting, sampling phase in [0, 1/rate), clock offset ±5 ms."""
    return [{'rate_hz': float(f), 'rotation': _random_rotation(rng),
             'phase_s': float(rng.uniform(0.0, 0.999 / f)), 'time_offset_s': float(rng.uniform(-5e-3, 5e-3))}
            for f in rates]


def array_config(seed: int, duration: float, rates: Sequence[float], jitter_s: float,
                 drop: float) -> dict:
    """config/simulate_dynamic4.yaml's noise and motion on a random layout of sensors at ``rates``."""
    d = _dynamic4()
    d['defaults'] = dict(d['defaults'], jitter_s=jitter_s, drop_probability=drop)
    d.update(seed=seed, duration_s=duration, sensor_count=len(rates),
             sensors=_layout(np.random.default_rng([seed, 1]), rates))
    return d


def _uniform_jitter(series: Sequence[ImuSeries], bound_s: float, rng: np.random.Generator) -> list[ImuSeries]:
    """Header stamps + U(-bound, bound) each (integer ns); receive stamps unchanged."""
    b = int(round(bound_s * 1e9))
    return [replace(s, stamp_ns=s.stamp_ns + rng.integers(-b, b, size=len(s), endpoint=True)) for s in series]


def _scenario(name: str, seed: int, sim: SimulatedArray, jitter_bound_s: float = 0.0,
              envelope: Callable | None = None) -> Scenario:
    series = list(sim.sensors)
    if jitter_bound_s > 0:
        series = _uniform_jitter(series, jitter_bound_s, np.random.default_rng([seed, 2]))
    return Scenario(name, seed, sim, calibration_from_simulation(sim), series, envelope=envelope)


def s4_envelope(t: np.ndarray) -> np.ndarray:
    """0 still, 1 in motion, raised-cosine ramps of S4_RAMP_S inside the motion segment."""
    t = np.asarray(t, float)
    a, b = S4_STILL_S, S4_STILL_S + S4_MOTION_S
    up = np.clip((t - a) / S4_RAMP_S, 0.0, 1.0)
    down = np.clip((b - t) / S4_RAMP_S, 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(math.pi * np.minimum(up, down)))


def _gated_profile(prof: ProfileConfig, duration: float, rate_hz: float = 1000.0) -> ProfileConfig:
    """The dynamic profile times :func:`s4_envelope`, tabulated at ``rate_hz`` as a file profile."""
    t = np.arange(int(math.ceil(duration * rate_hz)) + 2) / rate_hz
    w = prof.omega(t) * s4_envelope(t)[:, None]
    return ProfileConfig(kind='file', rate=np.zeros(3), file='(S4: still, motion, still)', file_t=t,
                         file_omega=w)


def build(name: str, seed: int | None = None, duration: float | None = None) -> Scenario:
    """The scenario ``name`` (S1..S4) with its fixed seed and duration unless given."""
    seed = SEEDS[name] if seed is None else int(seed)
    dur = DURATIONS[name] if duration is None else float(duration)
    if name == 'S1':
        cfg = SimulationConfig.from_dict(array_config(seed, dur, S1_RATES, 0.0, 0.01))
        return _scenario(name, seed, simulate_array(cfg), S1_JITTER_BOUND_S)
    if name == 'S2':
        cfg = SimulationConfig.from_dict(array_config(seed, dur, (100.0,) * 4, 2e-4, 0.002))
        return _scenario(name, seed, simulate_array(cfg))
    if name == 'S3':
        return _scenario(name, seed, R.table1_sim(dur, n=16, seed=seed))
    if name == 'S4':
        cfg = SimulationConfig.from_dict(array_config(seed, dur, S1_RATES, 0.0, 0.01))
        cfg.profile = _gated_profile(cfg.profile, dur)
        return _scenario(name, seed, simulate_array(cfg), S1_JITTER_BOUND_S, envelope=s4_envelope)
    raise KeyError(name)
