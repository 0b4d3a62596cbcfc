"""The live pipeline's committed pass: engine calls on the released batches, in order, in the caller's
thread or in a background one; after each, the filter's checkpoint (the publish-ahead replay goes on
from it, core/ahead.py). Pure numpy and threading.

With publish ahead the outputs do not wait for the committed pass, only for the state it leaves. Its
engine calls take several milliseconds (about 12 ms of CPU for a 200-ms batch of 16 sensors at 400 Hz), so
in the node they run in a thread of their own, as a coroutine: the worker runs only while the caller
lends it the turn (:meth:`Committer.lend`, between two messages, for a slice of time; or until a
result the caller needs is done) and gives it back at the engine's next pause point
(:attr:`FusionEngine.pause`: every epoch and stage) once the slice is over. The two threads never run
at once, so they never contend for the GIL: run side by side (the worker standing aside only while
a message was handled), the node took about 1.5 times the CPU of the same work in one thread, most
of it in the handovers of the GIL between the worker, the data path and rclpy's executor. Which
checkpoint the publish-ahead step starts from is decided by the caller from the order of events alone
(core/live_pipeline.py), never from the worker's progress, so a background and an in-thread committer
give the same numbers.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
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
        #: whose turn it is to run: the caller's, or the worker's until ``_until`` (perf_counter s)
        #: or until job ``_until_seq`` is done
        self._worker_turn = False
        self._until = 0.0
        self._until_seq: int | None = None
        if threaded:
            self._thread = threading.Thread(target=self._work, name='vg-commit', daemon=True)
            self._thread.start()
        self._thread_ident = self._thread.ident if self._thread is not None else None
        engine.pause = self._pause if threaded else no_pause

    @property
    def pending(self) -> int:
        """How many jobs are queued (a thread's: the caller should lend it time)."""
        return len(self._queue)

    def lend(self, until: float) -> None:
        """Give the worker the turn until ``until`` (time.perf_counter() s; to its first pause point
        after it, or until the queue is empty), and wait until it gives it back."""
        if self._thread is not None and self._queue and time.perf_counter() < until:
            self._run_worker(until, None)

    def _run_worker(self, until: float, until_seq: int | None) -> None:
        with self._cv:
            self._until, self._until_seq = until, until_seq
            self._worker_turn = True
            self._cv.notify_all()
            while self._worker_turn:
                self._cv.wait()

    def _give_back(self) -> None:
        """In the worker, holding the lock: the turn to the caller."""
        self._worker_turn = False
        self._cv.notify_all()

    def _pause(self) -> None:
        """The engine's pause point: in the worker, once its slice is over, the turn to the caller
        until it lends it again."""
        if time.perf_counter() < self._until or threading.get_ident() != self._thread_ident:
            return
        with self._cv:
            self._give_back()
            while not self._worker_turn and not self._stop:
                self._cv.wait()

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
        return job.seq

    def result(self, seq: int) -> JobResult:
        """The result of job ``seq`` (lending the worker the turn until it is done); the results
        before it are dropped."""
        if seq not in self._done and self._thread is not None:
            self._run_worker(math.inf, seq)
        with self._cv:
            for k in [k for k in self._done if k < seq]:
                del self._done[k]
            return self._done[seq]

    def wait_idle(self) -> None:
        """Lend the worker the turn until every queued job is done."""
        if self._thread is not None and self._queue:
            self._run_worker(math.inf, None)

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
                while not (self._worker_turn and self._queue) and not self._stop:
                    if self._worker_turn:          # nothing (left) to do: the turn back
                        self._give_back()
                    self._cv.wait()
                if self._stop:
                    return
                job = self._queue[0]
            self._run(job)
            with self._cv:
                self._queue.popleft()
                if job.seq == self._until_seq or time.perf_counter() >= self._until:
                    self._give_back()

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
