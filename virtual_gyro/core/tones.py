"""Sinusoidal noise (IEEE Std 952 Annex C) in a gyro channel: the tones a periodogram finds above
the white floor, and their share of the Allan variance.

Detection: Welch's averaged periodogram (Hann window of ``SEGMENT_S``, 50 % overlap, each frame's
mean removed) of a channel's uniform stretches. Against a tone-free floor, a bin's estimate is
P̂ = S·χ²_ν/ν with ν ≈ 2K/(1 + 2·0.167²) for K frames (the overlap's correlation, Welch 1967). The
floor is the power-law terms the samples hold, S(f) = a + b·sin²(πf·dt) + c/f + d/f² (angle
random walk N, quantization Q, bias instability B, rate random walk K) as the windowed,
mean-removed frames see them, fitted to the bins not flagged, iterated. A bin is flagged where P̂/S exceeds the
χ²_ν quantile of ``false_alarm``/(bins tested): a tone-free channel shows a tone with probability
``false_alarm`` (Bonferroni). A run of flagged bins no wider than the window's main lobe
(``MAIN_LOBE_BINS``) is one tone, at its power-weighted mean frequency; a wider run is a band,
kept as one tone per bin. A tone's power Ω₀²/2 is its bins' excess over the floor times the bin
width. Frequencies are those the samples hold (an aliased tone at its alias).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from virtual_gyro.core.chi2 import chi2_upper_quantile
from virtual_gyro.core.ieee952 import sinusoid_avar
from virtual_gyro.core.nnls import nnls_small

#: Welch segment (s): a power of two of samples nearest to this (resolution ≈ 0.12 Hz: a tone's
#: frequency, hence its phase sin(πf₀τ) at the τ ≤ 2-3 s that still stretches of ≤ 25 s resolve,
#: known well enough). Chosen on the MIMU4444 exp1 recording among 2, 4, 8, 16 s (channels whose
#: curve is within 10 %: 12, 15, 20, 19 of 24), checked on exp2 (docs/RESULTS.md)
SEGMENT_S = 8.0
#: a Hann window's main lobe: a line spreads its power over at most this many bins
MAIN_LOBE_BINS = 4
#: probability that a tone-free channel shows a tone
FALSE_ALARM = 0.01
#: correlation of the periodograms of Hann frames overlapping by half (Welch 1967)
_OVERLAP_RHO = 0.167


class Tone(NamedTuple):
    """A sinusoid Ω₀·sin(2πf₀t + φ) in a channel: ``frequency_hz`` f₀, ``amplitude`` Ω₀ (rad/s)."""

    frequency_hz: float
    amplitude: float


def segment_length(dt: float) -> int:
    """The Welch segment: the power of two of samples nearest to ``SEGMENT_S``."""
    return 1 << max(3, int(round(math.log2(SEGMENT_S / dt))))


class WelchAccumulator:
    """Welch's averaged periodogram of C channels over uniform stretches fed in pieces: ``add``
    rows of the current stretch, ``end_stretch`` at its end (frames never span two stretches;
    the result does not depend on how a stretch is cut into pieces)."""

    def __init__(self, channels: int, dt: float, length: int | None = None) -> None:
        self.dt = float(dt)
        self.length = segment_length(dt) if length is None else int(length)
        self.window = _window(self.length)
        self.sum = np.zeros((self.length // 2 + 1, channels))
        self.frames = 0
        self._tail = np.zeros((0, channels))

    def add(self, rows: np.ndarray) -> None:
        buf = np.concatenate([self._tail, np.asarray(rows, dtype=float)]) if len(self._tail) else rows
        n, step = len(buf), self.length // 2
        k = 0 if n < self.length else (n - self.length) // step + 1
        for i in range(k):
            x = buf[i * step:i * step + self.length]
            x = (x - x.mean(axis=0)) * self.window[:, None]
            self.sum += np.abs(np.fft.rfft(x, axis=0)) ** 2
        self.frames += k
        self._tail = np.array(buf[k * step:], dtype=float, copy=True)

    def end_stretch(self) -> None:
        self._tail = np.zeros((0, self.sum.shape[1]))

    def psd(self) -> tuple[np.ndarray, np.ndarray]:
        """(frequencies (F,), one-sided density (F, C) in units²/Hz), the mean over the frames."""
        f = np.fft.rfftfreq(self.length, self.dt)
        scale = 2.0 * self.dt / np.sum(self.window**2) / max(self.frames, 1)
        return f, self.sum * scale


@functools.lru_cache(maxsize=16)
def _floor_columns(length: int, dt: float, oversample: int = 16) -> np.ndarray:
    """(F, 4) the Welch estimate's expectation of white rate noise, quantization, flicker and rate
    random walk (S(f) ∝ 1, sin²(πf·dt), 1/f, 1/f², up to scale): each spectrum seen through the
    frame's mean removal and window, E|X_k|² = ∫ S(f)·|W(f_k − f) − c_k·D(f)|² df (W the window's
    transform, D the frame's, c_k = W(f_k)/L), on a grid ``oversample`` times finer than the bins.
    (The red terms leak into the lowest bins: 1/f² alone would misplace them.)"""
    m = length * oversample
    w = _window(length)
    wf = np.fft.fft(w, m)
    df = np.fft.fft(np.ones(length), m)
    af = np.abs(np.fft.fftfreq(m, dt))
    inv = np.divide(1.0, af, out=np.zeros(m), where=af > 0)
    shapes = np.stack([np.ones(m), np.sin(math.pi * af * dt) ** 2, inv, inv**2], axis=1)
    out = np.empty((length // 2 + 1, 4))
    j = np.arange(m)
    for k in range(len(out)):
        b = wf[(k * oversample - j) % m] - (wf[k * oversample % m] / length) * np.conj(df)
        out[k] = (np.abs(b) ** 2) @ shapes
    return out / out[len(out) // 2]


def _window(length: int) -> np.ndarray:
    """The Hann window of the frames (no zero end points)."""
    return np.hanning(length + 2)[1:-1]


def _floor(p: np.ndarray, keep: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The power-law floor Σ c_t·cols[:, t] (c ≥ 0; :func:`_floor_columns`: N, Q, B, K as the
    estimate sees them) fitted to the bins ``keep`` by non-negative least squares on the relative
    misfit (a bin's sd is proportional to its level)."""
    level = np.full(len(p), float(np.median(p[keep])))
    for _ in range(3):
        a = cols[keep] / level[keep, None]
        scale = np.linalg.norm(a, axis=0)
        scale[scale == 0] = 1.0
        c = nnls_small(a / scale, p[keep] / level[keep]) / scale
        level = np.maximum(cols @ c, 1e-300)
    return level


@functools.lru_cache(maxsize=64)
def _threshold(frames: int, bins: int, false_alarm: float) -> float:
    """The level over the floor that a tone-free bin of K = ``frames`` exceeds with probability
    ``false_alarm``/``bins``: the χ²_ν/ν quantile, ν = 2K/(1 + 2ρ²)."""
    nu = 2.0 * frames / (1.0 + 2.0 * _OVERLAP_RHO**2)
    return float(chi2_upper_quantile(np.array(nu), false_alarm / bins)) / nu


def detect_tones(f: np.ndarray, p: np.ndarray, frames: int, dt: float,
                 false_alarm: float = FALSE_ALARM) -> list[Tone]:
    """The tones of one channel's Welch density ``p`` (see the module docstring). Bins 0, 1 (the
    mean and its leakage) and the Nyquist bin are not tested."""
    if frames < 1 or len(f) < 8:
        return []
    tested = np.zeros(len(f), dtype=bool)
    tested[2:-1] = True
    thr = _threshold(frames, int(tested.sum()), false_alarm)
    flag = np.zeros(len(f), dtype=bool)
    cols = _floor_columns(2 * (len(f) - 1), dt)
    for _ in range(20):
        floor = _floor(p, tested & ~flag, cols)
        new = tested & (p > thr * floor)
        if np.array_equal(new, flag):
            break
        flag = new
    excess = np.where(flag, p - floor, 0.0) * (f[1] - f[0])
    idx = np.flatnonzero(flag)
    tones = []
    for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(idx) else []:
        if len(run) > MAIN_LOBE_BINS:
            tones += [Tone(float(f[j]), math.sqrt(2.0 * excess[j])) for j in run]
        else:
            power = float(excess[run].sum())
            tones.append(Tone(float(np.sum(f[run] * excess[run]) / power), math.sqrt(2.0 * power)))
    return tones


def channel_tones(segments: Sequence[np.ndarray], dt: float,
                  false_alarm: float = FALSE_ALARM) -> list[list[Tone]]:
    """Each column's tones in the uniform stretches ``segments`` ((n_k, C) each)."""
    acc = WelchAccumulator(segments[0].shape[1], dt)
    for seg in segments:
        acc.add(seg)
        acc.end_stretch()
    return accumulated_tones(acc, false_alarm)


def accumulated_tones(acc: WelchAccumulator, false_alarm: float = FALSE_ALARM) -> list[list[Tone]]:
    """Each channel's tones from a filled :class:`WelchAccumulator`."""
    f, p = acc.psd()
    return [detect_tones(f, p[:, c], acc.frames, acc.dt, false_alarm) for c in range(p.shape[1])]


def tones_avar(tau: np.ndarray, dt: float, tones: Sequence[Tone]) -> np.ndarray:
    """σ²(τ) of a channel's tones: the sum of their :func:`sinusoid_avar` (independent phases)."""
    out = np.zeros(np.shape(tau))
    for t in tones:
        out = out + sinusoid_avar(tau, dt, t.frequency_hz, t.amplitude)
    return out


def tone_power(tones: Sequence[Tone]) -> float:
    """The tones' variance Σ Ω₀²/2 (rad²/s²)."""
    return float(sum(0.5 * t.amplitude**2 for t in tones))
