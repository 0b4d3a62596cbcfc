"""The engine's outputs: the output times, and the estimates at them from the filter's records.

A mixin of :class:`~virtual_gyro.core.engine.FusionEngine` (its state: the records of a call, the
model, the adaptive bandwidth): reference or rate output times, ν and its covariance predicted from
each output's record (core/motion.py's Taylor row), the common-mode allowance and an unisolated
fault's inflation, the per-sensor biases, the accelerometer mean, the bandwidth in force, and with
``output_delay_s`` the fixed-lag estimates (core/fixed_lag.py).
"""

from __future__ import annotations

from fractions import Fraction
from typing import TYPE_CHECKING

import numpy as np

from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.motion import drive_cov_many, taylor_phi_many

if TYPE_CHECKING:
    from virtual_gyro.core.engine import _Epochs, _Inflation

_EYE3 = np.eye(3)


class EngineOutputs:
    """The output half of the fusion engine (see the module docstring)."""

    def _emit(self, watermark_ns: int | None, t_prev: int | None, sensor: np.ndarray, ep: _Epochs,
              Xr: np.ndarray, Pr: np.ndarray, acc_body: np.ndarray, ref_t: np.ndarray,
              infl: _Inflation | None, levels: np.ndarray | None) -> EstimateBatch:
        """Outputs at every pending time ≤ watermark, from the records (state after each epoch)."""
        n = self.n
        if self.t_last is None:
            return EstimateBatch.empty(n)
        out_t = self._output_times(watermark_ns, t_prev, ep, ref_t)
        rec = np.searchsorted(ep.stamp, out_t, side='right')   # record index: 0 = before this call
        lat, have = self.accel.latest(sensor, ep.mask, ep.size, acc_body, rec)
        if out_t.size == 0:
            return EstimateBatch.empty(n)
        # the bandwidth level of each output: that of its record's epoch
        lv = (np.where(rec > 0, levels[np.maximum(rec - 1, 0)], self._level_before)
              if levels is not None and levels.size else np.full(out_t.size, self.level))
        omega, cov, biases = self._rate_estimates(out_t, rec, t_prev, ep.stamp, Xr, Pr, infl, lv)
        self.last_emitted = int(out_t[-1])
        if self.lag is not None:
            return self._delayed(out_t)
        acc, acov = self.accel.mean(lat, have)
        return EstimateBatch(stamp_ns=out_t.astype(np.int64), omega=omega.copy(), omega_cov=cov,
                             accel=acc, accel_cov=acov, biases=biases, bandwidth_hz=self.bandwidth_hz(lv))

    def drive_at(self, levels: np.ndarray) -> np.ndarray:
        """The drive density at these bandwidth levels (the fixed one without adaptation)."""
        if self.adapter is not None:
            return self.adapter.q_array[levels]
        return np.full(np.shape(levels), self.model.drive_density)

    def bandwidth_hz(self, levels: np.ndarray) -> np.ndarray:
        """The motion model's bandwidth at these levels: (q/N_a)^(1/(k+1))/2π (estimates.py)."""
        m = self.model
        if m.accel_state:
            q = self.drive_at(levels)
        else:
            q = np.full(np.shape(levels), self.params.omega_density())
        return (q / self._white_density) ** (1.0 / (m.order + 1)) / (2 * np.pi)

    def _delayed(self, out_t: np.ndarray) -> EstimateBatch:
        """``output_delay_s``: the fixed-lag smoothed estimates at τ = t − d (core/fixed_lag.py),
        from the epochs up to each output time t (τ before the first epoch: none); the covariance
        with σ_c²·I added, as for the undelayed output."""
        lag = self.lag
        taus = out_t - lag.delay_ns
        keep = taus >= self.first_stamp
        if not keep.any():
            return EstimateBatch.empty(self.n)
        taus, ends = taus[keep], out_t[keep]
        sm = lag.estimate(self, taus, ends)
        lag.prune(int(taus[-1]))
        n = self.n
        biases = (sm.x @ self.bias_full.reshape(3 * n, -1).T).reshape(taus.size, n, 3) + self.gyro_bias[None]
        acc, acov = self.accel.mean(sm.accel_latest, sm.accel_have)
        cov = sm.omega_cov + (self.sigma_c ** 2) * _EYE3
        return EstimateBatch(stamp_ns=taus.astype(np.int64), omega=sm.omega, omega_cov=cov,
                             accel=acc, accel_cov=acov, biases=biases,
                             bandwidth_hz=self.bandwidth_hz(sm.level))

    def _output_times(self, watermark_ns: int | None, t_prev: int | None, ep: _Epochs,
                      ref_t: np.ndarray) -> np.ndarray:
        """The pending output times ≤ the watermark (default: the last epoch or reference sample).

        Reference mode: every (order-checked) sample time of the reference sensor, also when the
        fault detector rejected that sample. Rate mode: the grid k/``output_rate_hz``."""
        wm = self.t_last if watermark_ns is None else max(int(watermark_ns), self.t_last)
        if watermark_ns is None and ref_t.size:
            wm = max(wm, int(ref_t[-1]))
        if self.params.output_mode == 'reference':
            out_t = ref_t
            if self.last_emitted is not None:
                out_t = out_t[out_t > self.last_emitted]
            if t_prev is None:
                out_t = out_t[out_t >= (ep.stamp[0] if ep.stamp.size else self.t_last)]
        else:
            num, den = self._grid_period()
            if self.next_grid is None:
                self.next_grid = -((-int(ep.stamp[0]) * den) // num)       # ceil(t0 / period)
            ks = np.arange(self.next_grid, (wm * den) // num + 1, dtype=np.int64)
            out_t = _grid_times(ks, num, den)
            if ks.size:
                self.next_grid = int(ks[-1]) + 1
        return out_t[out_t <= wm]

    def _rate_estimates(self, out_t: np.ndarray, rec: np.ndarray, t_prev: int | None, ep_stamp: np.ndarray,
                        Xr: np.ndarray, Pr: np.ndarray, infl: _Inflation | None, levels: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """ν, its covariance (+ σ_c²·I and an unisolated fault's inflation) and the per-sensor
        biases at the output times, predicted from each output's record at its bandwidth level."""
        n = self.n
        K = out_t.size
        rec_stamp = np.concatenate([[t_prev if t_prev is not None else 0], ep_stamp]).astype(np.int64)
        dtp = (out_t - rec_stamp[rec]) * 1e-9
        Xo = Xr[rec]
        omega, cov = self.extrapolate(Xo, Pr[rec], dtp, self.drive_at(levels))
        if self.sigma_c:
            cov += (self.sigma_c ** 2) * _EYE3
        if infl is not None:     # an unisolated fault (2 active sensors): see core/faults.py
            li = np.searchsorted(infl.body, out_t, side='right') - 1
            add = np.where((li >= 0)[:, None], infl.inf[np.maximum(li, 0)], infl.before[None])
            cov += add[:, :, None] * _EYE3
        biases = (Xo @ self.bias_full.reshape(3 * n, -1).T).reshape(K, n, 3) + self.gyro_bias[None]
        return omega, cov, biases

    def extrapolate(self, X: np.ndarray, Pout: np.ndarray, dt: np.ndarray, drive: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
        """ν and its covariance predicted dt seconds past the records (X full state, Pout the
        out-block of P, ``drive`` the drive density of each): Φ = I, or with motion states the
        first row of the Taylor block, ν + dt·α (+ dt²/2·j) (core/motion.py)."""
        m = self.model
        om = m.omega
        if not dt.any():      # at the records' own stamps (an output at its epoch): ν and P_νν as they are
            return X[:, om], Pout[:, :3, :3].copy()
        q = m.Qc[om, om]
        if not m.accel_state:
            cov = Pout.copy()
            if np.any(dt):
                cov += q[None] * dt[:, None, None]
            return X[:, om], cov
        o = m.order
        c = taylor_phi_many(dt, o)[:, 0, :]                       # (K, o+1): ν's row of Φ
        Xo = X[:, m.out].reshape(-1, o + 1, 3)
        w = np.einsum('ki,kia->ka', c, Xo)
        Pb = Pout.reshape(-1, o + 1, 3, o + 1, 3)
        cov = np.einsum('ki,kiajb,kj->kab', c, Pb, c)
        cov += q[None] * dt[:, None, None]
        cov += (drive_cov_many(dt, o, 1.0)[:, 0, 0] * drive ** 2)[:, None, None] * _EYE3[None]
        return w, cov

    # ------------------------------------------------------------------ publish ahead (core/ahead.py)

    def measurement(self, mask: int) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
        """The filter's stacked H, block-diagonal R and sensors (ascending) of a sensor mask."""
        return self._hr(mask)

    def grid_between(self, after_ns: int | None, until_ns: int, next_grid: int | None) -> np.ndarray:
        """The output grid k/``output_rate_hz`` in (after_ns, until_ns], k from ``next_grid`` (the
        filter's ``next_grid`` at some time; None: before its first call, empty)."""
        if next_grid is None:
            return np.zeros(0, np.int64)
        num, den = self._grid_period()
        out_t = _grid_times(np.arange(next_grid, (int(until_ns) * den) // num + 1, dtype=np.int64), num, den)
        return out_t if after_ns is None else out_t[out_t > after_ns]

    def _grid_period(self) -> tuple[int, int]:
        """The output grid's period as num/den ns in exact integers (den ≤ 1000)."""
        per = Fraction(10 ** 9) / Fraction(self.params.output_rate_hz).limit_denominator(10 ** 6)
        per = per.limit_denominator(1000)
        return per.numerator, per.denominator


def _grid_times(ks: np.ndarray, num: int, den: int) -> np.ndarray:
    """The grid times k·num/den ns (floored), in exact integer arithmetic."""
    return (ks // den) * num + ((ks % den) * num) // den
