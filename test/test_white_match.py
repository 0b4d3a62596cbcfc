"""Issue 17: the white noise of a calibration without drift terms matched to the data
(core/white_match.py), and the real-data bar: a white-noise-only calibration fuses no worse than
1.05× the plain mean (1-s means in the still windows)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from virtual_gyro.core.calibration import Calibration, NoiseTerms, SensorCalibration
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.offline import fuse_all, merge_samples
from virtual_gyro.core.series import ImuSeries
from virtual_gyro.core.white_match import WhiteNoiseMatch

RATE = 100.0
REALDATA = Path(__file__).resolve().parents[2] / 'shared' / 'realdata'
EXP2 = REALDATA / 'mimu4444_exp2'


def colored_noise(rng: np.random.Generator, m: int, white: float, blue: float, red: float) -> np.ndarray:
    """(m, 3) rad/s per sample: white (density ``white``), blue (b_k − b_{k−1}: per-sample variance
    2·blue², none at low frequency: quantization-like) and red (a 2-s Gauss-Markov of std ``red``:
    excess at 1 s, like flicker)."""
    w = rng.normal(0.0, white * math.sqrt(RATE), (m, 3))
    b = rng.normal(0.0, blue, (m + 1, 3))
    a = math.exp(-1.0 / (2.0 * RATE))
    e = rng.normal(0.0, red * math.sqrt(1 - a * a), (m, 3))
    r = np.empty((m, 3))
    r[0] = rng.normal(0.0, red, 3)
    for k in range(1, m):
        r[k] = a * r[k - 1] + e[k]
    return w + np.diff(b, axis=0) + r


def allan_1s(v: np.ndarray) -> np.ndarray:
    """(3,) the Allan variance at τ = 1 s of one noise series (IEEE Std 952, non-overlapping)."""
    k = int(RATE)
    blk = v[:v.shape[0] // k * k].reshape(-1, k, 3).mean(axis=1)
    return 0.5 * np.mean(np.diff(blk, axis=0) ** 2, axis=0)


def array_noise(n: int, seconds: float, seed: int):
    """Noise of n sensors whose per-sample std misleads in both directions (blue on the even
    sensors, red on every third): the per-sample N_w, the truth (each one's own 1-s Allan
    deviation as a density) and the samples."""
    rng = np.random.default_rng(seed)
    m = int(seconds * RATE)
    white = 1e-3 * (1.0 + 0.5 * np.arange(n) / n)
    noise = [colored_noise(rng, m, white[i], 2e-2 * (i % 2 == 0), 3e-3 * (i % 3 == 0)) for i in range(n)]
    per_sample = np.array([v.std(axis=0) / math.sqrt(RATE) for v in noise])
    truth = np.sqrt(np.array([allan_1s(v) for v in noise]))
    return per_sample, truth, noise


def test_the_matched_noise_converges_to_each_sensors_1_s_allan_deviation():
    """8 sensors, 600 s still, turn-on offsets; per-sample N_w 0.6–3.3× the 1-s truth. The estimate
    holds ≈ 300·(1 − e⁻²) ≈ 260 weighted bin pairs, ≈ 450 effective under the exponential weights;
    adjacent pairs share a bin, so the Allan variance is χ² with ≈ 2/3 of that, ≈ 300 degrees of
    freedom: σ of a variance ≈ √(2/300) ≈ 8 %, of N ≈ 4 % (the 8-cornered hat adds ~1/(n − 2) of
    the others' scatter; the prior's 10 pairs at N_w bias it by ≤ 4 %; over seeds 0–5: σ 4.9 %, mean
    +2.6 %, worst 16 %). Every sensor axis within 20 % (≈ 3.5σ over 24 values), where N_w is ≥ 40 %
    off on half of them."""
    n, seconds = 8, 600.0
    per_sample, truth, noise = array_noise(n, seconds, seed=3)
    assert np.mean(np.abs(per_sample / truth - 1.0) > 0.4) >= 0.5
    t = (np.arange(int(seconds * RATE)) * 1e7).astype(np.int64) + 1_700_000_000_000_000_000
    offsets = np.random.default_rng(4).normal(0.0, 0.05, (n, 3))      # 3 °/s turn-on biases
    z = np.stack(noise, axis=1) + offsets                           # (m, n, 3), sample order (t, i)
    wm = WhiteNoiseMatch(per_sample, np.array([np.eye(3)] * n), np.full(n, RATE))
    changes = wm.push(np.tile(np.arange(n), t.size), np.repeat(t, n), z.reshape(-1, 3))
    err = wm.estimate() / truth - 1.0
    worst = np.unravel_index(np.argmax(np.abs(err)), err.shape)
    assert np.abs(err).max() < 0.2, f'sensor {worst[0]} axis {worst[1]}: {err[worst]:+.3f}'
    assert 1 <= len(changes) <= 30, len(changes)             # rare changes: the fast path stays
    assert np.all(np.diff([c.stamp_ns for c in changes]) > 0)


def test_alike_sensors_keep_alike_matched_noise():
    """12 sensors of one white noise, 200 s: the unpooled estimates would scatter by σ ≈ √(3/ν_eff)/2
    ≈ 6 % in N (≈ 200 pairs, chi2 as above), enough to cost ≈ 1.5 % of fused 1-s noise over equal
    weights (unpooled: 7.1 %); pooled toward the array's mean (empirical Bayes), under 3 %."""
    n, seconds = 12, 200.0
    rng = np.random.default_rng(7)
    m = int(seconds * RATE)
    nd = np.full((n, 3), 1e-3)
    t = (np.arange(m) * 1e7).astype(np.int64) + 1_700_000_000_000_000_000
    z = rng.normal(0.0, 1e-3 * math.sqrt(RATE), (m, n, 3)) + rng.normal(0.0, 0.05, (n, 3))
    wm = WhiteNoiseMatch(nd, np.array([np.eye(3)] * n), np.full(n, RATE))
    wm.push(np.tile(np.arange(n), m), np.repeat(t, n), z.reshape(-1, 3))
    spread = float(np.log(wm.estimate()).std(axis=0).max())
    unpooled = math.sqrt(3.0 * wm.pairs2 / wm.pairs ** 2) / 2
    assert unpooled > 0.05, unpooled
    assert spread < 0.03, f'spread of log N over alike sensors {spread:.3f} (unpooled σ {unpooled:.3f})'


def _calibration(n: int, noise_density: np.ndarray, rate: float = RATE) -> Calibration:
    sensors = [SensorCalibration(name=f'g{i}', topic=f'/g{i}', rate_hz=rate,
                                 gyro=NoiseTerms(noise_density=noise_density[i])) for i in range(n)]
    eye = Calibration.identity_correlation(n)
    return Calibration(sensors=sensors, gyro_random_walk_correlation=eye, gyro_white_correlation=eye.copy())


def _series(noise: list[np.ndarray]) -> list[ImuSeries]:
    t = (np.arange(noise[0].shape[0]) * 1e7).astype(np.int64) + 1_700_000_000_000_000_000
    return [ImuSeries(topic=f'/g{i}', frame_id=f'g{i}', stamp_ns=t, gyro=v,
                      accel=np.tile([0.0, 0.0, 9.81], (t.size, 1))) for i, v in enumerate(noise)]


def test_fed_sample_by_sample_the_matched_noise_gives_the_same_numbers():
    """A change of R is in force from the first sample of the bin after the one that decided it,
    whatever the calls: one call and a call per epoch (a live node) give the same estimates (to
    rounding: the fast path's block scan), and the R in force changed."""
    per_sample, _truth, noise = array_noise(4, 8.0, seed=5)
    cal = _calibration(4, per_sample)
    whole_eng = FusionEngine(cal, FusionParams())
    whole = fuse_all(whole_eng, _series(noise))
    assert not np.allclose(whole_eng.model.R, whole_eng._R0)
    eng = FusionEngine(cal, FusionParams())
    s, st, g, a, body = merge_samples(eng, _series(noise))
    out = []
    for k in range(0, len(s), 4):
        e = k + 4
        out.append(eng.process(s[k:e], st[k:e], g[k:e], a[k:e], int(body[e - 1])).omega)
    live = np.concatenate(out)
    assert live.shape == whole.omega.shape
    diff = np.abs(live - whole.omega).max()
    assert diff < 1e-12, f'max |Δω| {diff:.3g} rad/s'
    assert np.allclose(eng.model.R, whole_eng.model.R, rtol=1e-12)


def _still_windows(series: list[ImuSeries], rate: float) -> list[tuple[int, int]]:
    """Runs of ≥ 3 s whose 1-s std (mean over the sensors) is under 0.3 °/s, trimmed 0.5 s."""
    w = int(rate)
    g = np.stack([s.gyro for s in series])
    c1 = np.cumsum(np.pad(g, ((0, 0), (1, 0), (0, 0))), axis=1)
    c2 = np.cumsum(np.pad(g * g, ((0, 0), (1, 0), (0, 0))), axis=1)
    mean = (c1[:, w:] - c1[:, :-w]) / w
    sd = np.sqrt(np.maximum((c2[:, w:] - c2[:, :-w]) / w - mean ** 2, 0)).mean(axis=0).max(axis=1)
    ok = np.zeros(g.shape[1], bool)
    for k in np.flatnonzero(sd < math.radians(0.3)):
        ok[k:k + w] = True
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(int), 0]))
    trim = int(0.5 * rate)
    return [(a + trim, b - trim) for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a >= 3 * rate]


def one_s_std(y: np.ndarray, wins: list[tuple[int, int]], k: int) -> float:
    """The std of the 1-s means about each window's mean, mean over the axes."""
    res = []
    for a, b in wins:
        m = (b - a) // k
        blk = y[a:a + m * k].reshape(m, k, 3).mean(axis=1)
        res.append(blk - blk.mean(axis=0))
    return float(np.sqrt(np.mean(np.concatenate(res) ** 2, axis=0)).mean())


def cornered_hat_mean(body: np.ndarray, wins: list[tuple[int, int]], k: int) -> np.ndarray:
    """(m, 3) the inverse-variance mean of the body rates ``body`` (n, m, 3), each sensor axis
    weighted by its own 1-s Allan variance from the N-cornered hat over all the still bins (in
    sample, so a little optimistic): what matched weights can reach."""
    n = body.shape[0]
    V, pairs = np.zeros((n, 3)), 0
    for a, b in wins:
        m = (b - a) // k
        blk = body[:, a:a + m * k].reshape(n, m, k, 3).mean(axis=2)
        V += 0.5 * (np.diff(blk - blk.mean(axis=0), axis=1) ** 2).sum(axis=1)
        pairs += m - 1
    V /= pairs
    own = np.maximum((V - V.sum(axis=0) / (1 - 1 / n) / n ** 2) / (1 - 2 / n), 1e-12)
    w = 1.0 / own
    return np.einsum('nmc,nc->mc', body, w / w.sum(axis=0))


@pytest.mark.skipif(not EXP2.is_dir(), reason='real MIMU4444 data absent')
def test_a_white_only_calibration_fuses_no_worse_than_the_plain_mean_on_real_data():
    """The 8-IMU MIMU4444 board, the first 100 s of exp2 (4 still windows, ≈ 90 1-s means): N per
    sensor axis from the per-sample std of its still samples / √rate (a quick still test), biases
    0, the board's layout. The fused 1-s means' std ≤ 1.05× the plain mean's (the bar), and within
    10 % of the weights matched in sample (:func:`cornered_hat_mean`, 0.78× the plain mean): the
    filter starts on the prior N and its estimate of ≈ 90 bin pairs scatters by ≈ 10 % in variance
    (χ² with ≈ 60 degrees of freedom), measured 1.065; the ratio's own scatter, all sharing the
    noise, is ≈ 2 %. The per-sample N alone gives 0.99× the plain mean, 1.28× the matched.
    No exclusion."""
    from virtual_gyro.io.bag import read_imu_bag
    topics = [f'/mimu4444/imu{i}/data' for i in range(1, 9)]
    t0 = 1_600_000_000 * 10 ** 9          # the bags' first stamp (the data's README)
    rate, seconds = 62.5, 100
    data = read_imu_bag(EXP2, topics, end_ns=t0 + (seconds + 1) * 10 ** 9, fields=())
    m = min(min(len(data[t]) for t in topics), int(seconds * rate))
    series = [data[t].slice(slice(0, m)) for t in topics]
    wins = _still_windows(series, rate)
    still = np.concatenate([np.arange(a, b) for a, b in wins])
    nd = np.array([np.concatenate([s.gyro[a:b] - s.gyro[a:b].mean(axis=0) for a, b in wins]).std(axis=0)
                   for s in series]) / math.sqrt(rate)
    bottom = np.array([0.0, math.sqrt(0.5), -math.sqrt(0.5), 0.0])
    cal = _calibration(8, nd, rate)
    cal = replace(cal, sensors=[replace(s, topic=topics[i], rotation=bottom if i % 2 else s.rotation)
                                for i, s in enumerate(cal.sensors)])
    eng = FusionEngine(cal, FusionParams())
    fused = fuse_all(eng, series).omega
    body = np.stack([s.gyro @ eng.model.rot[i].T for i, s in enumerate(series)])
    assert len(wins) >= 4 and still.size > 80 * rate, (len(wins), still.size)
    assert sum(s.exclusions + s.rejected_samples for s in eng.health_record().sensors) == 0
    k = int(rate)
    matched_mean = cornered_hat_mean(body, wins, k)
    f, plain, matched = (one_s_std(y, wins, k) for y in (fused, body.mean(axis=0), matched_mean))
    assert f / plain <= 1.05, f'fused/plain 1-s std {f / plain:.4f} on the first 100 s of exp2'
    assert f / matched <= 1.10, f'fused/matched 1-s std {f / matched:.4f} (plain {plain / matched:.4f})'
