"""The live pipeline's committed pass: engine calls on the released batches, in order, in the caller's
thread or in a background one; after each, the filter's checkpoint (the publish-ahead replay goes on
from it, core/ahead.py). Pure numpy and threading.

With publish ahead the outputs do not wait for the committed pass, only for the state it leaves. In a
background thread its engine calls (several milliseconds for a batch of 50 ms of a 4-sensor array on
a loaded 2-core machine) no longer hold up the messages that arrive meanwhile: the caller's thread
takes the GIL between the worker's steps (fusion_node shortens the interpreter's switch interval to
0.5 ms for that). The worker also stands aside while the caller handles a message
(:meth:`Committer.foreground`): it waits at the engine's pause points (:attr:`FusionEngine.pause`:
every epoch and stage), so the message's publish-ahead step does not share the GIL with it; it
runs between the messages. Which checkpoint the publish-ahead step starts from is decided by the caller from
the order of events alone (core/live_pipeline.py), never from the worker's progress, so a background
and an in-thread committer give the same numbers; the caller waits only for a checkpoint it needs
that is not ready yet.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import NamedTuple

from virtual_gyro.core.ahead import Checkpoint
from virtual_gyro.core.align import Batch
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.faults.detector import no_pause
from virtual_gyro.core.replay_memo import StepMemo


class Job(NamedTuple):
    """An engine call on ``batch``."""

    seq: int
    batch: Batch


class JobResult(NamedTuple):
    """One engine call's estimates and the checkpoint after it (None: no state yet)."""

    estimates: EstimateBatch | None
    checkpoint: Checkpoint | None


class Committer:
    """Runs the jobs in submission order (see the module docstring); ``on_work(ns)`` receives each
    job's duration."""

    def __init__(self, engine: FusionEngine, threaded: bool, on_work: Callable[[int], None] | None = None
                 ) -> None:
        self.engine = engine
        self.on_work = on_work
        #: the publish-ahead replays' memoized covariance steps (core/replay_memo.py)
        self.memo = StepMemo()
        engine.step_memo, engine.p_token = self.memo, None     # the committed pass's steps too
        #: the first engine error ('filter refused a batch (...)'), for the caller to reset on
        self.error: str | None = None
        self._cv = threading.Condition()
        self._queue: deque[Job] = deque()
        self._done: dict[int, JobResult] = {}
        self._next = 0
        self._stop = False
        self._thread: threading.Thread | None = None
        #: set while the caller is not in :meth:`foreground`: the worker's pause points wait for it
        self._idle = threading.Event()
        self._idle.set()
        self._fg = False
        if threaded:
            self._thread = threading.Thread(target=self._work, name='vg-commit', daemon=True)
            self._thread.start()
        self._thread_ident = self._thread.ident if self._thread is not None else None
        engine.pause = self._pause if threaded else no_pause

    @contextmanager
    def foreground(self) -> Iterator[None]:
        """The caller handles a message: the worker waits at its next pause point until it is done
        (the caller's own waits for the worker let it go on)."""
        self._fg = True
        self._idle.clear()
        try:
            yield
        finally:
            self._fg = False
            self._idle.set()

    def _pause(self) -> None:
        """The engine's pause point: in the worker, wait while the caller is in the foreground."""
        if not self._idle.is_set() and threading.get_ident() == self._thread_ident:
            self._idle.wait()

    @contextmanager
    def _waiting(self) -> Iterator[None]:
        """The caller waits for the worker: let it run meanwhile."""
        self._idle.set()
        try:
            yield
        finally:
            if self._fg:
                self._idle.clear()

    @property
    def native_id(self) -> int | None:
        """The worker thread's native id (None: no thread)."""
        return self._thread.native_id if self._thread is not None else None

    def submit(self, batch: Batch, wait: bool = False) -> int:
        """Queue a job (run now without a thread, or with ``wait``, after the queued ones); returns
        its sequence number."""
        job = Job(self._next, batch)
        self._next += 1
        if self._thread is None or wait:
            self.wait_idle()
            self._run(job)
        else:
            with self._cv:
                self._queue.append(job)
                self._cv.notify_all()
        return job.seq

    def result(self, seq: int) -> JobResult:
        """The result of job ``seq``, once it is done; the results before it are dropped."""
        with self._cv:
            if seq not in self._done:
                with self._waiting():
                    while seq not in self._done:
                        self._cv.wait()
            for k in [k for k in self._done if k < seq]:
                del self._done[k]
            return self._done[seq]

    def wait_idle(self) -> None:
        """Wait until every queued job is done."""
        with self._cv, self._waiting():
            while self._queue:
                self._cv.wait()

    def close(self) -> None:
        """Finish the queued jobs and stop the thread."""
        if self._thread is not None:
            self.wait_idle()
            with self._cv:
                self._stop = True
                self._cv.notify_all()
            self._thread.join(timeout=10)
            self._thread = None

    def _work(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                job = self._queue[0]
            self._run(job)
            with self._cv:
                self._queue.popleft()
                self._cv.notify_all()

    def _run(self, job: Job) -> None:
        eng = self.engine
        b = job.batch
        t0 = time.perf_counter_ns()
        res = JobResult(None, None)
        try:
            est = eng.process(b.sensor, b.stamp_ns, b.gyro, b.accel, watermark_ns=b.watermark_ns)
            res = JobResult(est, Checkpoint.of(eng) if eng.t_last is not None else None)
        except ValueError as exc:        # never expected (the aligner sorts); the caller resets
            if self.error is None:
                self.error = f'filter refused a batch ({exc})'
        if self.on_work is not None:
            self.on_work(time.perf_counter_ns() - t0)
        with self._cv:
            self._done[job.seq] = res
            self._cv.notify_all()
