"""Work in a forked child that sends its result through a pipe (fuse_bag's second core)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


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
