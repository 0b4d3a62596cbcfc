"""The calibration document's version 2 (core.calibration): per-sensor gains, and version 1 still read."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from virtual_gyro.core.calibration import (
    Calibration,
    NoiseTerms,
    SensorCalibration,
    calibration_from_dict,
    calibration_to_dict,
    load_calibration,
    save_calibration,
)
from virtual_gyro.errors import UserError


def two_sensors() -> Calibration:
    gyro = NoiseTerms(noise_density=np.full(3, 1e-4))
    sensors = [SensorCalibration(f'imu{i}', f'/imu{i}/data', 100.0, gyro=gyro) for i in range(2)]
    return Calibration(sensors=sensors,
                       gyro_random_walk_correlation=Calibration.identity_correlation(2),
                       gyro_white_correlation=Calibration.identity_correlation(2))


def test_without_gains_written_as_version_1() -> None:
    doc = calibration_to_dict(two_sensors())
    assert doc['version'] == 1
    assert all('gain' not in s and 'gain_interval_95' not in s for s in doc['sensors'])
    back = calibration_from_dict(doc)
    assert np.array_equal(back.sensors[0].gain, np.eye(3)) and back.sensors[0].gain_interval_95 is None


def test_gains_round_trip_as_version_2(tmp_path) -> None:
    cal = two_sensors()
    gain = np.array([[1.004, 2e-3, -1e-3], [-2e-3, 0.997, 5e-4], [1e-3, 0.0, 1.001]])
    iv = np.stack([gain - 1e-5, gain + 1e-5], axis=-1)
    cal = replace(cal, sensors=[replace(cal.sensors[0], gain=gain, gain_interval_95=iv), cal.sensors[1]])
    save_calibration(cal, tmp_path / 'cal.yaml')
    text = (tmp_path / 'cal.yaml').read_text()
    assert 'version: 2' in text and text.count('gain:') == 2 and text.count('gain_interval_95:') == 1
    back = load_calibration(tmp_path / 'cal.yaml')
    assert np.array_equal(back.sensors[0].gain, gain)
    assert np.array_equal(back.sensors[0].gain_interval_95, iv)
    assert np.array_equal(back.sensors[1].gain, np.eye(3)) and back.sensors[1].gain_interval_95 is None


def test_version_2_read_and_version_3_refused() -> None:
    doc = calibration_to_dict(two_sensors())
    doc2 = dict(doc, version=2)
    doc2['sensors'] = [dict(doc['sensors'][0], gain=[[1.01, 0, 0], [0, 1, 0], [0, 0, 1]]), doc['sensors'][1]]
    assert calibration_from_dict(doc2).sensors[0].gain[0, 0] == 1.01
    with pytest.raises(UserError, match='version: expected one of 1, 2'):
        calibration_from_dict(dict(doc, version=3))


@pytest.mark.parametrize(('key', 'value', 'message'), [
    ('gain', [[1, 0], [0, 1]], r'sensors\[0\].gain: expected shape \(3, 3\)'),
    ('gain', [[-1, 0, 0], [0, 1, 0], [0, 0, 1]], 'positive determinant'),
    ('gain', [[1, 0, 0], [0, 1, 0], [0, 0, 'x']], 'expected an array'),
    ('gain_interval_95', [[[1, 0]] * 3] * 3, 'lo <= hi'),
    ('gain_interval_95', [[1, 1]] * 3, r'expected shape \(3, 3, 2\)'),
    ('gain_residual', [0.01, -0.01, 0.0], r'sensors\[0\].gain_residual: values must be >= 0'),
])
def test_bad_gain_one_line_errors(key, value, message) -> None:
    doc = dict(calibration_to_dict(two_sensors()), version=2)
    doc['sensors'] = [dict(doc['sensors'][0], **{key: value}), doc['sensors'][1]]
    with pytest.raises(UserError, match=message):
        calibration_from_dict(doc)
