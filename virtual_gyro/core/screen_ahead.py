"""Offline fault screening run ahead of the filter, in a forked child (a second core).

Offline, the fault detector's decisions depend on the samples alone (the calibrated biases,
mountings and noise), never on the filter's state. So :func:`~virtual_gyro.core.offline.fuse_all`
lets a child process screen chunk k+1 while this process filters chunk k. The child shows the
engine's detector what :meth:`~virtual_gyro.core.engine.FusionEngine.process` would
(:meth:`~virtual_gyro.core.engine.FusionEngine.screen_input`), chunk by chunk; each decision
travels with a fingerprint of the samples it was made on, and :class:`Remote`, the
:class:`~virtual_gyro.core.detector_protocol.Screener` this side's filter calls, checks it against
the samples the filter presents. At the end the child's detector state (events, counters, status;
:meth:`~virtual_gyro.core.detector_protocol.Detector.export_state`) replaces this side's, so the
engine ends exactly as a one-process run would.

The streamed fuse_bag (tools/fuse_stream.py) does the same piece by piece: its child
(:func:`start_pieces`) reads the bag, sends each piece it read to this process (which then does
not read the bag: one decode, not two) and screens the merged piece while this process filters
the one before. A thread of the child sends, so the child runs up to :data:`AHEAD` messages ahead
of this process's reading.

Anything unexpected (no fork, a child error, a fingerprint mismatch) raises
:class:`ScreenAheadFailed`; the caller then goes on in one process (the streamed fuse_bag: by the
whole-record path, with a one-line note).
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from multiprocessing.reduction import ForkingPickler
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from virtual_gyro.forked import SharedSlots, start_child, stop_child

if TYPE_CHECKING:
    from virtual_gyro.core.engine import FusionEngine
    from virtual_gyro.core.faults import DetectorState


class Chunk(NamedTuple):
    """Merged samples to screen (a slice of :class:`~virtual_gyro.core.offline.Merged`)."""

    sensor: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    body: np.ndarray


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


#: messages the child's sending thread holds before the child waits (a piece and its decisions)
AHEAD = 4
#: shared-memory slots for the pieces (core/forked.SharedSlots): the child is at most this many ahead
SLOTS = 3


class Remote:
    """This side's screener during a screened-ahead run: takes the child's decisions in order."""

    def __init__(self, conn: Any, child: Any, slots: SharedSlots | None = None) -> None:
        self.conn, self.child, self.slots = conn, child, slots

    def _recv(self) -> tuple:
        try:
            msg = self.conn.recv()
        except (EOFError, OSError) as e:
            raise ScreenAheadFailed(f'screening child ended early ({e or type(e).__name__})') from None
        if msg[0] == 'error':
            raise ScreenAheadFailed(f'screening child: {msg[1]}')
        return msg

    def screen(self, sensor: np.ndarray, body: np.ndarray, raw: np.ndarray, z: np.ndarray,
               bad: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The child's decisions on these samples: (accept mask, inflation (M, 3))."""
        msg = self._recv()
        if msg[0] != 'chunk' or msg[1] != _fingerprint(sensor, body, bad):
            raise ScreenAheadFailed('screening child decided on other samples')
        M = sensor.size
        ok = np.unpackbits(msg[2], count=M).astype(bool)
        inf = np.zeros((M, 3))
        inf[msg[3]] = msg[4]
        return ok, inf

    def payloads(self) -> Iterator[Any]:
        """What the child's ``send`` passed (:func:`start_pieces`), in order, up to ``send(None)``."""
        while True:
            msg = self._recv()
            if msg[0] == 'shared' and self.slots is not None:
                yield self.slots.loads(*msg[1:])
                continue
            if msg[0] != 'piece':
                raise ScreenAheadFailed('screening child sent decisions where a piece was due')
            if msg[1] is None:
                return
            yield msg[1]

    def final_state(self) -> DetectorState:
        """The child's detector state after the last chunk (for ``Detector.import_state``)."""
        msg = self._recv()
        if msg[0] != 'done':
            raise ScreenAheadFailed('screening child sent more chunks than were filtered')
        return msg[1]

    def close(self) -> None:
        if self.slots is not None:
            self.slots.stop()
        stop_child(self.conn, self.child)


def start(engine: FusionEngine, s: np.ndarray, g: np.ndarray, a: np.ndarray, body: np.ndarray,
          bounds: np.ndarray) -> Remote:
    """Fork the child that screens the chunks ``[bounds[k], bounds[k+1])`` of the merged samples
    (sensor ``s``, gyro ``g``, accel ``a``, body stamps) with ``engine``'s detector."""
    try:
        recv, child = start_child(_child, engine, s, g, a, body, bounds)
    except (ValueError, OSError) as e:
        raise ScreenAheadFailed(f'no fork: {e}') from None
    return Remote(recv, child)


def _child(conn: Any, engine: FusionEngine, s: np.ndarray, g: np.ndarray, a: np.ndarray, body: np.ndarray,
           bounds: np.ndarray) -> None:
    chunks = (Chunk(s[i:j], g[i:j], a[i:j], body[i:j])
              for i, j in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True))
    _screen_chunks(conn, engine, chunks)


def start_pieces(engine: FusionEngine, pieces: Callable[[FusionEngine, Callable[[Any], None]], Iterable[Any]],
                 slot_bytes: int = 0) -> Remote:
    """Fork the child that screens the merged pieces (``sensor``, ``gyro``, ``accel``, ``body``;
    sorted, cut between epochs) that ``pieces(its copy of engine, send)`` yields: the streamed
    fuse_bag reads the bag there and each piece read goes to ``send`` (:meth:`Remote.payloads`; ``None``
    after the last) before the merged piece made of it; its arrays through :data:`SLOTS` slots of
    shared memory of ``slot_bytes`` (0: the pipe; a larger piece: the pipe). Empty pieces are
    skipped, as the filter skips them."""
    slots = SharedSlots(SLOTS, slot_bytes) if slot_bytes > 0 else None
    try:
        recv, child = start_child(_pieces_child, engine, pieces, slots)
    except (ValueError, OSError) as e:
        raise ScreenAheadFailed(f'no fork: {e}') from None
    return Remote(recv, child, slots)


def _pieces_child(conn: Any, engine: FusionEngine, pieces: Callable[..., Iterable[Any]],
                  slots: SharedSlots | None) -> None:
    out = _Sender(conn, slots)
    _screen_chunks(out, engine, (p for p in pieces(engine, out.piece) if p.sensor.size))


class _Sender:
    """The child's end of the pipe: messages pickled in order, written by a thread (a pipe holds
    64 KB: the child reads and screens on while this side has not read the last piece)."""

    def __init__(self, conn: Any, slots: SharedSlots | None = None) -> None:
        self.conn, self.slots = conn, slots
        self.todo: queue.Queue[Any] = queue.Queue(AHEAD)
        self.failed: OSError | None = None
        self.thread = threading.Thread(target=self._write, daemon=True)
        self.thread.start()

    def _write(self) -> None:
        while (buf := self.todo.get()) is not None:
            if self.failed is None:
                try:
                    self.conn.send_bytes(buf)
                except OSError as e:        # the parent stopped reading
                    self.failed = e

    def send(self, msg: tuple) -> None:
        if self.failed is not None:
            raise self.failed
        self.todo.put(ForkingPickler.dumps(msg))

    def piece(self, payload: Any) -> None:
        shared = self.slots.dumps(payload) if self.slots is not None and payload is not None else None
        self.send(('shared', *shared) if shared is not None else ('piece', payload))

    def close(self) -> None:
        self.todo.put(None)
        self.thread.join()
        self.conn.close()


def _screen_chunks(conn: Any, engine: FusionEngine, chunks: Iterable[Any]) -> None:
    """Screen each chunk with ``engine``'s detector as the filter at the run's start would see it,
    send the decisions, then the detector's end state (or the error)."""
    det, since = engine.faults, engine.order_state()   # the filter stays where the run started
    try:
        for c in chunks:
            inp = engine.screen_input(c.sensor, c.body, c.gyro, c.accel, since)
            ok, inf = det.screen(*inp)
            rows = np.flatnonzero(inf.any(axis=1))
            fp = _fingerprint(inp.sensor, inp.body, inp.bad)
            conn.send(('chunk', fp, np.packbits(ok), rows, inf[rows]))
        conn.send(('done', det.export_state()))
    except BaseException as e:     # reported; the parent fuses in one process
        with contextlib.suppress(OSError):      # a parent that stopped reading (its run ended early)
            conn.send(('error', f'{type(e).__name__}: {e}'))
    finally:
        conn.close()
