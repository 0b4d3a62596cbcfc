"""Offline fault screening run ahead of the filter, in a forked child (a second core).

Offline, the fault detector's decisions depend on the samples alone (the calibrated biases,
mountings and noise), never on the filter's state. So :func:`~virtual_gyro.core.fusion.fuse_all`
can let a child process screen chunk k+1 while this process filters chunk k. The child runs the
engine's own :meth:`~virtual_gyro.core.fusion.FusionEngine._detect` on the same chunks; each
decision travels with a fingerprint of the samples it was made on, and this side checks it
against the samples its own filter step presents. At the end the child's detector state (events,
counters, status) replaces this side's, so the engine ends exactly as a one-process run would.

Anything unexpected (no fork, a child error, a fingerprint mismatch) raises
:class:`ScreenAheadFailed`; the caller then runs in one process.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from virtual_gyro.forked import start_child, stop_child


class ScreenAheadFailed(RuntimeError):
    """The child's decisions cannot be used; fuse in one process instead."""


def _fingerprint(sensor: np.ndarray, body: np.ndarray, bad: np.ndarray | None) -> tuple:
    """Which samples a decision was made on: the chunks are sorted and cut between epochs, so
    their size, first and last stamp and count of non-finite samples tell them apart."""
    M = int(sensor.size)
    if M == 0:
        return (0,)
    return M, int(body[0]), int(body[-1]), int(sensor[0]), int(sensor[-1]), \
        int(np.count_nonzero(bad)) if bad is not None else -1


class _Tap:
    """The child's detector: decides, and sends each decision with its fingerprint."""

    def __init__(self, detector: Any, conn: Any) -> None:
        self.det, self.conn, self.cfg = detector, conn, detector.cfg

    def screen(self, sensor, body, raw, z, bad=None):
        ok, inf = self.det.screen(sensor, body, raw, z, bad=bad)
        rows = np.flatnonzero(inf.any(axis=1))
        self.conn.send(('chunk', _fingerprint(sensor, body, bad), np.packbits(ok), rows, inf[rows]))
        return ok, inf


class Remote:
    """This side's detector during a screened-ahead run: takes the child's decisions in order."""

    def __init__(self, detector: Any, conn: Any, child: Any) -> None:
        self.det, self.conn, self.child, self.cfg = detector, conn, child, detector.cfg

    def _recv(self) -> tuple:
        try:
            msg = self.conn.recv()
        except (EOFError, OSError) as e:
            raise ScreenAheadFailed(f'screening child ended early ({e or type(e).__name__})') from None
        if msg[0] == 'error':
            raise ScreenAheadFailed(f'screening child: {msg[1]}')
        return msg

    def screen(self, sensor, body, raw, z, bad=None):
        msg = self._recv()
        if msg[0] != 'chunk' or msg[1] != _fingerprint(sensor, body, bad):
            raise ScreenAheadFailed('screening child decided on other samples')
        M = sensor.size
        ok = np.unpackbits(msg[2], count=M).astype(bool)
        inf = np.zeros((M, 3))
        inf[msg[3]] = msg[4]
        return ok, inf

    def finish(self) -> Any:
        """The child's final detector state, moved into the real detector; returns the detector."""
        msg = self._recv()
        if msg[0] != 'done':
            raise ScreenAheadFailed('screening child sent more chunks than were filtered')
        vars(self.det).update(msg[1])
        self.close()
        return self.det

    def close(self) -> None:
        stop_child(self.conn, self.child)


def start(engine: Any, s: np.ndarray, g: np.ndarray, a: np.ndarray, body: np.ndarray,
          bounds: np.ndarray) -> Remote:
    """Fork the child that screens the chunks ``[bounds[k], bounds[k+1])`` of the merged samples."""
    try:
        recv, child = start_child(_child, engine, s, g, a, body, bounds)
    except (ValueError, OSError) as e:
        raise ScreenAheadFailed(f'no fork: {e}') from None
    return Remote(engine.faults, recv, child)


def _child(conn: Any, engine: Any, s: np.ndarray, g: np.ndarray, a: np.ndarray, body: np.ndarray,
           bounds: np.ndarray) -> None:
    det = engine.faults
    engine.faults = _Tap(det, conn)
    try:
        for i, j in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
            sensor, b, gg, aa = s[i:j], body[i:j], g[i:j], a[i:j]
            keep, fin = engine._order_filter(sensor, b, gg, aa)
            engine._detect(sensor, b, gg, aa, keep, fin)
        conn.send(('done', {k: v for k, v in vars(det).items() if k != '_bad'}))
    except BaseException as e:     # reported; the parent fuses in one process
        conn.send(('error', f'{type(e).__name__}: {e}'))
    finally:
        conn.close()
