"""The commit stage: carry rows [0, e0) of a screened block (no event among them) into the
detector's per-sensor state — latest readings and references, runs and counters, the window
ring of residuals and motion allowances with its running sums, and the baseline."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from virtual_gyro.core.faults.records import OK, BlockIndex, Commit
from virtual_gyro.core.faults.stages import baseline_updates, ring

if TYPE_CHECKING:
    from virtual_gyro.core.faults.detector import FaultDetector


def commit_epoch(det: FaultDetector, c: Commit) -> None:
    """Each sensor at most once (vectorized over the sensors): the ring takes one residual per
    window row, the baseline one exponential-mean step b += max(1/n_b, 1/(n+1))·(r − b)."""
    s, t, g, z, r, ref, has_ref, m, still, use, saturated, rep_run, sat_run, good_run, cnt, win_rows, e0 = c
    W = det.cfg.window_samples
    sel = np.arange(e0)
    si = s[sel]
    det.g_prev[si] = g[sel]
    det.rep[si] = rep_run[sel]
    det.sat_run[si] = sat_run[sel]
    det.count[si] = cnt[sel]
    det.saturated[si] += saturated[sel]
    nok = det.status[si] != OK
    det.good_run[si[nok]] = good_run[sel][nok]
    u = sel[use[sel]]
    det.z_last[s[u]] = z[u]
    det.t_last[s[u]] = t[u]
    det.seen[s[u]] = True
    q = sel[has_ref[sel]]
    det.ref_last[s[q]] = ref[q]
    det.tref_last[s[q]] = t[q]
    w = win_rows[win_rows < e0]
    sw = s[w]
    hd = det.rhead[sw]
    det.rsum[sw] += r[w] - det.ring[sw, hd]
    det.rsum_m[sw] += m[w] - det.ring_m[sw, hd]
    det.ring[sw, hd] = r[w]
    det.ring_m[sw, hd] = m[w]
    hd = (hd + 1) % W
    det.rhead[sw] = hd
    det.rlen[sw] = np.minimum(det.rlen[sw] + 1, W)
    wrap = sw[hd == 0]
    if wrap.size:      # re-sum once per W samples: the running sums do not drift
        det.rsum[wrap] = det.ring[wrap].sum(axis=1)
        det.rsum_m[wrap] = det.ring_m[wrap].sum(axis=1)
    ok = det.status[sw] == OK
    learn = ok & (det.base_var[sw] > 0)
    if learn.any():      # converging: one Kalman step of a constant (stages.baseline_updates)
        wl, sl = w[learn], sw[learn]
        c = det.lam[sl] + m[wl] * m[wl]
        v = 1.0 / (1.0 / det.base_var[sl] + 1.0 / c)
        det.base[sl] = det.base[sl] + (v / c)[:, None] * (r[wl] - det.base[sl])
        det.base_learnt[sl] += 1
        det.base_var[sl] = np.where((v <= det.v_conv[sl]) | (det.base_learnt[sl] >= det.n_conv), 0.0, v)
        det.base_cnt[sl] += still[wl]
    ok &= ~learn & still[w]
    wo, so = w[ok], sw[ok]
    al = np.maximum(1.0 / det.nb[so], 1.0 / (det.base_cnt[so] + 1))
    det.base[so] = det.base[so] + al[:, None] * (r[wo] - det.base[so])
    det.base_cnt[so] += 1


def commit_block(det: FaultDetector, c: Commit, idx: BlockIndex) -> None:
    """Any block, one pass per sensor: the ring is refilled with its last W window residuals,
    the baseline runs its exponential mean over the still ones (the baseline stage's result
    when the whole block is committed)."""
    s, t, g, z, r, ref, has_ref, m, still, use, saturated, rep_run, sat_run, good_run, cnt, win_rows, e0 = c
    for i in range(det.n):
        sel = idx.rows[i]
        sel = sel[sel < e0]
        if not sel.size:
            continue
        last = sel[-1]
        det.g_prev[i] = g[last]
        det.rep[i] = rep_run[last]
        det.sat_run[i] = sat_run[last]
        det.count[i] = cnt[last]
        det.saturated[i] += int(saturated[sel].sum())
        if det.status[i] != OK:
            det.good_run[i] = good_run[last]
        u = sel[use[sel]]
        if u.size:
            det.z_last[i] = z[u[-1]]
            det.t_last[i] = t[u[-1]]
            det.seen[i] = True
        q = sel[has_ref[sel]]
        if q.size:
            det.ref_last[i] = ref[q[-1]]
            det.tref_last[i] = t[q[-1]]
        w = win_rows[i]
        w = w[w < e0]
        if not w.size:
            continue
        _refill_ring(det, i, w, r, m)
        if det.status[i] == OK:
            hit = idx.base_after.get(i) if e0 == s.size else None
            if hit is not None and np.array_equal(hit[0], w):     # the baseline stage's result
                up = hit[1]
            else:
                up = baseline_updates(det, i, w, still[w], r[w], m[w])
            if up.rows.size:
                det.base_learnt[i] += up.learnt
                det.base[i] = up.b[-1].copy()
                det.base_var[i] = up.v[-1]
                det.base_cnt[i] = up.cnt[-1]


def _refill_ring(det: FaultDetector, i: int, w: np.ndarray, r: np.ndarray, m: np.ndarray) -> None:
    """Sensor i's ring after its window rows ``w`` (residuals ``r``, motion allowances ``m``):
    its last W, oldest at slot 0."""
    W = det.cfg.window_samples
    if w.size >= W:          # the ring holds this block's last W residuals only
        new, newm = r[w[-W:]], m[w[-W:]]
    else:
        buf, mbuf = ring(det, i)
        new = np.concatenate([buf, r[w]])[-W:]
        newm = np.concatenate([mbuf, m[w]])[-W:]
    det.ring[i] = 0.0
    det.ring_m[i] = 0.0
    det.ring[i, :new.shape[0]] = new
    det.ring_m[i, :new.shape[0]] = newm
    det.rlen[i] = new.shape[0]
    det.rhead[i] = new.shape[0] % W
    det.rsum[i] = new.sum(axis=0)
    det.rsum_m[i] = newm.sum()
