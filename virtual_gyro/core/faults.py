"""Fault detection and isolation (FDI) of the array's gyros, ahead of the Kalman filter. Pure numpy.

Every sample that reaches :meth:`FusionEngine.process` passes :meth:`FaultDetector.screen`, in the
engine's (body stamp, sensor) order, so offline and live take the same decisions. A rejected sample
never enters the filter; an excluded sensor simply changes the measurement pattern.

**Leave-one-out residual** (a parity-space residual). For sample k of sensor i, in the body frame
z_i = R_i (y_i − b_i,cal), the others' prediction is their inverse-variance mean

    ẑ_¬i = (Σ_{j≠i} Λ_j)⁻¹ Σ_{j≠i} Λ_j z_j,    Λ_j = (R_j diag(N_w,j²·rate_j) R_jᵀ)⁻¹,

over the latest accepted sample of every other *active* sensor with stamp ≤ t_k (the same epoch
included); N_w² = N² + 2Q²·rate is the per-sample white variance of angle random walk and
quantization (the filter's R). r = z_i − ẑ_¬i has covariance C = Λ_i⁻¹ + (Σ_{j≠i} Λ_j)⁻¹ +
(max(α_max, |α̂|)·age)²·I (age = the oldest other sample's lag: 0 for a synchronous array). The
faulty sensor cannot hide by dragging the estimate: the filter's state is not used.

**Motion allowance.** Real gyros differ in scale factor, axis alignment and lag, so in motion the
residual carries m = s_f·|ẑ| + τ_d·|α̂| that no noise model holds (on the real MIMU4444 board:
up to ~100σ in hand-held motion). Each test adds m²·I to its covariance (the window test the
window mean of m: a scale-factor offset does not average out). s_f = ``scale_factor_tolerance``,
τ_d = ``timing_tolerance_s``, α̂ = the change of ẑ since the sensor's previous sample over its
interval; |ẑ|² and |Δẑ|² count only beyond 9× their own noise, so a static array gets m = 0 and
keeps its full sensitivity. In motion a fault must exceed about χ²₃(p)^½·m to be seen.

**Baseline.** Each sensor's residual has a slowly varying mean (bias differences, g-sensitivity):
an exponential mean over ``fault_baseline_s``, updated only by accepted samples of an 'ok' sensor
whose m² ≤ tr(C)/(3W) (frozen in motion and while not ok). Both tests use e = r − baseline.

Tests (thresholds: the χ²(3) upper tail at ``fault_false_alarm_probability`` p per sample and test;
the overlapping windows are correlated, so p × samples/h is an upper bound on false alarms):

- *spike*: eᵀ(C + m²I)⁻¹e > χ²₃(p) → the sample is rejected (delay 0). ``fault_spike_count`` rejections
  within ``fault_window_samples`` samples of that sensor → the sensor is excluded ('spikes').
  In an epoch with several failing samples only the largest is rejected, then the others are
  re-tested without it.
- *bias step / ramp* (windowed): d = mean of the last W = ``fault_window_samples`` residuals − the
  baseline, with covariance C/W + C/(2·T_b·rate) + (window mean of m)²·I + the calibrated drift
  over T_b (K_eff²·T_b + 2·(2 ln2/π)·B² + (R·T_b)², IEEE Std 952 terms, ×(1 + 1/(n−1)));
  dᵀΣ⁻¹d > χ²₃(p) → excluded ('bias').
  A step s is excluded after ≤ χ²₃(p)^½·σ_r·√W / |s| samples (≤ W when |s| ≥ χ²₃(p)^½·σ_r/√W).
- *stuck*: ``fault_stuck_samples`` identical consecutive readings (all 3 axes) → excluded ('stuck').
- *saturation*: any axis |y| ≥ ``gyro_range_rad_s`` → the sample is rejected; ``fault_saturation_
  samples`` in a row → excluded ('saturated').
- NaN/Inf never reach the detector (the engine drops and counts them).

**Readmission (hysteresis)**: an excluded sensor keeps being tested against the active ones; it is
taken back after ``fault_readmit_samples`` consecutive samples with the window statistic below
χ²₃(``fault_readmit_probability``), no repeat and no saturation. Its filter bias state is kept; its
covariance grew by the bias random walk while it was out, so it re-converges by itself.

**Isolation needs ≥ 3 active sensors.** With 2 the residuals of both are the same difference: a
spike or bias fault is *detected but not isolated* — both are kept and marked 'suspect' (their
baselines frozen), ``health()['filter']['unisolated_fault']`` names the test, and the published
covariance is inflated by d² per axis (d = the window discrepancy, a spike's r: with one faulty
sensor the fused error is at most |d|) until both are consistent again (the readmission rule).
Stuck, saturated and NaN sensors are self-evident and still excluded.

Per-sensor health (``FaultDetector.health``): ``fault`` ('ok' | 'excluded' | 'suspect'),
``fault_reason`` ('spikes', 'bias', 'stuck', 'saturated', 'nonfinite'; 'spike'/'bias' for suspect),
``excluded_since_ns`` (body stamp; -1 when ok), ``exclusions``, ``rejected_samples`` (spikes),
``saturated_samples``.

Cost: the matrices depend only on the set of active sensors and are cached per set; a call with
at most one sample per sensor (the live node's one-epoch calls) is vectorized over the sensors and
takes the same decisions as one offline call (tested).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from virtual_gyro.core.allan import chi2_upper_quantile

FLICKER = 2.0 * math.log(2.0) / math.pi

OK, EXCLUDED, SUSPECT = 0, 1, 2
STATUS_NAMES = {OK: 'ok', EXCLUDED: 'excluded', SUSPECT: 'suspect'}


def _all3(b: np.ndarray) -> np.ndarray:
    """``b.all(axis=1)`` for (k, 3) booleans, column-wise (numpy reduces a short last axis slowly)."""
    return b[:, 0] & b[:, 1] & b[:, 2]


def _any3(b: np.ndarray) -> np.ndarray:
    """``b.any(axis=1)`` for (k, 3) booleans, column-wise."""
    return b[:, 0] | b[:, 1] | b[:, 2]


def _sq(x: np.ndarray) -> np.ndarray:
    """Row-wise squared norms of (k, 3)."""
    return np.einsum('ka,ka->k', x, x)


def _quad(v: np.ndarray, M: np.ndarray) -> np.ndarray:
    """v_kᵀ M_k v_k for (k, 3) and (k, 3, 3): one einsum for a few rows, two (faster) on long blocks."""
    if v.shape[0] < 64:
        return np.einsum('ka,kab,kb->k', v, M, v)
    return np.einsum('ka,ka->k', v, np.einsum('kab,kb->ka', M, v))


def _chi2_3(q: float) -> float:
    """The χ²(3) upper-tail quantile (scipy's ``chdtri(3, q)``, without importing scipy)."""
    return float(chi2_upper_quantile(np.array([3.0]), q)[0])


@dataclass(frozen=True)
class FaultConfig:
    """The detector's parameters (SI); the ``fault_*`` fields of FusionParams."""

    enabled: bool = True
    false_alarm_probability: float = 1e-9
    window_samples: int = 100
    baseline_s: float = 60.0
    spike_count: int = 3
    stuck_samples: int = 0          # 0: derived from the calibrated quantization (≥ 10)
    saturation_samples: int = 5
    readmit_samples: int = 200
    readmit_probability: float = 0.01
    max_angular_accel: float = 10.0  # rad/s²: the motion allowance between asynchronous samples
    scale_factor_tolerance: float = 0.02  # the residual allowed per rad/s of rate (scale factor, axes)
    timing_tolerance_s: float = 0.002     # s: the residual allowed per rad/s² (lag/bandwidth mismatch)
    gyro_range: float | None = None  # rad/s


class FaultDetector:
    """Per-sensor state machine over the leave-one-out residuals (see the module docstring)."""

    BLOCK = 8192

    def __init__(self, rot: np.ndarray, noise_density: np.ndarray, rate_hz: np.ndarray,
                 drift_var: np.ndarray, quantization: np.ndarray, cfg: FaultConfig) -> None:
        """rot (N,3,3) sensor→body; noise_density (N,3) the white density N_w (rad/s/√Hz: the
        per-sample variance is N_w²·rate); rate_hz (N,); drift_var (N,)
        the calibrated bias-drift variance over the baseline (rad²/s²); quantization (N,3) Q (rad)."""
        self.cfg = cfg
        n = self.n = rot.shape[0]
        self.rot = rot
        cov = np.array([rot[i] @ np.diag(noise_density[i] ** 2 * rate_hz[i]) @ rot[i].T for i in range(n)])
        self.cov = cov
        self.info = np.linalg.inv(cov)
        self.rate = np.asarray(rate_hz, float)
        self.drift_var = np.asarray(drift_var, float) * (1.0 + 1.0 / max(n - 1, 1))
        self.thr = _chi2_3(cfg.false_alarm_probability)     # the χ²(3) upper tail
        self.thr_readmit = _chi2_3(cfg.readmit_probability)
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
        self._cache: dict[bytes, tuple] = {}
        self.reset()

    def reset(self) -> None:
        n = self.n
        self.status = np.zeros(n, dtype=np.int64)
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
        self._base_after: dict[int, tuple[int, np.ndarray]] = {}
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

    def screen(self, sensor: np.ndarray, body: np.ndarray, raw: np.ndarray, z: np.ndarray,
               bad: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Decide every sample (sorted by (body, sensor)); returns (accept mask, inflation (M,3)).

        ``bad``: samples with NaN/Inf (never accepted; in a row they exclude like saturation)."""
        M = sensor.size
        self._bad = np.zeros(M, dtype=bool) if bad is None else np.asarray(bad, dtype=bool)
        acc = np.ones(M, dtype=bool)
        infl = np.zeros((M, 3))
        if not self.cfg.enabled or M == 0:
            return acc, infl
        if M == self.n and self._quiet_epoch(sensor, body, raw, z):   # the live steady state
            return acc, infl
        k0 = 0
        while k0 < M:
            k1 = self._chunk_end(sensor, body, k0, M)
            k0 = self._block(sensor, body, raw, z, acc, infl, k0, k1)
        return acc, infl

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
        k1 = min(M, k0 + self.BLOCK)
        if k1 < M:   # cut between epochs
            while k1 > k0 + 1 and body[k1] == body[k1 - 1]:
                k1 -= 1
        return k1

    # ------------------------------------------------------------------ internals

    def _block(self, sensor, body, raw, z, acc, infl, k0: int, k1: int) -> int:
        """Evaluate [k0, k1) with the current state; commit up to the first event's epoch, apply
        the event, return where to continue."""
        cfg = self.cfg
        n = self.n
        s = sensor[k0:k1]
        t = body[k0:k1]
        g = raw[k0:k1]
        zz = z[k0:k1]
        B = s.size
        a = acc[k0:k1]     # rejections already decided in this block (re-entry after an event)
        # --- saturation (self-evident, decided per sample)
        bad = self._bad[k0:k1]
        if cfg.gyro_range is not None:
            sat = _any3(np.abs(np.where(bad[:, None], 0.0, g)) >= cfg.gyro_range)
        else:
            sat = np.zeros(B, dtype=bool)
        real_sat = sat
        sat = sat | bad
        # each sensor at most once (the live node's one-epoch calls): vectorized over the sensors
        small = B <= n and len(set(s.tolist())) == B
        # --- repeats (stuck)
        prev = np.empty((B, 3))
        rep_run = np.zeros(B, dtype=np.int64)
        sat_run = np.zeros(B, dtype=np.int64)
        cnt = np.zeros(B, dtype=np.int64)
        idx_of = []
        if small:
            eq = _all3(g == self.g_prev[s])
            rep_run = np.where(eq, self.rep[s] + 1, 0)
            sat_run = np.where(sat, self.sat_run[s] + 1, 0)
            cnt = self.count[s] + 1
        for i in range(0 if small else n):
            sel = np.flatnonzero(s == i)
            idx_of.append(sel)
            if not sel.size:
                continue
            gi = g[sel]
            prev[sel[0]] = self.g_prev[i]
            prev[sel[1:]] = gi[:-1]
            eq = _all3(gi == prev[sel])
            rep_run[sel] = _run_lengths(eq, self.rep[i])
            sat_run[sel] = _run_lengths(sat[sel], self.sat_run[i])
            cnt[sel] = self.count[i] + 1 + np.arange(sel.size)
        usable = a & ~sat & (self.status[s] != EXCLUDED)
        # --- every sensor's latest usable body reading as of each row (stamp ≤ t, same epoch incl.)
        # and info_z = Σ_{j≠i} Λ_j z_j over the active others. Two shortcuts where each row's
        # readings are those of its own epoch, Σ_{j≠i} = Σ_j − Λ_i z_i: one epoch (the live
        # node's calls), and whole synchronous epochs with every active sensor usable (offline).
        one = small and bool(t[0] == t[-1])
        width = 0 if small else self._sync_width(s, t, usable)
        if one:
            Zc, Tc, Sc = self.z_last.copy(), self.t_last.copy(), self.seen.copy()
            su = s[usable]
            Zc[su] = zz[usable]
            Tc[su] = t[0]
            Sc[su] = True
            act_c = (self.status != EXCLUDED) & Sc
            others = act_c[None, :] & (np.arange(n)[None, :] != s[:, None])
            ent = self._entry(act_c)
            A, ok_ref, tr_a = ent[0][s], ent[3][s], ent[5][s]
            lz = np.einsum('jab,jb->ja', self.info, np.where(act_c[:, None], Zc, 0.0))
            info_z = lz.sum(axis=0)[None, :] - lz[s]
            age = np.where(others, t[0] - Tc[None, :], 0).max(axis=1) * 1e-9
        elif width:
            act_c = np.zeros(n, dtype=bool)
            act_c[s[:width]] = True
            ent = self._entry(act_c)
            A, ok_ref, tr_a = None, ent[3][s], ent[5][s]
            # one (E, 3) × (3, 3) product per sensor column (a per-row gather of the matrices costs 3×)
            zg = zz.reshape(-1, width, 3)
            lz = np.empty_like(zg)
            for j, i in enumerate(s[:width].tolist()):
                np.matmul(zg[:, j], self.info[i].T, out=lz[:, j])
            info_z = np.einsum('kja->ka', lz)[:, None, :] - lz
            for j, i in enumerate(s[:width].tolist()):
                np.matmul(info_z[:, j].copy(), ent[0][i].T, out=lz[:, j])
            ref = lz.reshape(B, 3)
            age = np.zeros(B)
        else:
            Z = np.empty((B, n, 3))
            T = np.empty((B, n), dtype=np.int64)
            SEEN = np.empty((B, n), dtype=bool)
            if small:
                P = np.full(n, -1, dtype=np.int64)
                P[s[usable]] = np.flatnonzero(usable)
                Pj = np.maximum(P, 0)
                Mk = (P >= 0)[None, :] & (t[Pj][None, :] <= t[:, None])
                Z = np.where(Mk[:, :, None], zz[Pj][None], self.z_last[None])
                T = np.where(Mk, t[Pj][None, :], self.t_last[None, :])
                SEEN = Mk | self.seen[None, :]
            for j in range(0 if small else n):
                uj = idx_of[j][usable[idx_of[j]]]
                pos = np.searchsorted(t[uj], t, side='right') - 1
                have = pos >= 0
                pj = uj[np.maximum(pos, 0)] if uj.size else np.zeros(B, dtype=np.int64)
                Z[:, j] = np.where(have[:, None], zz[pj] if uj.size else 0.0, self.z_last[j])
                T[:, j] = np.where(have, t[pj] if uj.size else 0, self.t_last[j])
                SEEN[:, j] = have | self.seen[j]
            act = (self.status != EXCLUDED)[None, :] & SEEN
            others = act.copy()
            others[np.arange(B), s] = False
            # the matrices depend on the active set only: cached per set (steady state: no inversion)
            ent = self._entry(act[0]) if bool((act == act[0]).all()) else None
            if ent is not None:
                A, ok_ref, tr_a = ent[0][s], ent[3][s], ent[5][s]
            else:
                L = np.einsum('kj,jab->kab', others.astype(float), self.info)
                ok_ref = others.sum(axis=1) >= 1
                L[~ok_ref] = np.eye(3)
                A = np.linalg.inv(L)
            oth = others.astype(float)
            if small:
                info_z = np.einsum('kj,jab,kjb->ka', oth, self.info, Z)
            else:           # one matrix product per sensor: much faster on long blocks
                info_z = np.zeros((B, 3))
                for j in range(n):
                    info_z += oth[:, j, None] * (Z[:, j] @ self.info[j].T)
            age = np.where(others, t[:, None] - T, 0).max(axis=1) * 1e-9
        if A is not None:
            ref = np.einsum('kab,kb->ka', A, info_z)
        r = zz - ref
        sync = not age.any()
        # --- motion allowance m² (rad²/s²): scale factor × rate, timing × angular acceleration
        if ent is None:
            tr_a = np.einsum('kaa->k', A)
        pref = np.empty((B, 3))
        ptim = np.empty(B, dtype=np.int64)
        if small:
            pref[:] = self.ref_last[s]
            ptim[:] = self.tref_last[s]
        for i in range(0 if small else n):
            q = idx_of[i][ok_ref[idx_of[i]]]
            if not q.size:
                continue
            pref[q[0]], ptim[q[0]] = self.ref_last[i], self.tref_last[i]
            pref[q[1:]], ptim[q[1:]] = ref[q[:-1]], t[q[:-1]]
        m2, alpha2 = self._motion(ref, pref, t - ptim, ptim >= 0, tr_a)
        m2[~ok_ref] = 0.0
        mot = np.sqrt(m2)
        if ent is not None and sync:
            C = ent[1][s]
        else:
            acc2 = np.maximum(cfg.max_angular_accel ** 2, alpha2) * age ** 2
            C = self.cov[s] + A + acc2[:, None, None] * np.eye(3)
        moving = bool(m2.any())
        if ent is not None and sync and not moving:
            Ci = ent[2][s]
        elif ent is not None and sync:     # invert only where the motion allowance enters
            Ci = ent[2][s]
            mv = m2 > 0
            Ci[mv] = np.linalg.inv(C[mv] + m2[mv, None, None] * np.eye(3))
        else:
            Ci = np.linalg.inv(C + m2[:, None, None] * np.eye(3))
        # --- baseline before each sample (exponential mean of the residuals, frozen in motion
        # and while the sensor is not ok): the spike and window tests are about it
        still = m2 <= np.einsum('kaa->k', C) / (3.0 * cfg.window_samples)
        cand = a & ~sat & ok_ref
        if small:
            bprev = self.base[s]
        else:
            bprev = np.empty((B, 3))
            self._base_after = {}
            for i in range(n):
                bprev[idx_of[i]] = self._baseline(i, idx_of[i], cand, still, r)
        e = r - bprev
        nis = _quad(e, Ci)
        nis[~ok_ref] = 0.0
        iso = self.isolating()
        # --- spike events (only on usable samples of active sensors; never without isolation)
        spike = usable & ok_ref & (nis > self.thr)
        spike_first = int(np.flatnonzero(spike)[0]) if (iso and spike.any()) else B
        # --- windowed test per sensor (on non-rejected, non-saturated samples)
        wn = np.zeros(B)
        dwin = np.zeros((B, 3))
        win_rows = []
        if small:
            rows = np.flatnonzero((np.arange(B) < spike_first) & a & ~sat & ok_ref)
            si = s[rows]
            m, mw, w = self._ring_means(si, r[rows], mot[rows])
            d = m - bprev[rows]
            Si = self._window_info(C[rows], w, si, mw, ent if sync else None)
            wn[rows] = _quad(d, Si)
            dwin[rows] = d
            win_rows = rows
        for i in range(0 if small else n):
            sel = idx_of[i]
            sel = sel[(sel < spike_first) & a[sel] & ~sat[sel] & ok_ref[sel]]
            win_rows.append(sel)
            if not sel.size:
                continue
            m, mw, w = self._window(i, r[sel], mot[sel])
            d = m - bprev[sel]
            if ent is not None and sync and not ((mw != 0) | (w != cfg.window_samples)).any():
                wn[sel] = np.einsum('ka,ka->k', d @ ent[4][i], d)     # full windows, no motion
            else:
                Si = self._window_info(C[sel], w, np.full(sel.size, i), mw, ent if sync else None)
                wn[sel] = _quad(d, Si)
            dwin[sel] = d
        # --- first event
        st = self.status[s]
        cand = []
        if spike_first < B:
            cand.append((spike_first, 'spike'))
        if iso:
            bias = (st != EXCLUDED) & (wn > self.thr)
            if bias.any():
                cand.append((int(np.flatnonzero(bias)[0]), 'bias'))
        else:   # detected, not isolated: the sensor turns 'suspect' (kept, baseline frozen)
            alarm = (st == OK) & ((usable & ok_ref & (nis > self.thr)) | (wn > self.thr))
            if alarm.any():
                k = int(np.flatnonzero(alarm)[0])
                cand.append((k, 'suspect:' + ('spike' if nis[k] > self.thr else 'bias')))
        stuck = (st != EXCLUDED) & (rep_run + 1 >= self.stuck_k[s])
        if stuck.any():
            cand.append((int(np.flatnonzero(stuck)[0]), 'stuck'))
        satx = (st != EXCLUDED) & (sat_run >= cfg.saturation_samples)
        if satx.any():
            k = int(np.flatnonzero(satx)[0])
            cand.append((k, 'nonfinite' if bad[k] else 'saturated'))
        good = (st != OK) & (wn < self.thr_readmit) & (rep_run == 0) & ~sat & ok_ref
        if not iso:
            good &= nis < self.thr
        good_run = np.zeros(B, dtype=np.int64)
        if small:
            good_run = np.where(good, self.good_run[s] + 1, 0)
        for i in range(0 if small else n):
            if self.status[i] != OK and idx_of[i].size:
                good_run[idx_of[i]] = _run_lengths(good[idx_of[i]], self.good_run[i])
        readmit = (st != OK) & (good_run >= cfg.readmit_samples)
        if readmit.any():
            cand.append((int(np.flatnonzero(readmit)[0]), 'readmit'))
        ev_k, ev_kind = min(cand) if cand else (B, '')
        # --- commit up to the start of the event's epoch
        e0 = ev_k
        if ev_k < B:
            while e0 > 0 and t[e0 - 1] == t[ev_k]:
                e0 -= 1
        if small:
            self._commit_small(s, t, g, zz, r, usable, real_sat, rep_run, sat_run, good_run, cnt, e0,
                               win_rows, ref, ok_ref, mot, still)
        else:
            self._commit(s, t, g, zz, r, usable, real_sat, rep_run, sat_run, good_run, cnt, idx_of, e0,
                         win_rows, ref, ok_ref, mot, still)
        a[:e0] &= usable[:e0]
        if e0 and bool(np.any(st[:e0] == SUSPECT)):
            # suspect sensors (2 active): inflate the published covariance by d² (spike: r²)
            sus = st[:e0] == SUSPECT
            cur = np.where(sus[:, None], dwin[:e0] ** 2, 0.0)
            cur = np.where((sus & (nis[:e0] > self.thr))[:, None], np.maximum(cur, e[:e0] ** 2), cur)
            infl[k0:k0 + e0] = cur
            self.unisolated_alarms += int(np.sum(sus & ((nis[:e0] > self.thr) | (wn[:e0] > self.thr))))
            self.inflation = cur[-1].copy()
        elif e0:
            self.inflation = np.zeros(3)
        if ev_k == B:
            return k0 + B
        # --- apply the event at ev_k (sample of sensor i)
        i = int(s[ev_k])
        stamp = int(t[ev_k])
        if ev_kind == 'spike':
            # the largest failing sample of that epoch
            ep = np.flatnonzero((t == t[ev_k]) & spike)
            kk = int(ep[np.argmax(nis[ep])])
            i = int(s[kk])
            acc[k0 + kk] = False
            self.rejected[i] += 1
            hist = np.append(self.spike_hist[i], cnt[kk])
            hist = hist[hist > cnt[kk] - cfg.window_samples]
            self.spike_hist[i] = hist
            self._log(stamp, i, 'spike rejected')
            if hist.size >= cfg.spike_count:
                self._exclude(i, stamp, 'spikes')
        elif ev_kind.startswith('suspect:'):
            self.status[i] = SUSPECT
            self.reason[i] = ev_kind.split(':')[1]
            self.since[i] = stamp
            self.good_run[i] = 0
            self._log(stamp, i, f'suspect ({self.reason[i]}): detected, not isolated (2 active sensors)')
        elif ev_kind == 'readmit':
            self._log(stamp, i, 'readmitted' if self.status[i] == EXCLUDED else 'consistent again')
            self.status[i] = OK
            self.reason[i] = ''
            self.since[i] = -1
            self.good_run[i] = 0
            self.spike_hist[i] = np.zeros(0, dtype=np.int64)
        else:
            self._exclude(i, stamp, ev_kind)
        return k0 + e0

    def _motion(self, ref: np.ndarray, pref: np.ndarray, dt_ns: np.ndarray, have: np.ndarray,
                tr_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Motion allowance m² = (s_f·|ẑ|)² + (τ_d·|α̂|)² and α̂² (rad²/s⁴), from the reference ẑ,
        the previous one (dt_ns before; ``have``: there is one) and tr Cov ẑ: only what stands
        out of ẑ's noise (3σ) counts as motion."""
        cfg = self.cfg
        dtp = dt_ns * 1e-9
        have_prev = have & (dtp > 0)
        dz2 = np.maximum(0.0, _sq(ref - pref) - 18.0 * tr_a)
        alpha2 = np.where(have_prev, dz2 / np.where(have_prev, dtp, 1.0) ** 2, 0.0)
        m2 = ((cfg.scale_factor_tolerance ** 2) * np.maximum(0.0, _sq(ref) - 9.0 * tr_a)
              + (cfg.timing_tolerance_s ** 2) * alpha2)
        return m2, alpha2

    def _quiet_epoch(self, s: np.ndarray, t: np.ndarray, g: np.ndarray, zz: np.ndarray) -> bool:
        """One epoch of every sensor (in order), all ok and seen, with nothing to decide: the
        one-epoch path's arithmetic without its event bookkeeping (the same values, committed
        by :meth:`_commit_small`). False when it is not such an epoch: then :meth:`_block` runs."""
        cfg = self.cfg
        n = self.n
        if (n < 3 or t[0] != t[-1] or bool(self._bad.any()) or bool(self.status.any())
                or not bool(self.seen.all())):
            return False
        if cfg.gyro_range is not None and bool((np.abs(g) >= cfg.gyro_range).any()):
            return False
        rep_run = np.where(_all3(g == self.g_prev), self.rep + 1, 0)
        if bool((rep_run + 1 >= self.stuck_k).any()):
            return False
        ent = self._entry(np.ones(n, dtype=bool))
        A, C, tr_a = ent[0], ent[1], ent[5]
        lz = np.einsum('jab,jb->ja', self.info, zz)
        ref = np.einsum('kab,kb->ka', A, lz.sum(axis=0)[None, :] - lz)
        r = zz - ref
        m2, _ = self._motion(ref, self.ref_last, t - self.tref_last, self.tref_last >= 0, tr_a)
        mot = np.sqrt(m2)
        Ci = np.linalg.inv(C + m2[:, None, None] * np.eye(3)) if bool(m2.any()) else ent[2]
        e = r - self.base
        if bool((_quad(e, Ci) > self.thr).any()):
            return False
        W = cfg.window_samples
        ar = np.arange(n)
        m, mw, w = self._ring_means(ar, r, mot)
        d = m - self.base
        Si = self._window_info(C, w, ar, mw, ent)
        if bool((_quad(d, Si) > self.thr).any()):
            return False
        still = m2 <= ent[6] / (3.0 * W)
        yes, zero = np.ones(n, dtype=bool), np.zeros(n, dtype=np.int64)
        self._commit_small(s, t, g, zz, r, yes, np.zeros(n, dtype=bool), rep_run, zero, zero,
                           self.count + 1, n, ar, ref, yes, mot, still)
        self.inflation = np.zeros(3)
        self.quiet_epochs += 1
        return True

    def _sync_width(self, s: np.ndarray, t: np.ndarray, usable: np.ndarray) -> int:
        """Sensors per epoch if the block is whole epochs of the same sensors, every sample usable
        and every active sensor heard of among them (no row uses an older reading), else 0."""
        B = s.size
        if not usable.all():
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

    @property
    def unisolated(self) -> str:
        """'' or the test of a fault detected but not isolated (a 'suspect' sensor)."""
        r = sorted({self.reason[i] for i in range(self.n) if self.status[i] == SUSPECT})
        return ', '.join(r)

    def _exclude(self, i: int, stamp: int, why: str) -> None:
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

    def _window(self, i: int, ri: np.ndarray, mi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Means over the last W samples (each sample included) of the residuals and of the motion
        allowances; the window sizes."""
        W = self.cfg.window_samples
        buf, mbuf = self._buf(i)
        b, k = buf.shape[0], ri.shape[0]
        # cumulative sums behind W zeros: the sum over samples (e - W, e] is cs[W + e] - cs[e]
        cs = np.zeros((W + b + k + 1, 3))
        np.cumsum(buf, axis=0, out=cs[W + 1:W + 1 + b])
        if b:
            ri = ri.copy()
            ri[0] += cs[W + b]
        np.cumsum(ri, axis=0, out=cs[W + 1 + b:])
        cm = np.zeros(W + b + k + 1)
        np.cumsum(mbuf, out=cm[W + 1:W + 1 + b])
        if b:
            mi = mi.copy()
            mi[0] += cm[W + b]
        np.cumsum(mi, out=cm[W + 1 + b:])
        hi, lo = slice(W + b + 1, W + b + 1 + k), slice(b + 1, b + 1 + k)
        w = np.minimum(b + 1 + np.arange(k), W).astype(float)
        return (cs[hi] - cs[lo]) / w[:, None], (cm[hi] - cm[lo]) / w, w

    def _ring_means(self, si: np.ndarray, r: np.ndarray, mot: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_window` for one new sample of each sensor in ``si`` (distinct), from the running
        sums: the slot at a ring's head is its oldest residual when full, else unused (0)."""
        w = np.minimum(self.rlen[si] + 1, self.cfg.window_samples).astype(float)
        m = (self.rsum[si] - self.ring[si, self.rhead[si]] + r) / w[:, None]
        mw = (self.rsum_m[si] - self.ring_m[si, self.rhead[si]] + mot) / w
        return m, mw, w

    def _baseline(self, i: int, rows: np.ndarray, cand: np.ndarray, still: np.ndarray,
                  r: np.ndarray) -> np.ndarray:
        """Sensor i's baseline before each of its ``rows``, if every ``cand`` row among them enters
        the window and the ``still`` ones update the baseline (only while the sensor is ok)."""
        upd = rows[cand[rows] & still[rows]]
        if self.status[i] != OK or not upd.size:
            return np.broadcast_to(self.base[i], (rows.size, 3))
        after = _ewma(r[upd], self.base[i], 1.0 / self.nb[i], self.base_cnt[i])
        self._base_after[i] = (upd.size, after[-1].copy())   # the commit's result when the block has no event
        if upd.size == rows.size:     # every row updates: the baseline before row j is after row j-1
            out = np.empty_like(after)
            out[0] = self.base[i]
            out[1:] = after[:-1]
            return out
        pos = np.searchsorted(upd, rows, side='left') - 1
        return np.where((pos >= 0)[:, None], after[np.maximum(pos, 0)], self.base[i])

    def _window_info(self, C: np.ndarray, w: np.ndarray, si: np.ndarray, mw: np.ndarray,
                     ent: tuple | None) -> np.ndarray:
        """Inverse covariance of the window statistic d: C/w + C/(2·n_b) + drift + (mean motion
        allowance)² per axis (a scale-factor offset does not average out)."""
        if ent is None:
            return self._window_inv(C, w, si, mw)
        odd = (mw != 0) | (w != self.cfg.window_samples)
        out = ent[4][si]
        if odd.any():            # invert only where the window is short or motion enters
            out[odd] = self._window_inv(C[odd], w[odd], si[odd], mw[odd])
        return out

    def _window_inv(self, C: np.ndarray, w: np.ndarray, si: np.ndarray, mw: np.ndarray) -> np.ndarray:
        return np.linalg.inv(C * (1.0 / w + 1.0 / (2.0 * self.nb[si]))[:, None, None]
                             + (self.drift_var[si] + mw ** 2)[:, None, None] * np.eye(3)[None])

    def _entry(self, act: np.ndarray) -> tuple:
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
            ent = self._cache[key] = (A, C, np.linalg.inv(C), ok, Sinv, np.einsum('kaa->k', A),
                                      np.einsum('kaa->k', C))
        return ent

    def _buf(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Sensor i's last residuals and motion allowances, oldest first."""
        W = self.cfg.window_samples
        idx = (self.rhead[i] - self.rlen[i] + np.arange(self.rlen[i])) % W
        return self.ring[i, idx], self.ring_m[i, idx]

    def _commit_small(self, s, t, g, zz, r, usable, sat, rep_run, sat_run, good_run, cnt, e0,
                      win_rows, ref, ok_ref, mot, still) -> None:
        """:meth:`_commit` when each sensor has at most one sample (vectorized over sensors)."""
        W = self.cfg.window_samples
        sel = np.arange(e0)
        si = s[sel]
        self.g_prev[si] = g[sel]
        self.rep[si] = rep_run[sel]
        self.sat_run[si] = sat_run[sel]
        self.count[si] = cnt[sel]
        self.saturated[si] += sat[sel]
        nok = self.status[si] != OK
        self.good_run[si[nok]] = good_run[sel][nok]
        u = sel[usable[sel]]
        self.z_last[s[u]] = zz[u]
        self.t_last[s[u]] = t[u]
        self.seen[s[u]] = True
        q = sel[ok_ref[sel]]
        self.ref_last[s[q]] = ref[q]
        self.tref_last[s[q]] = t[q]
        w = win_rows[win_rows < e0]
        sw = s[w]
        hd = self.rhead[sw]
        self.rsum[sw] += r[w] - self.ring[sw, hd]
        self.rsum_m[sw] += mot[w] - self.ring_m[sw, hd]
        self.ring[sw, hd] = r[w]
        self.ring_m[sw, hd] = mot[w]
        hd = (hd + 1) % W
        self.rhead[sw] = hd
        self.rlen[sw] = np.minimum(self.rlen[sw] + 1, W)
        wrap = sw[hd == 0]
        if wrap.size:      # re-sum once per W samples: the running sums do not drift
            self.rsum[wrap] = self.ring[wrap].sum(axis=1)
            self.rsum_m[wrap] = self.ring_m[wrap].sum(axis=1)
        ok = (self.status[sw] == OK) & still[w]
        wo, so = w[ok], sw[ok]
        al = np.maximum(1.0 / self.nb[so], 1.0 / (self.base_cnt[so] + 1))
        self.base[so] = self.base[so] + al[:, None] * (r[wo] - self.base[so])
        self.base_cnt[so] += 1

    def _commit(self, s, t, g, zz, r, usable, sat, rep_run, sat_run, good_run, cnt, idx_of, e0,
                win_rows, ref, ok_ref, mot, still) -> None:
        """Carry the state over samples [0, e0) of the block (no event among them)."""
        W = self.cfg.window_samples
        for i in range(self.n):
            sel = idx_of[i]
            sel = sel[sel < e0]
            if not sel.size:
                continue
            last = sel[-1]
            self.g_prev[i] = g[last]
            self.rep[i] = rep_run[last]
            self.sat_run[i] = sat_run[last]
            self.count[i] = cnt[last]
            self.saturated[i] += int(sat[sel].sum())
            if self.status[i] != OK:
                self.good_run[i] = good_run[last]
            u = sel[usable[sel]]
            if u.size:
                self.z_last[i] = zz[u[-1]]
                self.t_last[i] = t[u[-1]]
                self.seen[i] = True
            q = sel[ok_ref[sel]]
            if q.size:
                self.ref_last[i] = ref[q[-1]]
                self.tref_last[i] = t[q[-1]]
            w = win_rows[i]
            w = w[w < e0]
            if not w.size:
                continue
            if w.size >= W:          # the ring holds this block's last W residuals only
                new, newm = r[w[-W:]], mot[w[-W:]]
            else:
                buf, mbuf = self._buf(i)
                new = np.concatenate([buf, r[w]])[-W:]
                newm = np.concatenate([mbuf, mot[w]])[-W:]
            self.ring[i] = 0.0
            self.ring_m[i] = 0.0
            self.ring[i, :new.shape[0]] = new
            self.ring_m[i, :new.shape[0]] = newm
            self.rlen[i] = new.shape[0]
            self.rhead[i] = new.shape[0] % W
            self.rsum[i] = new.sum(axis=0)
            self.rsum_m[i] = newm.sum()
            wu = w[still[w]]
            if self.status[i] == OK and wu.size:
                hit = self._base_after.get(i) if e0 == s.size else None
                if hit is not None and hit[0] == wu.size:
                    self.base[i] = hit[1]
                else:
                    self.base[i] = _ewma(r[wu], self.base[i], 1.0 / self.nb[i], self.base_cnt[i])[-1].copy()
                self.base_cnt[i] += wu.size

    # ------------------------------------------------------------------ state transfer

    def export_state(self) -> dict:
        """Everything :meth:`screen` learned (status, counters, events, windows, baselines; not the
        per-call scratch), picklable: for :meth:`import_state` in another process (screen_ahead)."""
        return {k: v for k, v in vars(self).items() if k != '_bad'}

    def import_state(self, state: dict) -> None:
        """Take over the state of :meth:`export_state` of a detector of the same configuration."""
        vars(self).update(state)


def _run_lengths(flag: np.ndarray, carry: int) -> np.ndarray:
    """Length of the run of True ending at each element (carry: the run before element 0)."""
    flag = np.asarray(flag, dtype=bool)
    if not flag.size:
        return np.zeros(0, dtype=np.int64)
    idx = np.arange(flag.size)
    last_false = np.where(~flag, idx, -1)
    np.maximum.accumulate(last_false, out=last_false)
    run = idx - last_false
    run = np.where(last_false < 0, run + int(carry), run)
    return np.where(flag, run, 0).astype(np.int64)


def _ewma(x: np.ndarray, b0: np.ndarray, alpha: float, n0: float) -> np.ndarray:
    """Exponential mean b_k = b_{k-1} + α_k (x_k − b_{k-1}), α_k = max(α, 1/(n0 + k)) (a plain mean
    while fewer than 1/α samples are in); returns b after each sample."""
    m = x.shape[0]
    b0 = np.asarray(b0, float)
    k = n0 + 1 + np.arange(m)
    npl = int(np.sum(1.0 / k > alpha))
    y = np.empty_like(x)
    if npl:
        y[:npl] = (b0 * n0 + np.cumsum(x[:npl], axis=0)) / k[:npl, None]
    bs = y[npl - 1] if npl else b0
    if npl < m:
        y[npl:] = _ewma_fixed(x[npl:], alpha, bs)
    return y


def _ewma_fixed(x: np.ndarray, alpha: float, y0: np.ndarray) -> np.ndarray:
    """y_k = (1 − α) y_{k−1} + α x_k from y_0, for k = 1..m, as y_k = aᵏ (y_0 + α Σ_{j≤k} a⁻ʲ x_j)
    (a = 1 − α) in runs short enough that a⁻ʲ stays ≤ 1e4 (rounding ≲ 1e-12 relative)."""
    a = 1.0 - alpha
    run = x.shape[0] if a >= 1.0 else max(1, int(math.log(1e4) / -math.log(a)))
    out = np.empty_like(x)
    y = np.asarray(y0, dtype=float)
    for s0 in range(0, x.shape[0], run):
        xb = x[s0:s0 + run]
        p = a ** np.arange(1, xb.shape[0] + 1, dtype=float)
        out[s0:s0 + xb.shape[0]] = p[:, None] * (y + alpha * np.cumsum(xb / p[:, None], axis=0))
        y = out[s0 + xb.shape[0] - 1]
    return out


FAULT_KINDS = ('spike', 'spike_burst', 'bias_step', 'bias_ramp', 'stuck', 'saturation', 'nan')


def inject_fault(gyro: np.ndarray, stamp_ns: np.ndarray, kind: str, t0_s: float, t1_s: float,
                 sigma: float, gyro_range: float = 0.5, rate_hz: float | None = None) -> np.ndarray:
    """A copy of one sensor's gyro (M, 3) with fault ``kind`` over [t0, t1) s from its first stamp
    (for benches and tests). ``sigma``: the sensor's per-sample white-noise σ (rad/s).

    spike: 30σ on x once per second; spike_burst: 30σ every 10 samples; bias_step: 1.5σ on y;
    bias_ramp: z reaching 3σ after 10 s; stuck: the onset reading held; saturation: x at
    +``gyro_range``; nan: NaN readings.
    """
    g = np.array(gyro, dtype=float, copy=True)
    t = (np.asarray(stamp_ns) - stamp_ns[0]) * 1e-9
    on = (t >= t0_s) & (t < t1_s)
    idx = np.flatnonzero(on)
    if not idx.size:
        return g
    rate = rate_hz or 1.0 / float(np.median(np.diff(t)))
    if kind == 'spike':
        g[idx[::max(1, int(round(rate)))], 0] += 30 * sigma
    elif kind == 'spike_burst':
        g[idx[::10], 0] += 30 * sigma
    elif kind == 'bias_step':
        g[on, 1] += 1.5 * sigma
    elif kind == 'bias_ramp':
        g[on, 2] += 3 * sigma * (t[on] - t0_s) / 10.0
    elif kind == 'stuck':
        g[on] = g[idx[0]]
    elif kind == 'saturation':
        g[on, 0] = gyro_range
    elif kind == 'nan':
        g[on] = np.nan
    else:
        raise ValueError(f'unknown fault kind {kind!r} (known: {", ".join(FAULT_KINDS)})')
    return g
