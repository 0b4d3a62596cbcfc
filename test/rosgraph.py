"""Test helpers for a real ROS graph: the installed node as a subprocess, a player, a recorder.

Each helper lives in the test's own ROS_DOMAIN_ID (the ``ros_domain`` fixture of conftest.py) so
tests cannot hear each other, nor other runs on the machine.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
import yaml
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from virtual_gyro.core.series import ImuSeries
from virtual_gyro.io.imu_cdr import encode_imu_batch


def reliable(depth: int = 1000) -> QoSProfile:
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=depth)


def write_params(path: Path, params: dict[str, Any]) -> Path:
    """A ROS 2 params file (``--params-file``) that applies ``params`` to any node name."""
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': params}}, sort_keys=False))
    return path


class NodeProcess:
    """The installed executable as a separate process, the way ``ros2 run`` starts it."""

    def __init__(self, exe: str, params_file: Path | None = None, ros_args: Sequence[str] = (),
                 domain: int | None = None, name: str = 'fusion_node') -> None:
        cmd = [exe]
        if params_file is not None or ros_args:
            cmd += ['--ros-args']
            if params_file is not None:
                cmd += ['--params-file', str(params_file)]
            cmd += list(ros_args)
        env = dict(os.environ)
        if domain is not None:
            env['ROS_DOMAIN_ID'] = str(domain)
        env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        env['PYTHONUNBUFFERED'] = '1'
        self.name = name
        self.proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.stdout = ''
        self.stderr = ''

    def wait(self, timeout: float = 20.0) -> int:
        """Wait for it to exit by itself; returns the exit code."""
        try:
            self.stdout, self.stderr = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise
        return self.proc.returncode

    def interrupt(self, timeout: float = 10.0) -> int:
        """Ctrl-C (SIGINT) and wait; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        return self.wait(timeout)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.stdout, self.stderr = self.proc.communicate()

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def __enter__(self) -> NodeProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.kill()


class Graph:
    """An rclpy context and node on ``domain``, spun in a background thread."""

    def __init__(self, domain: int, name: str = 'vg_test') -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self.executor.spin_once(timeout_sec=0.02)
            except Exception:  # noqa: BLE001 - context shut down under us at close()
                if self._stop.is_set():
                    return
                raise

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> Graph:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def call(self, future: Any, timeout: float = 10.0) -> Any:
        """Wait for a future completed by the spin thread."""
        end = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > end:
                raise TimeoutError('no answer from the service')
            time.sleep(0.01)
        return future.result()

    def service(self, srv_type: Any, name: str, timeout: float = 10.0) -> Any:
        """Call a service with an empty request and return the response."""
        client = self.node.create_client(srv_type, name)
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f'service {name} did not appear')
        return self.call(client.call_async(srv_type.Request()), timeout)


class Recorder:
    """Subscribes to topics and keeps (arrival monotonic ns, message) per topic."""

    def __init__(self, graph: Graph, topics: dict[str, Any], qos: QoSProfile | None = None,
                 raw: bool = False) -> None:
        self.graph = graph
        self.msgs: dict[str, list[tuple[int, Any]]] = {t: [] for t in topics}
        self.subs = [graph.node.create_subscription(
            typ, t, (lambda m, t=t: self.msgs[t].append((time.monotonic_ns(), m))),
            qos or reliable(), raw=raw) for t, typ in topics.items()]

    def wait_for(self, topic: str, count: int = 1, timeout: float = 10.0,
                 pred: Callable[[Any], bool] | None = None) -> list[Any]:
        """Block until ``count`` messages (satisfying ``pred``) arrived on ``topic``; return them."""
        end = time.monotonic() + timeout
        while True:
            got = [m for _, m in self.msgs[topic] if pred is None or pred(m)]
            if len(got) >= count:
                return got
            if time.monotonic() > end:
                raise TimeoutError(f'{topic}: {len(got)} of {count} messages after {timeout} s')
            time.sleep(0.02)

    def wait_quiet(self, topic: str, quiet_s: float = 0.5, timeout: float = 20.0) -> None:
        """Block until nothing new arrived on ``topic`` for ``quiet_s``."""
        end = time.monotonic() + timeout
        n = -1
        last_change = time.monotonic()
        while time.monotonic() < end:
            k = len(self.msgs[topic])
            if k != n:
                n, last_change = k, time.monotonic()
            elif time.monotonic() - last_change > quiet_s:
                return
            time.sleep(0.02)


class Player:
    """Publishes Imu series on their topics (raw CDR), in stamp order, paced like the recording."""

    def __init__(self, graph: Graph, series: Iterable[ImuSeries], qos: QoSProfile | None = None) -> None:
        from sensor_msgs.msg import Imu
        self.graph = graph
        self.series = list(series)
        self.pubs = [graph.node.create_publisher(Imu, s.topic, qos or reliable(5000)) for s in self.series]

    def wait_matched(self, timeout: float = 15.0, count: int = 1, settle: float = 0.5) -> None:
        """Wait until every publisher has ``count`` subscribers (DDS discovery), then ``settle`` s.

        The writer sees the reader first; a volatile reader that has not yet matched the writer
        on its side misses what is published meanwhile, so give discovery a moment to finish.
        """
        end = time.monotonic() + timeout
        while any(p.get_subscription_count() < count for p in self.pubs):
            if time.monotonic() > end:
                missing = [s.topic for s, p in zip(self.series, self.pubs, strict=True)
                           if p.get_subscription_count() < count]
                raise TimeoutError(f'no subscriber on {missing} after {timeout} s')
            time.sleep(0.02)
        time.sleep(settle)

    def schedule(self) -> tuple[np.ndarray, np.ndarray, list[bytes]]:
        """(stamp_ns, sensor, payload) of every message, in (stamp, sensor) order."""
        stamps = np.concatenate([s.stamp_ns for s in self.series])
        sensor = np.concatenate([np.full(len(s), i) for i, s in enumerate(self.series)])
        payloads = [p for s in self.series for p in encode_imu_batch(s)]
        order = np.lexsort((sensor, stamps))
        return stamps[order], sensor[order], [payloads[j] for j in order.tolist()]

    def play_in_order(self, order: Sequence[tuple[int, int]], spacing_s: float,
                      on_publish: Callable[[int, int, int], None] | None = None) -> int:
        """Publish message k of series i for each (i, k) of ``order``, ``spacing_s`` apart (wall
        time), so that they arrive in that order; returns the count."""
        payloads = [encode_imu_batch(s) for s in self.series]
        t0 = time.monotonic()
        for n, (i, k) in enumerate(order):
            delay = t0 + n * spacing_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self.pubs[i].publish(payloads[i][k])
            if on_publish is not None:
                on_publish(i, int(self.series[i].stamp_ns[k]), time.monotonic_ns())
        return len(order)

    def play(self, speed: float = 1.0, skip: Callable[[int, int], bool] | None = None,
             on_publish: Callable[[int, int, int], None] | None = None) -> int:
        """Publish everything; ``speed`` × real time (0: as fast as possible). Returns the count.

        ``skip(sensor, stamp_ns)`` True leaves a message out (a silent sensor);
        ``on_publish(sensor, stamp_ns, monotonic_ns)`` is called after each publish.
        """
        stamps, sensor, payloads = self.schedule()
        t0 = time.monotonic()
        s0 = int(stamps[0]) if len(stamps) else 0
        n = 0
        for st, i, raw in zip(stamps.tolist(), sensor.tolist(), payloads, strict=True):
            if skip is not None and skip(i, st):
                continue
            if speed > 0:
                delay = t0 + (st - s0) * 1e-9 / speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            self.pubs[i].publish(raw)
            n += 1
            if on_publish is not None:
                on_publish(i, st, time.monotonic_ns())
        return n
