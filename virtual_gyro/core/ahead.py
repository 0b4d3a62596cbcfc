"""Publish ahead: the estimate at an output time from the committed filter and the samples not yet
committed, without changing the filter. Pure numpy.

The live pipeline (:mod:`virtual_gyro.core.live_pipeline`) commits samples in stamp order only once
every active sensor has passed them (the watermark). An output is published before that, when the
sample that defines it arrives. From a copy of the committed state (x, P at the filter's last epoch
t_last) the exact filter runs over the buffered samples with body stamp ≤ t, in stamp order (on the
committed pass's frozen periodic gains where it runs on them and the epochs follow their pattern):
predict x = Φx, P = ΦPΦᵀ + Q_d (Φ = I: P + Qc·Δt), update with the filter's own H and R (stacked
per body stamp when ``batch_synchronous``; with the stamp-jitter and residual-gain terms where the
committed pass has them), the same gain correction and bias subtraction, at the bandwidth level the
committed pass will have at each epoch (the level and jitter estimators forked at the checkpoint,
core/replay_tracks.py; covariance steps memoized, core/replay_memo.py). Then ν and its covariance
are predicted to t as the filter does between epochs, with the same additions (σ_c²·I and the
fault detector's inflation in force). Nothing of it is kept: it is a rewind-and-replay
from the last committed checkpoint each time, so a sample with an earlier stamp that arrives later
(a slower sensor) is in every later publication and in the committed pass.

Screening: the committed pass screens each sample with the fault detector, whose leave-one-out
residual needs the other sensors' samples around it. Ahead of it, samples of a sensor the detector
has excluded are skipped, and so are saturated readings (|y| ≥ ``gyro_range_rad_s``); every other
sample must pass a χ²(3) test on its filter innovation, νᵢᵀ S_ii⁻¹ νᵢ ≤ χ²₃(p), with p the
detector's spike-test false-alarm probability (in an epoch with several failing samples the
largest goes first and the rest are tested again). A failing sample is left out of that
publication only; the committed pass decides it for good. Without fault detection nothing is
screened, as in the committed pass.
"""

from __future__ import annotations

import bisect
from typing import NamedTuple

import numpy as np

from virtual_gyro.core.align import Batch
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.faults import EXCLUDED
from virtual_gyro.core.faults.numerics import chi2_3
from virtual_gyro.core.filter import (
    Periodic,
    inverse_blocks,
    predict_covariance,
    predict_state,
    update_with_inverse,
)
from virtual_gyro.core.replay_memo import LaterPut, StepKey, StepMemo, step_key
from virtual_gyro.core.replay_tracks import BandwidthTrack, JitterTrack

_EYE3 = np.eye(3)


class Checkpoint(NamedTuple):
    """What the publish-ahead step reads of the committed filter, taken after an engine call."""

    t_last: int               # body stamp of the filter's last epoch
    x: np.ndarray             # (dim,) its state
    P: np.ndarray             # (dim, dim) its covariance
    excluded: np.ndarray      # (N,) sensors the fault detector excludes
    inflation: np.ndarray     # (3,) the detector's covariance inflation in force
    accel_last: np.ndarray    # (N, 3) each sensor's latest accelerometer sample (body frame)
    accel_seen: np.ndarray    # (N,) whether it has one
    next_grid: int | None     # output_mode 'rate': index of the next grid time
    level: int = 0            # the adaptive bandwidth's level in force (core/bandwidth.py)
    bandwidth: BandwidthTrack | None = None   # a fork of the adaptive bandwidth (None: fixed)
    jitter: JitterTrack | None = None         # a copy of the stamp-jitter estimates (None: none)
    token: int | None = None                  # P's token in the step memo (None: not known)
    periodic: Periodic | None = None          # the frozen periodic gains it runs on (None: exact)
    phase: int = 0                            # their phase at its next epoch
    r_token: int | None = None                # the token of the R they are for

    @staticmethod
    def of(engine: FusionEngine) -> Checkpoint:
        """The engine's committed state now (copies: the engine goes on)."""
        return Checkpoint(int(engine.t_last), engine.x.copy(), engine.P.copy(),
                          engine.faults.status == EXCLUDED, engine.inflation.copy(),
                          engine.accel.last.copy(), engine.accel.seen.copy(), engine.next_grid,
                          int(engine.level),
                          BandwidthTrack(engine.adapter.fork()) if engine.adapter is not None else None,
                          JitterTrack.of(engine.jitter) if engine.jitter is not None else None,
                          engine.p_token, engine.periodic, int(engine.phase) if engine.periodic else 0,
                          engine.r_token)


def gate_threshold(engine: FusionEngine) -> float | None:
    """χ²₃(p) of the detector's spike test (p = its false-alarm probability); None without fault
    detection."""
    cfg = engine.faults.cfg
    return chi2_3(cfg.false_alarm_probability) if cfg.enabled else None


def estimate_ahead(engine: FusionEngine, pend: Batch, out_t: np.ndarray, gate: float | None,
                   ckpt: Checkpoint | None = None) -> EstimateBatch:
    """The estimates at ``out_t`` (sorted, each ≥ the checkpoint's t_last) from the committed filter
    at ``ckpt`` (default: the engine's state now) and the pending samples ``pend`` (header stamps,
    (body stamp, sensor) order, all after t_last); ``gate`` from :func:`gate_threshold`. The engine
    is not changed (it lends its model, matrices and constants)."""
    rep = AheadReplay(engine, ckpt or Checkpoint.of(engine), gate)
    rep.extend(pend)
    return rep.estimate(out_t)


class _Rows(NamedTuple):
    """The samples of one :meth:`AheadReplay.extend`: sensors (array and list), body stamps, the
    rates y (sensor frame, gain and bias undone) and z (body frame), the accelerations (body
    frame), and per sample whether it is past its sensor's residual-gain onset (None: no gain
    residual; core/gain_residual.py)."""

    sensor: np.ndarray
    sensor_l: list[int]
    body_l: list[int]
    y: np.ndarray
    z: np.ndarray
    acc_body: np.ndarray
    moving: list[bool] | None


class _Epoch(NamedTuple):
    """One replayed epoch: its body stamp and the state after it (``t_state``: the stamp of the last
    epoch that updated, ``level`` its bandwidth level), with each sensor's latest accepted
    accelerometer sample (body frame) and the adaptive estimators after it."""

    stamp: int
    t_state: int
    x: np.ndarray
    P: np.ndarray
    acc: np.ndarray          # (N, 3)
    seen: np.ndarray         # (N,)
    level: int
    bandwidth: BandwidthTrack | None
    jitter: JitterTrack | None
    ptok: int | None         # the token of P in the step memo (None: not memoized)
    r_token: int | None      # the token of the R it updated with (None: R was changing)
    phase: int | None        # the checkpoint's periodic phase at the next epoch (None: off the pattern)
    later: LaterPut | None = None   # its covariance step, not yet in the memo (a provisional epoch)


class AheadReplay:
    """The exact filter from a checkpoint over the pending samples, kept epoch by epoch: a sample
    that arrives later with an earlier stamp (a slower sensor) cuts it there (:meth:`cut`), and
    :meth:`extend` replays from the last epoch kept. The same arithmetic in the same order as one
    replay of all the samples from the checkpoint, so the same numbers (after :meth:`rebase` on the
    frozen gains: within their tolerance)."""

    def __init__(self, engine: FusionEngine, ckpt: Checkpoint, gate: float | None,
                 memo: StepMemo | None = None) -> None:
        self.engine = engine
        self.ckpt = ckpt
        self.gate = gate
        self.memo = memo
        self._ck_token = (None if memo is None
                          else ckpt.token if ckpt.token is not None else memo.token_of(ckpt.P))
        self.epochs: list[_Epoch] = []
        #: the checkpoint's constants the steps read (the same for every epoch of this replay)
        self._screen = _Screen.of(engine, ckpt)
        self._out = engine.model.out
        self._bias_map = engine.bias_full.reshape(3 * engine.n, -1).T
        #: the last epoch's prior (its state's P, Δt, level, the prior): a cut and replayed epoch (the
        #: reference sample's alone, then with the others) predicts from the same state again
        self._prior: tuple[np.ndarray, int, int, _Prior] | None = None

    @property
    def end_ns(self) -> int:
        """Body stamp of the last epoch (the checkpoint's with none)."""
        return self.epochs[-1].stamp if self.epochs else self.ckpt.t_last

    def cut(self, lo_ns: int) -> None:
        """Forget the epochs at or after ``lo_ns`` (a sample stamped there came in)."""
        eps = self.epochs
        while eps and eps[-1].stamp >= lo_ns:
            eps.pop()

    def extend(self, pend: Batch, provisional_ns: int | None = None) -> None:
        """Replay the samples ``pend`` ((body stamp, sensor) order, all after :attr:`end_ns`), epoch by
        epoch (runs of equal body stamp when ``batch_synchronous``, else single samples): the level
        in force, predict, the χ² gate, the update (paper eqs. 9-11 with the filter's own H, R and
        transition), the accepted samples into the level and jitter tracks. The epoch at
        ``provisional_ns`` (other sensors' samples are due there: a :meth:`cut` will take it back)
        puts its covariance step into the memo only when the next call finds it kept."""
        eng, ck = self.engine, self.ckpt
        gyro = eng.gain_corrected(pend.sensor, pend.gyro)
        use = self._screen.usable(pend.sensor, gyro)
        if use is not None:
            pend = Batch(pend.sensor[use], pend.stamp_ns[use], gyro[use], pend.accel[use], pend.watermark_ns)
            gyro = pend.gyro
        sensor = pend.sensor
        M = sensor.size
        if not M:
            return
        body = eng.body_stamp(sensor, pend.stamp_ns)
        y = gyro - eng.gyro_bias[sensor]
        rot = eng.model.rot[sensor]
        acc_body = np.einsum('kab,kb->ka', rot, pend.accel - eng.accel_bias[sensor])
        z = np.einsum('kab,kb->ka', rot, y)
        gr = eng.gain_residual
        moving = (np.einsum('ka,ka->k', y, y) >= gr.onset[sensor]).tolist() if gr is not None else None
        smp = _Rows(sensor, sensor.tolist(), body.tolist(), y, z, acc_body, moving)
        last = self.epochs[-1] if self.epochs else None
        if last is None:
            st = _Epoch(ck.t_last, ck.t_last, ck.x, ck.P, ck.accel_last, ck.accel_seen, ck.level,
                        ck.bandwidth, ck.jitter, self._ck_token, eng.r_token,
                        ck.phase if ck.periodic is not None else None)
        else:
            st = last
        batch = eng.params.batch_synchronous
        body_l = smp.body_l
        a = 0
        while a < M:
            if st.later is not None:     # a provisional epoch kept (not cut): into the memo now
                st = self.epochs[-1] = st._replace(ptok=st.later.commit(st.r_token), later=None)
            te = body_l[a]
            b = a + 1
            if batch:
                while b < M and body_l[b] == te:
                    b += 1
            st = self._epoch(st, te, list(range(a, b)), smp, te != provisional_ns)
            self.epochs.append(st)
            a = b

    def _epoch(self, st: _Epoch, te: int, rows: list[int], smp: _Rows, memoize: bool = True) -> _Epoch:
        """One epoch at ``te`` with the samples ``rows`` of ``smp`` from the replay's state ``st``
        (its covariance step put into the memo at once, or where not ``memoize``, once it is kept:
        :class:`~virtual_gyro.core.replay_memo.LaterPut`)."""
        eng = self.engine
        rt = eng.r_token                 # (read before the update's R)
        sensor, sensor_l, body_l = smp.sensor, smp.sensor_l, smp.body_l
        level, bw = st.bandwidth.level_at(te) if st.bandwidth is not None else (st.level, None)
        dt = te - st.t_state
        Phi, Qd = eng.transition_ns(dt, level) if dt else (None, None)
        x = predict_state(st.x, Phi, eng.model.out) if dt else st.x
        jit = st.jitter.fork() if st.jitter is not None else None
        var = [jit.push(sensor_l[k], body_l[k]) for k in rows] if jit is not None else None
        phase = self._frozen_phase(st, dt, level, rows, smp, var)
        store = None
        done = self._frozen_update(x, phase, rows, smp) if phase is not None else None
        if done is not None:
            phase = (phase + 1) % self.ckpt.periodic.p
        else:
            phase = None
            prior = self._prior_of(st.P, dt, level, Phi, Qd)
            store = self.memo if memoize or self.memo is None else LaterPut(self.memo)
            memo = (store, (st.ptok, dt, level)) if (
                store is not None and st.ptok is not None and not (var and any(var))) else None
            done = _gated_update(eng, smp, rows, x, prior, self.gate, var, memo)
        if done is None:
            return st._replace(stamp=te, bandwidth=bw, jitter=st.jitter, phase=None)
        kept, x, P, token = done
        if jit is not None:
            for k in set(rows) - set(kept):        # taken back: not counted (as in the committed pass)
                jit.restore(sensor_l[k], st.jitter)
        acc, seen = st.acc.copy(), st.seen.copy()
        acc[sensor[kept]] = smp.acc_body[kept]    # (one sample per sensor in an epoch)
        seen[sensor[kept]] = True
        if bw is not None:
            bw = bw.add([sensor_l[k] for k in kept], [body_l[k] for k in kept], smp.z[kept])
        later = store if isinstance(store, LaterPut) and store.args is not None else None
        return _Epoch(te, te, x, P, acc, seen, level, bw, jit, token, rt, phase, later)

    def _frozen_phase(self, st: _Epoch, dt: int, level: int, rows: list[int], smp: _Rows,
                      var: list[float] | None) -> int | None:
        """The periodic phase this epoch takes on the checkpoint's frozen gains, where the committed
        pass takes them (engine._run_length: its Δt and sensors those of the phase, at the level in
        force, with no stamp-jitter or residual-gain term); None: the exact update."""
        ck = self.ckpt
        per, j = ck.periodic, st.phase
        if (per is None or j is None or level != ck.level or (var and any(var))
                or self.engine.r_token != ck.r_token):        # (a new R: new gains)
            return None
        if per.keys[j] != (dt, _mask(smp, rows)) or (
                smp.moving is not None and any(smp.moving[k] for k in rows)):
            return None
        return j

    def _frozen_update(self, x: np.ndarray, j: int, rows: list[int], smp: _Rows
                       ) -> tuple[list[int], np.ndarray, np.ndarray, None] | None:
        """Phase ``j``'s update on the frozen gains (core/filter.py run_periodic): x⁺ = x⁻ + K_j(y −
        H_j x⁻), P⁺ = P⁺_j; None when a sample fails the χ² gate with S_j's blocks (then the exact,
        gated update)."""
        per = self.ckpt.periodic
        nu = smp.y[rows].reshape(-1) - per.H[j] @ x
        if self.gate is not None:
            v = nu.reshape(-1, 3)
            if not (np.einsum('ka,kab,kb->k', v, per.S_inv_blocks[j], v) <= self.gate).all():
                return None
        return rows, x + per.K[j] @ nu, per.P_post[j], None

    def rebase(self, ckpt: Checkpoint) -> AheadReplay | None:
        """This replay's epochs after ``ckpt`` (a newer checkpoint of the committed pass) as a replay
        from it, when its epoch at ckpt's t_last holds ckpt's state: the committed pass took the same
        samples there (the same arithmetic: x and P the same bits; the latest accelerometer samples
        to rounding, as the committed pass turns a large batch to the body frame with one matrix
        product per sensor; on the frozen periodic gains, within the fast path's tolerance, see
        :func:`_holds`), with the same exclusions and inflation, and every later epoch was
        computed with the R in force now. Else None (replay from ``ckpt``)."""
        eps = self.epochs
        k = bisect.bisect_right(eps, ckpt.t_last, key=_stamp_of) - 1
        rt = self.engine.r_token
        if (k < 0 or rt is None or any(f.r_token != rt for f in eps[k + 1:])
                or ckpt.periodic is not None and ckpt.periodic is not self.ckpt.periodic
                or not _holds(eps[k], ckpt, self.engine.params.fast_path_tol)
                or not _same(self.ckpt.excluded, ckpt.excluded)
                or not _same(self.ckpt.inflation, ckpt.inflation)):
            return None
        rep = AheadReplay(self.engine, ckpt, self.gate, self.memo)
        rep.epochs = eps[k + 1:]
        return rep

    def _prior_of(self, P: np.ndarray, dt: int, level: int, Phi: np.ndarray | None,
                  Qd: np.ndarray | None) -> _Prior:
        """The prior from ``P`` over ``dt`` at ``level``: the last one again when it is from the same P."""
        last = self._prior
        if last is not None and last[0] is P and last[1] == dt and last[2] == level:
            return last[3]
        prior = _Prior(P, Phi, Qd, self.engine.model.out)
        self._prior = (P, dt, level, prior)
        return prior

    def estimate(self, out_t: np.ndarray) -> EstimateBatch:
        """The estimates at ``out_t`` (sorted, ≥ the checkpoint's t_last): the state after the last
        epoch at or before each, ν and its covariance predicted to it as the filter does between
        epochs, + σ_c²·I and the detector's inflation in force; the biases and the accelerometer
        mean of that state."""
        eng, ck = self.engine, self.ckpt
        eps = self.epochs
        r = [bisect.bisect_right(eps, t, key=_stamp_of) - 1 for t in out_t.tolist()]
        st = [eps[k] if k >= 0 else None for k in r]
        om = self._out
        X = np.array([e.x if e is not None else ck.x for e in st])
        Pout = np.array([(e.P if e is not None else ck.P)[om, om] for e in st])
        t0 = np.array([e.t_state if e is not None else ck.t_last for e in st], dtype=np.int64)
        levels = np.array([e.level if e is not None else ck.level for e in st], dtype=np.int64)
        omega, cov = eng.extrapolate(X, Pout, (out_t - t0) * 1e-9, eng.drive_at(levels))
        if eng.sigma_c:
            cov += (eng.sigma_c ** 2) * _EYE3
        if self._screen.inflated:      # an unisolated fault: the detector's inflation in force
            cov += ck.inflation[:, None] * _EYE3
        biases = (X @ self._bias_map).reshape(out_t.size, eng.n, 3) + eng.gyro_bias[None]
        lat = np.array([e.acc if e is not None else ck.accel_last for e in st])
        have = np.array([e.seen if e is not None else ck.accel_seen for e in st])
        acc, acov = eng.accel.mean(lat, have)
        return EstimateBatch(stamp_ns=np.asarray(out_t, np.int64), omega=omega.copy(), omega_cov=cov,
                             accel=acc, accel_cov=acov, biases=biases,
                             bandwidth_hz=eng.bandwidth_hz(levels))


def _stamp_of(e: _Epoch) -> int:
    return e.stamp


def _mask(smp: _Rows, rows: list[int]) -> int:
    """The sensor mask (bit i: sensor i) of the samples ``rows``."""
    mask = 0
    for k in rows:
        mask |= 1 << smp.sensor_l[k]
    return mask


def _holds(e: _Epoch, ck: Checkpoint, tol: float) -> bool:
    """Whether a replay's epoch is the checkpoint's state (:meth:`AheadReplay.rebase`): x and P the
    same bits; or, with the committed pass on its frozen periodic gains (an affine scan over each
    batch, never the replay's bits of x), the same phase of them, P the same bits and x within
    ``tol`` (``fast_path_tol``: that path's own accuracy) of it, |Δx_i| ≤ tol·σ_i."""
    if not (e.stamp == e.t_state == ck.t_last and e.level == ck.level
            and (e.bandwidth is None) == (ck.bandwidth is None) and (e.jitter is None) == (ck.jitter is None)
            and _same(e.seen, ck.accel_seen)
            and np.allclose(e.acc, ck.accel_last, rtol=1e-12, atol=0.0, equal_nan=True)):
        return False
    if ck.periodic is not None:
        return (e.phase == ck.phase and _same(e.P, ck.P)
                and bool((np.abs(e.x - ck.x) <= tol * np.sqrt(np.diag(ck.P))).all()))
    return _same(e.x, ck.x) and (e.ptok is not None and e.ptok == ck.token or _same(e.P, ck.P))


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit for bit (NaN included: the same state)."""
    return a.shape == b.shape and a.tobytes() == b.tobytes()


class _Screen(NamedTuple):
    """What a replay's screening reads of its checkpoint: the sensors the detector excluded (None:
    none, or no fault detection), the saturation limit (None: none), whether an inflation is in force."""

    excluded: np.ndarray | None
    gyro_range: float | None
    inflated: bool

    @staticmethod
    def of(engine: FusionEngine, ckpt: Checkpoint) -> _Screen:
        on = engine.faults.cfg.enabled
        return _Screen(ckpt.excluded if on and ckpt.excluded.any() else None,
                       engine.params.gyro_range_rad_s if on else None, bool(ckpt.inflation.any()))

    def usable(self, sensor: np.ndarray, gyro: np.ndarray) -> np.ndarray | None:
        """The samples that may enter (None: all): not of a sensor the detector excluded, not
        saturated (with fault detection; ``gyro`` with the relative gains undone)."""
        keep = None
        if self.excluded is not None:
            keep = ~self.excluded[sensor]
        if self.gyro_range:
            ok = (np.abs(gyro) < self.gyro_range).all(axis=1)
            keep = ok if keep is None else keep & ok
        return None if keep is None or keep.all() else keep


class _Prior:
    """An epoch's prior covariance P⁻ = ΦPΦᵀ + Q_d, computed when first needed (a memoized step
    does not need it; Φ and Q_d None: the same stamp, P⁻ = P)."""

    __slots__ = ('_P', '_Phi', '_Qd', '_motion', '_prior')

    def __init__(self, P: np.ndarray, Phi: np.ndarray | None, Qd: np.ndarray | None, motion: slice) -> None:
        self._P, self._Phi, self._Qd, self._motion = P, Phi, Qd, motion
        self._prior: np.ndarray | None = None

    @property
    def P(self) -> np.ndarray:
        if self._prior is None:
            self._prior = (self._P if self._Qd is None
                           else predict_covariance(self._P, self._Phi, self._Qd, self._motion))
        return self._prior


def _gated_update(engine: FusionEngine, smp: _Rows, rows: list[int], x: np.ndarray, prior: _Prior,
                  gate: float | None, jitter_var: list[float] | None = None,
                  memo: tuple[StepMemo, tuple] | None = None
                  ) -> tuple[list[int], np.ndarray, np.ndarray, int | None] | None:
    """One epoch's update with its samples ``rows`` from the prior (x⁻, P⁻), after the χ² gate drops
    the failing ones (the largest first): (rows kept, x⁺, P⁺, P⁺'s memo token); None when none is
    left. The stamp-jitter term with each row's σ_t² (``jitter_var``, in the order of ``rows``:
    sensors ascending), and in motion the residual gain error's (as the committed pass: an epoch with
    a sample past its onset). ``memo``: the step memo and the key of this epoch's prior
    (core/replay_memo.py); not for a moving epoch (its R depends on ν̂)."""
    var = dict(zip(rows, jitter_var, strict=True)) if jitter_var is not None else None
    while rows:
        mask = _mask(smp, rows)
        sz = len(rows)
        yk = smp.y[rows].reshape(-1)
        moving = smp.moving is not None and any(smp.moving[k] for k in rows)
        rt = engine.r_token
        key = (memo[0], step_key(*memo[1], mask, rt)) if memo is not None and not moving and rt else None
        step = key[0].get(key[1]) if key is not None else None
        if step is None:
            u = _exact_update(engine, mask, yk, x, prior, gate, [var[k] for k in rows] if var else None,
                              key, moving)
            x1, P1, nu, Sinv, blocks, token = u
        else:
            nu = yk - step.H @ x
            x1 = x + step.K @ nu
            P1, Sinv, blocks, token = step.P, step.Sinv, step.blocks, step.token
        if gate is None:
            return rows, x1, P1, token
        if sz == 1:
            nis = np.array([float(nu @ Sinv @ nu)])
        else:
            v = nu.reshape(-1, 3)
            nis = np.einsum('ka,kab,kb->k', v, blocks, v)
        worst = int(np.argmax(nis))
        if nis[worst] <= gate:        # (a NaN innovation fails)
            return rows, x1, P1, token
        rows = rows[:worst] + rows[worst + 1:]
    return None


class _Update(NamedTuple):
    """An exact update's result: x⁺, P⁺, the innovation, S⁻¹ (one sample) or the inverses of its
    per-sample blocks (several, for the gate), and P⁺'s memo token (None: not memoized)."""

    x: np.ndarray
    P: np.ndarray
    nu: np.ndarray
    Sinv: np.ndarray | None
    blocks: np.ndarray | None
    token: int | None


def _exact_update(engine: FusionEngine, mask: int, yk: np.ndarray, x: np.ndarray, prior: _Prior,
                  gate: float | None, var: list[float] | None, memo: tuple[StepMemo, StepKey] | None,
                  moving: bool = False) -> _Update:
    """The update of paper eqs. 9-11 with the sensors of ``mask`` (σ_t² ``var`` per sample and,
    ``moving``, the residual gain error in the noise, as in the committed pass), its covariance side
    kept in the memo under ``memo``'s key when the step is memoized (and R is still the key's)."""
    H, R, sens = engine.measurement(mask)
    sz = len(sens)
    P = prior.P
    if var is not None and any(var):
        R = engine.jitter_noise(R, sens, np.array(var), x, P)
    if moving:
        om = engine.model.omega
        R = engine.gain_residual.add(R, sens, x[om], P[om, om])
    x1, P1, K, nu, S, Sinv = update_with_inverse(x, P, H, R, yk, inverse=sz == 1)
    blocks = inverse_blocks(S, sz) if sz > 1 and (gate is not None or memo is not None) else None
    if memo is None or engine.r_token != memo[1][-1]:     # (R changed meanwhile: not kept)
        return _Update(x1, P1, nu, Sinv, blocks, None)
    step = memo[0].put(memo[1], H, K, P1, Sinv, blocks)
    return _Update(x1, P1, nu, Sinv, blocks, step.token)
