"""The RTS smoother of a stream, in fixed-interval blocks with a lag (``fuse_bag --smooth`` on a long
bag). Pure numpy.

The forward pass is the whole-record smoother's (:func:`~virtual_gyro.core.smoother.smoothing_engine`:
the same motion model and bandwidth levels); its epochs' posteriors are kept for the current block
only. Once they reach L + M s past the first output still pending, the backward pass
(:func:`~virtual_gyro.core.smoother.backward_pass`) runs from the newest epoch K, started at the
filter's posterior there, and the outputs older than t_K − M are written (the block's interior:
each with at least M s of future data); the epochs before them are dropped. At the end of the
stream the rest is smoothed as the whole-record smoother does it: a record shorter than L + M is
one block, the whole-record result.

**The lag M** (:func:`truncation_lag`). Starting at K from the filter's posterior instead of the
smoothed state is an error δ_K of covariance D = P_K − P̂_K, carried back exactly by the smoother
gains, δ_k = C_k ⋯ C_{K−1} δ_K. In the filter's periodic steady state (one period: A = C_0 ⋯ C_{p−1},
P̂ from P̂ = S + A P̂ Aᵀ), the truncation error n periods back has the covariance T_n = Aⁿ D Aⁿᵀ; M is
the shortest lag with √T_ii ≤ ε·√P̂_ii for every state (ν, its derivatives, the bias deviations),
ε = :data:`LAG_TOLERANCE`: the truncation adds at most ε² = 1e-6 of the smoothed error variance.
M is taken afresh at each block from the state in force there (bandwidth level, sensors in use);
on the paper's Table 1 array it is ≈ 45 s, set by the bias deviations' memory (ν's own: ≈ 5 s).

**Memory**: the epochs of at most (1.25 L + M) s (the forward pass runs in calls of L/4 s), each
8·(dim + 3) bytes plus, on epochs off the steady-state fast path, its P (8·dim² bytes; on the fast
path the period's P are shared), plus the outputs' forward estimates, 8·(25 + 3N) bytes each.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import NamedTuple

import numpy as np

from virtual_gyro.core.engine import EpochRecord, FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.offline import Merged
from virtual_gyro.core.smoother import smoothed_batch

#: ε: the truncation error's std at the lag, as a share of the smoothed std (each state)
LAG_TOLERANCE = 1e-3
#: s, the lag's resolution
LAG_STEP_S = 0.5
#: s, the longest lag (a state the data never pin down, e.g. the paper's unreduced model)
MAX_LAG_S = 600.0
#: s, the default block L (the backward pass costs (L + M) / L of the whole-record one)
DEFAULT_BLOCK_S = 120.0


class Lag(NamedTuple):
    """The smoothing lag M and the truncation error it leaves (steady state, per state)."""

    seconds: float
    truncation_std: np.ndarray    # (dim,) √T_ii at the lag
    smoothed_std: np.ndarray      # (dim,) √P̂_ii


def _phases(eng: FusionEngine, last_dt_ns: int) -> list[tuple[np.ndarray, int]]:
    """The posterior P of each phase of the period and the Δt (ns) to the next epoch; off the fast
    path, the latest P and Δt as a period of one."""
    per = eng.periodic
    if per is None:
        return [(eng.P, last_dt_ns)]
    return [(per.P_post[j], per.keys[(j + 1) % per.p][0]) for j in range(per.p)]


def truncation_lag(eng: FusionEngine, last_dt_ns: int, tol: float = LAG_TOLERANCE) -> Lag:
    """The lag M (see the module docstring) at the engine's state and bandwidth level in force."""
    m = eng.model
    eye = np.eye(m.dim)
    A, S, period_ns = eye, np.zeros_like(eye), 0
    phases = _phases(eng, max(int(last_dt_ns), 1))
    for P, dt in reversed(phases):       # P̂_j = s_j + C_j P̂_{j+1} C_jᵀ, composed over the period
        Phi, Qd = eng.transition_ns(int(dt), eng.level)
        Phi = eye if Phi is None else Phi
        Pp = Phi @ P @ Phi.T + Qd
        C = np.linalg.solve(Pp, Phi @ P).T
        S = P - C @ Pp @ C.T + C @ S @ C.T
        A = C @ A
        period_ns += int(dt)
    Phat, B = S, A
    for _ in range(64):                  # P̂ = Σ Aⁿ S Aⁿᵀ by doubling
        Phat = Phat + B @ Phat @ B.T
        B = B @ B
        if not np.isfinite(B).all() or np.abs(B).max() < 1e-30:
            break
    var = np.maximum(np.diag(Phat), np.finfo(float).tiny)
    if not np.isfinite(Phat).all():
        return Lag(MAX_LAG_S, np.full(m.dim, np.nan), np.full(m.dim, np.nan))
    step = max(1, int(round(LAG_STEP_S * 1e9 / period_ns)))
    As = np.linalg.matrix_power(A, step)
    T = phases[0][0] - Phat
    lag = 0.0
    while lag < MAX_LAG_S and np.sqrt(np.abs(np.diag(T)) / var).max() > tol:
        T = As @ T @ As.T
        lag += step * period_ns * 1e-9
    return Lag(min(lag, MAX_LAG_S), np.sqrt(np.abs(np.diag(T))), np.sqrt(var))


class BlockSmoother:
    """The forward pass over merged samples (:meth:`process`), the smoothed estimates out block by
    block; :meth:`flush` at the end. ``eng``: a :func:`~.smoother.smoothing_engine`."""

    def __init__(self, eng: FusionEngine, block_s: float = DEFAULT_BLOCK_S) -> None:
        if eng.recorder is None:
            eng.recorder = []
        self.eng = eng
        self.block_ns = int(round(block_s * 1e9))
        self.records: list[EpochRecord] = []
        self.pending: list[EstimateBatch] = []
        self.lag: Lag | None = None
        self.blocks = 0
        self.most_epochs = 0          # the most epochs held at once

    def process(self, mg: Merged) -> Iterator[EstimateBatch]:
        """Filter ``mg`` in calls of at most L/4 s; the blocks smoothed meanwhile."""
        for i, j in _calls(mg.body, max(self.block_ns // 4, 1)):
            out = self.eng.process(mg.sensor[i:j], mg.stamp_ns[i:j], mg.gyro[i:j], mg.accel[i:j])
            self.records.extend(self.eng.recorder)
            self.eng.recorder.clear()
            if len(out):
                self.pending.append(out)
            done = self._block()
            if done is not None:
                yield done

    def flush(self) -> EstimateBatch | None:
        """The outputs still pending, smoothed from the last epoch (as the whole-record smoother)."""
        return self._smooth(None) if self.pending and self.records else None

    def _block(self) -> EstimateBatch | None:
        """The next block's interior, once the epochs reach L + M past the first pending output."""
        if not (self.pending and self.records):
            return None
        newest = int(self.records[-1].stamp_ns[-1])
        span = newest - int(self.pending[0].stamp_ns[0])
        if span < self.block_ns + (self._lag_ns() if self.lag is not None else 0):
            return None
        st = self.records[-1].stamp_ns
        last_dt = int(st[-1] - st[-2]) if st.size > 1 else 0
        self.lag = truncation_lag(self.eng, last_dt)
        if span < self.block_ns + self._lag_ns():
            return None
        return self._smooth(newest - self._lag_ns())

    def _lag_ns(self) -> int:
        return int(round(self.lag.seconds * 1e9))

    def _smooth(self, cut: int | None) -> EstimateBatch | None:
        """Smooth the pending outputs before ``cut`` (None: all) from the newest epoch back; keep
        the epochs from the last one at or before ``cut`` on."""
        rs = self.records
        ep = EpochRecord(np.concatenate([r.stamp_ns for r in rs]), np.concatenate([r.level for r in rs]),
                         np.concatenate([r.x for r in rs]), [P for r in rs for P in r.P])
        self.most_epochs = max(self.most_epochs, ep.stamp_ns.size)
        causal = EstimateBatch.concat(self.pending)
        now = causal.stamp_ns < cut if cut is not None else np.ones(len(causal), bool)
        self.pending = [causal.take(~now)] if not now.all() else []
        j = max(int(np.searchsorted(ep.stamp_ns, cut, side='right')) - 1, 0) if cut is not None else 0
        self.records = [EpochRecord(ep.stamp_ns[j:].copy(), ep.level[j:].copy(), ep.x[j:].copy(), ep.P[j:])]
        if not now.any():
            return None
        self.blocks += 1
        return smoothed_batch(self.eng, causal.take(now), ep)


def _calls(body: np.ndarray, span_ns: int) -> Iterator[tuple[int, int]]:
    """[i, j) sample ranges of at most ``span_ns`` of body time each, cut between epochs."""
    M = body.size
    if not M:
        return
    edges = np.arange(int(body[0]) + span_ns, int(body[-1]) + 1, span_ns, dtype=np.int64)
    bounds = np.unique(np.r_[0, np.searchsorted(body, edges, side='left'), M])
    yield from zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True)
