"""The fault detector: per-sensor state, :meth:`FaultDetector.screen` and its two paths (see the
package docstring for the tests). Each path is the same sequence of named stages
(:mod:`~virtual_gyro.core.faults.stages`, :mod:`~virtual_gyro.core.faults.commit`)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from virtual_gyro.core.faults import commit, stages
from virtual_gyro.core.faults.numerics import all3, chi2_3, quad
from virtual_gyro.core.faults.records import (
    EXCLUDED,
    OK,
    STATUS_NAMES,
    SUSPECT,
    Commit,
    Decision,
    DetectorState,
    Entry,
    FaultConfig,
    Runs,
    Samples,
    SpikeTest,
    WindowTest,
)
from virtual_gyro.core.restarts import epoch_start, restart_rows


class FaultDetector:
    """Per-sensor state machine over the leave-one-out residuals (see the package docstring)."""

    #: samples per block of the offline (block) path after an event; each block without one doubles
    #: it, up to BLOCK_MAX: fewer calls on a quiet recording, little screening repeated after an event
    #: (the rest of a block an event cuts short is screened again). Measured on fuse_bag: the 1-h
    #: 16 x 100 Hz Table-1 bag 10.2 -> 8.6 s wall with 32768-sample blocks, where the MIMU4444 exp1
    #: recording (motion, 8 IMUs) went 8.8 -> 12.1 s with them fixed
    BLOCK = 8192
    BLOCK_MAX = 32768

    #: the baseline counts as converged after this many windows of samples: its variance is then
    #: ≤ 10 % of the window mean's (C/W + m̄²), and is left out (the steady state's C/(2·n_b) stays)
    CONVERGED_WINDOWS = 10

    def __init__(self, rot: np.ndarray, noise_density: np.ndarray, rate_hz: np.ndarray,
                 drift_var: np.ndarray, quantization: np.ndarray, cfg: FaultConfig,
                 bias_prior: np.ndarray | None = None) -> None:
        """rot (N,3,3) sensor→body; noise_density (N,3) the white density N_w (rad/s/√Hz: the
        per-sample variance is N_w²·rate); rate_hz (N,); drift_var (N,)
        the calibrated bias-drift variance over the baseline (rad²/s²); quantization (N,3) Q (rad);
        bias_prior (N,) rad/s: the 1σ of each sensor's offset not in the calibration (the turn-on
        bias prior; None = 0, every offset calibrated)."""
        self.cfg = cfg
        self._block_size = self.BLOCK
        #: called between the screening's chunks and stages (the live committed thread's pause
        #: point, core/live_commit.py)
        self.pause: Callable[[], None] = no_pause
        n = self.n = rot.shape[0]
        self.rot = rot
        cov = np.array([rot[i] @ np.diag(noise_density[i] ** 2 * rate_hz[i]) @ rot[i].T for i in range(n)])
        self.cov = cov
        self.info = np.linalg.inv(cov)
        self.rate = np.asarray(rate_hz, float)
        self.drift_var = np.asarray(drift_var, float) * (1.0 + 1.0 / max(n - 1, 1))
        self.thr = chi2_3(cfg.false_alarm_probability)     # the χ²(3) upper tail
        self.thr_readmit = chi2_3(cfg.readmit_probability)
        self.nb = np.maximum(cfg.baseline_s * self.rate, 1.0)      # baseline length in samples
        if cfg.stuck_samples > 0:
            self.stuck_k = np.full(n, int(cfg.stuck_samples))
        else:
            # rate quantum δ = Q·√12·rate; P(one axis repeats) ≈ δ/(σ√(4π)) for δ ≪ σ
            sig = noise_density * np.sqrt(rate_hz)[:, None]
            delta = quantization * math.sqrt(12.0) * rate_hz[:, None]
            prep = np.prod(np.minimum(1.0, delta / (sig * math.sqrt(4 * math.pi)) + 1e-300), axis=1)
            k = np.where(prep < 1.0, np.ceil(np.log(cfg.false_alarm_probability) /
                                            np.log(np.clip(prep, 1e-300, 0.999999))) + 1, 1e9)
            self.stuck_k = np.maximum(10, k).astype(np.int64)
        self._cache: dict[bytes, Entry] = {}
        self._bias_prior(np.zeros(n) if bias_prior is None else np.asarray(bias_prior, float))
        self.reset()

    def _bias_prior(self, sigma0: np.ndarray) -> None:
        """The residual offset's prior variance σ_i² + Σ_{j≠i} σ_j²/(n−1)² (the reference is a mean
        of n−1 others) and the residual's largest variance λ_i (a bound over the active sets)."""
        n = self.n
        self.sigma0 = sigma0
        s2 = sigma0 ** 2
        self.prior_var = s2 + (s2.sum() - s2) / max(n - 1, 1) ** 2
        top = np.linalg.eigvalsh(self.cov)[:, -1]
        self.lam = top + top.max()
        self.n_conv = self.CONVERGED_WINDOWS * self.cfg.window_samples

        self.v_conv = self.lam / self.n_conv

    def converged(self) -> bool:
        """Every baseline has converged (or no offset is unknown): the tests take no v_b."""
        return not bool(self.base_var.any())

    def reset(self) -> None:
        n = self.n
        self.status = np.zeros(n, dtype=np.int64)
        self.kept = np.zeros(n, dtype=bool)     # suspect because most would be excluded ('model')
        self.reason = [''] * n
        self.since = np.full(n, -1, dtype=np.int64)
        self.exclusions = np.zeros(n, dtype=np.int64)
        self.rejected = np.zeros(n, dtype=np.int64)      # spike-rejected samples
        self.saturated = np.zeros(n, dtype=np.int64)
        self.z_last = np.zeros((n, 3))
        self.t_last = np.full(n, -1, dtype=np.int64)
        self.seen = np.zeros(n, dtype=bool)
        self.ref_last = np.zeros((n, 3))      # the previous reference ẑ_¬i of each sensor, its stamp
        self.tref_last = np.full(n, -1, dtype=np.int64)
        W = self.cfg.window_samples
        self.ring = np.zeros((n, W, 3))       # last W residuals per sensor (ring; unused rows 0)
        self.ring_m = np.zeros((n, W))        # their motion allowances m (rad/s)
        self.rlen = np.zeros(n, dtype=np.int64)
        self.rhead = np.zeros(n, dtype=np.int64)
        self.rsum = np.zeros((n, 3))          # running sums of ring and ring_m (refreshed per wrap)
        self.rsum_m = np.zeros(n)
        self.base = np.zeros((n, 3))
        self.base_cnt = np.zeros(n)
        self.base_var = self.prior_var.copy()     # v_b: 0 once converged
        self.base_learnt = np.zeros(n, dtype=np.int64)   # its converging updates
        self.t_screen = np.full(n, -1, dtype=np.int64)   # each sensor's latest screened stamp
        self.g_prev = np.full((n, 3), np.nan)
        self.rep = np.zeros(n, dtype=np.int64)
        self.sat_run = np.zeros(n, dtype=np.int64)
        self.good_run = np.zeros(n, dtype=np.int64)
        self.spike_hist = [np.zeros(0, dtype=np.int64) for _ in range(n)]  # sample counters of spikes
        self.count = np.zeros(n, dtype=np.int64)          # samples seen per sensor
        self.unisolated_alarms = 0
        self.quiet_epochs = 0          # epochs decided by _quiet_epoch
        self.inflation = np.zeros(3)
        self.events: list[tuple[int, int, str]] = []     # (stamp, sensor, what), last 1000

    # ------------------------------------------------------------------ API

    def health(self, i: int) -> dict:
        return {'fault': STATUS_NAMES[int(self.status[i])], 'fault_reason': self.reason[i],
                'excluded_since_ns': int(self.since[i]), 'exclusions': int(self.exclusions[i]),
                'rejected_samples': int(self.rejected[i]), 'saturated_samples': int(self.saturated[i])}

    def isolating(self) -> bool:
        return int(np.sum(self.status != EXCLUDED)) >= 3

    @property
    def unisolated(self) -> str:
        """'' or the test of a fault detected but not isolated (a 'suspect' sensor)."""
        r = sorted({self.reason[i] for i in range(self.n) if self.status[i] == SUSPECT and not self.kept[i]})
        return ', '.join(r)

    def screen(self, sensor: np.ndarray, body: np.ndarray, raw: np.ndarray, z: np.ndarray,
               bad: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Decide every sample (sorted by (body, sensor)); returns (accept mask, inflation (M,3)).

        ``bad``: samples with NaN/Inf (never accepted; in a row they exclude like saturation)."""
        M = sensor.size
        bad = np.zeros(M, dtype=bool) if bad is None else np.asarray(bad, dtype=bool)
        acc = np.ones(M, dtype=bool)
        infl = np.zeros((M, 3))
        if not self.cfg.enabled or M == 0:
            return acc, infl
        gaps = restart_rows(sensor, body, self.t_screen)
        starts = np.array([epoch_start(body, int(r)) for r in gaps], dtype=np.int64)
        np.maximum.at(self.t_screen, sensor, body)
        if (not gaps.size and M == self.n
                and self._quiet_epoch(sensor, body, raw, z, bad)):   # the live steady state
            return acc, infl
        k0 = 0
        while k0 < M:
            self.pause()
            for r in gaps[starts == k0]:      # a stream gap: the sensor learns its offset again
                self.restart(int(sensor[r]), int(body[r]))
            k1 = self._chunk_end(sensor, body, k0, M)
            later = starts[starts > k0]
            k1 = min(k1, int(later.min())) if later.size else k1
            blk = stages.samples(self, sensor, body, raw, z, bad, k0, k1)
            B = k1 - k0
            one_each = B <= self.n and len(set(blk.s.tolist())) == B
            k0 = (self._epoch if one_each else self._block)(blk, acc[k0:k1], infl, k0)
            if B > 4 * self.n:          # (the block path's size: after an event back to BLOCK)
                self._block_size = min(2 * self._block_size, self.BLOCK_MAX) if k0 >= k1 else self.BLOCK
        return acc, infl

    def restart(self, i: int, stamp: int) -> None:
        """Sensor i restarted (core/restarts.py): its baseline learns again from the offset prior,
        and so do the others' (i's new offset enters their references with weight ≈ 1/(n−1))."""
        if self.prior_var[i] <= 0:
            return
        others = np.arange(self.n) != i
        share = self.sigma0[i] ** 2 / max(self.n - 1, 1) ** 2
        self.base_var[others] = np.maximum(self.base_var[others], share)
        self.base_learnt[others] = 0
        self.base_var[i] = self.prior_var[i]
        self.base_learnt[i] = 0
        self.base_cnt[i] = 0
        # the windows hold residuals of the old offsets: they start again
        self.ring[:] = 0.0
        self.ring_m[:] = 0.0
        self.rlen[:] = 0
        self.rhead[:] = 0
        self.rsum[:] = 0.0
        self.rsum_m[:] = 0.0
        self._log(stamp, i, 'restarted (stream gap): learning its offset again')

    def _chunk_end(self, sensor: np.ndarray, body: np.ndarray, k0: int, M: int) -> int:
        """End of the next chunk: whole epochs. A short call (a live node's one or few epochs) is cut
        before the first epoch that repeats a sensor, so that each chunk takes the vectorized
        one-sample-per-sensor path (the same decisions as the general one)."""
        if M - k0 <= 4 * self.n:
            seen = 0
            k = k0
            start = k0          # first sample of the current epoch
            while k < M:
                if k > k0 and body[k] != body[k - 1]:
                    start = k
                bit = 1 << int(sensor[k])
                if seen & bit:
                    return start if start > k0 else M
                seen |= bit
                k += 1
            return M
        k1 = min(M, k0 + self._block_size)
        if k1 < M:   # cut between epochs
            while k1 > k0 + 1 and body[k1] == body[k1 - 1]:
                k1 -= 1
        return k1

    # ------------------------------------------------------------------ the two paths

    def _epoch(self, blk: Samples, a: np.ndarray, infl: np.ndarray, k0: int) -> int:
        """Screen a block with each sensor at most once (the live node's one-epoch calls),
        vectorized over the sensors; ``a``: the block's accept mask (updated). Commits up to the
        first event's epoch, applies the event; returns where to continue."""
        s = blk.s
        runs = stages.runs_epoch(self, blk)
        use = stages.usable(self, blk, a)
        if blk.t[0] == blk.t[-1]:
            gat = stages.gather_one_epoch(self, blk, use)
        else:
            gat = stages.gather_epoch(self, blk, use)
        res = stages.residuals(blk, gat)
        mo = stages.motion_allowance(self, res, blk.t, self.ref_last[s], self.tref_last[s])
        cov = stages.covariances(self, s, res, mo)
        base = stages.baseline_epoch(self, s)
        spk = stages.spike_test(self, use, res, cov, mo, base)
        win = stages.window_epoch(self, blk, a, res, mo, cov, base, spk)
        st = self.status[s]
        good = stages.consistent(self, st, blk, runs, res, spk, win)
        dec = stages.decide(self, st, blk, runs, use, res, spk, win,
                            np.where(good, self.good_run[s] + 1, 0))
        commit.commit_epoch(self, stages.commit_record(blk, runs, use, res, mo, cov, win, dec))
        return self._finish(blk, a, infl, k0, use, runs, spk, win, dec)

    def _block(self, blk: Samples, a: np.ndarray, infl: np.ndarray, k0: int) -> int:
        """Screen any block (offline: up to :attr:`BLOCK` samples) with the current state, one
        pass per sensor; as :meth:`_epoch` otherwise."""
        pause = self.pause
        runs, idx = stages.runs_block(self, blk)
        use = stages.usable(self, blk, a)
        width = self._sync_width(blk.s, blk.t, use)
        pause()
        if width:
            gat = stages.gather_sync(self, blk, width)
        else:
            gat = stages.gather_block(self, blk, use, idx)
        res = stages.residuals(blk, gat)
        pause()
        pref, ptim = stages.previous_ref_block(self, blk, res, idx)
        mo = stages.motion_allowance(self, res, blk.t, pref, ptim)
        cov = stages.covariances(self, blk.s, res, mo)
        pause()
        base = stages.baseline_block(self, blk, a, res, cov, mo, idx)
        pause()
        spk = stages.spike_test(self, use, res, cov, mo, base)
        pause()
        win = stages.window_block(self, blk, a, res, mo, cov, base, spk, idx)
        pause()
        st = self.status[blk.s]
        good = stages.consistent(self, st, blk, runs, res, spk, win)
        dec = stages.decide(self, st, blk, runs, use, res, spk, win, stages.good_runs_block(self, good, idx))
        pause()
        commit.commit_block(self, stages.commit_record(blk, runs, use, res, mo, cov, win, dec), idx)
        return self._finish(blk, a, infl, k0, use, runs, spk, win, dec)

    def _quiet_epoch(self, s: np.ndarray, t: np.ndarray, g: np.ndarray, zz: np.ndarray,
                     bad: np.ndarray) -> bool:
        """One epoch of every sensor (in order), all ok and seen, with nothing to decide: the
        one-epoch path's arithmetic without its event bookkeeping (the same values, committed
        by :func:`~virtual_gyro.core.faults.commit.commit_epoch`). False when it is not such an
        epoch: then :meth:`_epoch` runs."""
        cfg = self.cfg
        n = self.n
        if (n < 3 or t[0] != t[-1] or bool(bad.any()) or bool(self.status.any())
                or not bool(self.seen.all()) or not self.converged()):
            return False
        if cfg.gyro_range is not None and bool((np.abs(g) >= cfg.gyro_range).any()):
            return False
        rep_run = np.where(all3(g == self.g_prev), self.rep + 1, 0)
        if bool((rep_run + 1 >= self.stuck_k).any()):
            return False
        yes = np.ones(n, dtype=bool)
        ent = self.entry(yes)
        lz = np.einsum('jab,jb->ja', self.info, zz)
        ref = np.einsum('kab,kb->ka', ent.A, lz.sum(axis=0)[None, :] - lz)
        r = zz - ref
        m2, _ = stages.motion(cfg, ref, self.ref_last, t - self.tref_last, self.tref_last >= 0, ent.tr_A)
        mot = np.sqrt(m2)
        Ci = np.linalg.inv(ent.C + m2[:, None, None] * np.eye(3)) if bool(m2.any()) else ent.C_inv
        e = r - self.base
        if bool((quad(e, Ci) > self.thr).any()):
            return False
        ar = np.arange(n)
        m, mw, w = stages.ring_means(self, ar, r, mot)
        d = m - self.base
        Si = stages.window_info(self, ent.C, w, ar, mw, ent)
        if bool((quad(d, Si) > self.thr).any()):
            return False
        still = m2 <= ent.tr_C / (3.0 * cfg.window_samples)
        zero = np.zeros(n, dtype=np.int64)
        # positional (the live steady state: keywords cost more than the record's use)
        commit.commit_epoch(self, Commit(s, t, g, zz, r, ref, yes, mot, still, yes, np.zeros(n, dtype=bool),
                                         rep_run, zero, zero, self.count + 1, ar, n))
        self.inflation = np.zeros(3)
        self.quiet_epochs += 1
        return True

    # ------------------------------------------------------------------ after the commit: inflation, events

    def _finish(self, blk: Samples, a: np.ndarray, infl: np.ndarray, k0: int, use: np.ndarray,
                runs: Runs, spk: SpikeTest, win: WindowTest, dec: Decision) -> int:
        """Mark the committed rows, inflate the published covariance while a fault is detected
        but not isolated (by d², a spike's by r²), apply the event; returns where to continue."""
        e0, st = dec.e0, dec.status
        a[:e0] &= use[:e0]
        if e0 and bool(np.any(st[:e0] == SUSPECT)):
            # suspect sensors (2 active): inflate the published covariance by d² (spike: r²)
            sus = st[:e0] == SUSPECT
            hit = spk.nis[:e0] > self.thr
            cur = np.where(sus[:, None], win.d[:e0] ** 2, 0.0)
            cur = np.where((sus & hit)[:, None], np.maximum(cur, spk.e[:e0] ** 2), cur)
            infl[k0:k0 + e0] = cur
            self.unisolated_alarms += int(np.sum(sus & (hit | (win.wn[:e0] > self.thr))))
            self.inflation = cur[-1].copy()
        elif e0:
            self.inflation = np.zeros(3)
        if dec.k == blk.s.size:
            return k0 + dec.k
        self._apply_event(blk, a, runs, spk, dec)
        return k0 + e0

    def _apply_event(self, blk: Samples, a: np.ndarray, runs: Runs, spk: SpikeTest, dec: Decision) -> None:
        """The event at row ``dec.k``: reject a spike (the largest failing sample of its epoch;
        ``fault_spike_count`` within the window exclude), turn suspect, readmit, or exclude."""
        cfg = self.cfg
        i = int(blk.s[dec.k])
        stamp = int(blk.t[dec.k])
        if dec.kind == 'spike':
            ep = np.flatnonzero((blk.t == blk.t[dec.k]) & spk.spike)
            kk = int(ep[np.argmax(spk.nis[ep])])
            i = int(blk.s[kk])
            a[kk] = False
            self.rejected[i] += 1
            cnt = runs.cnt[kk]
            hist = np.append(self.spike_hist[i], cnt)
            hist = hist[hist > cnt - cfg.window_samples]
            self.spike_hist[i] = hist
            self._log(stamp, i, 'spike rejected')
            if hist.size >= cfg.spike_count:
                self._exclude(i, stamp, 'spikes')
        elif dec.kind.startswith('suspect:'):
            self.status[i] = SUSPECT
            self.reason[i] = dec.kind.split(':')[1]
            self.since[i] = stamp
            self.good_run[i] = 0
            self._log(stamp, i, f'suspect ({self.reason[i]}): detected, not isolated (2 active sensors)')
        elif dec.kind == 'readmit':
            self._log(stamp, i, 'readmitted' if self.status[i] == EXCLUDED else 'consistent again')
            self.status[i] = OK
            self.kept[i] = False
            self.reason[i] = ''
            self.since[i] = -1
            self.good_run[i] = 0
            self.spike_hist[i] = np.zeros(0, dtype=np.int64)
        else:
            self._exclude(i, stamp, dec.kind)

    def _exclude(self, i: int, stamp: int, why: str) -> None:
        if why in ('spikes', 'bias') and int(np.sum(self.status == EXCLUDED)) + 1 > (self.n - 1) // 2:
            # most of the array would be out for a statistical test: the model is wrong, not the
            # sensors. Kept as suspect (its covariance inflated), readmitted as a suspect is.
            self.status[i] = SUSPECT
            self.reason[i] = 'model'
            self.kept[i] = True
            self.since[i] = stamp
            self.good_run[i] = 0
            self._log(stamp, i, f'kept ({why}): most sensors would be excluded, the model does not fit')
            return
        self.status[i] = EXCLUDED
        self.reason[i] = why
        self.since[i] = stamp
        self.exclusions[i] += 1
        self.good_run[i] = 0
        self._log(stamp, i, f'excluded ({why})')

    def _log(self, stamp: int, i: int, what: str) -> None:
        self.events.append((stamp, i, what))
        if len(self.events) > 1000:
            del self.events[0]

    # ------------------------------------------------------------------ cached matrices

    def entry(self, act: np.ndarray) -> Entry:
        """Per sensor, for this set of active (and seen) sensors: A_i = (Σ_{j≠i} Λ_j)⁻¹, the
        synchronous residual covariance C_i and C_i⁻¹, whether i has a reference, and the inverse
        of the full-window covariance. Computed as the per-sample path does, then cached."""
        key = act.tobytes()
        ent = self._cache.get(key)
        if ent is None:
            n = self.n
            oth = np.repeat(act[None, :], n, axis=0)
            oth[np.arange(n), np.arange(n)] = False
            L = np.einsum('kj,jab->kab', oth.astype(float), self.info)
            ok = oth.sum(axis=1) >= 1
            L[~ok] = np.eye(3)
            A = np.linalg.inv(L)
            C = self.cov + A + 0.0 * np.eye(3)
            W = self.cfg.window_samples
            Sinv = np.linalg.inv(C * (1.0 / np.full(n, float(W)) + 1.0 / (2.0 * self.nb))[:, None, None]
                                 + self.drift_var[:, None, None] * np.eye(3)[None])
            if len(self._cache) > 256:
                self._cache.clear()
            ent = self._cache[key] = Entry(A=A, C=C, C_inv=np.linalg.inv(C), has_ref=ok, window_inv=Sinv,
                                           tr_A=np.einsum('kaa->k', A), tr_C=np.einsum('kaa->k', C))
        return ent

    def _sync_width(self, s: np.ndarray, t: np.ndarray, use: np.ndarray) -> int:
        """Sensors per epoch if the block is whole epochs of the same sensors, every sample usable
        and every active sensor heard of among them (no row uses an older reading), else 0."""
        B = s.size
        if not use.all():
            return 0
        brk = np.flatnonzero(t[1:] != t[:-1])
        m = int(brk[0]) + 1 if brk.size else B
        if m < 2 or B % m:
            return 0
        S2, T2 = s.reshape(-1, m), t.reshape(-1, m)
        if not (bool((S2 == S2[0]).all()) and bool((T2 == T2[:, :1]).all())):
            return 0
        present = np.zeros(self.n, dtype=bool)
        present[S2[0]] = True
        if bool(np.any((self.status != EXCLUDED) & self.seen & ~present)):
            return 0
        return m

    # ------------------------------------------------------------------ state transfer

    def export_state(self) -> DetectorState:
        """Everything :meth:`screen` learned (status, counters, events, windows, baselines), copied:
        for :meth:`import_state` in another process (screen_ahead)."""
        return DetectorState(
            status=self.status.copy(), kept=self.kept.copy(), reason=tuple(self.reason),
            since=self.since.copy(),
            exclusions=self.exclusions.copy(), rejected=self.rejected.copy(), saturated=self.saturated.copy(),
            z_last=self.z_last.copy(), t_last=self.t_last.copy(), seen=self.seen.copy(),
            ref_last=self.ref_last.copy(), tref_last=self.tref_last.copy(),
            ring=self.ring.copy(), ring_m=self.ring_m.copy(), rlen=self.rlen.copy(), rhead=self.rhead.copy(),
            rsum=self.rsum.copy(), rsum_m=self.rsum_m.copy(),
            base=self.base.copy(), base_cnt=self.base_cnt.copy(), base_var=self.base_var.copy(),
            base_learnt=self.base_learnt.copy(), t_screen=self.t_screen.copy(),
            g_prev=self.g_prev.copy(), rep=self.rep.copy(), sat_run=self.sat_run.copy(),
            good_run=self.good_run.copy(), spike_hist=tuple(h.copy() for h in self.spike_hist),
            count=self.count.copy(), unisolated_alarms=int(self.unisolated_alarms),
            quiet_epochs=int(self.quiet_epochs), inflation=self.inflation.copy(), events=tuple(self.events))

    def import_state(self, state: DetectorState) -> None:
        """Take over (a copy of) the state of :meth:`export_state` of a detector of the same configuration."""
        self.status = state.status.copy()
        self.kept = state.kept.copy()
        self.reason = list(state.reason)
        self.since = state.since.copy()
        self.exclusions = state.exclusions.copy()
        self.rejected = state.rejected.copy()
        self.saturated = state.saturated.copy()
        self.z_last = state.z_last.copy()
        self.t_last = state.t_last.copy()
        self.seen = state.seen.copy()
        self.ref_last = state.ref_last.copy()
        self.tref_last = state.tref_last.copy()
        self.ring = state.ring.copy()
        self.ring_m = state.ring_m.copy()
        self.rlen = state.rlen.copy()
        self.rhead = state.rhead.copy()
        self.rsum = state.rsum.copy()
        self.rsum_m = state.rsum_m.copy()
        self.base = state.base.copy()
        self.base_cnt = state.base_cnt.copy()
        self.base_var = state.base_var.copy()
        self.base_learnt = state.base_learnt.copy()
        self.t_screen = state.t_screen.copy()
        self.g_prev = state.g_prev.copy()
        self.rep = state.rep.copy()
        self.sat_run = state.sat_run.copy()
        self.good_run = state.good_run.copy()
        self.spike_hist = [h.copy() for h in state.spike_hist]
        self.count = state.count.copy()
        self.unisolated_alarms = state.unisolated_alarms
        self.quiet_epochs = state.quiet_epochs
        self.inflation = state.inflation.copy()
        self.events = list(state.events)


def no_pause() -> None:
    """No pause point: the default :attr:`FaultDetector.pause` and ``FusionEngine.pause`` (no live
    committed thread)."""
