"""The helper math of bench/motion.py (issue 15's motion bench): lag, interpolated mean, truth rate.

Not the bars themselves (those are measurements, printed by the bench): only that the yardsticks
measure what they say.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'bench'))

import motion_scenarios as S  # noqa: E402

from virtual_gyro.core.model import calibration_from_simulation  # noqa: E402
from virtual_gyro.core.simulation_config import ProfileConfig, SinusoidComponent  # noqa: E402
from virtual_gyro.core.simulator import SimulationConfig, simulate_array  # noqa: E402

#: Hz, rad/s: a sum of sinusoids like config/simulate_dynamic4.yaml's (integer cycles in 60 s)
_COMPONENTS = [SinusoidComponent(0, 0.35, 0.1), SinusoidComponent(0, 0.09, 1.0, 0.5),
               SinusoidComponent(1, 0.26, 0.2, 1.0), SinusoidComponent(1, 0.05, 2.0),
               SinusoidComponent(2, 0.52, 0.05, 1.6), SinusoidComponent(2, 0.14, 0.5, 0.8)]


def _shifted(rate_hz: float, d: float, duration: float = 60.0):
    prof = ProfileConfig(kind='dynamic', components=_COMPONENTS)
    t = np.arange(int(duration * rate_hz)) / rate_hz
    h = 1e-5
    wdot = (prof.omega(t + h) - prof.omega(t - h)) / (2 * h)
    return prof.omega(t - d) - prof.omega(t), wdot


def test_lag_of_a_time_shifted_signal():
    """e = ω(t - d) - ω(t) gives d back at any sampling rate: for one sinusoid of angular
    frequency Ω the estimate is sin(Ωd)/Ω = d (1 - (Ωd)²/6 + ...), at 2 Hz and d = 3 ms a bias of
    2.4e-4·d; over whole cycles of every component the cross terms vanish. 1e-3·d holds it."""
    for rate in (50.0, 100.0, 200.0, 333.0):
        for d in (3e-3, -1e-3, 0.0):
            e, wdot = _shifted(rate, d)
            assert abs(S.lsq_lag_s(e, wdot) - d) <= 1e-3 * abs(d) + 1e-12, (rate, d)


def test_lag_with_noise_within_its_statistics():
    """Plus white noise σ: the least-squares estimate scatters by σ/√Σω̇² (1σ); 5σ bounds it."""
    rng = np.random.default_rng(7)
    e, wdot = _shifted(100.0, 2e-3)
    sigma = 1e-3                                     # rad/s, ~200 °/h per sample
    lag = S.lsq_lag_s(e + sigma * rng.standard_normal(e.shape), wdot)
    assert abs(lag - 2e-3) <= 5 * sigma / math.sqrt(np.sum(wdot ** 2)) + 1e-3 * 2e-3, lag
    assert math.isnan(S.lsq_lag_s(e, np.zeros_like(wdot)))


def _noise_free_array(profile: ProfileConfig):
    """S1's layout (random mountings, clock offsets, phases, turn-on biases), without noise or drops
    (a drop doubles a sample gap)."""
    d = S.array_config(5, 10.0, S.S1_RATES, 0.0, 0.0)
    d['defaults']['gyro'] = {'noise_density': 0.0, 'bias_instability': 0.0, 'random_walk': 0.0,
                             'rate_ramp': 0.0, 'quantization': 0.0, 'lsb': 0.0,
                             'turn_on_bias_deg_per_s': 0.05}
    cfg = SimulationConfig.from_dict(d)
    cfg.profile = profile
    sim = simulate_array(cfg)
    return sim, calibration_from_simulation(sim)


def test_interpolated_mean_is_exact_for_a_linear_rate():
    """ω linear in time: every sensor's linear interpolation is exact, so the mean of the rotated,
    bias-corrected, offset-corrected sensors is the truth to rounding (≪ the 1e-3 rad/s biases and
    the 5 ms × 0.5 rad/s² offsets a mistake in any of them would leave)."""
    t = np.array([0.0, 11.0])
    w = np.array([[0.1, -0.2, 0.3], [5.6, 0.2, -2.0]])           # 0.5, 0.04, -0.2 rad/s²
    sim, cal = _noise_free_array(ProfileConfig(kind='file', file='(linear)', file_t=t, file_omega=w))
    assert max(float(np.abs(c.gyro.bias).max()) for c in cal.sensors) > 1e-4   # the biases matter
    start = int(round(sim.config.start_time_s * 1e9))
    q = start + np.arange(int(0.5e9), int(9.5e9), int(3.7e6))   # not on any sensor's grid
    got = S.interpolated_mean(cal, sim.sensors, q)
    want = sim.config.profile.omega((q - start) * 1e-9)
    assert np.abs(got - want).max() < 1e-9


def test_interpolated_mean_of_sinusoids_within_the_interpolation_bound():
    """Sinusoids: the linear interpolation of sensor i errs by at most h_i²/8·max|ω̈|₂ on each axis
    of its own frame (h_i its sample period), so by √3 times that in norm, in any frame; the mean
    of the 4 sensors by the mean of their bounds. |ω̈|₂ ≤ (Σ_a W_a²)^½, W_a = Σ A Ω² on axis a."""
    prof = ProfileConfig(kind='dynamic', components=_COMPONENTS)
    sim, cal = _noise_free_array(prof)
    start = int(round(sim.config.start_time_s * 1e9))
    q = start + np.arange(int(0.5e9), int(9.5e9), int(3.7e6))
    err = S.interpolated_mean(cal, sim.sensors, q) - prof.omega((q - start) * 1e-9)
    wdd = math.sqrt(sum(sum(c.amplitude * (2 * math.pi * c.frequency) ** 2 for c in _COMPONENTS
                            if c.axis == a) ** 2 for a in range(3)))
    bound = math.sqrt(3) * np.mean([(1.0 / f) ** 2 / 8 for f in S.S1_RATES]) * wdd
    assert np.abs(err).max() <= bound, (np.abs(err).max(), bound)
    assert np.abs(err).max() > 0.05 * bound     # the bound is not vacuous: interpolation does err


def test_truth_rate_is_the_profile_derivative():
    """The central difference ±0.1 ms of a sinusoid is Ω cos(·) (1 - (Ωh)²/6): 3e-7 relative at 2 Hz,
    the rounding of ω/(2h) ~1e-12 rad/s²; 1e-5 of the peak holds both with room."""
    scn = S.build('S1', seed=3, duration=3.0)
    prof = scn.sim.config.profile
    st = scn.series[0].stamp_ns
    t = scn.run_time(st)
    want = np.zeros((t.size, 3))
    for c in prof.components:
        om = 2 * math.pi * c.frequency
        want[:, c.axis] += c.amplitude * om * np.cos(om * t + c.phase)
    assert np.abs(scn.truth_rate(st) - want).max() <= 1e-5 * np.abs(want).max()
    assert np.array_equal(scn.truth(st), prof.omega(t))
