"""A sensor's stream gap is a restart: a power cycle gives a new turn-on bias, learnt again. Pure numpy.

A sample that follows its sensor's previous one by more than :data:`RESTART_GAP_S` of body time
restarts that sensor: the fault screening's baseline of it learns again from the turn-on bias prior
(core/faults), and the filter's bias covariance of it grows back by the prior σ₀² (core/engine.py),
so that a new offset is learnt within seconds and not taken for a fault.
"""

from __future__ import annotations

import numpy as np

#: s of body time without a sample of a sensor that make its next sample a restart
RESTART_GAP_S = 1.0


def restart_rows(sensor: np.ndarray, body: np.ndarray, last_stamp: np.ndarray) -> np.ndarray:
    """Rows (ascending) of the samples (sorted by body stamp) that follow their sensor's previous
    sample, in the call or ``last_stamp`` (N,; -1: none yet, not a restart), by > RESTART_GAP_S."""
    if not sensor.size:
        return np.zeros(0, dtype=np.int64)
    gap = int(round(RESTART_GAP_S * 1e9))
    order = np.lexsort((body, sensor))            # by sensor, then time
    s, t = sensor[order], body[order]
    prev = np.empty_like(t)
    first = np.r_[True, s[1:] != s[:-1]]
    prev[~first] = t[:-1][~first[1:]]
    prev[first] = last_stamp[s[first]]
    hit = (prev >= 0) & (t - prev > gap)
    return np.sort(order[hit])


def epoch_start(body: np.ndarray, row: int) -> int:
    """The first row of the epoch (the run of equal body stamps) of ``row``."""
    return int(np.searchsorted(body, body[row], side='left'))


def regrow_bias(P: np.ndarray, T: np.ndarray, i: int, sigma0: float) -> np.ndarray:
    """P + σ₀²·T_i T_iᵀ: sensor i's bias (paper-state columns 3i..3i+2 of the state map T) back to
    its turn-on prior."""
    Ti = T[:, 3 * i:3 * i + 3]
    return P + sigma0 ** 2 * (Ti @ Ti.T)
