"""The engine undoes each gyro's relative gain (calibration v2) before the filter (issue 16).

8 gyros with a 3 % scale-factor spread and 0.3° misalignments in motion of up to ~400 °/s. Without
the gains the fused rate errs by the array's mean gain error times the rate: ~3 %/√8 × ~150 °/s rms
≈ 1.5 °/s rms per axis. With the true gains what is left is the noise (~0.07 °/s for 8 gyros of
0.2 °/s per sample) and the filter's lag: far below half of that. The tolerance (0.5×) has a margin
of more than 5× on both sides.
"""

from __future__ import annotations

import copy

import numpy as np
from test_array_gains import MEMS_GYRO, MOTION, RATE, ROTATIONS

from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.offline import fuse_all
from virtual_gyro.core.simulator import SimulationConfig, simulate_array


def _sim():
    cfg = SimulationConfig.from_dict({
        'sensor_count': 8, 'duration_s': 60.0, 'seed': 9,
        'profile': {'type': 'dynamic', 'components': MOTION},
        'defaults': {'rate_hz': RATE, 'gyro': {**MEMS_GYRO, 'scale_factor_percent': 3.0,
                                                'misalignment_deg': 0.3}},
        'sensors': [{'rotation': q} for q in ROTATIONS]})
    return simulate_array(cfg)


def _rms_error(cal, sim) -> float:
    out = fuse_all(FusionEngine(cal, FusionParams(fault_detection=False)), sim.sensors)
    t = sim.truth.stamp_ns
    truth = np.stack([np.interp(out.stamp_ns, t, sim.truth.gyro[:, a]) for a in range(3)], axis=1)
    keep = out.stamp_ns > out.stamp_ns[0] + int(5e9)            # after the start-up transient
    return float(np.sqrt(np.mean((out.omega[keep] - truth[keep]) ** 2)))


def test_gains_undone_before_the_filter() -> None:
    sim = _sim()
    plain = calibration_from_simulation(sim)
    assert all(not s.has_gain for s in plain.sensors)
    assert FusionEngine(plain, FusionParams()).gain_inverse is None   # no gains: the samples as given
    with_gains = copy.deepcopy(plain)
    for s, p in zip(with_gains.sensors, sim.params, strict=True):
        s.gain = np.asarray(p.gain, dtype=float)
    before, after = _rms_error(plain, sim), _rms_error(with_gains, sim)
    assert after < 0.5 * before, (np.degrees(before), np.degrees(after))
