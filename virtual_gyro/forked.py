"""Work in a forked child that sends its result through a pipe, large arrays through shared memory
(fuse_bag's second core)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np


def start_child(target: Callable[..., None], *args: Any) -> tuple[Any, Any]:
    """Fork ``target(conn, *args)``, ``conn`` the write end of a pipe; returns (read end, process).

    Raises OSError or ValueError where fork is not available."""
    import multiprocessing as mp
    ctx = mp.get_context('fork')
    recv, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=target, args=(send, *args), daemon=True)
    child.start()
    send.close()
    return recv, child


def stop_child(conn: Any, child: Any, timeout_s: float = 5.0) -> None:
    """Close the read end and reap the child (killed if it has not ended within ``timeout_s``)."""
    conn.close()
    child.join(timeout=timeout_s)
    if child.is_alive():
        child.kill()
        child.join()


#: byte alignment of each buffer in a slot (numpy's float64 and cache lines)
_ALIGN = 64


class SharedSlots:
    """Slots of anonymous shared memory made before a fork, for large pickled objects from the
    child: the child writes an object's out-of-band buffers (pickle protocol 5: numpy arrays' bytes)
    into the next free slot and sends only the small pickle; this side copies the slot out once and
    frees it. Against the pipe (a 64-KB buffer, read and unpickled: about 30 ms per 16 MB), one copy
    on each side."""

    def __init__(self, count: int, size: int) -> None:
        import mmap
        import multiprocessing as mp
        self.count, self.size = count, size
        self.mem = mmap.mmap(-1, count * size + 1)       # the last byte: this side has stopped
        self.free = mp.get_context('fork').Semaphore(count)
        self.next = 0           # the child's next slot (slots are filled and freed in order)

    def dumps(self, obj: Any) -> tuple | None:
        """(child) ``obj`` pickled, its buffers in the next slot: what :meth:`loads` takes; None if
        they do not fit a slot (send it whole). Waits for a free slot; OSError once this side stopped."""
        import pickle
        bufs: list[pickle.PickleBuffer] = []
        data = pickle.dumps(obj, protocol=5, buffer_callback=bufs.append)
        raws = [b.raw() for b in bufs]
        spans, at = [], 0
        for r in raws:
            spans.append((at, r.nbytes))
            at += -(-r.nbytes // _ALIGN) * _ALIGN
        if at > self.size:
            return None
        while not self.free.acquire(timeout=0.2):
            self._check()
        self._check()
        k, base = self.next, self.next * self.size
        self.next = (k + 1) % self.count
        for (o, n), r in zip(spans, raws, strict=True):
            self.mem[base + o:base + o + n] = r
        return data, k, spans, at

    def _check(self) -> None:
        if self.mem[self.count * self.size]:
            raise OSError('the reading side stopped')

    def loads(self, data: bytes, k: int, spans: list[tuple[int, int]], used: int) -> Any:
        """(this side) The object :meth:`dumps` put in slot k, its arrays in a copy of the slot."""
        import pickle
        region = np.empty(used, np.uint8)
        src = np.frombuffer(self.mem, np.uint8, used, k * self.size)
        region[:] = src
        del src
        self.free.release()
        return pickle.loads(data, buffers=[region[o:o + n] for o, n in spans])

    def stop(self) -> None:
        """(this side) No more reading: a child waiting for a slot ends (OSError)."""
        self.mem[self.count * self.size] = 1
        for _ in range(self.count):
            self.free.release()
