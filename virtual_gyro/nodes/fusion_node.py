"""fusion_node: the live virtual gyro. A thin rclpy shell over core.align + core.fusion.

Topics (relative names resolve in the node's namespace):

- in: the ``input_topics`` (sensor_msgs/Imu), one per calibration sensor, matched by topic name;
- out: ``virtual_gyro/imu`` (sensor_msgs/Imu): stamp = time of the estimate (body clock), frame_id from
  the ``frame_id`` parameter, covariances from the filter, orientation_covariance[0] = -1 (REP 145);
- out: ``virtual_gyro/bias/<sensor name>`` (geometry_msgs/Vector3Stamped), as fuse_bag writes them:
  rad/s in the sensor's own frame (frame_id = the input's), its calibrated turn-on bias plus its
  estimated deviation from the common mode, at ``bias_publish_rate_hz`` of stamp time;
- out: ``/diagnostics`` (diagnostic_msgs/DiagnosticArray), 1 Hz on the node clock: one status per sensor
  and one for the filter.

Services: ``~/zero_rate_update`` (std_srvs/Trigger): the platform has been still for the last
``zero_rate_window_s``: take the mean fused rate over that window as the common-mode bias c (which the
array cannot observe) and subtract it from the output from now on. ``~/save_bias`` (std_srvs/Trigger):
write the estimated biases back into the calibration file (atomically).

Parameters: see ``config/virtual_gyro.yaml``. The filter's own parameters are the fields of
``FusionParams`` under the same names as in fuse_bag's ``--params`` file.
"""

# ruff: noqa: E402  (the BLAS thread count must be set before numpy is imported)
from __future__ import annotations

import os

# The filter's matrices are small (3N x 3N): BLAS threads never help them, and on a loaded
# machine OpenBLAS's spinning threads made each filter update ~10x slower (measured: 13 ms vs
# 0.8 ms per 16-sensor epoch). An explicit OPENBLAS_NUM_THREADS from the user is kept.
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import copy
import dataclasses
import math
import re
import sys
import time
from collections import deque
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Vector3Stamped
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from virtual_gyro.cli import run
from virtual_gyro.core.align import ACCEPTED, JUMP, Aligner
from virtual_gyro.core.calibration import Calibration, load_calibration, save_calibration
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.units import split_unit_key
from virtual_gyro.errors import UserError
from virtual_gyro.io.diagnostics_cdr import Status, encode_diagnostic_array
from virtual_gyro.io.imu_cdr import decode_imu_one, encode_imu_one

PROG = 'fusion_node'
OUTPUT_TOPIC = 'virtual_gyro/imu'
BIAS_TOPIC = 'virtual_gyro/bias/'

#: the node's own parameters: name -> (default, description). The filter's come from FusionParams.
NODE_PARAMS: dict[str, tuple[Any, str]] = {
    'input_topics': ([''], 'sensor_msgs/Imu topics, one per calibration sensor (empty: its topics)'),
    'calibration_file': ('', 'calibration YAML (noise model, mounting, time offsets)'),
    'frame_id': ('base_link', 'frame_id of the fused Imu (the body frame of the calibration)'),
    'qos': ('sensor_data', "input/output QoS: 'sensor_data' (best effort) or 'reliable'"),
    'qos_depth': (50, 'history depth of each input subscription (messages kept through a pause of the node)'),
    'max_latency_s': (0.05, 's: longest the reorder buffer waits for a slow sensor; later ones are dropped'),
    'sensor_timeout_s': (0.5, 's on the node clock: a silent sensor is excluded after this'),
    'bias_publish_rate_hz': (10.0, 'Hz of stamp time for virtual_gyro/bias/*; 0 = with every estimate'),
    'zero_rate_window_s': (2.0, 's: the still window averaged by ~/zero_rate_update'),
    'zero_rate_auto': (False, 'estimate the common-mode bias whenever the platform looks still'),
    'zero_rate_still_threshold_rad_s': (0.005, 'rad/s: largest per-axis std of the fused rate when still'),
    'executor': ('auto', "'events' (rclpy.experimental.EventsExecutor: C++, ~3x less CPU per message), "
                 "'single_threaded' (rclpy's SingleThreadedExecutor) or 'auto' (events, but "
                 "single_threaded with use_sim_time: the EventsExecutor's timers misfire on /clock; "
                 "and switching to single_threaded on an input overrun: the EventsExecutor's event "
                 "queue would grow without bound)"),
}
#: input overrun (see _check_overrun): then 'auto' leaves the EventsExecutor
OVERRUN_SHARE = 0.25
OVERRUN_BUSY = 0.9
OVERRUN_TICKS = 5
OVERRUN_WINDOW = 6
READ_ONLY = ('input_topics', 'calibration_file', 'qos', 'qos_depth', 'executor')
EXECUTORS = ('auto', 'events', 'single_threaded')


def _filter_fields() -> list[dataclasses.Field]:
    return list(dataclasses.fields(FusionParams))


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
    lat = _positive(values, 'max_latency_s', source)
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
        sensor_timeout_s=_positive(values, 'sensor_timeout_s', source), reset_on_backwards_s=jump,
        bias_publish_rate_hz=_positive(values, 'bias_publish_rate_hz', source, allow_zero=True),
        zero_rate_window_s=_positive(values, 'zero_rate_window_s', source),
        zero_rate_auto=auto, executor=executor,
        zero_rate_still_threshold_rad_s=_positive(values, 'zero_rate_still_threshold_rad_s', source))


def match_topics(cal: Calibration, input_topics: Sequence[str], cal_path: str) -> list[str]:
    """Order ``input_topics`` as the calibration's sensors (matched by name, leading '/' ignored)."""
    topics = [t for t in input_topics if t]
    if not topics:
        return cal.topics()
    want = {t.lstrip('/'): i for i, t in enumerate(cal.topics())}
    out: list[str | None] = [None] * cal.n
    for t in topics:
        i = want.get(t.lstrip('/'))
        if i is None:
            raise UserError(f'parameter input_topics: topic {t} is not in calibration file {cal_path} '
                            f'(its topics: {", ".join(cal.topics())})')
        if out[i] is not None:
            raise UserError(f'parameter input_topics: topic {t} is listed twice')
        out[i] = t
    missing = [cal.topics()[i] for i, t in enumerate(out) if t is None]
    if missing:
        raise UserError(f'parameter input_topics: calibration file {cal_path} also has '
                        f'{", ".join(missing)}; list every sensor of the calibration')
    return [t for t in out if t is not None]


def _qos(kind: str, depth: int) -> QoSProfile:
    if kind == 'reliable':
        return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                          depth=depth)
    sd = qos_profile_sensor_data
    return QoSProfile(reliability=sd.reliability, history=sd.history, durability=sd.durability, depth=depth)


def _topic_token(name: str) -> str:
    tok = re.sub(r'[^A-Za-z0-9_]', '_', name)
    return tok if tok and not tok[0].isdigit() else 's_' + tok


class ZeroRate:
    """Common-mode bias from a still window (node shell, on the output stream).

    A static array cannot separate its common-mode bias c from ω: the fused rate ν contains it.
    While the platform is known to be still, the mean of ν over the last ``window_s`` (estimate
    stamps) is c (Earth rate included); it is subtracted from every output afterwards.
    """

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self.offset: np.ndarray | None = None
        self._buf: deque[tuple[int, float, float, float]] = deque()

    def reset_window(self) -> None:
        self._buf.clear()

    def add(self, stamp_ns: np.ndarray, omega: np.ndarray, _accel: np.ndarray) -> None:
        buf = self._buf
        buf.extend(zip(stamp_ns.tolist(), *omega.T.tolist(), strict=True))
        if buf:
            oldest = buf[-1][0] - round(self.window_s * 1e9)
            while buf and buf[0][0] < oldest:
                buf.popleft()

    def update(self, still_threshold: float) -> tuple[bool, str]:
        """Take c = mean ν over the window, if the window is full and looks still."""
        if len(self._buf) < 2:
            return False, 'no fused output yet'
        arr = np.array(self._buf, dtype=float)
        span = (self._buf[-1][0] - self._buf[0][0]) * 1e-9
        if span < 0.9 * self.window_s:
            return False, f'only {span:.2f} s of output, need zero_rate_window_s = {self.window_s} s'
        nu = arr[:, 1:]
        std = nu.std(axis=0)
        if np.any(std > still_threshold):
            return False, (f'platform not still: std of the fused rate {_vec(std)} rad/s exceeds '
                           f'zero_rate_still_threshold_rad_s = {still_threshold}')
        self.offset = nu.mean(axis=0)
        return True, (f'common-mode bias {_vec(self.offset)} rad/s from {len(nu)} estimates '
                      f'over {span:.2f} s (std {_vec(std)} rad/s)')


class FusionNode(Node):
    """Subscriptions → Aligner → FusionEngine → fused Imu, biases and /diagnostics."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('fusion_node', **kwargs)
        try:
            self._setup()
        except BaseException:
            # a refused start leaves no half-made node behind: its DDS participant, destroyed only
            # at interpreter exit after rclpy's shutdown, could hang the exit
            self.destroy_node()
            raise

    def _setup(self) -> None:
        self._unit_keys: list[str] = []
        for name, (default, desc) in NODE_PARAMS.items():
            self.declare_parameter(name, default, ParameterDescriptor(
                description=desc, read_only=name in READ_ONLY))
        for f in _filter_fields():
            default = f.default if f.default is not dataclasses.MISSING else None
            if default == ():              # an empty array has no ROS type: leave it unset
                default = None
            self.declare_parameter(f.name, default, ParameterDescriptor(
                description=f'filter parameter (see FusionParams.{f.name})', dynamic_typing=True))
        filter_names = {f.name for f in _filter_fields()}
        for key in self._parameter_overrides:   # e.g. common_mode_bias_stddev_deg_per_h
            base, unit = split_unit_key(key)
            if unit is not None and base in filter_names and not self.has_parameter(key):
                self.declare_parameter(key, None, ParameterDescriptor(
                    description=f'filter parameter {base} in {unit}', dynamic_typing=True))
                self._unit_keys.append(key)
        unknown = sorted(k for k in self._parameter_overrides
                         if not self.has_parameter(k) and not k.startswith('qos_overrides.'))
        if unknown:
            self.get_logger().warning(f'unknown parameters ignored: {", ".join(unknown)}')
        values = self._values()
        self.settings = node_settings(values)
        cal_path = values['calibration_file']
        if not cal_path:
            raise UserError('parameter calibration_file: not set (give the calibration YAML)')
        self.cal_path = str(Path(cal_path).expanduser())
        self.cal = load_calibration(self.cal_path)
        self.params = self._fusion_params(values)
        self.topics = match_topics(self.cal, values['input_topics'], self.cal_path)
        self.names = [s.name for s in self.cal.sensors]
        #: each input's frame_id (from its first message): the frame of its bias topic
        self.frames: list[str | None] = [None] * self.cal.n
        self.engine = FusionEngine(self.cal, self.params)
        n = self.cal.n
        self.offsets_ns = [int(v) for v in self.engine.body_stamp(np.arange(n), np.zeros(n, np.int64))]
        self.aligner = self._make_aligner(self.settings)
        self._max_pending = max(256, 64 * n)    # samples held at most while waiting for an output time
        self._now_ns = self.get_clock().now().nanoseconds
        self.zero = ZeroRate(self.settings.zero_rate_window_s)
        self.n_out = 0
        self.n_resets = 0
        self.n_nonfinite = 0
        self.proc_ns: deque[int] = deque(maxlen=4000)
        self._next_bias_ns = 0
        self._last_est: EstimateBatch | None = None
        self._prev_counts = [0] * n
        self._prev_rejected = [0] * n
        self._prev_lost = [0] * n
        self._prev_out = 0
        self._prev_diag_ns: int | None = None
        #: the executor actually spinning the node (set by the entry point), and the overrun check
        self.executor_kind = ''
        self.overrun = False
        self._overrun_ticks: deque[bool] = deque(maxlen=OVERRUN_WINDOW)
        self._prev_io = (0, 0)
        self._overrun_check = time.monotonic()
        self._busy_s = _thread_busy_s()
        self._n_msgs = 0

        qos = _qos(self.settings.qos, self.settings.qos_depth)
        # every QoS event handler is one more entity in each executor wait: keep only the warning
        # about an incompatible input publisher (rclpy's default adds two per publisher and subscription)
        no_events = PublisherEventCallbacks(use_default_callbacks=False)
        self.pub = self.create_publisher(Imu, OUTPUT_TOPIC, _qos(self.settings.qos, 100),
                                         event_callbacks=no_events)
        self.bias_pubs = [self.create_publisher(Vector3Stamped, BIAS_TOPIC + _topic_token(nm), 10,
                                                event_callbacks=no_events) for nm in self.names]
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10, event_callbacks=no_events)
        self.subs = [self.create_subscription(
            Imu, t, partial(self._on_raw, i), qos, raw=True,
            event_callbacks=SubscriptionEventCallbacks(
                incompatible_qos=partial(self._on_incompatible_qos, t), use_default_callbacks=False))
            for i, t in enumerate(self.topics)]
        self.create_service(Trigger, '~/zero_rate_update', self._srv_zero_rate)
        self.create_service(Trigger, '~/save_bias', self._srv_save_bias)
        self.create_timer(1.0, self._on_diagnostics)
        self._timeout_timer = self.create_timer(self._timeout_period(), self._on_timeout_check)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f'fusing {n} sensors ({", ".join(self.topics)}) with {self.cal_path} -> '
            f'{self.resolve_topic_name(OUTPUT_TOPIC)} [{self.settings.qos}]')

    # ------------------------------------------------------------------ parameters

    def _values(self) -> dict[str, Any]:
        names = list(NODE_PARAMS) + [f.name for f in _filter_fields()] + self._unit_keys
        return {p.name: p.value for p in self.get_parameters(names)}

    def _filter_values(self, values: dict[str, Any]) -> dict[str, Any]:
        keys = [f.name for f in _filter_fields()] + self._unit_keys
        return {k: values[k] for k in keys if values.get(k) is not None}

    def _fusion_params(self, values: dict[str, Any]) -> FusionParams:
        params = FusionParams.from_dict(self._filter_values(values), source='parameters')
        params.check_calibration(self.cal, source='parameters')
        return params

    def _make_aligner(self, s: Settings) -> Aligner:
        return Aligner(self.cal.n, self.offsets_ns, round(s.max_latency_s * 1e9),
                       round(s.sensor_timeout_s * 1e9), round(s.reset_on_backwards_s * 1e9),
                       periods_ns=[round(1e9 / c.rate_hz) for c in self.cal.sensors])

    def _timeout_period(self) -> float:
        """Period of the node-clock tick that stamps arrivals and checks timeouts (s)."""
        return min(max(self.settings.sensor_timeout_s / 8, 0.01), 0.1)

    def _on_set_parameters(self, changes: list[Parameter]) -> SetParametersResult:
        values = self._values()
        for p in changes:
            values[p.name] = p.value
        try:
            settings = node_settings(values)
            params = self._fusion_params(values)
        except UserError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if params != self.params:
            self._drain(flush=True)
            self.params = params
            self.engine = FusionEngine(self.cal, params)
            self.get_logger().info('filter parameters changed: filter restarted')
        if settings != self.settings:
            self.settings = settings
            al = self.aligner               # the timeline and the buffer stay
            al.max_latency_ns = round(settings.max_latency_s * 1e9)
            al.sensor_timeout_ns = round(settings.sensor_timeout_s * 1e9)
            al.time_jump_ns = round(settings.reset_on_backwards_s * 1e9)
            self.zero.window_s = settings.zero_rate_window_s
            self._timeout_timer.cancel()
            self.destroy_timer(self._timeout_timer)
            self._timeout_timer = self.create_timer(self._timeout_period(), self._on_timeout_check)
        return SetParametersResult(successful=True)

    def _on_incompatible_qos(self, topic: str, _event: Any) -> None:
        self.get_logger().warning(
            f'{topic}: a publisher offers QoS incompatible with qos={self.settings.qos} '
            f'(e.g. best effort against reliable): none of its messages will arrive')

    # ------------------------------------------------------------------ data path

    def _on_raw(self, i: int, raw: bytes) -> None:
        self._n_msgs += 1
        if not self._n_msgs & 63:
            self._check_overrun()
        try:
            stamp, frame, gyro, accel = decode_imu_one(raw)
        except ValueError:
            self.aligner.stats[i].received += 1
            self.aligner.stats[i].invalid += 1
            return
        # arrival time on the node clock, as of the last timeout tick (saves a clock read per message)
        if self.frames[i] is None:
            self.frames[i] = frame or self.names[i]
        r = self.aligner.push(i, stamp, gyro, accel, self._now_ns)
        if r is ACCEPTED:
            self._drain()
        elif r is JUMP:
            self._on_jump(i, stamp, gyro, accel, self._now_ns)

    def _on_jump(self, i: int, stamp: int, gyro: np.ndarray, accel: np.ndarray, now: int) -> None:
        self._drain(flush=True)
        self.engine.reset()
        self.aligner.reset()
        self.zero.reset_window()
        self._next_bias_ns = 0
        self.n_resets += 1
        self.get_logger().warning(
            f'{self.topics[i]}: time jumped backwards ({self.aligner.events[-1][2]}): filter reset')
        self.aligner.events.clear()
        if self.aligner.push(i, stamp, gyro, accel, now) is ACCEPTED:
            self._drain()

    def _on_timeout_check(self) -> None:
        self._now_ns = self.get_clock().now().nanoseconds
        self.aligner.check_timeouts(self._now_ns)
        self._log_events()
        self._drain()

    def _drain(self, flush: bool = False) -> None:
        if flush:
            b = self.aligner.flush()
        elif self.params.output_mode == 'reference':
            # hold until the next reference sample can be emitted: earlier releases only cost
            # engine calls (asynchronous sensors would otherwise need one call per sample)
            t = self.aligner.first_pending(self.params.reference_sensor)
            b = self.aligner.release(-1 if t is None else t, self._max_pending)
        else:
            b = self.aligner.release()
        if b is None:
            return
        t0 = time.perf_counter_ns()
        try:
            est = self.engine.process(b.sensor, b.stamp_ns, b.gyro, b.accel, watermark_ns=b.watermark_ns)
        except ValueError as exc:        # never expected (the aligner sorts); do not die for it
            self.get_logger().error(f'filter refused a batch ({exc}): filter reset')
            self.engine.reset()
            self.aligner.reset()
            self.n_resets += 1
            return
        if len(est):
            self._publish(est)
        self.proc_ns.append(time.perf_counter_ns() - t0)

    def _publish(self, est: EstimateBatch) -> None:
        frame = self.settings.frame_id
        c = self.zero.offset
        omega = est.omega - c if c is not None else est.omega
        ok = np.isfinite(omega).all(axis=1) & np.isfinite(est.accel).all(axis=1)
        ok &= np.isfinite(est.omega_cov).all(axis=(1, 2)) & np.isfinite(est.accel_cov).all(axis=(1, 2))
        publish = self.pub.publish
        for k in range(len(est)):
            if not ok[k]:
                self.n_nonfinite += 1
                continue
            try:
                raw = encode_imu_one(int(est.stamp_ns[k]), frame, omega[k], est.accel[k],
                                     est.omega_cov[k], est.accel_cov[k])
            except ValueError:           # a stamp outside builtin_interfaces/Time
                ok[k] = False
                self.n_nonfinite += 1
                continue
            publish(raw)
        self.n_out += int(ok.sum())
        self.zero.add(est.stamp_ns[ok], est.omega[ok], est.accel[ok])
        self._last_est = est
        self._publish_biases(est)

    def _publish_biases(self, est: EstimateBatch) -> None:
        rate = self.settings.bias_publish_rate_hz
        stamps = est.stamp_ns
        if rate > 0:
            if stamps[-1] < self._next_bias_ns:
                return
            ks = [len(est) - 1]
            self._next_bias_ns = int(stamps[-1]) + round(1e9 / rate)
        else:
            ks = range(len(est))
        for k in ks:
            msg = Vector3Stamped()
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamps[k]), 1_000_000_000)
            for i, pub in enumerate(self.bias_pubs):
                b = est.biases[k, i]
                if not np.isfinite(b).all():
                    continue
                msg.header.frame_id = self.frames[i] or self.names[i]
                msg.vector.x, msg.vector.y, msg.vector.z = (float(b[0]), float(b[1]), float(b[2]))
                pub.publish(msg)

    def _log_events(self) -> None:
        log = self.get_logger()
        for kind, i, text in self.aligner.events:
            if kind == 'excluded':
                log.warning(f'{self.topics[i]}: stale, excluded ({text})')
            elif kind == 'returned':
                log.info(f'{self.topics[i]}: {text}, taken back')
        self.aligner.events.clear()

    # ------------------------------------------------------------------ diagnostics

    def _on_diagnostics(self) -> None:
        try:
            self._publish_diagnostics()
        except Exception as exc:  # noqa: BLE001 - a report must never stop the fusion
            self.get_logger().error(f'diagnostics failed: {exc!r}')
        if self.settings.zero_rate_auto:
            self._zero_rate(auto=True)

    def _check_overrun(self) -> None:
        """Input overrun: in OVERRUN_TICKS of the last OVERRUN_WINDOW seconds the executor thread
        hardly idled (running or waiting for a CPU ≥ OVERRUN_BUSY of the time) and more than
        OVERRUN_SHARE of the expected messages were lost (stamp gaps). Losses alone may be the
        link's or a stall's; a thread with time to spare sleeps in the executor's wait.
        Checked from the data path (every 64 messages, at most once per second of wall time): an
        overrun EventsExecutor starves its timers."""
        now = time.monotonic()
        if now - self._overrun_check < 1.0:
            return
        busy_s = _thread_busy_s()
        busy = (busy_s - self._busy_s) / (now - self._overrun_check)
        self._overrun_check, self._busy_s = now, busy_s
        lost = sum(st.lost for st in self.aligner.stats)
        got = sum(st.accepted for st in self.aligner.stats)
        d_lost, d_got = lost - self._prev_io[0], got - self._prev_io[1]
        self._prev_io = (lost, got)
        heavy = busy >= OVERRUN_BUSY and d_lost > OVERRUN_SHARE * (d_lost + d_got) and d_lost > 0
        self._overrun_ticks.append(heavy)
        if sum(self._overrun_ticks) >= OVERRUN_TICKS:
            self.overrun = True

    def _publish_diagnostics(self) -> None:
        now = self.get_clock().now().nanoseconds
        self._log_events()
        # (0 after a sim-time reset: no rate for that period)
        dt = (now - self._prev_diag_ns) * 1e-9 if self._prev_diag_ns is not None else 0.0
        dt = max(dt, 0.0)
        self._prev_diag_ns = now
        health = self.engine.health_record()
        statuses: list[Status] = []
        name = self.get_fully_qualified_name()
        for i, st in enumerate(self.aligner.stats):
            s = Status(name=f'{name}: {self.names[i]}', hardware_id=self.topics[i])
            rate = (st.accepted - self._prev_counts[i]) / dt if dt > 0 else 0.0
            self._prev_counts[i] = st.accepted
            h = health.sensors[i]
            if not st.active:
                silent = (now - st.last_arrival_ns) * 1e-9
                s.level, s.message = DiagnosticStatus.STALE, f'stale: excluded, no message for {silent:.2f} s'
            elif not st.seen:
                s.level, s.message = DiagnosticStatus.WARN, 'no message yet'
            elif h.excluded:
                why = h.fault_reason or 'inconsistent with the others'
                s.level, s.message = DiagnosticStatus.ERROR, f'excluded by the filter: {why}'
            elif h.suspect:
                s.level = DiagnosticStatus.WARN
                s.message = f'suspect: {h.fault_reason or "inconsistent with the others"}'
            elif st.rejected > self._prev_rejected[i]:
                s.level = DiagnosticStatus.WARN
                s.message = (f'rejected samples in the last {dt:.1f} s: '
                             f'{st.rejected - self._prev_rejected[i]} (in all {st.late} late, '
                             f'{st.duplicate} duplicate, {st.invalid} invalid)')
            elif st.lost > self._prev_lost[i]:
                s.level = DiagnosticStatus.WARN
                s.message = (f'lost before the node in the last {dt:.1f} s: {st.lost - self._prev_lost[i]} '
                             f'messages (gaps in the stamps; {st.lost} in all)')
            else:
                s.level, s.message = DiagnosticStatus.OK, 'OK'
            self._prev_rejected[i] = st.rejected
            self._prev_lost[i] = st.lost
            kv = {'topic': self.topics[i], 'rate_hz': f'{rate:.2f}',
                  'last_stamp': f'{st.last_stamp_ns * 1e-9:.9f}', 'received': st.received,
                  'accepted': st.accepted, 'late': st.late, 'duplicate': st.duplicate,
                  'invalid': st.invalid, 'lost': st.lost, 'time_jumps': st.jumps, 'exclusions': st.exclusions,
                  'active': st.active}
            kv.update({f'filter_{k}': v for k, v in h.as_dict().items() if k not in ('name', 'topic')})
            s.values = _kv(kv)
            statuses.append(s)
        f = Status(name=f'{name}: filter', hardware_id=self.settings.frame_id)
        out_rate = (self.n_out - self._prev_out) / dt if dt > 0 else 0.0
        self._prev_out = self.n_out
        active = sum(st.active for st in self.aligner.stats)
        proc = np.array(self.proc_ns) if self.proc_ns else np.zeros(1)
        fkv = {'outputs': self.n_out, 'output_rate_hz': f'{out_rate:.2f}', 'active_sensors': active,
               'pending_samples': self.aligner.pending(), 'resets': self.n_resets,
               'lost_messages': sum(st.lost for st in self.aligner.stats),
               'unpublishable_dropped': self.n_nonfinite,
               'processing_p99_ms': f'{np.percentile(proc, 99) * 1e-6:.3f}', 'executor': self.executor_kind,
               'common_mode_bias': _vec(self.zero.offset)}
        fkv.update(health.filter.as_dict())
        if active == 0:
            f.level, f.message = DiagnosticStatus.STALE, 'no active sensor'
        elif active < 2:
            f.level, f.message = DiagnosticStatus.WARN, f'only {active} active sensor'
        elif health.filter.excluded_sensors:
            f.level = DiagnosticStatus.WARN
            f.message = f'fault: {", ".join(health.filter.excluded_sensors)} excluded by the filter'
        elif health.filter.unisolated_fault:
            f.level, f.message = DiagnosticStatus.WARN, 'a fault is detected but cannot be isolated'
        elif self.n_nonfinite:
            f.level, f.message = DiagnosticStatus.WARN, f'{self.n_nonfinite} unpublishable estimates dropped'
        else:
            f.level, f.message = DiagnosticStatus.OK, f'OK: {active}/{self.cal.n} sensors'
        f.values = _kv(fkv)
        statuses.append(f)
        self.diag_pub.publish(encode_diagnostic_array(self.get_clock().now().nanoseconds, statuses))

    # ------------------------------------------------------------------ services

    def _zero_rate(self, auto: bool = False) -> tuple[bool, str]:
        ok, text = self.zero.update(self.settings.zero_rate_still_threshold_rad_s)
        if ok or not auto:
            (self.get_logger().info if ok else self.get_logger().warning)(f'zero-rate update: {text}')
        return ok, text

    def _srv_zero_rate(self, _req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        resp.success, resp.message = self._zero_rate()
        return resp

    def _srv_save_bias(self, _req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        est = self._last_est
        if est is None:
            resp.success, resp.message = False, 'no estimate yet: nothing to save'
            return resp
        cal = calibration_with_bias(self.cal, est.biases[-1], self.engine.model.rot, self.zero.offset)
        try:
            save_calibration(cal, self.cal_path)
        except (UserError, OSError) as exc:
            resp.success, resp.message = False, f'{self.cal_path}: not written ({exc})'
            return resp
        note = ('' if self.zero.offset is not None
                else ' (differential part only: no zero-rate update yet, the common mode stays)')
        resp.success, resp.message = True, f'gyro biases written to {self.cal_path}{note}'
        self.get_logger().info(resp.message)
        return resp


def _thread_busy_s() -> float:
    """Seconds the calling thread has been running or runnable (waiting for a CPU): Linux
    schedstat; elsewhere its CPU time."""
    try:
        with open('/proc/thread-self/schedstat') as f:
            run_ns, wait_ns, _ = f.read().split()
        return (int(run_ns) + int(wait_ns)) * 1e-9
    except (OSError, ValueError):
        return time.thread_time()


def calibration_with_bias(cal: Calibration, biases: np.ndarray, rot: np.ndarray,
                          common_mode: np.ndarray | None) -> Calibration:
    """A copy of ``cal`` whose gyro.bias are the filter's estimates (sensor frames).

    ``biases[i]`` (the engine's: calibrated turn-on bias + estimated deviation from the common
    mode) plus, when known from a zero-rate update, the common-mode bias c seen in sensor i's
    frame, R_iᵀ·c (``rot[i]`` = R_i, sensor -> body).
    """
    out = copy.deepcopy(cal)
    for i, s in enumerate(out.sensors):
        b = np.asarray(biases[i], dtype=float).copy()
        if common_mode is not None:
            b += rot[i].T @ common_mode
        s.gyro.bias = b
    out.notes = [*out.notes, 'gyro.bias: written by fusion_node ~/save_bias'
                 + (' (with the zero-rate common mode)' if common_mode is not None else '')]
    return out

def _vec(v: np.ndarray | None) -> str:
    return 'none' if v is None else '[' + ', '.join(f'{x:.6g}' for x in np.ravel(v)) + ']'


def _kv(d: dict) -> list[tuple[str, str]]:
    out = []
    for k, v in d.items():
        if isinstance(v, float | np.floating):
            v = f'{float(v):.6g}'
        elif isinstance(v, np.ndarray | list | tuple):
            try:
                v = _vec(np.asarray(v, dtype=float))
            except (TypeError, ValueError):          # e.g. a list of messages or names
                v = '; '.join(str(x) for x in v)
        out.append((str(k), str(v)))
    return out


def _spin(args: Sequence[str] | None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        node = FusionNode()
        kind = node.settings.executor
        if kind == 'auto':
            kind = 'single_threaded' if node.get_parameter('use_sim_time').value else 'events'
        node.get_logger().info(f'executor: {kind}')
        node.executor_kind = kind
        if kind == 'events':
            from rclpy.experimental import EventsExecutor
            executor = EventsExecutor()
            executor.add_node(node)
            fallback = node.settings.executor == 'auto'
            # (this EventsExecutor's spin() never runs timers here; spin_once does)
            while rclpy.ok():
                executor.spin_once(timeout_sec=0.1)
                if node.overrun and fallback:
                    # it queues one event per arriving message, without bound (ros2/rclcpp#2771,
                    # #3213): an input it cannot keep up with grows the process's memory forever
                    node.get_logger().warning(
                        f'input overrun: the node hardly idled and lost more than {OVERRUN_SHARE:.0%} '
                        f'of the messages in {OVERRUN_TICKS} of {OVERRUN_WINDOW} s; the EventsExecutor '
                        'queues an event per message without bound, switching to the '
                        'SingleThreadedExecutor (memory stays flat, losses are counted on /diagnostics)')
                    executor.remove_node(node)
                    executor.shutdown()
                    kind = node.executor_kind = 'single_threaded (input overrun)'
                    break
        if kind != 'events':
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


USAGE = f"""usage: {PROG} [-h] [--ros-args --params-file PARAMS.yaml -p calibration_file:=CAL.yaml ...]

The live virtual gyro: fuses the array's sensor_msgs/Imu topics into one fused Imu.
""" + (__doc__ or '').split('\n', 2)[2] + """
Example:
  ros2 run virtual_gyro fusion_node --ros-args --params-file config/virtual_gyro.yaml \\
      -p calibration_file:=cal.yaml
"""


def main(args: Sequence[str] | None = None) -> int:
    """Entry point (``ros2 run virtual_gyro fusion_node --ros-args --params-file ...``)."""
    argv = list(sys.argv if args is None else args)
    own = argv[1:argv.index('--ros-args')] if '--ros-args' in argv else argv[1:]
    if '-h' in own or '--help' in own:
        return run(lambda _: print(USAGE), PROG)
    return run(_spin, PROG, argv)


if __name__ == '__main__':
    sys.exit(main())
