"""fusion_node's executor choice and input-overrun watch, without spinning a node."""

from __future__ import annotations

import pytest

pytest.importorskip('rclpy')
from virtual_gyro.nodes.executor import (  # noqa: E402
    OVERRUN_TICKS,
    OVERRUN_WINDOW,
    ExecutorWatch,
    choose_executor,
    parse_schedstat,
    thread_busy_s,
)


def test_parse_schedstat():
    assert parse_schedstat('1500000000 250000000 42\n') == pytest.approx(1.75)
    with pytest.raises(ValueError):
        parse_schedstat('1 2')
    with pytest.raises(ValueError):
        parse_schedstat('a b c')


def test_thread_busy_s_grows():
    a = thread_busy_s()
    sum(range(200_000))
    assert thread_busy_s() >= a >= 0.0


def test_choose_executor():
    assert choose_executor('auto', False) == 'events'
    assert choose_executor('auto', True) == 'single_threaded'
    assert choose_executor('events', True) == 'events'
    assert choose_executor('single_threaded', False) == 'single_threaded'


def run(watch: ExecutorWatch, seconds: list[tuple[float, int, int]]) -> list[bool]:
    """One tick per (busy share, lost, accepted) second; the verdict after each."""
    t, busy, lost, got = watch.last_check, watch.busy_s, watch.lost, watch.got
    out = []
    for share, d_lost, d_got in seconds:
        t += 1.0
        busy += share
        lost += d_lost
        got += d_got
        assert watch.due(t)
        out.append(watch.tick(t, busy, lost, got))
    return out


def test_overrun_needs_a_busy_thread_and_losses_in_enough_seconds():
    heavy = (0.95, 400, 600)           # busy, 40% lost
    assert run(ExecutorWatch(0.0, 0.0), [heavy] * (OVERRUN_TICKS - 1)) == [False] * (OVERRUN_TICKS - 1)
    w = ExecutorWatch(0.0, 0.0)
    assert run(w, [heavy] * OVERRUN_TICKS)[-1] and w.overrun
    # losses alone (an idle thread: a lossy link), or a busy thread without losses: never
    assert not any(run(ExecutorWatch(0.0, 0.0), [(0.3, 500, 500)] * 10))
    assert not any(run(ExecutorWatch(0.0, 0.0), [(1.0, 0, 1000)] * 10))
    assert not any(run(ExecutorWatch(0.0, 0.0), [(1.0, 200, 800)] * 10))      # 20% lost: not > 25%
    # the heavy seconds must fall within the last OVERRUN_WINDOW ticks
    calm = (0.1, 0, 1000)
    spread = ([heavy] * (OVERRUN_TICKS - 1) + [calm] * OVERRUN_WINDOW) * 2
    assert not any(run(ExecutorWatch(0.0, 0.0), spread))
    # once seen, the verdict stays
    w = ExecutorWatch(0.0, 0.0)
    assert run(w, [heavy] * OVERRUN_TICKS + [calm] * 3) == [False] * (OVERRUN_TICKS - 1) + [True] * 4


def test_due_once_a_second():
    w = ExecutorWatch(10.0, 0.0)
    assert not w.due(10.5) and w.due(11.0)
