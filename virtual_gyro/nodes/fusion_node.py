"""fusion_node: the live virtual gyro. A thin rclpy shell over core.live_pipeline (the reorder buffer,
the engine and the publish-ahead step, shared with ``fuse_bag --order receive``).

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

# Here: the parameters, the wiring (publishers, subscriptions, services, timers) and the callbacks.
# Elsewhere: parameter records and validation (nodes/settings.py), the /diagnostics statuses
# (nodes/diagnostics.py, pure), the executor and its overrun watch (nodes/executor.py), the three
# ways of publishing (nodes/publish.py), the zero-rate update (core/zero_rate.py).

# ruff: noqa: E402  (the BLAS thread count must be set before numpy is imported)
from __future__ import annotations

import os

# The filter's matrices are small (3N x 3N): BLAS threads never help them, and on a loaded
# machine OpenBLAS's spinning threads made each filter update ~10x slower (measured: 13 ms vs
# 0.8 ms per 16-sensor epoch). An explicit OPENBLAS_NUM_THREADS from the user is kept.
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
import re
import sys
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from virtual_gyro.cli import run
from virtual_gyro.core.calibration import load_calibration, save_calibration
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.live_pipeline import LivePipeline
from virtual_gyro.core.units import split_unit_key
from virtual_gyro.core.zero_rate import ZeroRate, ZeroRateResult, calibration_with_bias
from virtual_gyro.errors import UserError
from virtual_gyro.io.imu_cdr import decode_imu_one
from virtual_gyro.nodes.diagnostics import Counters, NodeState, build_statuses
from virtual_gyro.nodes.executor import ExecutorWatch, spin, thread_busy_s
from virtual_gyro.nodes.publish import bias_rows, publish_biases, publish_diagnostics, publish_imu
from virtual_gyro.nodes.settings import NODE_PARAMS, Settings, filter_params, match_topics, node_settings

PROG = 'fusion_node'
OUTPUT_TOPIC = 'virtual_gyro/imu'
BIAS_TOPIC = 'virtual_gyro/bias/'


def _qos(kind: str, depth: int) -> QoSProfile:
    if kind == 'reliable':
        return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                          depth=depth)
    sd = qos_profile_sensor_data
    return QoSProfile(reliability=sd.reliability, history=sd.history, durability=sd.durability, depth=depth)


def _topic_token(name: str) -> str:
    tok = re.sub(r'[^A-Za-z0-9_]', '_', name)
    return tok if tok and not tok[0].isdigit() else 's_' + tok


class FusionNode(Node):
    """Subscriptions → LivePipeline (aligner, engine, publish ahead) → fused Imu, biases and /diagnostics."""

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
        values = self._declare_parameters()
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
        n = self.cal.n
        # the committed pass in a thread of its own, run between the messages (core/live_commit.py)
        self.pipe = LivePipeline(FusionEngine(self.cal, self.params), self.settings.live(), self._on_reset,
                                 threaded=True)
        self._now_ns = self.get_clock().now().nanoseconds
        self.zero = ZeroRate(self.settings.zero_rate_window_s)
        self._init_counters(n)
        self._wire()
        self.get_logger().info(
            f'fusing {n} sensors ({", ".join(self.topics)}) with {self.cal_path} -> '
            f'{self.resolve_topic_name(OUTPUT_TOPIC)} [{self.settings.qos}]')

    def destroy_node(self) -> None:
        pipe = getattr(self, 'pipe', None)
        if pipe is not None:
            pipe.close()
        super().destroy_node()

    def _init_counters(self, n: int) -> None:
        """The output counters, the last estimate, the previous report's counters, the executor watch."""
        self.n_out = 0
        self.n_nonfinite = 0
        self._next_bias_ns = 0
        self._last_est: EstimateBatch | None = None
        self._diag_counters = Counters.start(n)
        #: the executor actually spinning the node (set by executor.spin), and the overrun check
        self.executor_watch = ExecutorWatch(time.monotonic(), thread_busy_s(self.pipe.thread_ids()))
        self._n_msgs = 0

    def _wire(self) -> None:
        """Publishers, subscriptions, services, timers and the parameter callback."""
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
        self._timeout_timer = self.create_timer(self.settings.timeout_period_s(), self._on_timeout_check)
        self.add_on_set_parameters_callback(self._on_set_parameters)

    # ------------------------------------------------------------------ parameters

    def _declare_parameters(self) -> dict[str, Any]:
        """Declare the node's and the filter's parameters (and a filter parameter given with a unit
        suffix, e.g. common_mode_bias_stddev_deg_per_h); warn of unknown ones; their values."""
        self._unit_keys: list[str] = []
        for name, p in NODE_PARAMS.items():
            self.declare_parameter(name, p.default, ParameterDescriptor(
                description=p.description, read_only=p.read_only))
        filt = filter_params()
        for name, p in filt.items():
            self.declare_parameter(name, p.default, ParameterDescriptor(
                description=p.description, dynamic_typing=True))
        self._filter_names = list(filt)
        for key in self._parameter_overrides:
            base, unit = split_unit_key(key)
            if unit is not None and base in self._filter_names and not self.has_parameter(key):
                self.declare_parameter(key, None, ParameterDescriptor(
                    description=f'filter parameter {base} in {unit}', dynamic_typing=True))
                self._unit_keys.append(key)
        unknown = sorted(k for k in self._parameter_overrides
                         if not self.has_parameter(k) and not k.startswith('qos_overrides.'))
        if unknown:
            self.get_logger().warning(f'unknown parameters ignored: {", ".join(unknown)}')
        return self._values()

    def _values(self) -> dict[str, Any]:
        names = list(NODE_PARAMS) + self._filter_names + self._unit_keys
        return {p.name: p.value for p in self.get_parameters(names)}

    def _filter_values(self, values: dict[str, Any]) -> dict[str, Any]:
        keys = self._filter_names + self._unit_keys
        return {k: values[k] for k in keys if values.get(k) is not None}

    def _fusion_params(self, values: dict[str, Any]) -> FusionParams:
        params = FusionParams.from_dict(self._filter_values(values), source='parameters')
        params.check_calibration(self.cal, source='parameters')
        return params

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
            self.params = params
            self._publish(self.pipe.replace_engine(FusionEngine(self.cal, params)))
            self.get_logger().info('filter parameters changed: filter restarted')
        if settings != self.settings:
            self._apply_settings(settings)
        return SetParametersResult(successful=True)

    def _apply_settings(self, settings: Settings) -> None:
        """Take changed node settings at run time: the pipeline's limits (its timeline and buffer
        stay), the zero-rate window, the timeout tick."""
        self.settings = settings
        self.pipe.apply(settings.live())
        self.pipe.aligner.time_jump_ns = round(settings.reset_on_backwards_s * 1e9)
        self.zero.window_s = settings.zero_rate_window_s
        self._timeout_timer.cancel()
        self.destroy_timer(self._timeout_timer)
        self._timeout_timer = self.create_timer(settings.timeout_period_s(), self._on_timeout_check)

    def _on_incompatible_qos(self, topic: str, _event: Any) -> None:
        self.get_logger().warning(
            f'{topic}: a publisher offers QoS incompatible with qos={self.settings.qos} '
            f'(e.g. best effort against reliable): none of its messages will arrive')

    # ------------------------------------------------------------------ data path

    @property
    def engine(self) -> FusionEngine:
        return self.pipe.engine

    def _on_raw(self, i: int, raw: bytes) -> None:
        self._n_msgs += 1
        if not self._n_msgs & 63:
            self._check_overrun()
        first = self.frames[i] is None
        try:
            stamp, frame, gyro, accel = decode_imu_one(raw, first)
        except ValueError:
            st = self.pipe.aligner.stats[i]
            st.received += 1
            st.invalid += 1
            return
        if first:
            self.frames[i] = frame or self.names[i]
        # arrival time on the node clock, as of the last timeout tick (saves a clock read per message)
        pipe = self.pipe
        est = pipe.push(i, stamp, gyro, accel, self._now_ns)
        if est is not None:
            self._publish(est)
        if (est := pipe.settle()) is not None:      # the committed pass, once the outputs are out
            self._publish(est)
        pipe.lend()                          # its thread's turn, for a share of the output period

    def _check_overrun(self) -> None:
        """One tick of the input-overrun watch (nodes/executor.py), at most once per second of wall
        time: from the data path, as an overrun EventsExecutor starves its timers."""
        now = time.monotonic()
        watch = self.executor_watch
        if watch.due(now):
            stats = self.pipe.aligner.stats
            watch.tick(now, thread_busy_s(self.pipe.thread_ids()), sum(st.lost for st in stats),
                       sum(st.accepted for st in stats))

    def _on_reset(self, sensor: int | None, text: str) -> None:
        """The pipeline reset the filter (core/live_pipeline.py): a backwards time jump of the
        stamps of ``sensor``, or a batch the engine refused."""
        self.zero.reset_window()
        self._next_bias_ns = 0
        log = self.get_logger()
        if sensor is None:
            log.error(f'{text}: filter reset')
        else:
            log.warning(f'{self.topics[sensor]}: time jumped backwards ({text}): filter reset')

    def _on_timeout_check(self) -> None:
        self._now_ns = self.get_clock().now().nanoseconds
        est = self.pipe.tick(self._now_ns)
        self._log_events()
        self._publish(est)
        self.pipe.lend(tick=True)

    def _publish(self, est: EstimateBatch | None) -> None:
        if est is None or not len(est):
            return
        ok = publish_imu(self.pub.publish, est, self.settings.frame_id, self.zero.offset)
        n_ok = int(ok.sum())
        self.n_nonfinite += len(est) - n_ok
        self.n_out += n_ok
        self.zero.add(est.stamp_ns[ok], est.omega[ok], est.accel[ok])
        self._last_est = est
        rows, self._next_bias_ns = bias_rows(est.stamp_ns, self.settings.bias_publish_rate_hz,
                                             self._next_bias_ns)
        if rows:
            frames = [f or nm for f, nm in zip(self.frames, self.names, strict=True)]
            publish_biases(self.bias_pubs, est, rows, frames)

    def _log_events(self) -> None:
        log = self.get_logger()
        events = self.pipe.aligner.events
        for kind, i, text in events:
            if kind == 'excluded':
                log.warning(f'{self.topics[i]}: stale, excluded ({text})')
            elif kind == 'returned':
                log.info(f'{self.topics[i]}: {text}, taken back')
        events.clear()

    # ------------------------------------------------------------------ diagnostics

    def _on_diagnostics(self) -> None:
        try:
            self._publish_diagnostics()
        except Exception as exc:  # noqa: BLE001 - a report must never stop the fusion
            self.get_logger().error(f'diagnostics failed: {exc!r}')
        if self.settings.zero_rate_auto:
            self._zero_rate(auto=True)

    def _publish_diagnostics(self) -> None:
        now = self.get_clock().now().nanoseconds
        self._log_events()
        health = self.engine.health_record()
        state = NodeState(
            node_name=self.get_fully_qualified_name(), names=self.names, topics=self.topics,
            frame_id=self.settings.frame_id, outputs=self.n_out, pending=self.pipe.aligner.pending(),
            resets=self.pipe.resets, unpublishable=self.n_nonfinite, processing_ns=self.pipe.work_ns,
            executor=self.executor_watch.kind, common_mode_bias=self.zero.offset)
        report = build_statuses(state, self.pipe.aligner.stats, health, now, self._diag_counters)
        self._diag_counters = report.counters
        publish_diagnostics(self.diag_pub, self.get_clock().now().nanoseconds, report.statuses)

    # ------------------------------------------------------------------ services

    def _zero_rate(self, auto: bool = False) -> ZeroRateResult:
        res = self.zero.update(self.settings.zero_rate_still_threshold_rad_s)
        if res.ok or not auto:
            log = self.get_logger()
            (log.info if res.ok else log.warning)(f'zero-rate update: {res.message}')
        return res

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


def _spin(args: Sequence[str] | None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        node = FusionNode()
        spin(node, node.settings.executor, node.executor_watch)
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
