"""Which input topic feeds which calibration sensor: matched by name, in any order.

A user lists input topics (``fuse_bag --topics``, the node's ``input_topics``). Each entry is either

- ``TOPIC``: the calibration sensor whose ``topic`` is TOPIC (a leading '/' is ignored), or whose
  ``name`` is TOPIC (it then reads the calibration's topic);
- ``CAL:=ACTUAL``: the calibration sensor CAL (its topic or name) reads topic ACTUAL, as in ROS
  remapping. This is the only way to feed a sensor from a topic of another name.

Every calibration sensor must be fed exactly once. The result is in the calibration's order, so the
fusion is the same whatever order the user wrote.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

from virtual_gyro.errors import UserError

REMAP = ':='


class SensorInput(NamedTuple):
    """The topic that feeds one calibration sensor, and whether the user remapped it explicitly."""

    topic: str
    remapped: bool


def _key(name: str) -> str:
    return name.strip().lstrip('/')


def _index(topics: Sequence[str], names: Sequence[str]) -> dict[str, tuple[int, bool]]:
    """Calibration topic or name (without leading '/') -> (sensor index, matched by its name)."""
    index = {_key(t): (i, False) for i, t in enumerate(topics)}
    for i, n in enumerate(names):
        index.setdefault(_key(n), (i, True))
    return index


def match_inputs(cal_topics: Sequence[str], cal_names: Sequence[str], given: Sequence[str],
                 where: str) -> list[SensorInput]:
    """The input of each calibration sensor, in calibration order; ``where`` names the option in errors.

    An empty ``given`` means the calibration's own topics. Unknown, duplicate and missing sensors
    raise a one-line :class:`UserError`.
    """
    given = [g.strip() for g in given if g.strip()]
    if not given:
        return [SensorInput(t, False) for t in cal_topics]
    index = _index(cal_topics, cal_names)
    known = ', '.join(cal_topics)
    out: list[SensorInput | None] = [None] * len(cal_topics)
    for entry in given:
        cal, remapped, actual = entry.partition(REMAP)
        topic = actual.strip() if remapped else entry
        if remapped and not (_key(cal) and _key(topic)):
            raise UserError(f'{where}: {entry!r}: expected CALIBRATION_TOPIC{REMAP}ACTUAL_TOPIC')
        i, by_name = index.get(_key(cal), (None, False))
        if i is None:
            hint = '' if remapped else f' (write CALIBRATION_TOPIC{REMAP}{entry} to feed a sensor from it)'
            raise UserError(f'{where}: {cal.strip()} is not a sensor of the calibration '
                            f'(its topics: {known}){hint}')
        if out[i] is not None:
            raise UserError(f'{where}: calibration sensor {cal_topics[i]} is given twice '
                            f'({out[i].topic} and {topic})')
        # a sensor named by its calibration name reads the calibration's topic
        out[i] = SensorInput(cal_topics[i] if by_name and not remapped else topic, bool(remapped))
    missing = [cal_topics[i] for i, s in enumerate(out) if s is None]
    if missing:
        raise UserError(f'{where}: no input for calibration sensor(s) {", ".join(missing)}; '
                        f'list every sensor of the calibration')
    feeds = [s.topic for s in out if s is not None]
    dup = sorted({t for t in feeds if feeds.count(t) > 1})
    if dup:
        raise UserError(f'{where}: topic {dup[0]} feeds more than one calibration sensor')
    return [s for s in out if s is not None]
