"""Fault injection into one sensor's readings, for the benches and tests (the kinds the detector screens)."""

from __future__ import annotations

import numpy as np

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
