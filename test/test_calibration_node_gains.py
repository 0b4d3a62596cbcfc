"""calibration_node's relative gains (issue 16 item 1), run as the installed executable on a bag.

8 simulated gyros (the array of test_array_gains: turned mountings, MEMS noise), 1 % scale-factor
spread and 0.3° misalignments, 10 min of hand-held-like motion at 62.5 Hz. The YAML's gains are
compared with the simulator's truth in the same convention and against the rotations the node wrote.

Tolerances from the standard error. One element's SE is about σ / (rms rate · √T): σ = 0.025 °/s/√Hz
· √62.5 Hz = 0.198 °/s per sample, a rate of ~191 °/s rms per axis, T = 37 500 samples: 5.4e-6. The
bootstrap SE (the 95 % half-width / 1.96) must agree with that within a factor 2, and then every
element must lie within 5 SE of the truth: for 72 normal errors P(max |z| > 5) ≈ 4e-5, and a bias
of 5 SE (0.003 %) is 15× below the issue's bars (0.05 %, 0.02° = 3.5e-4 rad), which are checked too.
Coverage of the 95 % intervals ≥ 80 % (the issue's bar; 72 elements: P(< 80 %) < 1e-6).
"""

from __future__ import annotations

import math
import subprocess

import numpy as np
import pytest
import yaml
from test_array_gains import MOTION, array_config, true_relative_gains

from virtual_gyro.core import array_gains as ag
from virtual_gyro.core.calibration import load_calibration
from virtual_gyro.core.quaternion import rotation_matrix
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.io.bag import write_imu_bag

PROG = 'calibration_node'
SE_THEORY = math.radians(0.025) * math.sqrt(62.5) / (
    math.radians(math.sqrt(sum(a ** 2 for a in (240.0, 120.0, 60.0, 30.0)) / 2)) * math.sqrt(600 * 62.5))


def _run(exe, *args):
    p = subprocess.run([exe(PROG), *map(str, args)], capture_output=True, text=True, timeout=120)
    assert 'Traceback' not in p.stderr, p.stderr
    assert p.returncode == 0, (p.stdout[-2000:], p.stderr[-2000:])
    return p


@pytest.fixture(scope='module')
def gain_run(exe, tmp_path_factory):
    sim = simulate_array(array_config(scale_factor_percent=1.0, misalignment_deg=0.3))
    d = tmp_path_factory.mktemp('gains')
    write_imu_bag(d / 'bag', sim.sensors)
    out = d / 'cal.yaml'
    p = _run(exe, d / 'bag', '--output', out)
    return sim, load_calibration(out), yaml.safe_load(out.read_text()), p


def test_gains_against_the_truth(gain_run) -> None:
    sim, cal, _doc, _p = gain_run
    rotations = np.array([s.rotation for s in cal.sensors])
    truth = true_relative_gains(sim, rotations)
    assert np.abs(ag.scale_factors(truth)).max() > 0.01            # a spread to find
    gain = np.array([s.gain for s in cal.sensors])
    iv = np.array([s.gain_interval_95 for s in cal.sensors])
    se = (iv[..., 1] - iv[..., 0]) / (2 * ag.Z95)
    assert 0.5 * SE_THEORY < np.median(se) < 2 * SE_THEORY, (np.median(se), SE_THEORY)
    err = gain - truth
    assert np.abs(err / se).max() < 5.0
    assert np.abs(np.diagonal(err, axis1=1, axis2=2)).max() < 5e-4                 # 0.05 %
    assert np.abs(ag.misalignments(err)).max() < math.radians(0.02)                 # 0.02°
    assert np.mean((iv[..., 0] <= truth) & (truth <= iv[..., 1])) >= 0.8
    # the convention, with the rotations written next to the gains
    rot = np.array([rotation_matrix(q) for q in rotations])
    assert np.allclose(np.mean(rot @ gain @ rot.transpose(0, 2, 1), axis=0), np.eye(3), atol=1e-9)


def test_document_and_report(gain_run) -> None:
    _sim, cal, doc, p = gain_run
    assert doc['version'] == 2
    assert all(len(s['gain']) == 3 and np.shape(s['gain_interval_95']) == (3, 3, 2) for s in doc['sensors'])
    fit = cal.extra['gain_fit']
    assert fit['estimated'] is True and fit['samples'] > 0.99 * 600 * 62.5
    # κ: the misfit per rad/s, here only the white noise (0.198 °/s per sample, quantization +1 %)
    # over the rms rate (√3 × 191 °/s); its estimate from 37 500 samples has an SE of 0.4 %
    kappa = np.array([s['gain_residual'] for s in doc['sensors']])
    want = SE_THEORY * math.sqrt(600 * 62.5) / math.sqrt(3)
    assert np.allclose(kappa, want, rtol=0.1), (kappa.min(), kappa.max(), want)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith('  gain ')]
    assert len(lines) == 8 and all('scale factor [%]' in ln and 'misalignment [deg]' in ln
                                   and 'misfit per rate [%]' in ln for ln in lines)
    # the first sensor's x scale factor as printed, against the YAML
    want = f'x {(cal.sensors[0].gain[0, 0] - 1) * 100:+.3f}+-'
    assert want in lines[0]


def test_motion_on_two_axes_gains_not_estimable(exe, tmp_path) -> None:
    """Turning about x and y only: the mounting is estimable, the gains are not (a note says why),
    and the document stays version 1 with identity gains."""
    cfg = SimulationConfig.from_dict({
        'sensor_count': 3, 'duration_s': 60.0, 'seed': 2,
        'profile': {'type': 'dynamic', 'components': [c for c in MOTION if c['axis'] != 'z']},
        'defaults': {'rate_hz': 62.5, 'gyro': {'scale_factor_percent': 1.0}},
        'sensors': [{'rotation': [1.0, 0, 0, 0]}, {'rotation': [0.0, 0.70710678, -0.70710678, 0.0]},
                    {'rotation': [0.70710678, 0.0, 0.0, 0.70710678]}]})
    bag = tmp_path / 'bag'
    write_imu_bag(bag, simulate_array(cfg).sensors)
    out = tmp_path / 'cal.yaml'
    p = _run(exe, bag, '--output', out)
    doc = yaml.safe_load(out.read_text())
    assert doc['version'] == 1 and not any('gain' in s for s in doc['sensors'])
    notes = [n for n in doc['notes'] if n.startswith('gains not estimated')]
    assert len(notes) == 1 and 'motion too weak' in notes[0], doc['notes']
    assert doc['gain_fit']['estimated'] is False
    assert 'gains: not estimated (motion too weak' in p.stdout
