"""SunSpec driver node: the suite's measurement from a device; certified setpoints to it.

One I/O thread owns the Modbus link (:class:`inv_driver.link.DeviceLink`): it connects
(backoff after a failure), scans, polls 701 at ``poll_hz`` and publishes ``measurement``
(P, Q, V_G amplitude; stamped with the poll time, Modbus models carry none; ``step`` the
device's step counter from vendor model 64900 when it has one, else the poll count, counted
from the session's first poll; ``run_id`` the link session, new at every reconnection (a new
run to the admission node, starting at step 0); ``theta`` 0, ``v_alpha`` = V_G: the
angle is not on Modbus). ``/diagnostics`` (1 Hz and at every change of the link, from the I/O thread): the
connection (ERROR while down, with the reason), poll latency, write latency.

Setpoints (``setpoint``): the signature is checked as the controller checks it; the order is
queued to the I/O thread which refuses, with the reason, when the link is down, the node is
read-only, the order is a plan (a device applies a write within a window, not at an exact
step), the device file describes a loop this re-verification does not cover (delay or R, L
uncertainty), the device is not at rest (two polls differ by more than ``rest_tolerance``),
or the latest poll is older than ``window`` s. Otherwise it quantises the setpoint as the
registers will hold it, re-verifies **that** value from the latest polled state (the
controller's own re-verification, ``inv_control``'s through :mod:`inv_driver.setpoint_check`, with the
registers' quantisation as the measurement noise), writes 704 in one FC16 request, reads it
back and acks (``setpoint_ack``): applied (``applied_step`` the session step of the poll the
re-verification started from, a recorded measurement; the device's own apply step, from its
vendor model when it has one, in the reason), refused (why) or write failed. Nothing reaches the device that was not signed and re-verified.
"""

from __future__ import annotations

import collections
import math
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from inv_core import ParamSpec
from inv_interfaces.msg import Measurement, Setpoint, SetpointAck
from inv_ros import topics
from inv_ros.conversions import certificate_to_msg, refusal_fields
from inv_ros.guard import guarded
from inv_ros.nodemain import run_node
from inv_ros.rosparam import declare
from inv_sunspec.device_file import DeviceFile, DeviceFileError, load_device_file
from inv_sunspec.models import SunSpecError

from inv_driver import setpoint_check as verification
from inv_driver.link import APPLIED, DeviceLink

SPECS = (
    ParamSpec('device.host', '127.0.0.1', 'address of the SunSpec device (Modbus TCP)',
              read_only=True),
    ParamSpec('device.port', 1502, 'its TCP port', '', 1, 65535, read_only=True),
    ParamSpec('device.unit_id', 1, 'its Modbus unit id', '', 0, 247, read_only=True),
    ParamSpec('device_file', '', 'the device file: R, L, uncertainty, gain, ts, delay of its '
              'loop ("" = the suite defaults; docs/device.md)', read_only=True),
    ParamSpec('poll_hz', 50.0, 'polls of model 701 per second', 'Hz', 0.1, 1000.0,
              read_only=True),
    ParamSpec('read_only', False, 'never write the device (setpoints refused: read and '
              'certify only)', read_only=True),
    ParamSpec('timeout', 0.5, 'seconds per Modbus request', 's', 1e-3, 60.0, read_only=True),
    ParamSpec('backoff_min', 0.1, 'first reconnection delay, doubled per failure', 's', 1e-3,
              60.0, read_only=True),
    ParamSpec('backoff_max', 5.0, 'longest reconnection delay', 's', 1e-3, 600.0,
              read_only=True),
    ParamSpec('window', 0.2, 'a setpoint is written only if the latest poll is younger than '
              'this and its latency below it (a slow device: refused, not applied late)', 's',
              1e-3, 60.0, read_only=True),
    ParamSpec('rest_tolerance', [2.0, 2.0], 'the device is at rest when two consecutive polls '
              'differ by at most this (W, var): the state over the write window is then the '
              'polled one', 'W, var', read_only=True),
    ParamSpec('pairing_token', '', 'apply only setpoints carrying this token', read_only=True),
) + verification.AUTH_SPECS


class DriverNode(Node):
    def __init__(self, *, context=None, namespace: str = topics.DEFAULT_NAMESPACE,
                 parameter_overrides=None, cli_args=None) -> None:
        super().__init__('driver', namespace=namespace, context=context,
                         parameter_overrides=parameter_overrides, cli_args=cli_args)
        v = declare(self, SPECS)
        try:
            self.device: DeviceFile = load_device_file(v['device_file']) if v['device_file'] \
                else DeviceFile()
        except DeviceFileError as exc:
            raise ValueError(str(exc)) from None
        self.host, self.port = str(v['device.host']), int(v['device.port'])
        self.read_only = bool(v['read_only'])
        self.period = 1.0 / float(v['poll_hz'])
        self.window = float(v['window'])
        self.rest_tol = tuple(float(x) for x in v['rest_tolerance'])
        self.pairing_token = str(v['pairing_token'])
        self.auth = verification.make_auth(v, namespace=self.get_namespace(),
                                           pairing_token=self.pairing_token)
        self.link = DeviceLink(self.host, self.port, int(v['device.unit_id']),
                               timeout=float(v['timeout']), backoff_min=float(v['backoff_min']),
                               backoff_max=float(v['backoff_max']))
        self.run_base = int(time.time()) % (1 << 30) * 2
        self.reverifier = None
        self.last_poll = None
        self.prev_poll = None
        self.polls = 0
        self.poll_errors = 0
        self.poll_error = ''
        self.latencies = collections.deque(maxlen=500)
        self.written = None
        self.step0 = None
        self.acks = {'applied': 0, 'refused': 0, 'write failed': 0}
        self._queue: collections.deque = collections.deque()
        self._stop = threading.Event()
        self._wake = threading.Event()
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self._pub_meas = self.create_publisher(Measurement, topics.MEASUREMENT, qos)
        self._pub_ack = self.create_publisher(SetpointAck, topics.SETPOINT_ACK, QoSProfile(
            depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_subscription(Setpoint, topics.SETPOINT,
                                 guarded(self, 'setpoint', self._on_setpoint,
                                         self._refuse_msg), QoSProfile(depth=100))
        self._thread = threading.Thread(target=self._io, name='sunspec-io', daemon=True)
        self._thread.start()
        self.get_logger().info(f'driver for {self.host}:{self.port} at {1 / self.period:g} Hz'
                               f'{" (read-only)" if self.read_only else ""}')

    def destroy_node(self):
        self._stop.set()
        self._wake.set()
        self._thread.join(5.0)
        self.link.close()
        return super().destroy_node()

    @property
    def run_id(self) -> int:
        return (self.run_base + self.link.session) & 0xFFFFFFFF

    # --- I/O thread ---------------------------------------------------------------------------
    def _io(self) -> None:
        next_t = time.monotonic()
        next_diag = next_t
        while not self._stop.is_set():
            try:
                self._io_once()
                if time.monotonic() >= next_diag:
                    next_diag = time.monotonic() + 1.0
                    self._publish_diagnostics()
            except Exception as exc:  # noqa: BLE001 - last resort: the thread keeps polling
                self.get_logger().error(f'driver I/O: {exc!r}', throttle_duration_sec=1.0)
            next_t += self.period
            now = time.monotonic()
            if next_t < now:
                next_t = now
            self._wake.wait(max(0.0, next_t - now))
            self._wake.clear()

    def _io_once(self) -> None:
        was = self.link.connected
        if not self.link.ensure():
            if was:
                self._publish_diagnostics()
            self._drain_refusing(f'device {self.host}:{self.port} disconnected: '
                                 f'{self.link.last_error}')
            return
        if not was and not self._on_connected():
            self._drain_refusing(f'device {self.host}:{self.port}: {self.link.last_error}')
            return
        try:
            poll = self.link.poll()
        except SunSpecError as exc:
            self.poll_errors += 1
            self.poll_error = str(exc)
            self.get_logger().error(f'poll failed: {exc}', throttle_duration_sec=1.0)
            if not self.link.connected:
                self._publish_diagnostics()
            self._drain_refusing(f'device poll failed: {exc}')
            return
        self.polls += 1
        self.poll_error = ''
        self.latencies.append(poll.latency)
        self.prev_poll, self.last_poll = self.last_poll, poll
        self._publish_measurement(poll)
        if self.written is not None and poll.setpoint != self.written:
            self.get_logger().warning(f'704 holds {list(poll.setpoint)}, the driver wrote '
                                      f'{list(self.written)}: another master?',
                                      throttle_duration_sec=1.0)
        while self._queue:
            order, run_id = self._queue.popleft()
            try:
                self._handle(order, run_id)
            except Exception as exc:  # noqa: BLE001 - last resort: every setpoint gets its ack
                self.get_logger().error(f'setpoint handling failed: {exc!r}')
                self._ack(order, run_id, False, f'refused: internal error in the driver: {exc!r}')

    def _on_connected(self) -> bool:
        """Set up a session; False (link dropped, backoff) if the device cannot be used."""
        try:
            m = self.link.client.read_model(701)
            lsb = [0.5 * 10.0 ** (m.sf(name) or 0) for name in ('W', 'Var', 'LNV')]
        except SunSpecError as exc:
            self.link.lost(f'cannot set up the session: {exc}')
            self._publish_diagnostics()
            return False
        lsb[2] *= math.sqrt(2.0)            # RMS register -> amplitude
        d = self.device
        self.reverifier = verification.Reverifier(d.plant, d.gain, d.ts,
                                                  pairing_token=self.pairing_token,
                                                  noise=tuple(lsb))
        self.prev_poll = self.last_poll = None
        self.written = None
        self.step0 = None
        self.get_logger().info(f'connected to {self.host}:{self.port} (session {self.run_id}); '
                               f'measurement quantisation {lsb}')
        self._publish_diagnostics()
        return True

    def _rel(self, device_step) -> int:
        """A device step (None: the poll count) as a step of this session's measurements."""
        k = device_step if device_step is not None else self.polls
        return max(0, int(k) - int(self.step0 if self.step0 is not None else k))

    def _publish_measurement(self, poll) -> None:
        r = poll.reading
        msg = Measurement()
        sec = int(poll.time)
        msg.header.stamp.sec = sec
        msg.header.stamp.nanosec = int((poll.time - sec) * 1e9)
        msg.header.frame_id = 'sunspec'
        if self.step0 is None:
            self.step0 = poll.step if poll.step is not None else self.polls
        msg.step = self._rel(poll.step)
        msg.run_id = self.run_id
        msg.ts = float(self.device.ts)
        msg.p, msg.q, msg.vg = float(r.p), float(r.q), float(r.vg)
        msg.v_alpha, msg.v_beta, msg.theta = float(r.vg), 0.0, 0.0
        self._pub_meas.publish(msg)

    # --- setpoints ------------------------------------------------------------------------------
    def _on_setpoint(self, msg: Setpoint) -> None:
        fields, refusal = verification.check_setpoint(self.auth, msg)
        if refusal is not None:
            self._refuse_msg(f'not authorized: {refusal}', msg, auth_code=refusal.code)
            return
        self._queue.append((verification.order_from_fields(fields), int(msg.run_id)))
        self._wake.set()

    def _drain_refusing(self, why: str) -> None:
        while self._queue:
            order, run_id = self._queue.popleft()
            self._ack(order, run_id, False, why)

    def _precheck(self, order) -> str | None:
        d = self.device
        if self.read_only:
            return 'the driver is read-only (./run up --read-only): nothing is written'
        if order.segments:
            return ('plans need an exact switch step; a device applies a write within a window '
                    'the driver measures, not at a step')
        if d.delay or d.r_rel or d.l_rel:
            return (f'the device file states delay {d.delay}, R, L uncertainty {d.r_rel:g}, '
                    f'{d.l_rel:g}: this re-verification covers the nominal loop without delay only')
        poll, prev = self.last_poll, self.prev_poll
        if poll is None or prev is None or prev.session != poll.session:
            return 'no two polls of the device yet in this session'
        age = time.time() - poll.time
        if age > self.window or poll.latency > self.window:
            return (f'the device is too slow: the latest poll is {age:.3f} s old, took '
                    f'{poll.latency:.3f} s (window {self.window:g} s): refused, not applied late')
        dp, dq = abs(poll.reading.p - prev.reading.p), abs(poll.reading.q - prev.reading.q)
        if dp > self.rest_tol[0] or dq > self.rest_tol[1]:
            return (f'the device is not at rest (P, Q moved {dp:.3g} W, {dq:.3g} var between two '
                    f'polls; tolerance {list(self.rest_tol)}): the state at the unknown apply '
                    'step is not the polled one')
        return None

    def _handle(self, order, msg_run_id: int) -> None:
        why = self._precheck(order)
        if why is not None:
            self._ack(order, msg_run_id, False, why)
            return
        poll = self.last_poll
        try:
            pw, qw = self.link.quantised(order.p_ref, order.q_ref)
        except SunSpecError as exc:
            self._ack(order, msg_run_id, False, f'cannot be written: {exc}')
            return
        r = poll.reading
        ok, reason, cert = self.reverifier.verify(order, run_id=self.run_id, step=self._rel(poll.step),
                                                  x=(r.p, r.q), vg=r.vg, x_ref=(pw, qw))
        if not ok:
            self._ack(order, msg_run_id, False, f'refused by re-verification of the written '
                      f'value [{pw:g}, {qw:g}]: {reason}', cert, (pw, qw))
            return
        age = time.time() - poll.time
        if age > self.window:
            self._ack(order, msg_run_id, False, f'the device is too slow: {age:.3f} s from the poll '
                      f'to the write (window {self.window:g} s): refused, not applied late', cert,
                      (pw, qw))
            return
        res = self.link.write_setpoint(order.p_ref, order.q_ref)
        window = time.time() - poll.time
        if res.outcome == APPLIED:
            self.written = (res.p_written, res.q_written)
            # applied_step: the polled step the re-verification started from (a recorded
            # measurement: the audit re-certifies from it); the device's own first step of the
            # new reference (vendor model ApplStep) lies within the window after it
            where = (f'applied at device step {res.device_step} (session step '
                     f'{res.device_step - (self.step0 or 0)}), re-verified from the poll of '
                     f'session step {self._rel(poll.step)}') if res.device_step is not None \
                else f'applied, re-verified from the poll of session step {self._rel(poll.step)}'
            where += f'; {window * 1e3:.1f} ms from the poll to the read-back'
            self._ack(order, msg_run_id, True, where, cert, (res.p_written, res.q_written),
                      poll.step)
        else:
            self._ack(order, msg_run_id, False, f'{res.outcome}: {res.reason}', cert,
                      (res.p_written, res.q_written), outcome=res.outcome)

    def _ack(self, order, run_id: int, accepted: bool, reason: str, cert=None, written=None,
             device_step=None, outcome=None) -> None:
        outcome = outcome or ('applied' if accepted else 'refused')
        self.acks[outcome] = self.acks.get(outcome, 0) + 1
        msg = SetpointAck()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.certificate_id = str(order.certificate_id)
        msg.accepted = bool(accepted)
        step = device_step if device_step is not None else \
            (self.last_poll.step if self.last_poll is not None else None)
        msg.applied_step = self._rel(step)                  # the session's steps
        msg.run_id = int(run_id) & 0xFFFFFFFF
        p, q = written if written is not None and all(map(math.isfinite, written)) else \
            (order.p_ref, order.q_ref)
        msg.p_ref, msg.q_ref = float(p), float(q)
        msg.reason = reason
        if cert is not None:
            certificate_to_msg(cert, msg.certificate, cert_id=f'{order.certificate_id}/verified',
                               start_step=msg.applied_step)
        self._pub_ack.publish(msg)
        log = self.get_logger()
        if accepted:
            log.info(f'wrote setpoint [{p:g}, {q:g}] ({order.certificate_id}): {reason}')
        else:
            log.warning(f'setpoint [{p:g}, {q:g}] ({order.certificate_id}) {outcome}: {reason}')

    def _refuse_msg(self, reason: str, msg, auth_code: str = '') -> None:
        out = SetpointAck()
        out.header.stamp = self.get_clock().now().to_msg()
        refusal_fields(out, msg, reason, auth_code)
        self.acks['refused'] += 1
        self._pub_ack.publish(out)

    # --- diagnostics ----------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        ds = DiagnosticStatus()
        ds.name = f'{self.get_namespace().rstrip("/")}/driver: device'
        ds.hardware_id = self.get_namespace()          # the suite's, as the simulator's
        lat = sorted(self.latencies)
        p50 = lat[len(lat) // 2] if lat else 0.0
        if not self.link.connected:
            ds.level = DiagnosticStatus.ERROR
            ds.message = f'disconnected: {self.link.last_error or "not connected yet"}'
        elif self.poll_error:
            ds.level = DiagnosticStatus.ERROR
            ds.message = f'poll failed: {self.poll_error}'
        elif lat and lat[-1] > self.window:
            ds.level = DiagnosticStatus.WARN
            ds.message = f'slow device: poll latency up to {lat[-1]:.3f} s (window {self.window:g} s)'
        else:
            ds.level = DiagnosticStatus.OK
            ds.message = 'connected' + (' (read-only)' if self.read_only else '')
        values = (('device', f'{self.host}:{self.port}'), ('connected', self.link.connected),
                  ('session', self.run_id),
                  ('attempts', self.link.attempts), ('backoff_s', f'{self.link.backoff:g}'),
                  ('polls', self.polls), ('poll_errors', self.poll_errors),
                  ('poll_latency_p50_ms', f'{p50 * 1e3:.3f}'),
                  ('poll_latency_max_ms', f'{(lat[-1] if lat else 0.0) * 1e3:.3f}'),
                  ('write_latency_ms', f'{self.link.last_write_latency * 1e3:.3f}'),
                  ('applied', self.acks['applied']), ('refused', self.acks['refused']),
                  ('write_failed', self.acks['write failed']), ('read_only', self.read_only),
                  ('last_error', self.link.last_error))
        ds.values = [KeyValue(key=k, value=str(val)) for k, val in values]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [ds]
        self._pub_diag.publish(arr)


def main(args=None) -> int:
    return run_node(DriverNode, args, specs=SPECS, name='driver')


if __name__ == '__main__':
    raise SystemExit(main())
