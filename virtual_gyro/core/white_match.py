"""Each sensor's white noise at the output's scale, learnt from the array: the N of a hand-written
calibration matched to the data. Pure numpy.

A quick still test gives N as the per-sample std/√rate. On real MEMS parts that is a poor guide
to the noise of the 1-s means (MIMU4444: the ratio of the two ranges 0.34–2.1 over the sensor
axes: quantization and other blue noise raise the per-sample std, flicker raises the 1-s one), so
inverse-variance weights from it can fuse worse than the plain mean.

Per :data:`BIN_S` bin of body time, each sensor's mean body rate against the array's plain mean,
d_i; in still bins (every sensor with :data:`FULL_BIN` of its rate's samples; the plain mean, and
the sensors' rms spread about their bin means, under :data:`MOTION_RAD_S`), the Allan variance at
τ = BIN_S (IEEE Std 952) of each d_i, V_i = ½⟨(d_i,k − d_i,k−1)²⟩, exponentially weighted over
:data:`TIME_CONSTANT_S`. The N-cornered hat (independent sensors) gives each sensor's own Allan
variance, σ_i² = (V_i − S/n²)/(1 − 2/n) with S = ΣV_i/(1 − 1/n), and its matched white noise
N_i = σ_i·√τ (each axis's log(σ_i²/prior) pooled toward the array's mean by empirical Bayes, so
alike sensors keep alike weights), with the calibration's N as :data:`PRIOR_PAIRS`
pseudo-observations (a conjugate update: it moves down as well as up). A new N is handed on when
one sensor axis moved by more than :data:`CHANGE_RATIO` from the N in force (so the filter's gains
stay frozen between).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from virtual_gyro.core.calibration import Calibration

#: s: the Allan τ and the bin of the matched noise
BIN_S = 1.0
#: s: the estimator's memory (σ of N after it ≈ 1/√(2·300) ≈ 4 %)
TIME_CONSTANT_S = 300.0
#: the calibration's N counts as this many bin pairs
PRIOR_PAIRS = 10.0
#: a new N is handed on when one sensor axis moved by more than this ratio (≈ 2σ after 100 pairs)
CHANGE_RATIO = 1.15
#: rad/s: a bin whose plain mean exceeds this on any axis is a moving bin (not used)
MOTION_RAD_S = 0.05
#: a bin counts when every sensor has this share of its rate's samples in it
FULL_BIN = 0.9
#: the matched N never goes below this fraction of the calibration's
FLOOR = 0.1


class NoiseChange(NamedTuple):
    """A new white noise, in force from the first sample at or after ``stamp_ns``."""

    stamp_ns: int
    noise_density: np.ndarray     # (N, 3) rad/s/√Hz, sensor frames


class WhiteNoiseMatch:
    """The N-cornered hat of the 1-s Allan variances (see the module docstring)."""

    def __init__(self, noise_density: np.ndarray, rot: np.ndarray, rate_hz: np.ndarray) -> None:
        """``noise_density`` (N, 3): the calibration's white noise (sensor frames); ``rot`` (N, 3, 3):
        sensor → body; ``rate_hz`` (N,): the sensors' rates."""
        self.prior = np.asarray(noise_density, dtype=float)
        #: samples a full bin holds per sensor (a partial bin, at a start or a gap, is not a τ-average)
        self.full = FULL_BIN * np.asarray(rate_hz, dtype=float) * BIN_S
        self.rot2 = np.asarray(rot, dtype=float) ** 2     # variance body → sensor: (R²)ᵀ
        self.n = self.prior.shape[0]
        self.bin_ns = int(round(BIN_S * 1e9))
        self.forget = float(np.exp(-BIN_S / TIME_CONSTANT_S))
        self.reset()

    def reset(self) -> None:
        """Back to the calibration's N."""
        self.applied = self.prior.copy()
        self._bin: int | None = None
        self._acc = np.zeros((self.n, 7))        # per sensor: count, Σz (3), Σz² (3)
        self._last: np.ndarray | None = None     # d of the previous still bin (N, 3)
        self.pairs = 0.0                          # weighted count of still bin pairs
        self.pairs2 = 0.0                         # Σ of the squared weights (effective count)
        self._sum = np.zeros((self.n, 3))        # weighted Σ ½(Δd)²

    def push(self, sensor: np.ndarray, body_ns: np.ndarray, z: np.ndarray) -> list[NoiseChange]:
        """Feed samples in body-stamp order (body-frame rates, calibrated bias removed); returns the
        changes of N, each in force from its stamp."""
        if not sensor.size:
            return []
        bins = -(-body_ns.astype(np.int64) // self.bin_ns)
        cuts = np.flatnonzero(np.diff(bins)) + 1
        out: list[NoiseChange] = []
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, bins.size], strict=True):
            if self._bin is not None and bins[a] != self._bin:
                if self._close(int(bins[a]) - self._bin == 1):
                    out.append(NoiseChange(int(body_ns[a]), self.applied.copy()))
            self._bin = int(bins[a])
            s, v = sensor[a:b], z[a:b]
            np.add.at(self._acc, s, np.c_[np.ones(s.size), v, v * v])
        return out

    def _close(self, adjacent: bool) -> bool:
        """Close the open bin; True when the matched N moved past :data:`CHANGE_RATIO`."""
        acc = self._acc
        self._acc = np.zeros((self.n, 7))
        if np.any(acc[:, 0] < self.full):
            self._last = None
            return False
        m = acc[:, 1:4] / acc[:, :1]
        spread = np.sqrt(np.maximum(acc[:, 4:] / acc[:, :1] - m * m, 0.0).mean(axis=0))
        if max(float(np.abs(m.mean(axis=0)).max()), float(spread.max())) > MOTION_RAD_S:
            self._last = None          # a moving bin: the array's gain differences enter d
            return False
        d = m - m.mean(axis=0)
        last, self._last = self._last, d
        if last is None or not adjacent:
            return False
        self._sum = self.forget * self._sum + 0.5 * (d - last) ** 2
        self.pairs = self.forget * self.pairs + 1.0
        self.pairs2 = self.forget ** 2 * self.pairs2 + 1.0
        est = self.estimate()
        if float(np.max(np.abs(np.log(est / self.applied)))) <= np.log(CHANGE_RATIO):
            return False
        self.applied = est
        return True

    def estimate(self) -> np.ndarray:
        """(N, 3) rad/s/√Hz: the matched white noise (sensor frames); the prior before any pair."""
        if self.pairs <= 0:
            return self.prior.copy()
        n = self.n
        V = self._sum / self.pairs                          # Allan variance of each d_i (body axes)
        S = V.sum(axis=0) / (1.0 - 1.0 / n)
        own = (V - S / n ** 2) / (1.0 - 2.0 / n)
        own_s = np.einsum('iba,ib->ia', self.rot2, own)    # sensor axes: Σ_b R_ba² σ_b²
        tau = BIN_S
        prior_var = self.prior ** 2 / tau
        ratio = np.maximum(own_s, FLOOR ** 2 * prior_var) / prior_var
        own_s = prior_var * np.exp(self._pooled(np.log(ratio)))
        var = (PRIOR_PAIRS * prior_var + self.pairs * own_s) / (PRIOR_PAIRS + self.pairs)
        return np.maximum(np.sqrt(np.maximum(var, 0.0) * tau), FLOOR * self.prior)


    def _pooled(self, log_ratio: np.ndarray) -> np.ndarray:
        """Each sensor axis's log(σ²/prior) shrunk toward the array's mean (empirical Bayes, per
        axis): the estimate's sampling variance 2/ν, ν ≈ ⅔ of the effective pair count (adjacent pairs
        share a bin), against the spread between the sensors beyond it. Alike sensors keep alike
        weights (the scatter of the estimates alone would cost), unlike ones their own."""
        s2 = 3.0 * self.pairs2 / self.pairs ** 2
        mean = log_ratio.mean(axis=0)
        between = np.maximum(log_ratio.var(axis=0, ddof=1) - s2, 0.0)
        return mean + between / (between + s2) * (log_ratio - mean)


def noise_matrices(noise_density: np.ndarray, cal: Calibration) -> np.ndarray:
    """(N, 3, 3) one sample's noise R_i = diag(N_ia²·rate_i) (paper eq. 12) for a white noise N."""
    rate = np.array([s.rate_hz for s in cal.sensors], float)
    return np.einsum('na,ab->nab', np.asarray(noise_density) ** 2 * rate[:, None], np.eye(3))
