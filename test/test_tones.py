"""Sinusoidal noise (IEEE Std 952 Annex C, issue 17): tones found in a gyro channel's spectrum,
their share of the Allan variance in the fit, their key in the calibration file, their power in
the filter's R."""

from __future__ import annotations

import math

import numpy as np
import pytest

from virtual_gyro.core import allan
from virtual_gyro.core.allan_fit import fit_allan
from virtual_gyro.core.calibration import calibration_from_dict, calibration_to_dict
from virtual_gyro.core.ieee952 import sinusoid_avar
from virtual_gyro.core.model import build_model, calibration_from_simulation
from virtual_gyro.core.noise_processes import flicker_rate_noise
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.core.tones import FALSE_ALARM, Tone, WelchAccumulator, channel_tones, segment_length
from virtual_gyro.errors import UserError

DT = 0.01
DEG = math.pi / 180.0
SIGMA = 0.2 * DEG            # per-sample white noise, rad/s (as the MIMU4444's)


def _white(n: int, channels: int, seed: int) -> np.ndarray:
    return SIGMA * np.random.default_rng(seed).standard_normal((n, channels))


def _tone(n: int, f0: float, amp: float, phase: float = 0.3) -> np.ndarray:
    return amp * np.sin(2 * math.pi * f0 * DT * np.arange(n) + phase)


def test_sinusoid_avar_is_the_annex_c_term_and_the_sampled_tones_variance():
    tau = np.array([0.05, 0.13, 0.5, 1.7])
    # dt -> 0: Ω₀²·(sin²(πf₀τ)/(πf₀τ))²
    x = math.pi * 3.0 * tau
    assert np.allclose(sinusoid_avar(tau, 1e-6, 3.0, 2.0), 4.0 * (np.sin(x) ** 2 / x) ** 2, rtol=1e-6)
    # the overlapping Allan variance of a sampled tone (many periods, so the phase averages out)
    y = _tone(200_000, 7.31, 1.0)
    m = np.array([1, 3, 7, 20, 64])
    _tau, adev = allan.oadev(y, DT, m=m)
    want = sinusoid_avar(m * DT, DT, 7.31, 1.0)
    big = want > 1e-3 * want.max()
    assert np.allclose(adev[big] ** 2, want[big], rtol=0.01), np.round(adev[big] ** 2 / want[big], 3)


def test_a_tone_is_found_and_its_allan_curve_joins_the_fit():
    """10 min at 100 Hz of white noise (σ 0.2 °/s a sample) with a tone of 0.1 °/s at 7.31 Hz and one
    of 0.08 °/s at 87.3 Hz (sampled at 100 Hz: it is a tone at 12.7 Hz)."""
    n = 60_000
    y = _white(n, 1, 1)[:, 0] + _tone(n, 7.31, 0.1 * DEG) + _tone(n, 87.3, 0.08 * DEG, 1.1)
    tones = channel_tones([y[:, None]], DT)[0]
    df = 1.0 / (segment_length(DT) * DT)
    assert len(tones) == 2, tones
    for t, (f0, amp) in zip(sorted(tones), ((7.31, 0.1 * DEG), (12.7, 0.08 * DEG)), strict=True):
        assert abs(t.frequency_hz - f0) <= df, (t, f0)
        # K = 116 frames, ν ≈ 220: a bin's relative sd 9.5 %, the 3-4 bins of the tone's run
        # together ~5 % on the power, 2.5 % on Ω₀; the Hann main lobe holds > 99 % of it: ±8 % is 3 sd
        assert abs(t.amplitude / amp - 1) <= 0.08, (t, amp)
    ac = allan.allan_covariance([y[:, None]], DT)
    t_max = 0.1 * n * DT
    sel = ac.tau <= t_max
    with_tones = fit_allan(ac, 0, tones=tones)
    resolved = sel & (1 / np.sqrt(2 * with_tones.edf) <= 0.1 / 3)    # σ̂'s relative sd ≤ 3.3 %
    miss = np.abs(np.sqrt(with_tones.model(ac.tau) / ac.avar[:, 0]) - 1)[resolved]
    at = ac.tau[resolved][miss.argmax()]
    assert miss.max() <= 0.10, f'with tones: miss {miss.max():.3f} at tau {at:.3g} s'
    # the power-law terms alone cannot follow it (what makes the test able to fail)
    without = fit_allan(ac, 0)
    miss0 = np.abs(np.sqrt(without.model(ac.tau) / ac.avar[:, 0]) - 1)[resolved]
    assert miss0.max() > 0.2, miss0.max()


def test_no_tone_on_tone_free_channels_beyond_the_false_alarm_rate():
    """200 channels of 10 min: white noise, and white noise with flicker and rate random walk strong
    strong enough to lift the lowest tested bins (0.2-0.4 Hz) several times over the white floor (a
    white floor flags them in every such channel; the power-law floor holds them).
    Tone-free channels showing a tone: Binomial(200, 1 %), mean 2, sd 1.4; ≥ 8 by chance with
    probability 0.1 %."""
    n, c = 60_000, 100
    white = _white(n, c, 2)
    rng = np.random.default_rng(3)
    n_w = SIGMA * math.sqrt(DT)                  # white density N (rad/√s)
    k, b = 3.0 * n_w, 1.2 * n_w                  # K (rad/s/√s), B (rad/s): 6 N², 2.3 N² at 0.2 Hz
    drift = white + np.cumsum(k * math.sqrt(DT) * rng.standard_normal((n, c)), axis=0)
    drift += flicker_rate_noise(n, DT, np.full(c, b), rng)
    found = [bool(t) for t in channel_tones([white], DT) + channel_tones([drift], DT)]
    assert FALSE_ALARM == 0.01
    assert sum(found) <= 7, f'{sum(found)} of {len(found)} tone-free channels show a tone'


def test_welch_pieces_equal_one_stretch():
    y = _white(5000, 2, 4)
    whole = WelchAccumulator(2, DT)
    whole.add(y)
    pieces = WelchAccumulator(2, DT)
    for a, b in ((0, 7), (7, 900), (900, 901), (901, 5000)):
        pieces.add(y[a:b])
    assert whole.frames == pieces.frames
    assert np.allclose(whole.psd()[1], pieces.psd()[1], rtol=1e-12, atol=0)


@pytest.fixture(scope='module')
def cal_doc():
    sim = simulate_array(SimulationConfig.from_dict({'duration_s': 5.0, 'sensor_count': 2}), seed=3)
    return calibration_to_dict(calibration_from_simulation(sim))


def test_tones_in_the_calibration_file_round_trip_and_enter_R(cal_doc):
    doc = dict(cal_doc)
    assert 'tones' not in doc['sensors'][0]['gyro']          # none: the file is as before
    plain = calibration_from_dict(doc)
    assert plain.sensors[0].gyro.tones == [[], [], []]
    doc['sensors'][0]['gyro'] = dict(doc['sensors'][0]['gyro'],
                                     tones=[[{'frequency_hz': 7.5, 'amplitude_deg_per_s': 0.2}], [], []])
    cal = calibration_from_dict(doc)
    assert cal.sensors[0].gyro.tones[0] == [Tone(7.5, pytest.approx(0.2 * DEG))]
    back = calibration_to_dict(cal)['sensors'][0]['gyro']['tones']
    assert back[0][0]['amplitude_deg_per_s'] == pytest.approx(0.2) and back[1:] == [[], []]
    r0 = build_model(plain, 1e-3).R[0]
    r1 = build_model(cal, 1e-3).R[0]
    # the tone's power Ω₀²/2 joins the x axis' per-sample variance, nothing else changes
    assert r1[0, 0] - r0[0, 0] == pytest.approx(0.5 * (0.2 * DEG) ** 2, rel=1e-9)
    assert np.array_equal(np.diag(r1)[1:], np.diag(r0)[1:])


@pytest.mark.parametrize('bad', [
    [[{'frequency_hz': 7.5}], [], []],
    [[{'frequency_hz': -1.0, 'amplitude_deg_per_s': 0.2}], [], []],
    [[], []],
])
def test_a_bad_tone_is_a_one_line_error_naming_the_key(cal_doc, bad):
    doc = dict(cal_doc)
    doc['sensors'] = [dict(doc['sensors'][0], gyro=dict(doc['sensors'][0]['gyro'], tones=bad)),
                      doc['sensors'][1]]
    with pytest.raises(UserError, match=r'sensors\[0\]\.gyro\.tones') as exc:
        calibration_from_dict(doc)
    assert '\n' not in str(exc.value)
