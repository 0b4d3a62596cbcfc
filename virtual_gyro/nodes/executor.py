"""fusion_node's executor: which one spins the node, and the input-overrun watch that leaves it.

'events' is rclpy.experimental.EventsExecutor (C++, ~3x less CPU per message); 'single_threaded' is
rclpy's SingleThreadedExecutor; 'auto' takes events, but single_threaded with use_sim_time (the
EventsExecutor's timers misfire on /clock) and after an input overrun: the EventsExecutor queues one
event per arriving message, without bound (ros2/rclcpp#2771, #3213), so an input it cannot keep up
with grows the process's memory forever, and its timers starve.

Overrun (:class:`ExecutorWatch`): in OVERRUN_TICKS of the last OVERRUN_WINDOW seconds the executor
thread and the committed pass's thread together hardly idled (running or waiting for a CPU ≥
OVERRUN_BUSY of the time, from their ``schedstat``) and more than OVERRUN_SHARE of the expected
messages were lost (stamp gaps). Losses alone may be the link's or a stall's; a thread with time
to spare sleeps in the executor's wait.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

#: input overrun (see the module docstring): then 'auto' leaves the EventsExecutor
OVERRUN_SHARE = 0.25
OVERRUN_BUSY = 0.9
OVERRUN_TICKS = 5
OVERRUN_WINDOW = 6
SCHEDSTAT = '/proc/thread-self/schedstat'


def parse_schedstat(text: str) -> float:
    """Seconds run + seconds runnable (waiting for a CPU) from a schedstat line
    ``run_ns wait_ns timeslices``; ValueError if it is not one."""
    run_ns, wait_ns, _ = text.split()
    return (int(run_ns) + int(wait_ns)) * 1e-9


def thread_busy_s(others: Sequence[int] = ()) -> float:
    """Seconds the calling thread, and the threads of native ids ``others`` (the node's committed
    pass, which holds the GIL while the executor thread waits for it), have been running or
    runnable (waiting for a CPU): Linux schedstat; elsewhere the calling thread's CPU time."""
    try:
        total = 0.0
        for path in (SCHEDSTAT, *(f'/proc/self/task/{tid}/schedstat' for tid in others)):
            with open(path) as f:
                total += parse_schedstat(f.read())
        return total
    except (OSError, ValueError):
        return time.thread_time()


@dataclass
class ExecutorWatch:
    """The executor actually spinning the node (``kind``, on /diagnostics) and the overrun check.

    :meth:`tick` is called from the data path (at most once per second of wall time is taken):
    an overrun EventsExecutor starves its timers."""

    last_check: float               # time.monotonic() of the last tick
    busy_s: float                   # thread_busy_s() then
    kind: str = ''
    overrun: bool = False
    ticks: deque[bool] = field(default_factory=lambda: deque(maxlen=OVERRUN_WINDOW))
    lost: int = 0                   # the input counters (all sensors) at the last tick
    got: int = 0

    def due(self, now: float) -> bool:
        """A second has passed since the last tick."""
        return now - self.last_check >= 1.0

    def tick(self, now: float, busy_s: float, lost: int, got: int) -> bool:
        """One second's verdict from the thread's busy seconds and the inputs' lost and accepted
        totals; True (and :attr:`overrun` set) once OVERRUN_TICKS of the window were heavy."""
        busy = (busy_s - self.busy_s) / (now - self.last_check)
        self.last_check, self.busy_s = now, busy_s
        d_lost, d_got = lost - self.lost, got - self.got
        self.lost, self.got = lost, got
        heavy = busy >= OVERRUN_BUSY and d_lost > OVERRUN_SHARE * (d_lost + d_got) and d_lost > 0
        self.ticks.append(heavy)
        if sum(self.ticks) >= OVERRUN_TICKS:
            self.overrun = True
        return self.overrun


def choose_executor(setting: str, use_sim_time: bool) -> str:
    """'events' or 'single_threaded' for the ``executor`` parameter ('auto': see the module docstring)."""
    if setting == 'auto':
        return 'single_threaded' if use_sim_time else 'events'
    return setting


def spin(node: Node, setting: str, watch: ExecutorWatch) -> None:
    """Spin ``node`` until shutdown on the chosen executor; 'auto' leaves the EventsExecutor for
    the SingleThreadedExecutor when ``watch`` sees an input overrun."""
    kind = choose_executor(setting, bool(node.get_parameter('use_sim_time').value))
    node.get_logger().info(f'executor: {kind}')
    watch.kind = kind
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor()
        executor.add_node(node)
        fallback = setting == 'auto'
        down: list[bool] = []              # (rclpy.ok() per message cost 3 % of the node's CPU)
        node.context.on_shutdown(lambda: down.append(True))
        # (this EventsExecutor's spin() never runs timers here; spin_once does)
        while not down:
            executor.spin_once(timeout_sec=0.1)
            if watch.overrun and fallback:
                node.get_logger().warning(
                    f'input overrun: the node hardly idled and lost more than {OVERRUN_SHARE:.0%} '
                    f'of the messages in {OVERRUN_TICKS} of {OVERRUN_WINDOW} s; the EventsExecutor '
                    'queues an event per message without bound, switching to the '
                    'SingleThreadedExecutor (memory stays flat, losses are counted on /diagnostics)')
                executor.remove_node(node)
                executor.shutdown()
                kind = watch.kind = 'single_threaded (input overrun)'
                break
    if kind != 'events':
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
