"""Recorder node: every message of the given topics, raw, into rosbag2-style ``.mcap`` files.

The node only wires subscriptions to :class:`inv_bag.mcap_bag.BagWriter` (or
:class:`~inv_bag.split_bag.SplitBagWriter` when ``max_bag_size`` / ``max_bag_duration``
split the recording): raw subscriptions (CDR bytes, no deserialisation), queued per
message and written in batches, ``log_time`` = node clock at the callback,
``publish_time`` = the DDS source timestamp. It runs on whatever executor its
owner adds it to (the demo's single-threaded one); the owner calls :meth:`Recorder.close`
(or ``destroy_node``). As a process (``recorder_node`` / ``python -m
inv_bag.recorder_node``) it finishes the file on SIGINT/SIGTERM after taking every
message already delivered to its subscriptions. The parameters below are data in
:mod:`inv_bag.recorder_config`, parsed and checked there (ROS-free).

Parameters (read-only, set at start)
------------------------------------
output : str
    Bag path; ``''`` = ``bags/run_<UTC time>.mcap`` under the working directory.
topics : string array
    ``'/topic:pkg/msg/Type'``, or ``'/topic'`` to take the type from the ROS graph once
    a publisher appears.
qos_depth : int
    Subscription history depth (KEEP_LAST), >= 1 (default 1000: depth 10 drops bursts).
reliability : str
    ``reliable`` or ``best_effort`` (subscription).
chunk_size : int
    Uncompressed bytes per MCAP chunk, 4 KiB .. 64 MiB.
compression : str
    ``zstd``, ``lz4`` or ``none``.
flush_period : float
    s between forced chunk flushes (bounds what a SIGKILL loses), 0 = never.
discovery_period : float
    s between graph look-ups for topics given without a type, > 0.
max_bag_size : int
    Split: bytes per file (rosbag2's ``max_bag_size``), 0 = no limit, else >= chunk_size.
    With a split the output (without ``.mcap``) is a directory of ``<name>_<n>.mcap``.
max_bag_duration : float
    Split: seconds of log_time per file (rosbag2's ``max_bag_duration``), 0 = no limit.
status_period : float
    s between log lines saying where and how much has been written (0 = none).
batch : int
    Messages queued before one batched write (1 = each at once); flushes, ``counts()``
    and ``close()`` write the queue too.
source_timestamps : bool
    True: callbacks take the message info and ``publish_time`` is the DDS source
    timestamp. False (needed on rclpy jazzy's ``EventsExecutor``, whose
    subscription callbacks with message info fail: "SystemError: null argument
    to internal routine"): ``publish_time`` is the message's own
    ``header.stamp`` (the publisher's node clock at publication) for types whose
    first field is a ``std_msgs/Header``, read straight from the CDR bytes, and
    the receive time otherwise.
"""

from __future__ import annotations

import importlib
import json
import signal
import struct
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Iterable, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)

from inv_bag.mcap_bag import BagWriter
from inv_bag.recorder_config import (DEFAULT_TOPICS, PARAMS, Param, bag_path,
                                     config_from_values, describe, parse_topic, topic_spec)
from inv_bag.qos import QosProfile
from inv_bag.split_bag import SplitBagWriter

__all__ = ['Recorder', 'main']

def _starts_with_header(type_name: str) -> bool:
    """True if the type's first field is a std_msgs/Header (its stamp leads the CDR)."""
    try:
        fields = _message_class(type_name).get_fields_and_field_types()
    except Exception:
        return False
    first = next(iter(fields.values()), '')
    return first == 'std_msgs/Header'


def _header_stamp_ns(data: bytes, default: int) -> int:
    """``header.stamp`` (ns) of a CDR message whose first field is a std_msgs/Header;
    ``default`` when ``data`` is too short to hold one (a malformed message is recorded as
    it came, with its receive time as publish time).

    CDR: a 4-byte encapsulation header (byte 1: 0x01 little endian, 0x00 big),
    then ``int32 sec``, ``uint32 nanosec``.
    """
    if len(data) < 12:
        return default
    order = '<' if data[1] & 1 else '>'
    sec, nsec = struct.unpack_from(order + 'iI', data, 4)
    return sec * 1_000_000_000 + nsec


def _message_class(type_name: str):
    package, namespace, name = type_name.split('/')
    module = importlib.import_module(f'{package}.{namespace}')
    return getattr(module, name)


def _duration(d) -> tuple[int, int]:
    ns = int(d.nanoseconds)
    return ns // 1_000_000_000, ns % 1_000_000_000


def _policy_name(value) -> str:
    name = getattr(value, 'name', None)
    return name.lower() if name else 'unknown'


def _descriptor(p: Param) -> ParameterDescriptor:
    """The read-only ROS descriptor of one recorder parameter."""
    ranges = {}
    if p.kind == 'int' and p.low is not None:
        ranges['integer_range'] = [IntegerRange(from_value=int(p.low), to_value=int(p.high))]
    elif p.kind == 'float' and p.low is not None:
        ranges['floating_point_range'] = [FloatingPointRange(from_value=float(p.low),
                                                             to_value=float(p.high))]
    elif p.kind == 'strings':
        ranges['type'] = ParameterType.PARAMETER_STRING_ARRAY
    return ParameterDescriptor(description=p.description, read_only=True, **ranges)


def qos_from_rclpy(q) -> QosProfile:
    """rclpy ``QoSProfile`` (e.g. of a publisher from the graph) -> :class:`QosProfile`."""
    return QosProfile(
        history=_policy_name(q.history), depth=int(q.depth),
        reliability=_policy_name(q.reliability), durability=_policy_name(q.durability),
        deadline=_duration(q.deadline), lifespan=_duration(q.lifespan),
        liveliness=_policy_name(q.liveliness),
        liveliness_lease_duration=_duration(q.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions))


class Recorder(Node):
    """Record topics, raw, to one ``.mcap`` (see the module docstring).

    Parameters
    ----------
    context : rclpy.Context, optional
        Context of the node (in-process use).
    topics, output, qos_depth, ... :
        Defaults of the ROS parameters of the same names (``--ros-args -p`` wins).
    """

    def __init__(self, *, context=None, topics: Iterable[str | tuple] | None = None,
                 output: str | Path = '', qos_depth: int = 1000,
                 reliability: str = 'reliable', chunk_size: int = 128 * 1024,
                 compression: str = 'zstd', flush_period: float = 1.0,
                 discovery_period: float = 0.5, source_timestamps: bool = True,
                 max_bag_size: int = 0, max_bag_duration: float = 0.0,
                 batch: int = 256, status_period: float = 60.0,
                 node_name: str = 'recorder') -> None:
        super().__init__(node_name, context=context)
        defaults = dict(output=str(output), qos_depth=int(qos_depth), reliability=reliability,
                        chunk_size=int(chunk_size), compression=compression,
                        flush_period=float(flush_period),
                        discovery_period=float(discovery_period),
                        source_timestamps=bool(source_timestamps),
                        max_bag_size=int(max_bag_size),
                        max_bag_duration=float(max_bag_duration), batch=int(batch),
                        status_period=float(status_period),
                        topics=[topic_spec(s) for s in
                                (DEFAULT_TOPICS if topics is None else topics)])
        cfg = config_from_values({p.name: self.declare_parameter(
            p.name, defaults[p.name], _descriptor(p)).value for p in PARAMS})
        self.config = cfg
        self.path = bag_path(cfg)
        self._split = cfg.split
        self._qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=cfg.qos_depth,
            reliability=(ReliabilityPolicy.RELIABLE if cfg.reliability == 'reliable'
                         else ReliabilityPolicy.BEST_EFFORT),
            durability=DurabilityPolicy.VOLATILE)
        if self._split:
            self._bag = SplitBagWriter(
                self.path, max_bag_size=cfg.max_bag_size,
                max_bag_duration=cfg.max_bag_duration, chunk_size=cfg.chunk_size,
                compression=cfg.compression, on_split=self._on_split)
        else:
            self._bag = BagWriter(self.path, chunk_size=cfg.chunk_size,
                                  compression=cfg.compression)
        self._types: dict[str, str] = {}         # topic -> type (subscribed)
        self._pending: list[str] = []            # topics waiting for a type from the graph
        self._subscriptions_by_topic = {}
        self._closed = False
        self._discovery_timer = None
        self._queue: deque = deque()             # (channel, data, log ns, publish ns)
        self._drain_lock = threading.Lock()
        self._flush_timer = (self.create_timer(cfg.flush_period, self._flush)
                             if cfg.flush_period > 0 else None)
        self._status_timer = (self.create_timer(cfg.status_period, self._status)
                              if cfg.status_period > 0 else None)
        # The node clock is the system clock unless use_sim_time is set: time.time_ns()
        # reads it for a twentieth of the cost of Clock.now() (0.12 us against 3.1 us).
        sim_time = self.get_parameter('use_sim_time').value
        now = self.get_clock().now
        self._now_ns = (lambda: now().nanoseconds) if sim_time else time.time_ns
        for topic, type_name in cfg.topics:
            self.record(topic, type_name)
        self.get_logger().info(describe(cfg, self.path, self._bag.path))

    def _on_split(self, closed: Path, messages: int, size: int, nxt: Path) -> None:
        self.get_logger().info(f'split: closed {closed} ({messages} messages, '
                               f'{size / 1e6:.2f} MB); now writing {nxt}')

    # -- writing -----------------------------------------------------------------------
    def _drain_queue(self) -> int:
        """Write every queued message in one batch (any thread; order kept)."""
        with self._drain_lock:
            q = self._queue
            n = len(q)
            if n:
                pop = q.popleft
                self._bag.write_many([pop() for _ in range(n)])
            return n

    def _status(self) -> None:
        try:
            n = self.message_count
            files = self._bag.files
            self.get_logger().info(
                f'recording: {n} messages, {self._bag.bytes_written / 1e6:.2f} MB so far'
                + (f' in {len(files)} files, now {files[-1]}' if self._split else
                   f' to {self.path}'))
        except Exception as exc:  # noqa: BLE001 nothing raises out of a timer callback
            self.get_logger().error(f'status failed: {exc!r}', throttle_duration_sec=60.0)

    def _flush(self) -> None:
        try:
            self._drain_queue()
            self._bag.flush()
        except Exception as exc:  # noqa: BLE001 nothing raises out of a timer callback
            self.get_logger().error(f'flush failed: {exc!r}', throttle_duration_sec=5.0)

    # -- topics ------------------------------------------------------------------------
    def record(self, topic: str, type_name: str | None = None) -> None:
        """Record one more topic; without a type it is taken from the graph when seen."""
        topic, type_name = parse_topic((topic, type_name))
        if topic in self._types or topic in self._pending:
            return
        if type_name is None:
            self._pending.append(topic)
            if self._discovery_timer is None:
                self._discovery_timer = self.create_timer(self.config.discovery_period,
                                                          self._discover)
            return
        msg_class = _message_class(type_name)
        self._types[topic] = type_name
        self._subscriptions_by_topic[topic] = self.create_subscription(
            msg_class, topic, self._make_callback(topic, type_name), self._qos, raw=True)

    def _discover(self) -> None:
        if not self._pending or self._closed:
            if self._discovery_timer is not None:
                self._discovery_timer.cancel()
            return
        known = dict(self.get_topic_names_and_types())
        for topic in list(self._pending):
            types = known.get(topic)
            if types:
                if len(types) > 1:
                    self.get_logger().warn(f'{topic} has several types {types}: '
                                           f'recording {types[0]}')
                self._pending.remove(topic)
                self.record(topic, types[0])

    def _offered_qos(self, topic: str) -> list[QosProfile]:
        try:
            return [qos_from_rclpy(info.qos_profile)
                    for info in self.get_publishers_info_by_topic(topic)]
        except Exception:  # noqa: BLE001 graph unavailable (context shut down)
            return []

    def _make_callback(self, topic: str, type_name: str):
        """The subscription callback: as little as possible per message (docs/recording.md).

        It appends (channel, bytes, log ns, publish ns) to a queue (a deque: thread-safe)
        and writes the queue to the bag in one batch when it holds ``batch`` messages.
        """
        bag = self._bag
        now = self._now_ns
        channel = [None]
        queue = self._queue
        append = queue.append
        batch = self.config.batch
        drain = self._drain_queue

        def store(data, log_time, publish_time) -> None:
            cid = channel[0]
            if cid is None:   # first message: the channel carries the publishers' QoS
                try:
                    cid = channel[0] = bag.add_topic(
                        topic, type_name, offered_qos_profiles=self._offered_qos(topic))
                except ValueError:  # bag already closed
                    return
            if self._closed:
                return
            append((cid, data, log_time, publish_time))
            if len(queue) >= batch:
                drain()

        def on_message(data, info) -> None:
            store(data, now(), info['source_timestamp'])

        if not _starts_with_header(type_name):
            def on_message_no_info(data) -> None:
                t = now()
                store(data, t, t)
        else:
            def on_message_no_info(data) -> None:   # the hot path
                cid = channel[0]
                t = now()
                if cid is None or self._closed:
                    store(data, t, _header_stamp_ns(data, t))
                    return
                append((cid, data, t, _header_stamp_ns(data, t)))
                if len(queue) >= batch:
                    drain()

        return on_message if self.config.source_timestamps else on_message_no_info

    # -- state -------------------------------------------------------------------------
    @property
    def files(self) -> list[Path]:
        """The files written so far (one, or the split files in order)."""
        return list(self._bag.files)

    def counts(self) -> dict[str, int]:
        """{topic: messages recorded} for every subscribed topic (the queue is written
        first, so every message taken from DDS is counted)."""
        if not self._closed:
            self._drain_queue()
        got = self._bag.counts()
        return {t: got.get(t, 0) for t in self._types} | \
            {t: 0 for t in self._pending}

    def matched_publishers(self) -> dict[str, int]:
        """{topic: publishers its subscription has matched} for every subscribed topic: a
        message is recorded only once the subscription side has matched its writer
        (matching is asymmetric; a writer that counts this reader is not enough)."""
        return {t: sub.get_publisher_count()
                for t, sub in list(self._subscriptions_by_topic.items())}

    @property
    def message_count(self) -> int:
        """Messages taken from DDS so far (written or queued)."""
        return self._bag.message_count + len(self._queue)

    @property
    def bytes_written(self) -> int:
        """Bytes written to the file(s) so far (finished chunks)."""
        return self._bag.bytes_written

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> dict[str, int]:
        """Finish the bag (summary, footer); idempotent. Returns :meth:`counts`.

        Messages arriving afterwards are dropped (the owner should stop spinning first).
        """
        if not self._closed:
            self._closed = True
            for timer in (self._flush_timer, self._discovery_timer, self._status_timer):
                if timer is not None:
                    timer.cancel()
            self._drain_queue()              # every message taken so far
            for topic, type_name in self._types.items():
                if self._bag.channel_id(topic) is None:   # nothing received: list it anyway
                    self._bag.add_topic(topic, type_name,
                                        offered_qos_profiles=self._offered_qos(topic))
            self._bag.close()
            counts = self.counts()
            files = self._bag.files
            where = (f'{len(files)} files in {self.path}' if self._split else str(self.path))
            self.get_logger().info(
                f'closed {where}: {sum(counts.values())} messages, '
                f'{self._bag.bytes_written / 1e6:.2f} MB; '
                + ', '.join(f'{t}: {n}' for t, n in counts.items()))
        return self.counts()

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()


def _drain(executor, recorder: Recorder, *, quiet_s: float = 0.1, max_s: float = 8.0) -> None:
    """Spin until no message arrived for ``quiet_s`` (at most ``max_s``): takes what DDS
    had already delivered when the signal came. ``max_s`` is long (``./run up`` stops the
    recorder last and waits 10 s before SIGKILL): a recorder behind by 1.5 s of a 4-inverter
    fleet at 200 Hz (about 3600 messages) on a loaded machine lost that tail with 2 s."""
    import time
    deadline = time.monotonic() + max_s
    last, quiet_since = recorder.message_count, time.monotonic()
    while time.monotonic() < deadline and recorder.context.ok():
        executor.spin_once(timeout_sec=0.02)
        n = recorder.message_count
        if n != last:
            last, quiet_since = n, time.monotonic()
        elif time.monotonic() - quiet_since >= quiet_s:
            return


def main(args: Sequence[str] | None = None) -> int:
    """Console script ``recorder_node``: record until SIGINT/SIGTERM, then finish the file.

    Prints ``RECORDED {"path": ..., "counts": {...}, "signal": ...}`` on stdout at exit.
    """
    from rclpy.signals import SignalHandlerOptions
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = {'signal': None}

    def on_signal(signum, _frame):   # only flags: the loop below drains and finishes
        stop['signal'] = signal.Signals(signum).name

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    recorder = None
    executor = None
    status = 0
    try:
        # rclpy's EventsExecutor takes ~3x the message rate of the SingleThreadedExecutor
        # (a 1 kHz suite sends 3k msg/s); it cannot deliver message info, so publish_time
        # comes from the header stamps there. source_timestamps:=true forces the
        # SingleThreadedExecutor and the DDS source timestamps.
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:          # pragma: no cover - older rclpy
            EventsExecutor = None
        recorder = Recorder(source_timestamps=EventsExecutor is None)
        if recorder.config.source_timestamps or EventsExecutor is None:
            executor = SingleThreadedExecutor(context=recorder.context)
        else:
            executor = EventsExecutor(context=recorder.context)
        executor.add_node(recorder)
        while stop['signal'] is None and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        if stop['signal'] is not None:
            _drain(executor, recorder)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as exc:
        print(f'recorder_node: {exc}', file=sys.stderr)
        status = 2
    finally:
        if recorder is not None:
            counts = recorder.close()
            print('RECORDED ' + json.dumps({'path': str(recorder.path), 'counts': counts,
                                            'files': [str(f) for f in recorder.files],
                                            'bytes': recorder.bytes_written,
                                            'signal': stop['signal']}), flush=True)
            if executor is not None:
                executor.shutdown(timeout_sec=1.0)
            recorder.destroy_node()
        rclpy.try_shutdown()
        for s, h in previous.items():
            signal.signal(s, h)
    return status


if __name__ == '__main__':
    sys.exit(main())
