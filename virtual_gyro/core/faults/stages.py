"""The detector's stages, in their order: samples → runs → gather → residuals → motion allowance →
covariances → baseline → tests (spike, window) → decision. The commit is in
:mod:`~virtual_gyro.core.faults.commit`.

The two paths of :class:`~virtual_gyro.core.faults.detector.FaultDetector` share these stages.
Where they differ (how each row finds the others' latest readings, its sensor's previous values
and its window), a stage has an ``_epoch`` variant (each sensor at most once: vectorized over the
sensors) and a ``_block`` variant (any block: one pass per sensor); both give the same values.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from virtual_gyro.core.faults.numerics import all3, any3, ewma, quad, run_lengths, sq
from virtual_gyro.core.faults.records import (
    EXCLUDED,
    OK,
    Baseline,
    BaselineUpdates,
    BlockIndex,
    Commit,
    Covariances,
    Decision,
    Entry,
    FaultConfig,
    Gathered,
    Motion,
    Residuals,
    Runs,
    Samples,
    SpikeTest,
    WindowTest,
)

if TYPE_CHECKING:
    from virtual_gyro.core.faults.detector import FaultDetector

# ------------------------------------------------------------------ samples and runs


def samples(det: FaultDetector, sensor: np.ndarray, body: np.ndarray, raw: np.ndarray, z: np.ndarray,
            bad: np.ndarray, k0: int, k1: int) -> Samples:
    """Rows [k0, k1) and their saturation (|y| ≥ ``gyro_range`` on any axis; self-evident)."""
    g = raw[k0:k1]
    b = bad[k0:k1]
    if det.cfg.gyro_range is not None:
        saturated = any3(np.abs(np.where(b[:, None], 0.0, g)) >= det.cfg.gyro_range)
    else:
        saturated = np.zeros(k1 - k0, dtype=bool)
    return Samples(sensor[k0:k1], body[k0:k1], g, z[k0:k1], b, saturated, saturated | b)


def runs_epoch(det: FaultDetector, blk: Samples) -> Runs:
    """Repeat and saturation runs, sample counters: each sensor at most once."""
    s = blk.s
    eq = all3(blk.g == det.g_prev[s])
    return Runs(np.where(eq, det.rep[s] + 1, 0), np.where(blk.sat, det.sat_run[s] + 1, 0), det.count[s] + 1)


def runs_block(det: FaultDetector, blk: Samples) -> tuple[Runs, BlockIndex]:
    """Repeat and saturation runs, sample counters, and each sensor's rows: any block."""
    s, g = blk.s, blk.g
    B = s.size
    prev = np.empty((B, 3))
    rep = np.zeros(B, dtype=np.int64)
    sat = np.zeros(B, dtype=np.int64)
    cnt = np.zeros(B, dtype=np.int64)
    rows = []
    for i in range(det.n):
        sel = np.flatnonzero(s == i)
        rows.append(sel)
        if not sel.size:
            continue
        gi = g[sel]
        prev[sel[0]] = det.g_prev[i]
        prev[sel[1:]] = gi[:-1]
        eq = all3(gi == prev[sel])
        rep[sel] = run_lengths(eq, det.rep[i])
        sat[sel] = run_lengths(blk.sat[sel], det.sat_run[i])
        cnt[sel] = det.count[i] + 1 + np.arange(sel.size)
    return Runs(rep, sat, cnt), BlockIndex(rows)


def usable(det: FaultDetector, blk: Samples, a: np.ndarray) -> np.ndarray:
    """Rows that may become their sensor's latest reading: not rejected, not saturated or
    non-finite, of a sensor that is not excluded."""
    return a & ~blk.sat & (det.status[blk.s] != EXCLUDED)

# ------------------------------------------------------------------ gather


def gather_one_epoch(det: FaultDetector, blk: Samples, use: np.ndarray) -> Gathered:
    """One epoch, each sensor at most once: Σ_{j≠i} Λ_j z_j = Σ_j Λ_j z_j − Λ_i z_i over every
    active sensor's latest reading (this epoch's where usable)."""
    s, t, n = blk.s, blk.t, det.n
    Zc, Tc, Sc = det.z_last.copy(), det.t_last.copy(), det.seen.copy()
    su = s[use]
    Zc[su] = blk.z[use]
    Tc[su] = t[0]
    Sc[su] = True
    act_c = (det.status != EXCLUDED) & Sc
    others = act_c[None, :] & (np.arange(n)[None, :] != s[:, None])
    ent = det.entry(act_c)
    lz = np.einsum('jab,jb->ja', det.info, np.where(act_c[:, None], Zc, 0.0))
    info_z = lz.sum(axis=0)[None, :] - lz[s]
    age = np.where(others, t[0] - Tc[None, :], 0).max(axis=1) * 1e-9
    return Gathered(ent, ent.A[s], ent.has_ref[s], age, info_z, None)


def gather_sync(det: FaultDetector, blk: Samples, width: int) -> Gathered:
    """Whole synchronous epochs of the same ``width`` sensors, all usable (offline): the same
    Σ_j − Λ_i z_i per epoch, and ẑ_¬i = A_i Σ_{j≠i} Λ_j z_j as one (E, 3) × (3, 3) product per
    sensor column (a per-row gather of the matrices costs 3×)."""
    s, zz = blk.s, blk.z
    B = s.size
    act_c = np.zeros(det.n, dtype=bool)
    act_c[s[:width]] = True
    ent = det.entry(act_c)
    zg = zz.reshape(-1, width, 3)
    lz = np.empty_like(zg)
    cols = s[:width].tolist()
    for j, i in enumerate(cols):
        np.matmul(zg[:, j], det.info[i].T, out=lz[:, j])
    info_z = np.einsum('kja->ka', lz)[:, None, :] - lz
    for j, i in enumerate(cols):
        np.matmul(info_z[:, j].copy(), ent.A[i].T, out=lz[:, j])
    return Gathered(ent, None, ent.has_ref[s], np.zeros(B), None, lz.reshape(B, 3))


def gather_epoch(det: FaultDetector, blk: Samples, use: np.ndarray) -> Gathered:
    """Each sensor at most once, over several stamps: every sensor's latest usable reading with
    stamp ≤ each row's (the same epoch included), vectorized over the sensors."""
    s, t, zz, n = blk.s, blk.t, blk.z, det.n
    P = np.full(n, -1, dtype=np.int64)
    P[s[use]] = np.flatnonzero(use)
    Pj = np.maximum(P, 0)
    Mk = (P >= 0)[None, :] & (t[Pj][None, :] <= t[:, None])
    Z = np.where(Mk[:, :, None], zz[Pj][None], det.z_last[None])
    T = np.where(Mk, t[Pj][None, :], det.t_last[None, :])
    SEEN = Mk | det.seen[None, :]
    ent, A, has_ref, others = _reference_matrices(det, s, SEEN)
    info_z = np.einsum('kj,jab,kjb->ka', others.astype(float), det.info, Z)
    return Gathered(ent, A, has_ref, _age(others, t, T), info_z, None)


def gather_block(det: FaultDetector, blk: Samples, use: np.ndarray, idx: BlockIndex) -> Gathered:
    """Any block: every sensor's latest usable reading with stamp ≤ each row's (the same epoch
    included), one search and one matrix product per sensor (much faster on long blocks)."""
    s, t, zz, n = blk.s, blk.t, blk.z, det.n
    B = s.size
    Z = np.empty((B, n, 3))
    T = np.empty((B, n), dtype=np.int64)
    SEEN = np.empty((B, n), dtype=bool)
    for j in range(n):
        uj = idx.rows[j][use[idx.rows[j]]]
        pos = np.searchsorted(t[uj], t, side='right') - 1
        have = pos >= 0
        pj = uj[np.maximum(pos, 0)] if uj.size else np.zeros(B, dtype=np.int64)
        Z[:, j] = np.where(have[:, None], zz[pj] if uj.size else 0.0, det.z_last[j])
        T[:, j] = np.where(have, t[pj] if uj.size else 0, det.t_last[j])
        SEEN[:, j] = have | det.seen[j]
    ent, A, has_ref, others = _reference_matrices(det, s, SEEN)
    oth = others.astype(float)
    info_z = np.zeros((B, 3))
    for j in range(n):
        info_z += oth[:, j, None] * (Z[:, j] @ det.info[j].T)
    return Gathered(ent, A, has_ref, _age(others, t, T), info_z, None)


def _reference_matrices(det: FaultDetector, s: np.ndarray, seen: np.ndarray
                        ) -> tuple[Entry | None, np.ndarray, np.ndarray, np.ndarray]:
    """Per row, from the sensors heard of as of it: the active others, A = (Σ_{j≠i} Λ_j)⁻¹ and
    whether there is a reference; the cached entry when every row has the same active set
    (steady state: no inversion)."""
    B = s.size
    act = (det.status != EXCLUDED)[None, :] & seen
    others = act.copy()
    others[np.arange(B), s] = False
    ent = det.entry(act[0]) if bool((act == act[0]).all()) else None
    if ent is not None:
        return ent, ent.A[s], ent.has_ref[s], others
    L = np.einsum('kj,jab->kab', others.astype(float), det.info)
    has_ref = others.sum(axis=1) >= 1
    L[~has_ref] = np.eye(3)
    return None, np.linalg.inv(L), has_ref, others


def _age(others: np.ndarray, t: np.ndarray, T: np.ndarray) -> np.ndarray:
    """The oldest other reading's lag behind each row (s)."""
    return np.where(others, t[:, None] - T, 0).max(axis=1) * 1e-9

# ------------------------------------------------------------------ residuals and motion allowance


def residuals(blk: Samples, gat: Gathered) -> Residuals:
    """ẑ_¬i = A Σ_{j≠i} Λ_j z_j (the others' inverse-variance mean) and r = z_i − ẑ_¬i."""
    ref = gat.ref if gat.A is None else np.einsum('kab,kb->ka', gat.A, gat.info_z)
    tr_a = gat.ent.tr_A[blk.s] if gat.ent is not None else np.einsum('kaa->k', gat.A)
    return Residuals(gat.ent, gat.A, gat.has_ref, tr_a, gat.age, not gat.age.any(), ref, blk.z - ref)


def previous_ref_block(det: FaultDetector, blk: Samples, res: Residuals, idx: BlockIndex
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Each row's previous reference of its sensor and its stamp (-1: none), any block (rows
    without a reference are left unset: their allowance is zeroed)."""
    B = blk.s.size
    pref = np.empty((B, 3))
    ptim = np.empty(B, dtype=np.int64)
    for i in range(det.n):
        q = idx.rows[i][res.has_ref[idx.rows[i]]]
        if not q.size:
            continue
        pref[q[0]], ptim[q[0]] = det.ref_last[i], det.tref_last[i]
        pref[q[1:]], ptim[q[1:]] = res.ref[q[:-1]], blk.t[q[:-1]]
    return pref, ptim


def motion_allowance(det: FaultDetector, res: Residuals, t: np.ndarray, pref: np.ndarray,
                     ptim: np.ndarray) -> Motion:
    """m² of each row from its reference and its sensor's previous one (0 without a reference)."""
    m2, alpha2 = motion(det.cfg, res.ref, pref, t - ptim, ptim >= 0, res.tr_A)
    m2[~res.has_ref] = 0.0
    return Motion(m2, alpha2, np.sqrt(m2))


def motion(cfg: FaultConfig, ref: np.ndarray, pref: np.ndarray, dt_ns: np.ndarray, have: np.ndarray,
           tr_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Motion allowance m² = (s_f·|ẑ|)² + (τ_d·|α̂|)² and α̂² (rad²/s⁴), from the reference ẑ,
    the previous one (dt_ns before; ``have``: there is one) and tr Cov ẑ: only what stands
    out of ẑ's noise (3σ) counts as motion."""
    dtp = dt_ns * 1e-9
    have_prev = have & (dtp > 0)
    dz2 = np.maximum(0.0, sq(ref - pref) - 18.0 * tr_a)
    alpha2 = np.where(have_prev, dz2 / np.where(have_prev, dtp, 1.0) ** 2, 0.0)
    m2 = ((cfg.scale_factor_tolerance ** 2) * np.maximum(0.0, sq(ref) - 9.0 * tr_a)
          + (cfg.timing_tolerance_s ** 2) * alpha2)
    return m2, alpha2

# ------------------------------------------------------------------ covariances and baseline


def covariances(det: FaultDetector, s: np.ndarray, res: Residuals, mo: Motion) -> Covariances:
    """C = Λ_i⁻¹ + A + (max(α_max, |α̂|)·age)²·I (cached when synchronous), (C + m²I)⁻¹ (inverted
    only where motion enters), and which rows update the baseline (m² ≤ tr C / (3W))."""
    cfg, ent, m2 = det.cfg, res.ent, mo.m2
    if ent is not None and res.sync:
        C = ent.C[s]
    else:
        acc2 = np.maximum(cfg.max_angular_accel ** 2, mo.alpha2) * res.age ** 2
        C = det.cov[s] + res.A + acc2[:, None, None] * np.eye(3)
    moving = bool(m2.any())
    if ent is not None and res.sync and not moving:
        Ci = ent.C_inv[s]
    elif ent is not None and res.sync:     # invert only where the motion allowance enters
        Ci = ent.C_inv[s]
        mv = m2 > 0
        Ci[mv] = np.linalg.inv(C[mv] + m2[mv, None, None] * np.eye(3))
    else:
        Ci = np.linalg.inv(C + m2[:, None, None] * np.eye(3))
    still = m2 <= np.einsum('kaa->k', C) / (3.0 * cfg.window_samples)
    return Covariances(C, Ci, still)


def baseline_block(det: FaultDetector, blk: Samples, a: np.ndarray, res: Residuals, cov: Covariances,
                   mo: Motion, idx: BlockIndex) -> Baseline:
    """Each row's baseline before it and its variance, any block (:func:`baseline_updates` over
    the rows that enter the window)."""
    cand = a & ~blk.sat & res.has_ref
    bprev = np.empty((blk.s.size, 3))
    vprev = np.empty(blk.s.size)
    for i in range(det.n):
        rows = idx.rows[i]
        c = rows[cand[rows]]
        up = baseline_updates(det, i, c, cov.still[c], res.r[c], mo.m[c])
        idx.base_after[i] = (c, up)
        pos = np.searchsorted(up.rows, rows, side='left') - 1
        have = pos >= 0
        p = np.maximum(pos, 0)
        if up.rows.size:
            bprev[rows] = np.where(have[:, None], up.b[p], det.base[i])
            vprev[rows] = np.where(have, up.v[p], det.base_var[i])
        else:
            bprev[rows], vprev[rows] = det.base[i], det.base_var[i]
    return Baseline(bprev, vprev)


def baseline_epoch(det: FaultDetector, s: np.ndarray) -> Baseline:
    """Each sensor at most once: its baseline and the baseline's variance before this sample."""
    return Baseline(det.base[s], det.base_var[s])


def baseline_updates(det: FaultDetector, i: int, rows: np.ndarray, still: np.ndarray, r: np.ndarray,
                     m: np.ndarray) -> BaselineUpdates:
    """Sensor i's baseline over its window ``rows`` (only while the sensor is ok).

    While it converges (v_b > 0) every row updates it, as a Kalman filter of a constant from the
    offset prior (1/v_b += 1/(λ + m²): a moving row weighs less), until v_b ≤ λ/(10·W) or after
    10·W rows (in motion: v_b ≤ (λ + m²)/(10·W), small beside the window's C/W + m̄²); after, the
    exponential mean over the still rows (frozen in motion)."""
    none = BaselineUpdates(rows[:0], np.zeros((0, 3)), np.zeros(0), np.zeros(0))
    if det.status[i] != OK or not rows.size:
        return none
    b0, v0, n0 = det.base[i], float(det.base_var[i]), float(det.base_cnt[i])
    k = 0
    parts = []
    if v0 > 0:
        info = 1.0 / v0 + np.cumsum(1.0 / (det.lam[i] + m * m))
        seen = det.base_learnt[i] + 1 + np.arange(rows.size)
        done = np.flatnonzero((info >= 1.0 / det.v_conv[i]) | (seen >= det.n_conv))
        k = int(done[0]) + 1 if done.size else rows.size
        w = 1.0 / (det.lam[i] + m[:k] * m[:k])
        bl = (b0 / v0 + np.cumsum(r[:k] * w[:, None], axis=0)) / info[:k, None]
        vl = 1.0 / info[:k]
        if done.size:
            vl[-1] = 0.0
        cl = n0 + np.cumsum(still[:k])
        parts.append(BaselineUpdates(rows[:k], bl, vl, cl, k))
        b0, n0 = bl[-1], float(cl[-1])
        if not done.size:
            return parts[0]
    su = np.flatnonzero(still[k:]) + k
    if su.size:
        be = ewma(r[su], b0, 1.0 / det.nb[i], n0)
        parts.append(BaselineUpdates(rows[su], be, np.zeros(su.size), n0 + 1.0 + np.arange(su.size)))
    if not parts:
        return none
    if len(parts) == 1:
        return parts[0]
    return BaselineUpdates(*(np.concatenate([p[j] for p in parts]) for j in range(4)), k)

# ------------------------------------------------------------------ tests


def spike_test(det: FaultDetector, use: np.ndarray, res: Residuals, cov: Covariances, mo: Motion,
               base: Baseline) -> SpikeTest:
    """eᵀ(C + (m² + v_b)I)⁻¹e > χ²₃(p) on usable rows with a reference (never an event without
    isolation); v_b the baseline's variance while it converges (0 after)."""
    e = res.r - base.b
    Ci = cov.C_inv
    learning = base.v > 0
    if learning.any():
        Ci = Ci.copy()
        Ci[learning] = np.linalg.inv(cov.C[learning]
                                     + (mo.m2[learning] + base.v[learning])[:, None, None] * np.eye(3))
    nis = quad(e, Ci)
    nis[~res.has_ref] = 0.0
    iso = det.isolating()
    spike = use & res.has_ref & (nis > det.thr)
    first = int(np.flatnonzero(spike)[0]) if (iso and spike.any()) else spike.size
    return SpikeTest(e, nis, spike, first, iso)


def window_epoch(det: FaultDetector, blk: Samples, a: np.ndarray, res: Residuals, mo: Motion,
                 cov: Covariances, base: Baseline, spk: SpikeTest) -> WindowTest:
    """The window test, each sensor at most once: the window means from the running sums."""
    B = blk.s.size
    wn = np.zeros(B)
    dwin = np.zeros((B, 3))
    rows = np.flatnonzero((np.arange(B) < spk.first) & a & ~blk.sat & res.has_ref)
    si = blk.s[rows]
    m, mw, w = ring_means(det, si, res.r[rows], mo.m[rows])
    d = m - base.b[rows]
    Si = window_info(det, cov.C[rows], w, si, mw, res.ent if res.sync else None, base.v[rows])
    wn[rows] = quad(d, Si)
    dwin[rows] = d
    return WindowTest(wn, dwin, rows)


def window_block(det: FaultDetector, blk: Samples, a: np.ndarray, res: Residuals, mo: Motion,
                 cov: Covariances, base: Baseline, spk: SpikeTest, idx: BlockIndex) -> WindowTest:
    """The window test, any block: per sensor, the window means over its ring and its rows."""
    W, ent = det.cfg.window_samples, res.ent
    B = blk.s.size
    wn = np.zeros(B)
    dwin = np.zeros((B, 3))
    rows = []
    for i in range(det.n):
        sel = idx.rows[i]
        sel = sel[(sel < spk.first) & a[sel] & ~blk.sat[sel] & res.has_ref[sel]]
        rows.append(sel)
        if not sel.size:
            continue
        m, mw, w = _window(det, i, res.r[sel], mo.m[sel])
        d = m - base.b[sel]
        v = base.v[sel]
        if ent is not None and res.sync and not ((mw != 0) | (w != W) | (v != 0)).any():
            wn[sel] = np.einsum('ka,ka->k', d @ ent.window_inv[i], d)     # full windows, no motion
        else:
            Si = window_info(det, cov.C[sel], w, np.full(sel.size, i), mw, ent if res.sync else None, v)
            wn[sel] = quad(d, Si)
        dwin[sel] = d
    return WindowTest(wn, dwin, rows)


def ring(det: FaultDetector, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Sensor i's last residuals and motion allowances, oldest first."""
    W = det.cfg.window_samples
    idx = (det.rhead[i] - det.rlen[i] + np.arange(det.rlen[i])) % W
    return det.ring[i, idx], det.ring_m[i, idx]


def _window(det: FaultDetector, i: int, ri: np.ndarray, mi: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Means over the last W samples (each sample included) of the residuals and of the motion
    allowances; the window sizes."""
    W = det.cfg.window_samples
    buf, mbuf = ring(det, i)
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


def ring_means(det: FaultDetector, si: np.ndarray, r: np.ndarray, mot: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_window` for one new sample of each sensor in ``si`` (distinct), from the running
    sums: the slot at a ring's head is its oldest residual when full, else unused (0)."""
    w = np.minimum(det.rlen[si] + 1, det.cfg.window_samples).astype(float)
    m = (det.rsum[si] - det.ring[si, det.rhead[si]] + r) / w[:, None]
    mw = (det.rsum_m[si] - det.ring_m[si, det.rhead[si]] + mot) / w
    return m, mw, w


def window_info(det: FaultDetector, C: np.ndarray, w: np.ndarray, si: np.ndarray, mw: np.ndarray,
                ent: Entry | None, v: np.ndarray | None = None) -> np.ndarray:
    """Inverse covariance of the window statistic d: C/w + C/(2·n_b) + drift + (mean motion
    allowance)² per axis (a scale-factor offset does not average out) + v_b (the baseline's
    variance while it converges)."""
    v = np.zeros(si.size) if v is None else v
    if ent is None:
        return window_inv(det, C, w, si, mw, v)
    odd = (mw != 0) | (w != det.cfg.window_samples) | (v != 0)
    out = ent.window_inv[si]
    if odd.any():            # invert only where the window is short, motion enters or the baseline learns
        out[odd] = window_inv(det, C[odd], w[odd], si[odd], mw[odd], v[odd])
    return out


def window_inv(det: FaultDetector, C: np.ndarray, w: np.ndarray, si: np.ndarray, mw: np.ndarray,
               v: np.ndarray) -> np.ndarray:
    """(C/w + C/(2·n_b) + (drift + m̄² + v_b)·I)⁻¹ per row."""
    return np.linalg.inv(C * (1.0 / w + 1.0 / (2.0 * det.nb[si]))[:, None, None]
                         + (det.drift_var[si] + mw ** 2 + v)[:, None, None] * np.eye(3)[None])

# ------------------------------------------------------------------ decision


def consistent(det: FaultDetector, st: np.ndarray, blk: Samples, runs: Runs, res: Residuals,
               spk: SpikeTest, win: WindowTest) -> np.ndarray:
    """Rows of a sensor not ok that count towards readmission: window statistic below
    χ²₃(``fault_readmit_probability``), no repeat, no saturation (and no spike without isolation)."""
    good = (st != OK) & (win.wn < det.thr_readmit) & (runs.rep == 0) & ~blk.sat & res.has_ref
    if not spk.iso:
        good &= spk.nis < det.thr
    return good


def good_runs_block(det: FaultDetector, good: np.ndarray, idx: BlockIndex) -> np.ndarray:
    """Consecutive consistent rows of each sensor not ok, any block."""
    good_run = np.zeros(good.size, dtype=np.int64)
    for i in range(det.n):
        if det.status[i] != OK and idx.rows[i].size:
            good_run[idx.rows[i]] = run_lengths(good[idx.rows[i]], det.good_run[i])
    return good_run


def decide(det: FaultDetector, st: np.ndarray, blk: Samples, runs: Runs, use: np.ndarray,
           res: Residuals, spk: SpikeTest, win: WindowTest, good_run: np.ndarray) -> Decision:
    """The first event of the block (the lowest row; at a tie the first kind by name) and the
    start of its epoch: spike, bias (window), suspect (no isolation), stuck, saturated or
    non-finite, readmission."""
    cfg, thr = det.cfg, det.thr
    B = blk.s.size
    cand = []
    if spk.first < B:
        cand.append((spk.first, 'spike'))
    if spk.iso:
        bias = (st != EXCLUDED) & ~det.kept[blk.s] & (win.wn > thr)
        if bias.any():
            cand.append((int(np.flatnonzero(bias)[0]), 'bias'))
    else:   # detected, not isolated: the sensor turns 'suspect' (kept, baseline frozen)
        alarm = (st == OK) & ((use & res.has_ref & (spk.nis > thr)) | (win.wn > thr))
        if alarm.any():
            k = int(np.flatnonzero(alarm)[0])
            cand.append((k, 'suspect:' + ('spike' if spk.nis[k] > thr else 'bias')))
    stuck = (st != EXCLUDED) & (runs.rep + 1 >= det.stuck_k[blk.s])
    if stuck.any():
        cand.append((int(np.flatnonzero(stuck)[0]), 'stuck'))
    satx = (st != EXCLUDED) & (runs.sat >= cfg.saturation_samples)
    if satx.any():
        k = int(np.flatnonzero(satx)[0])
        cand.append((k, 'nonfinite' if blk.bad[k] else 'saturated'))
    readmit = (st != OK) & (good_run >= cfg.readmit_samples)
    if readmit.any():
        cand.append((int(np.flatnonzero(readmit)[0]), 'readmit'))
    ev_k, ev_kind = min(cand) if cand else (B, '')
    e0 = ev_k
    if ev_k < B:
        while e0 > 0 and blk.t[e0 - 1] == blk.t[ev_k]:
            e0 -= 1
    return Decision(ev_k, ev_kind, e0, st, good_run)


def commit_record(blk: Samples, runs: Runs, use: np.ndarray, res: Residuals, mo: Motion,
                  cov: Covariances, win: WindowTest, dec: Decision) -> Commit:
    """What the commit of rows [0, e0) takes, from the stages' records."""
    return Commit(blk.s, blk.t, blk.g, blk.z, res.r, res.ref, res.has_ref, mo.m, cov.still, use,
                  blk.saturated, runs.rep, runs.sat, dec.good_run, runs.cnt, win.rows, dec.e0)
