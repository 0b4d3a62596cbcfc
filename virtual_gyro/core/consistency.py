"""Does the calibration fit the data? A running test of the filter's innovations per sensor and for
the array. Pure numpy.

The filter hands each epoch's whitened innovations w = Lᵀν (S⁻¹ = L Lᵀ: under the model the three
components are independent, unit variance, and white in time). Per sensor and per bin of
:data:`BIN_S` (body clock), with M samples in the bin:

- the NIS, Σ|w|²/(3M) ~ χ²(3M)/(3M): the white level (≈ 1);
- the mean test over the last :data:`MEAN_BINS` still bins, |Σw|²/M ~ χ²(3): a slowly varying
  offset the filter does not absorb, i.e. a bias that drifts faster than its process noise (K, B,
  R) allows (tail :data:`MEAN_PROBABILITY`).

A bin fails when either lies outside its two-sided χ² band at :data:`BAND_PROBABILITY` (per side,
per test). :data:`SUSTAINED_BINS` failing bins in a row (still bins only: in motion, uncalibrated
scale-factor and lag differences enter the innovations) mean the calibration does not fit: the
first such misfit is said once, in one line naming the sensors and the likely term; later ones
show in each sensor's health (``consistency``). When most sensors fail at once the model is
wrong, not the sensors: the line says so (the monitor never excludes; the fault screening
keeps the majority: core/faults).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from virtual_gyro.core.chi2 import chi2_upper_quantile

#: s of body time per bin of the running test
BIN_S = 1.0
#: per side and test: a consistent model fails a bin this often (and SUSTAINED_BINS in a row ~never)
BAND_PROBABILITY = 1e-3
#: failing still bins in a row that make a warning
SUSTAINED_BINS = 3
#: still bins (the last ones) of the mean test: a drift's offset grows, so a longer mean sees it sooner
MEAN_BINS = 3
#: the mean test's tail (its windows overlap: a smaller p than the NIS band's)
MEAN_PROBABILITY = 1e-5
#: rad/s: a bin whose fused |ω| exceeds this is a moving bin (not judged)
MOTION_RAD_S = 0.05

#: the misfits said in a warning line (and a WARN on /diagnostics); 'low' shows in the health only
WARN_KINDS = ('drift', 'white')
KINDS = {
    'drift': 'drift larger than calibrated: recalibrate, or raise its random_walk / bias_instability',
    'white': 'white noise larger than calibrated: recalibrate, or raise its noise_density',
    'low': 'noise smaller than calibrated (the calibration is conservative: fusion is not optimal)',
}


@dataclass
class SensorConsistency:
    """One sensor's running test: the last closed bin and the current run of failing bins."""

    nis: float = float('nan')          # the last still bin's NIS per axis (≈ 1)
    mean_stat: float = float('nan')    # its mean test, χ²(3) under the model
    run: int = 0                       # failing still bins in a row
    kind: str = ''                     # '' (fits) or a key of KINDS, once sustained


class ConsistencyMonitor:
    """The running NIS and mean tests per sensor and for the array (see the module docstring)."""

    def __init__(self, names: list[str], on_warning: Callable[[str], None] | None = None) -> None:
        """``names``: the sensors'; ``on_warning``: called with the misfit line when it is said."""
        self.names = list(names)
        self.on_warning = on_warning
        self.n = len(names)
        self.bin_ns = int(round(BIN_S * 1e9))
        self.thr_mean = float(chi2_upper_quantile(np.array([3.0]), MEAN_PROBABILITY)[0])
        self.warned: list[str] = []
        self._bands: dict[float, tuple[float, float]] = {}
        self.sensors = [SensorConsistency() for _ in range(self.n)]
        self.array = SensorConsistency()
        self.reset()

    def reset(self) -> None:
        """A new start (a filter reset): the open bin is dropped; the warnings given stay given."""
        self._bin: int | None = None
        self._acc = np.zeros((self.n, 5))    # per sensor: M, Σw (3), Σ|w|²
        self._moving = False
        self._recent: list[np.ndarray] = []     # the last MEAN_BINS still bins' sums

    def health(self, i: int) -> dict:
        """Sensor i's fields of the engine's SensorHealth: its misfit, last NIS and mean test."""
        c = self.sensors[i]
        return {'consistency': c.kind, 'consistency_nis': c.nis, 'consistency_mean': c.mean_stat}

    def push(self, stamp_ns: np.ndarray, white: np.ndarray, omega: np.ndarray) -> list[str]:
        """Feed epochs (stamps (E,), whitened innovations (E, N, 3), NaN where a sensor has no
        sample, fused rate (E, 3)); returns the new warnings (each once)."""
        if not stamp_ns.size:
            return []
        bins = -(-stamp_ns.astype(np.int64) // self.bin_ns)
        new: list[str] = []
        cuts = np.flatnonzero(np.diff(bins)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, bins.size], strict=True):
            if self._bin is not None and bins[a] != self._bin:
                new += self._close()
            self._bin = int(bins[a])
            self._add(white[a:b], omega[a:b])
        return new

    def _add(self, w: np.ndarray, omega: np.ndarray) -> None:
        have = np.isfinite(w[:, :, 0])
        w0 = np.where(have[:, :, None], w, 0.0)
        self._acc[:, 0] += have.sum(axis=0)
        self._acc[:, 1:4] += w0.sum(axis=0)
        self._acc[:, 4] += np.einsum('ena,ena->n', w0, w0)
        if omega.size and float(np.abs(omega).max()) > MOTION_RAD_S:
            self._moving = True

    def _close(self) -> list[str]:
        acc, moving = self._acc, self._moving
        self._acc = np.zeros((self.n, 5))
        self._moving = False
        if moving:
            self._recent = []
            return []
        self._recent.append(acc)
        del self._recent[:-MEAN_BINS]
        span = sum(self._recent[1:], self._recent[0])     # in order, as np.sum over the list
        tests = self._tests(np.vstack([acc, acc.sum(axis=0)]), np.vstack([span, span.sum(axis=0)]))
        states = [*self.sensors, self.array]          # the sensors, then the array
        hit = [i for i, t in enumerate(tests) if t is not None and self._judge(states[i], *t)]
        hit = [i for i in hit if i < self.n and self.sensors[i].kind in WARN_KINDS]
        if not hit or self.warned:
            return []
        kind = self.sensors[hit[0]].kind
        who = [i for i in hit if self.sensors[i].kind == kind]
        st = self.sensors[who[0]]
        line = (f'calibration does not fit sensor{"s" if len(who) > 1 else ""} '
                f'{", ".join(self.names[i] for i in who)}: {KINDS[kind]} (NIS {st.nis:.3g} per axis, '
                f'mean test {st.mean_stat:.3g} against χ²(3), over {SUSTAINED_BINS} s)')
        failing = sum(bool(x.kind) for x in self.sensors)
        if failing > self.n // 2:
            line += '; most sensors disagree with the model at once: the model is wrong, not the sensors'
        self.warned.append(line)
        if self.on_warning is not None:
            self.on_warning(line)
        return [line]

    def _tests(self, acc: np.ndarray, span: np.ndarray) -> list[tuple[float, float, str] | None]:
        """Per row of closed-bin sums ``acc`` (and of the last :data:`MEAN_BINS` bins, ``span``): the
        NIS per axis, the mean test and the misfit it shows ('' none); None where the bin is empty."""
        m = acc[:, 0]
        dof = 3.0 * np.maximum(m, 1.0)
        nis = acc[:, 4] / dof
        mean = np.einsum('ka,ka->k', span[:, 1:4], span[:, 1:4]) / np.maximum(span[:, 0], 1.0)
        out: list[tuple[float, float, str] | None] = []
        for mk, dk, nk, ek in zip(m.tolist(), dof.tolist(), nis.tolist(), mean.tolist(), strict=True):
            if mk <= 0:
                out.append(None)
                continue
            hi, lo = self._band(dk)
            # the mean test at the white level seen (a larger white noise inflates it too)
            kind = ('drift' if ek / max(nk, 1.0) > self.thr_mean else 'white' if nk > hi
                    else 'low' if nk < lo else '')
            out.append((nk, ek, kind))
        return out

    def _band(self, dof: float) -> tuple[float, float]:
        """The NIS band per axis (upper, lower) for ``dof`` degrees of freedom, kept per dof."""
        band = self._bands.get(dof)
        if band is None:
            band = self._bands[dof] = (
                float(chi2_upper_quantile(np.array([dof]), BAND_PROBABILITY)[0]) / dof,
                float(chi2_upper_quantile(np.array([dof]), 1.0 - BAND_PROBABILITY)[0]) / dof)
        return band

    def _judge(self, st: SensorConsistency, nis: float, mean_stat: float, kind: str) -> bool:
        """One closed bin's test results into ``st``: True when the misfit has just become sustained."""
        st.nis, st.mean_stat = nis, mean_stat
        st.run = st.run + 1 if kind else 0
        if not kind:
            st.kind = ''
            return False
        if st.run < SUSTAINED_BINS or st.kind:
            return False
        st.kind = kind
        return True
