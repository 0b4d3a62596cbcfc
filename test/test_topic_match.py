"""core.topic_match: inputs matched to calibration sensors by topic or name, in any order."""

from __future__ import annotations

import pytest

from virtual_gyro.core.topic_match import SensorInput, match_inputs
from virtual_gyro.errors import UserError

TOPICS = [f'/xdot{i}' for i in sorted(range(1, 11), key=str)]   # /xdot1, /xdot10, /xdot2, ...
NAMES = [t.lstrip('/') + '_frame' for t in TOPICS]


def test_any_order_gives_calibration_order() -> None:
    numeric = [f'/xdot{i}' for i in range(1, 11)]                   # what a user types
    got = match_inputs(TOPICS, NAMES, numeric, '--topics')
    assert got == [SensorInput(t, False) for t in TOPICS]
    assert match_inputs(TOPICS, NAMES, [], '--topics') == got      # empty: the calibration's topics
    by_name = match_inputs(TOPICS, NAMES, list(reversed(NAMES)), '--topics')
    assert [s.topic for s in by_name] == TOPICS                     # a name reads the calibration topic


def test_explicit_remap() -> None:
    given = [*TOPICS[1:], '/xdot1:=/left/imu']
    got = match_inputs(TOPICS, NAMES, given, 'input_topics')
    assert got[0] == SensorInput('/left/imu', True) and all(not s.remapped for s in got[1:])


@pytest.mark.parametrize('given, expect', [
    (TOPICS[:-1], 'no input for calibration sensor(s) /xdot9'),
    ([*TOPICS[:-1], '/xdot11'], '/xdot11 is not a sensor of the calibration'),
    ([*TOPICS[:-1], '/xdot1'], 'calibration sensor /xdot1 is given twice'),
    ([*TOPICS[1:], '/xdot1:='], "expected CALIBRATION_TOPIC:=ACTUAL_TOPIC"),
    ([*TOPICS[1:], '/xdot1:=/xdot10'], 'topic /xdot10 feeds more than one calibration sensor'),
])
def test_bad_lists_are_one_line_errors(given, expect) -> None:
    with pytest.raises(UserError) as e:
        match_inputs(TOPICS, NAMES, given, '--topics')
    msg = str(e.value)
    assert expect in msg and msg.startswith('--topics: ') and '\n' not in msg, msg
