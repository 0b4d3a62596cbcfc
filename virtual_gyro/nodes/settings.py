"""fusion_node's parameters as typed records: their declarations, and their validation into :class:`Settings`.

No rclpy here: the node declares what :data:`NODE_PARAMS` and :func:`filter_params` list, reads the
values back as a dict and hands them to :func:`node_settings` (its own) and
``FusionParams.from_dict`` (the filter's, the same names as fuse_bag's ``--params`` file).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

from virtual_gyro.core.calibration import Calibration
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.live_pipeline import LiveSettings
from virtual_gyro.core.topic_match import match_inputs
from virtual_gyro.errors import UserError

#: values of the ``executor`` parameter (see nodes/executor.py)
EXECUTORS = ('auto', 'events', 'single_threaded')


class NodeParam(NamedTuple):
    """One declared parameter: its default, description, and whether it is fixed at start."""

    default: Any
    description: str
    read_only: bool = False


#: the node's own parameters by name. The filter's come from FusionParams (:func:`filter_params`).
NODE_PARAMS: dict[str, NodeParam] = {
    'input_topics': NodeParam(
        [''], 'sensor_msgs/Imu topics, one per calibration sensor (empty: its topics)', True),
    'calibration_file': NodeParam('', 'calibration YAML (noise model, mounting, time offsets)', True),
    'frame_id': NodeParam('base_link', 'frame_id of the fused Imu (the body frame of the calibration)'),
    'qos': NodeParam('sensor_data', "input/output QoS: 'sensor_data' (best effort) or 'reliable'", True),
    'qos_depth': NodeParam(
        50, 'history depth of each input subscription (messages kept through a pause of the node)', True),
    'max_latency_s': NodeParam(
        0.05, 's: longest the reorder buffer waits for a slow sensor; later ones are dropped'),
    'sensor_timeout_s': NodeParam(0.5, 's on the node clock: a silent sensor is excluded after this'),
    'publish_ahead': NodeParam(
        True, 'publish each output when the sample defining it arrives (false: once every sensor '
              'has passed it, the numbers of fuse_bag in stamp order)'),
    'bias_publish_rate_hz': NodeParam(
        10.0, 'Hz of stamp time for virtual_gyro/bias/*; 0 = with every estimate'),
    'zero_rate_window_s': NodeParam(2.0, 's: the still window averaged by ~/zero_rate_update'),
    'zero_rate_auto': NodeParam(False, 'estimate the common-mode bias whenever the platform looks still'),
    'zero_rate_still_threshold_rad_s': NodeParam(
        0.005, 'rad/s: largest per-axis std of the fused rate when still'),
    'executor': NodeParam(
        'auto', "'events' (rclpy.experimental.EventsExecutor: C++, ~3x less CPU per message), "
                "'single_threaded' (rclpy's SingleThreadedExecutor) or 'auto' (events, but "
                "single_threaded with use_sim_time: the EventsExecutor's timers misfire on /clock; "
                "and switching to single_threaded on an input overrun: the EventsExecutor's event "
                "queue would grow without bound)", True),
}


def filter_params() -> dict[str, NodeParam]:
    """The filter's parameters (the fields of FusionParams) by name, with their defaults; an empty
    array has no ROS type, so its default is None (unset)."""
    out = {}
    for f in dataclasses.fields(FusionParams):
        default = f.default if f.default is not dataclasses.MISSING else None
        if default == ():
            default = None
        out[f.name] = NodeParam(default, f'filter parameter (see FusionParams.{f.name})')
    return out


@dataclasses.dataclass(frozen=True)
class Settings:
    """The node's validated parameters (SI)."""

    frame_id: str
    qos: str
    qos_depth: int
    max_latency_s: float
    sensor_timeout_s: float
    reset_on_backwards_s: float     # the filter parameter of that name: also the aligner's jump test
    bias_publish_rate_hz: float
    zero_rate_window_s: float
    zero_rate_auto: bool
    zero_rate_still_threshold_rad_s: float
    executor: str = 'auto'
    publish_ahead: bool = True

    def live(self) -> LiveSettings:
        """The live pipeline's part (core/live_pipeline.py)."""
        return LiveSettings(self.max_latency_s, self.sensor_timeout_s, self.publish_ahead)

    def timeout_period_s(self) -> float:
        """Period of the node-clock tick that stamps arrivals and checks timeouts (s)."""
        return min(max(self.sensor_timeout_s / 8, 0.01), 0.1)


def _positive(values: dict, key: str, source: str, allow_zero: bool = False) -> float:
    v = values[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise UserError(f'{source}: key {key}: expected a number, got {v!r}')
    v = float(v)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise UserError(f'{source}: key {key}: must be {">= 0" if allow_zero else "> 0"}, got {v!r}')
    return v


def node_settings(values: dict, source: str = 'parameters') -> Settings:
    """Validate the node's own parameters; a bad value raises UserError naming the key."""
    qos = values['qos']
    if qos not in ('sensor_data', 'reliable'):
        raise UserError(f"{source}: key qos: expected 'sensor_data' or 'reliable', got {qos!r}")
    frame = values['frame_id']
    if not isinstance(frame, str) or not frame:
        raise UserError(f'{source}: key frame_id: must be a non-empty string')
    depth = values['qos_depth']
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
        raise UserError(f'{source}: key qos_depth: must be an integer >= 1, got {depth!r}')
    live = LiveSettings.from_dict(values, source)
    lat = live.max_latency_s
    # a backwards jump of the stamps: the filter's own parameter (one name for fuse_bag and the node)
    jump = _positive(values, 'reset_on_backwards_s', source)
    if jump <= lat:
        raise UserError(f'{source}: key reset_on_backwards_s: must be > max_latency_s ({lat}), got {jump}')
    executor = values.get('executor', 'auto')
    if executor not in EXECUTORS:
        raise UserError(f"{source}: key executor: expected one of {', '.join(EXECUTORS)}, got {executor!r}")
    auto = values['zero_rate_auto']
    if not isinstance(auto, bool):
        raise UserError(f'{source}: key zero_rate_auto: expected true or false, got {auto!r}')
    return Settings(
        frame_id=frame, qos=qos, qos_depth=depth, max_latency_s=lat,
        sensor_timeout_s=live.sensor_timeout_s, reset_on_backwards_s=jump, publish_ahead=live.publish_ahead,
        bias_publish_rate_hz=_positive(values, 'bias_publish_rate_hz', source, allow_zero=True),
        zero_rate_window_s=_positive(values, 'zero_rate_window_s', source),
        zero_rate_auto=auto, executor=executor,
        zero_rate_still_threshold_rad_s=_positive(values, 'zero_rate_still_threshold_rad_s', source))


def match_topics(cal: Calibration, input_topics: Sequence[str], cal_path: str) -> list[str]:
    """The topic of each calibration sensor, in its order: matched by topic or name, or CAL:=ACTUAL."""
    inputs = match_inputs(cal.topics(), [s.name for s in cal.sensors], input_topics,
                          f'parameter input_topics (calibration file {cal_path})')
    return [s.topic for s in inputs]
