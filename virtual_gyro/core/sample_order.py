"""The engine's order check: which samples of a call may update the filter. Pure numpy.

Samples come sorted by (body stamp, sensor). Dropped: NaN/Inf, a zero or negative stamp (an unset
header), a stamp before the last epoch or the last output, and a second sample of a sensor at the
last epoch's stamp. The fault detector sees the kept samples and the NaN/Inf ones after the last
epoch (in a row, those exclude the sensor).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class OrderState(NamedTuple):
    """What the order check compares new samples with (None / -1: nothing yet)."""

    t_last: int | None        # body stamp of the last epoch
    last_emitted: int | None  # stamp of the last output
    last_stamp: np.ndarray    # (N,) body stamp of each sensor's last order-checked sample


class Samples(NamedTuple):
    """Samples in (body stamp, sensor) order."""

    sensor: np.ndarray        # (M,) int64
    body: np.ndarray          # (M,) int64 body stamps, ns
    gyro: np.ndarray          # (M, 3) rad/s, sensor frame
    accel: np.ndarray         # (M, 3) m/s², sensor frame

    def take(self, rows: np.ndarray) -> Samples:
        return Samples(self.sensor[rows], self.body[rows], self.gyro[rows], self.accel[rows])


def order_check(x: Samples, since: OrderState) -> tuple[np.ndarray, np.ndarray]:
    """(keep, fin): the samples that may update the filter, and the finite ones. Raises unless
    sorted by (body stamp, sensor) without duplicates."""
    sensor, body = x.sensor, x.body
    fin = finite_rows(x.gyro, x.accel)
    keep = fin & (body > 0)
    if sensor.size:
        order_ok = np.ones(sensor.size, dtype=bool)
        order_ok[1:] = (body[1:] > body[:-1]) | ((body[1:] == body[:-1]) & (sensor[1:] > sensor[:-1]))
        if not order_ok.all():
            raise ValueError('samples must be sorted by (body stamp, sensor) without duplicates; '
                             'sort them with FusionEngine.body_stamp first')
        lo = since.t_last
        if lo is not None:
            keep &= body >= lo
            # a sensor already updated at the last epoch's stamp cannot be updated there again
            keep &= ~((body == lo) & (since.last_stamp[sensor] == lo))
        if since.last_emitted is not None:
            keep &= body > since.last_emitted
    return keep, fin


def screened_rows(x: Samples, keep: np.ndarray, fin: np.ndarray, t_last: int | None
                  ) -> tuple[Samples, np.ndarray]:
    """The samples the fault detector sees, and which of them are finite."""
    seen = keep | (~fin & ((x.body > t_last) if t_last is not None else True))
    if seen.all():
        return x, fin
    return x.take(seen), fin[seen]


def finite_rows(gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """Rows where every gyro and accel value is finite (column-wise: numpy's reductions along a
    short last axis are several times slower)."""
    f = np.isfinite(gyro) & np.isfinite(accel)
    return f[:, 0] & f[:, 1] & f[:, 2]


_EYE3 = np.eye(3)


def rotate_samples(rot: np.ndarray, sensor: np.ndarray, v: np.ndarray) -> np.ndarray:
    """rot[sensor[k]] @ v[k] for every sample: one einsum for a few samples (a live epoch), one
    matrix product per sensor for many (an offline block)."""
    n = rot.shape[0]
    if sensor.size <= 4 * n:
        return np.einsum('kab,kb->ka', rot[sensor], v)
    ident = [bool((rot[i] == _EYE3).all()) for i in range(n)]
    if all(ident):          # an array mounted alike (the usual board): nothing to turn
        return v.copy()
    out = np.empty_like(v)
    for i in range(n):
        sel = sensor == i
        out[sel] = v[sel] if ident[i] else v[sel] @ rot[i].T
    return out
