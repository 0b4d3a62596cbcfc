"""Publish ahead: the estimate at an output time from the committed filter and the samples not yet
committed, without changing the filter. Pure numpy.

The live pipeline (:mod:`virtual_gyro.core.live_pipeline`) commits samples in stamp order only once
every active sensor has passed them (the watermark). An output is published before that, when the
sample that defines it arrives. From a copy of the committed state (x, P at the filter's last epoch
t_last) the exact filter runs over the buffered samples with body stamp ≤ t, in stamp order:
predict x = Φx, P = ΦPΦᵀ + Q_d (Φ = I: P + Qc·Δt), update with the filter's own H and R (stacked
per body stamp when ``batch_synchronous``), the same gain correction and bias subtraction. Then ν and
its covariance are predicted to t as the filter does between epochs, with the same additions
(σ_c²·I and the fault detector's inflation in force). Nothing of it is kept: it is a rewind-and-replay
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

from typing import NamedTuple

import numpy as np

from virtual_gyro.core.align import Batch
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.faults import EXCLUDED
from virtual_gyro.core.faults.numerics import chi2_3
from virtual_gyro.core.filter import update_with_inverse


class _Replay(NamedTuple):
    """The replay's records: the checkpoint (row 0) and the state after each epoch that updated."""

    stamp: np.ndarray        # (E + 1,) body stamps
    x: np.ndarray            # (E + 1, dim)
    Pout: np.ndarray         # (E + 1, no, no) out-blocks of P
    accepted: np.ndarray     # (M,) the samples that updated


def gate_threshold(engine: FusionEngine) -> float | None:
    """χ²₃(p) of the detector's spike test (p = its false-alarm probability); None without fault
    detection."""
    cfg = engine.faults.cfg
    return chi2_3(cfg.false_alarm_probability) if cfg.enabled else None


def estimate_ahead(engine: FusionEngine, pend: Batch, out_t: np.ndarray, gate: float | None) -> EstimateBatch:
    """The estimates at ``out_t`` (sorted, each ≥ the filter's t_last) from the committed filter and
    the pending samples ``pend`` (header stamps, (body stamp, sensor) order, all after t_last and
    ≤ out_t[-1]); ``gate`` from :func:`gate_threshold`. The engine is not changed."""
    n = engine.n
    m = engine.model
    use = _usable(engine, pend.sensor, pend.gyro)
    sensor = pend.sensor[use]
    body = engine.body_stamp(sensor, pend.stamp_ns[use])
    y = engine.gain_corrected(sensor, pend.gyro[use]) - engine.gyro_bias[sensor]
    rep = _replay(engine, sensor, body, y, gate)
    r = np.searchsorted(rep.stamp, out_t, side='right') - 1
    X = rep.x[r]
    omega, cov = engine.predict_output(X, rep.Pout[r], (out_t - rep.stamp[r]) * 1e-9)
    if engine.sigma_c:
        cov += (engine.sigma_c ** 2) * np.eye(3)
    if engine.inflation.any():      # an unisolated fault: the detector's inflation in force
        cov += engine.inflation[:, None] * np.eye(3)
    K = out_t.size
    biases = (X @ engine.bias_full.reshape(3 * n, -1).T).reshape(K, n, 3) + engine.gyro_bias[None]
    acc_body = np.einsum('kab,kb->ka', m.rot[sensor], pend.accel[use] - engine.accel_bias[sensor])
    lat, have = _latest_accel(engine, sensor, body, acc_body, rep.accepted, out_t)
    acc, acov = engine.accel.mean(lat, have)
    return EstimateBatch(stamp_ns=np.asarray(out_t, np.int64), omega=omega.copy(), omega_cov=cov,
                         accel=acc, accel_cov=acov, biases=biases)


def _usable(engine: FusionEngine, sensor: np.ndarray, gyro: np.ndarray) -> np.ndarray:
    """Samples that may enter: not of a sensor the detector excluded, not saturated."""
    det = engine.faults
    keep = np.ones(sensor.size, dtype=bool)
    if det.cfg.enabled and sensor.size:
        keep &= det.status[sensor] != EXCLUDED
        rng = engine.params.gyro_range_rad_s
        if rng:
            keep &= (np.abs(engine.gain_corrected(sensor, gyro)) < rng).all(axis=1)
    return keep


def _replay(engine: FusionEngine, sensor: np.ndarray, body: np.ndarray, y: np.ndarray,
            gate: float | None) -> _Replay:
    """The exact filter from the committed state over the samples, epoch by epoch (runs of equal
    body stamp when ``batch_synchronous``, else single samples), each sample gated."""
    om = engine.model.out
    x, P, t = engine.x, engine.P, int(engine.t_last)
    stamps, xs, ps = [t], [x], [P[om, om]]
    accepted = np.zeros(sensor.size, dtype=bool)
    M = sensor.size
    if engine.params.batch_synchronous and M:
        starts = np.flatnonzero(np.r_[True, body[1:] != body[:-1]]).tolist()
    else:
        starts = list(range(M))
    ends = starts[1:] + [M] if M else []
    body_l = body.tolist()
    for a, b in zip(starts, ends, strict=True):
        te = body_l[a]
        xp, Pp = x, P
        if te != t:
            Phi, Qd = engine.transition_ns(te - t)
            if Phi is None:
                Pp = P + Qd
            else:
                xp, Pp = Phi @ x, Phi @ P @ Phi.T + Qd
        rows = _gated_update(engine, sensor, y, list(range(a, b)), xp, Pp, gate)
        if rows is None:
            continue
        rows_used, x, P = rows
        t = te
        accepted[rows_used] = True
        stamps.append(t)
        xs.append(x)
        ps.append(P[om, om])
    return _Replay(np.array(stamps, np.int64), np.array(xs), np.array(ps), accepted)


def _gated_update(engine: FusionEngine, sensor: np.ndarray, y: np.ndarray, rows: list[int],
                  x: np.ndarray, P: np.ndarray, gate: float | None
                  ) -> tuple[list[int], np.ndarray, np.ndarray] | None:
    """One epoch's update with its samples ``rows``, after the χ² gate drops the failing ones (the
    largest first); None when none is left."""
    while rows:
        mask = 0
        for k in rows:
            mask |= 1 << int(sensor[k])
        H, R, _sens = engine.measurement(mask)
        sz = len(rows)
        x1, P1, _K, nu, S, Sinv = update_with_inverse(x, P, H, R, y[rows].reshape(-1), inverse=sz == 1)
        if gate is None:
            return rows, x1, P1
        if sz == 1:
            nis = np.array([float(nu @ Sinv @ nu)])
        else:
            ar = np.arange(sz)
            blocks = np.linalg.inv(S.reshape(sz, 3, sz, 3)[ar, :, ar, :])
            v = nu.reshape(-1, 3)
            nis = np.einsum('ka,kab,kb->k', v, blocks, v)
        worst = int(np.argmax(nis))
        if nis[worst] <= gate:        # (a NaN innovation fails)
            return rows, x1, P1
        rows = rows[:worst] + rows[worst + 1:]
    return None


def _latest_accel(engine: FusionEngine, sensor: np.ndarray, body: np.ndarray, acc_body: np.ndarray,
                  accepted: np.ndarray, out_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each sensor's latest accelerometer sample (body frame) as of each output time: the committed
    ones, then the accepted pending samples up to that time; (K, N, 3) and which sensors have one."""
    K = out_t.size
    lat = np.repeat(engine.accel.last[None], K, axis=0)
    have = np.repeat(engine.accel.seen[None], K, axis=0)
    for k in range(K):
        idx = np.flatnonzero(accepted & (body <= out_t[k]))
        if idx.size:
            u, first_rev = np.unique(sensor[idx][::-1], return_index=True)
            lat[k, u] = acc_body[idx[idx.size - 1 - first_rev]]
            have[k, u] = True
    return lat, have
