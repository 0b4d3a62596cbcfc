"""The commit stage: carry rows [0, e0) of a screened block (no event among them) into the
detector's per-sensor state — latest readings and references, runs and counters, the window
ring of residuals and motion allowances with its running sums, and the baseline."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from virtual_gyro.core.faults.numerics import ewma
from virtual_gyro.core.faults.records import OK, BlockIndex, Commit
from virtual_gyro.core.faults.stages import ring

if TYPE_CHECKING:
    from virtual_gyro.core.faults.detector import FaultDetector


def commit_epoch(det: FaultDetector, c: Commit) -> None:
    """Each sensor at most once (vectorized over the sensors): the ring takes one residual per
    window row, the baseline one exponential-mean step b += max(1/n_b, 1/(n+1))·(r − b)."""
    W = det.cfg.window_samples
    sel = np.arange(c.e0)
    si = c.s[sel]
    det.g_prev[si] = c.g[sel]
    det.rep[si] = c.rep_run[sel]
    det.sat_run[si] = c.sat_run[sel]
    det.count[si] = c.cnt[sel]
    det.saturated[si] += c.saturated[sel]
    nok = det.status[si] != OK
    det.good_run[si[nok]] = c.good_run[sel][nok]
    u = sel[c.usable[sel]]
    det.z_last[c.s[u]] = c.z[u]
    det.t_last[c.s[u]] = c.t[u]
    det.seen[c.s[u]] = True
    q = sel[c.has_ref[sel]]
    det.ref_last[c.s[q]] = c.ref[q]
    det.tref_last[c.s[q]] = c.t[q]
    w = c.win_rows[c.win_rows < c.e0]
    sw = c.s[w]
    hd = det.rhead[sw]
    det.rsum[sw] += c.r[w] - det.ring[sw, hd]
    det.rsum_m[sw] += c.m[w] - det.ring_m[sw, hd]
    det.ring[sw, hd] = c.r[w]
    det.ring_m[sw, hd] = c.m[w]
    hd = (hd + 1) % W
    det.rhead[sw] = hd
    det.rlen[sw] = np.minimum(det.rlen[sw] + 1, W)
    wrap = sw[hd == 0]
    if wrap.size:      # re-sum once per W samples: the running sums do not drift
        det.rsum[wrap] = det.ring[wrap].sum(axis=1)
        det.rsum_m[wrap] = det.ring_m[wrap].sum(axis=1)
    ok = (det.status[sw] == OK) & c.still[w]
    wo, so = w[ok], sw[ok]
    al = np.maximum(1.0 / det.nb[so], 1.0 / (det.base_cnt[so] + 1))
    det.base[so] = det.base[so] + al[:, None] * (c.r[wo] - det.base[so])
    det.base_cnt[so] += 1


def commit_block(det: FaultDetector, c: Commit, idx: BlockIndex) -> None:
    """Any block, one pass per sensor: the ring is refilled with its last W window residuals,
    the baseline runs its exponential mean over the still ones (the baseline stage's result
    when the whole block is committed)."""
    e0 = c.e0
    for i in range(det.n):
        sel = idx.rows[i]
        sel = sel[sel < e0]
        if not sel.size:
            continue
        last = sel[-1]
        det.g_prev[i] = c.g[last]
        det.rep[i] = c.rep_run[last]
        det.sat_run[i] = c.sat_run[last]
        det.count[i] = c.cnt[last]
        det.saturated[i] += int(c.saturated[sel].sum())
        if det.status[i] != OK:
            det.good_run[i] = c.good_run[last]
        u = sel[c.usable[sel]]
        if u.size:
            det.z_last[i] = c.z[u[-1]]
            det.t_last[i] = c.t[u[-1]]
            det.seen[i] = True
        q = sel[c.has_ref[sel]]
        if q.size:
            det.ref_last[i] = c.ref[q[-1]]
            det.tref_last[i] = c.t[q[-1]]
        w = c.win_rows[i]
        w = w[w < e0]
        if not w.size:
            continue
        _refill_ring(det, i, c.r[w], c.m[w])
        wu = w[c.still[w]]
        if det.status[i] == OK and wu.size:
            hit = idx.base_after.get(i) if e0 == c.s.size else None
            if hit is not None and hit[0] == wu.size:
                det.base[i] = hit[1]
            else:
                det.base[i] = ewma(c.r[wu], det.base[i], 1.0 / det.nb[i], det.base_cnt[i])[-1].copy()
            det.base_cnt[i] += wu.size


def _refill_ring(det: FaultDetector, i: int, r: np.ndarray, m: np.ndarray) -> None:
    """Sensor i's ring after residuals ``r`` and motion allowances ``m``: its last W, oldest at 0."""
    W = det.cfg.window_samples
    if r.shape[0] >= W:          # the ring holds this block's last W residuals only
        new, newm = r[-W:], m[-W:]
    else:
        buf, mbuf = ring(det, i)
        new = np.concatenate([buf, r])[-W:]
        newm = np.concatenate([mbuf, m])[-W:]
    det.ring[i] = 0.0
    det.ring_m[i] = 0.0
    det.ring[i, :new.shape[0]] = new
    det.ring_m[i, :new.shape[0]] = newm
    det.rlen[i] = new.shape[0]
    det.rhead[i] = new.shape[0] % W
    det.rsum[i] = new.sum(axis=0)
    det.rsum_m[i] = newm.sum()
