"""The recording's array mean: the drift the array's common mode had on the calibration record.

On a static record the true rate is constant, so the equal-weight mean of the gyros (in their
frames as calibrated: a static record gives no mounting, the rotations are identity) shows the
array's common-mode error itself. Its bias stability (the paper's: the std of
w-averages about the record mean) less its white part (Var ȳ_w = N²/w + 2Q²/w² for angle random
walk N and quantization Q, IEEE Std 952) is the common-mode drift this record realized: the
random walks' and ramps' weighted sum with the signs and chance correlations they happened to
have, which the noise terms (independent sensors, random signs) give only in expectation. Over one
hour that sum varies by tens of percent between records; fusion on this record achieves its
realized value (:func:`virtual_gyro.core.predict.predict`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from virtual_gyro.core import allan, allan_fit
from virtual_gyro.core.allan import AllanCovariance
from virtual_gyro.core.units import from_si, to_si

#: the extra section's key in a calibration document
KEY = 'array_mean'
#: a requested record length within this fraction of the calibration's is "this record"
SAME_RECORD = 0.01


@dataclass(frozen=True)
class ArrayMean:
    """The equal-weight mean of ``n`` gyros over one uniform static record of ``duration_s``:
    its bias stability per window (s → (3,) rad/s) and its white terms N (rad/s/√Hz) and Q (rad)."""

    n: int
    duration_s: float
    bias_stability: dict[float, np.ndarray]
    noise_density: np.ndarray
    quantization: np.ndarray

    def drift_variance(self, window_s: float) -> np.ndarray | None:
        """(3,) the realized drift's share of Var ȳ_w (rad²/s²), None for a window not measured."""
        bs = self.bias_stability.get(window_s)
        if bs is None:
            return None
        white = self.noise_density**2 / window_s + 2.0 * self.quantization**2 / window_s**2
        return np.maximum(bs**2 - white, 0.0)

    def as_dict(self) -> dict:
        """The document's ``extra.array_mean`` (datasheet units, as the other extra sections)."""
        return {
            'sensors': self.n, 'duration_s': self.duration_s,
            'bias_stability': {f'window_{w:g}s_deg_per_h': from_si(v, 'deg_per_h').tolist()
                               for w, v in self.bias_stability.items()},
            'noise_density_deg_per_sqrt_h': from_si(self.noise_density, 'deg_per_sqrt_h').tolist(),
            'quantization_deg': from_si(self.quantization, 'deg').tolist(),
            'note': 'the equal-weight mean of the gyros over this static record: its measured bias '
                    'stability is the common-mode drift the record had (fuse_bag predict uses it for '
                    'this array and record length)',
        }


def white_terms(ac: AllanCovariance, n: int) -> tuple[np.ndarray, np.ndarray]:
    """N and Q (3,) of the equal-weight mean of ``n`` gyros from their Allan covariance (channel
    3·i + a: sensor i's axis a, every pair): σ²_mean(τ) = Σ_ij σ²_ij(τ)/n², fitted (IEEE Std 952)."""
    avar = np.zeros((len(ac.tau), 3))
    for a in range(3):
        idx = [ac.cross_idx.index(3 * i + a) for i in range(n)]
        avar[:, a] = ac.cov[:, idx][:, :, idx].sum(axis=(1, 2)) / n**2
    mean_ac = AllanCovariance(ac.tau, ac.m, ac.dt, avar, ac.count, ac.seg_n)
    fits = [allan_fit.fit_allan(mean_ac, a) for a in range(3)]
    return np.array([f.value[1] for f in fits]), np.array([f.value[0] for f in fits])


def measure(segments: Sequence[np.ndarray], dt: float, windows: Sequence[float],
            ac: AllanCovariance | None = None) -> ArrayMean:
    """The array mean of ``segments`` (one uniform (m, 3) gyro record per sensor, the same grid
    and, the record being static and uncalibrated for mounting, the same frame); ``ac`` their
    Allan covariance (channel 3·i + a), computed here when not given."""
    n = len(segments)
    if ac is None:
        ac = allan.allan_covariance([np.hstack(segments)], dt, cross=True)
    mean = sum(np.asarray(y, dtype=float) for y in segments) / n
    nd, q = white_terms(ac, n)
    return ArrayMean(n=n, duration_s=len(mean) * dt, noise_density=nd, quantization=q,
                     bias_stability={float(w): allan.bias_stability([mean], dt, w) for w in windows})


def from_extra(extra: Mapping) -> ArrayMean | None:
    """The calibration document's ``extra.array_mean``, None when absent or malformed."""
    d = extra.get(KEY)
    try:
        bs = {}
        for key, v in d['bias_stability'].items():
            w = float(key.removeprefix('window_').removesuffix('s_deg_per_h'))
            bs[w] = np.asarray(to_si(np.asarray(v, dtype=float), 'deg_per_h'))
        out = ArrayMean(n=int(d['sensors']), duration_s=float(d['duration_s']), bias_stability=bs,
                        noise_density=np.asarray(to_si(np.asarray(d['noise_density_deg_per_sqrt_h'],
                                                                  dtype=float), 'deg_per_sqrt_h')),
                        quantization=np.asarray(to_si(np.asarray(d['quantization_deg'], dtype=float), 'deg')))
    except (TypeError, KeyError, ValueError, AttributeError):
        return None
    ok = all(np.shape(v) == (3,) and np.all(np.isfinite(v)) for v in (*bs.values(), out.noise_density,
                                                                       out.quantization))
    return out if ok and out.duration_s > 0 else None


def same_record(am: ArrayMean, n_sensors: int, duration_s: float) -> bool:
    """Whether a prediction for ``n_sensors`` over ``duration_s`` is one for this record."""
    return n_sensors == am.n and abs(duration_s - am.duration_s) <= SAME_RECORD * am.duration_s
