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
read-only, the order is a plan (a plan needs exact switch steps), the device file describes a
loop the window certificate does not prove (a delay without a snapshot of the command in force
or without a finite-rate grid envelope, a delay with R, L uncertainty), or the latest poll is
older than ``window`` s. Otherwise it quantises the setpoint as the registers will hold it and
re-verifies **that** value over the **write window** (:mod:`inv_driver.write_window`: the
device applies a write at a control period within W of the poll's step; W the largest of
``window_min`` and the recent writes' measured spans): from the box of every state the device
can be in at a switch in the window, under the reference 704 holds, the polled state known
within the registers' quantisation (the controller's own re-verification,
``inv_control.reverify_window`` through :mod:`inv_driver.setpoint_check`); a certificate
whose signed window is shorter than W is refused. When 704 holds no setpoint (disabled: the
reference in force is the device's own, not known) the device must be at rest instead (two
polls within ``rest_tolerance``), the polled state taken as the reference and the box widened
by the tolerance. It writes 704 in one FC16 request, reads it back with the device step and
acks (``setpoint_ack``): applied (``applied_step`` the session step of the poll the
re-verification started from, a recorded measurement; the measured span and the device's own
apply step, from its vendor model when it has one, in the reason; a span beyond the proved
window is said so and counted, WARN on ``/diagnostics``), refused (why) or write failed.
Nothing reaches the device that was not signed and re-verified. The measured window and the
reference the device holds are published on ``write_window`` (TRANSIENT_LOCAL, at every
change and 1 Hz) for the admission node, and on ``/diagnostics``.

Under a computation delay (device file ``delay: 1``, ``snapshot: model_64900``, ``grid:
{rate: ...}``) each poll is the device's snapshot (vendor model 64900: state, V_G and the
command in force of one step, one read): the measurement published is its state, the window
certificate starts from it and the command in force (the reference the command used when 704
holds none: no rest needed), and ``write_window`` carries the command (at every poll).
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
from inv_interfaces.msg import Measurement, Setpoint, SetpointAck, WriteWindow
from inv_ros import topics
from inv_ros.conversions import certificate_to_msg, refusal_fields
from inv_ros.guard import guarded
from inv_ros.nodemain import run_node
from inv_ros.rosparam import declare
from inv_sunspec.device_file import DeviceFile, DeviceFileError, load_device_file
from inv_sunspec.models import VENDOR_MODEL_ID, SunSpecError

from inv_driver import setpoint_check as verification
from inv_driver.link import APPLIED, DeviceLink
from inv_driver.write_window import WindowMeter, wall_span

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
    ParamSpec('window_min', 50, 'least write window certificates must cover: a write is in '
              'force within this many control periods after the poll it was re-verified from '
              '(the measured spans of recent writes raise it)', 'periods', 0, 100000,
              read_only=True),
    ParamSpec('window_history', 32, 'recent writes whose largest span is the measured window',
              '', 1, 100000, read_only=True),
    ParamSpec('rest_tolerance', [2.0, 2.0], 'when 704 holds no setpoint (the reference in force '
              'is the device\'s own): the device is at rest when two consecutive polls differ '
              'by at most this (W, var), and the box around the polled state widens by it',
              'W, var', read_only=True),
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
        self.meter = WindowMeter(int(v['window_min']), int(v['window_history']))
        self.quantisation = (0.0, 0.0)
        self._window_sent = None
        self.pairing_token = str(v['pairing_token'])
        self.auth = verification.make_auth(v, namespace=self.get_namespace(),
                                           pairing_token=self.pairing_token)
        self.link = DeviceLink(self.host, self.port, int(v['device.unit_id']),
                               timeout=float(v['timeout']), backoff_min=float(v['backoff_min']),
                               backoff_max=float(v['backoff_max']),
                               snapshot=self.device.snapshot is not None)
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
        self._pub_window = self.create_publisher(WriteWindow, topics.WRITE_WINDOW, QoSProfile(
            depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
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
                    self._publish_window(force=True)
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
        self._publish_window()
        if self.written is not None and poll.setpoint != self.written:
            self.get_logger().warning(f'704 holds {list(poll.setpoint)}, the driver wrote '
                                      f'{list(self.written)}: another master?',
                                      throttle_duration_sec=1.0)
        while self._queue:
            # one write per poll: after a write the polled state and reference are not the
            # device's any more, the next order waits for the next poll
            order, run_id = self._queue.popleft()
            try:
                if self._handle(order, run_id):
                    break
            except Exception as exc:  # noqa: BLE001 - last resort: every setpoint gets its ack
                self.get_logger().error(f'setpoint handling failed: {exc!r}')
                self._ack(order, run_id, False, f'refused: internal error in the driver: {exc!r}')
                break

    def _on_connected(self) -> bool:
        """Set up a session; False (link dropped, backoff) if the device cannot be used."""
        try:
            m = self.link.client.read_model(701)
            lsb = [0.5 * 10.0 ** (m.sf(name) or 0) for name in ('W', 'Var', 'LNV')]
            if self.link.snapshot:          # the snapshot's registers are the measurement
                if not self.link.has_vendor:
                    raise SunSpecError('the device file declares snapshot: model_64900, the '
                                       'device has no model 64900')
                mv = self.link.client.read_model(VENDOR_MODEL_ID)
                lsb = [0.5 * 10.0 ** mv.sf(name) for name in ('SnW', 'SnVar', 'SnV')]
        except SunSpecError as exc:
            self.link.lost(f'cannot set up the session: {exc}')
            self._publish_diagnostics()
            return False
        lsb[2] *= math.sqrt(2.0)            # RMS register -> amplitude
        d = self.device
        box = d.box()
        self.quantisation = (lsb[0], lsb[1])
        self.reverifier = verification.Reverifier(
            d.plant, d.gain, d.ts, pairing_token=self.pairing_token,
            quantisation=self.quantisation, uncertainty=box, delay=d.delay,
            grid_rate=d.grid_rate, grid_measurement_error=d.grid_error + lsb[2],
            snapshot=d.snapshot is not None)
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
        if self.read_only:
            return 'the driver is read-only (./run up --read-only): nothing is written'
        if order.segments:
            return ('plans need an exact switch step; a device applies a write within a window '
                    'the driver measures, not at a step')
        d = self.device
        if self.reverifier is not None and self.reverifier.refusal:
            return (f'the device file states delay {d.delay}, R, L uncertainty {d.r_rel:g}, '
                    f'{d.l_rel:g}: not proved over a write window: {self.reverifier.refusal}')
        poll, prev = self.last_poll, self.prev_poll
        if poll is None or prev is None or prev.session != poll.session:
            return 'no two polls of the device yet in this session'
        age = time.time() - poll.time
        if age > self.window or poll.latency > self.window:
            return (f'the device is too slow: the latest poll is {age:.3f} s old, took '
                    f'{poll.latency:.3f} s (window {self.window:g} s): refused, not applied late')
        return None

    def _reference(self, poll, prev):
        """``(reference, quantisation, None)`` the window box starts from, or ``(None, None,
        why)``: the setpoint 704 holds; when it holds none (disabled, the device's own
        reference) the device must be at rest and the polled state is taken as the
        reference, the box widened by ``rest_tolerance``."""
        ref = poll.setpoint
        if ref[0] is not None and ref[1] is not None:
            if self._delayed(poll):
                got = poll.snapshot.command_reference
                if any(abs(a - b) > 2.0 * q for a, b, q in zip(got, ref, self.quantisation)):
                    return None, None, (
                        f'704 holds [{ref[0]:g}, {ref[1]:g}], the command in force was computed '
                        f'under [{got[0]:g}, {got[1]:g}] (a write not in force yet): the '
                        'reference until the switch is not known: retry')
            return (float(ref[0]), float(ref[1])), self.quantisation, None
        if self._delayed(poll):
            # the snapshot says the reference the command in force was computed with: the
            # device's own, in force (no write of the suite's is) until the switch
            return None, self.quantisation, None
        dp, dq = abs(poll.reading.p - prev.reading.p), abs(poll.reading.q - prev.reading.q)
        if dp > self.rest_tol[0] or dq > self.rest_tol[1]:
            return None, None, (
                f'704 holds no setpoint (the reference in force is the device\'s own, not '
                f'known) and the device is not at rest (P, Q moved {dp:.3g} W, {dq:.3g} var '
                f'between two polls; tolerance {list(self.rest_tol)})')
        r = poll.reading
        q = (self.quantisation[0] + self.rest_tol[0], self.quantisation[1] + self.rest_tol[1])
        return (float(r.p), float(r.q)), q, None

    def _delayed(self, poll) -> bool:
        """True when the window starts from the poll's snapshot under a delay."""
        return bool(self.device.delay) and poll is not None and poll.snapshot is not None

    def _handle(self, order, msg_run_id: int) -> bool:
        """Refuse, or re-verify, write and ack ``order``; True if a write was attempted."""
        why = self._precheck(order)
        if why is not None:
            self._ack(order, msg_run_id, False, why)
            return False
        poll, prev = self.last_poll, self.prev_poll
        try:
            pw, qw = self.link.quantised(order.p_ref, order.q_ref)
        except SunSpecError as exc:
            self._ack(order, msg_run_id, False, f'cannot be written: {exc}')
            return False
        reference, quant, why = self._reference(poll, prev)
        if why is not None:
            self._ack(order, msg_run_id, False, why, written=(pw, qw))
            return False
        ts = float(self.device.ts)
        window = self.meter.bound
        r = poll.reading
        snap = poll.snapshot if self._delayed(poll) else None
        ok, reason, cert = self.reverifier.verify(
            order, run_id=self.run_id, step=self._rel(poll.step), x=(r.p, r.q), vg=r.vg,
            reference=reference, window=window, x_ref=(pw, qw), quantisation=quant,
            command=None if snap is None else (snap.command_x, snap.command_reference))
        if not ok:
            over = 'none' if order.window is None else f'{order.window} periods'
            self._ack(order, msg_run_id, False, f'refused by re-verification of the written '
                      f'value [{pw:g}, {qw:g}] over the write window (the certificate\'s: '
                      f'{over}; measured: {window} periods): {reason}', cert, (pw, qw))
            return False
        proved = int(order.window)     # what was re-proved: >= window (reverify_window)
        elapsed = time.monotonic() - poll.mono + self.link.last_write_latency
        late = self.device.write_delay          # the device file: periods after the next one
        if wall_span(elapsed, ts) + late > proved + 1 or time.time() - poll.time > self.window:
            self._ack(order, msg_run_id, False, f'the device is too slow: {elapsed * 1e3:.1f} ms '
                      f'from the poll to the expected end of the write (and a write delay of '
                      f'{late} periods), beyond the proved window of {proved} periods of '
                      f'{ts * 1e3:g} ms: refused, not applied late', cert, (pw, qw))
            return False
        res = self.link.write_setpoint(order.p_ref, order.q_ref)
        wall = time.monotonic() - poll.mono
        if res.outcome != APPLIED:
            self._ack(order, msg_run_id, False, f'{res.outcome}: {res.reason}', cert,
                      (res.p_written, res.q_written), outcome=res.outcome)
            return True
        self.written = (res.p_written, res.q_written)
        span = (res.readback_step - poll.step if res.readback_step is not None and
                poll.step is not None else wall_span(wall, ts)) + late
        inside = self.meter.observe(span, proved)
        self._publish_window(force=True)
        # applied_step: the polled step the re-verification started from (a recorded
        # measurement: the audit re-certifies from it); the device's own first step of the
        # new reference (vendor model ApplStep) lies within the window after it
        where = (f'applied at device step {res.device_step} (session step '
                 f'{res.device_step - (self.step0 or 0)}), re-verified from the poll of '
                 f'session step {self._rel(poll.step)}') if res.device_step is not None \
            else f'applied, re-verified from the poll of session step {self._rel(poll.step)}'
        where += (f'; write window: in force within {span} periods of the poll (measured, '
                  f'poll to read-back), proved over {proved}; {wall * 1e3:.1f} ms from the '
                  'poll to the read-back')
        if not inside:
            where = (f'applied OUTSIDE the proved window: the write may have taken effect '
                     f'{span} periods after the poll, the proof covers {proved}; ' + where)
            self.get_logger().error(where)
        self._ack(order, msg_run_id, True, where, cert, (res.p_written, res.q_written),
                  poll.step)
        return True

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
        elif self.meter.breaches:
            ds.level = DiagnosticStatus.WARN
            ds.message = (f'{self.meter.breaches} write(s) took effect beyond the window they '
                          f'were proved over (measured window now {self.meter.bound} periods)')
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
                  ('write_window_periods', self.meter.bound),
                  ('write_window_min', self.meter.minimum),
                  ('write_span_last', self.meter.last), ('write_span_max', self.meter.largest),
                  ('writes_measured', self.meter.writes),
                  ('window_breaches', self.meter.breaches),
                  ('last_error', self.link.last_error))
        ds.values = [KeyValue(key=k, value=str(val)) for k, val in values]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [ds]
        self._pub_diag.publish(arr)


    def _publish_window(self, force: bool = False) -> None:
        """``write_window``: the window certificates must cover and the reference 704 holds
        (at every change; ``force``: also unchanged, the 1 Hz refresh)."""
        poll = self.last_poll
        if poll is None or not self.link.connected:
            return
        ref = poll.setpoint
        known = ref[0] is not None and ref[1] is not None
        snap = poll.snapshot if self._delayed(poll) else None
        state = (self.run_id, self.meter.bound, self.meter.writes, known,
                 tuple(ref) if known else None, self.quantisation,
                 None if snap is None else poll.step)       # a delay: every poll
        if not force and state == self._window_sent:
            return
        self._window_sent = state
        msg = WriteWindow()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = 'sunspec'
        msg.run_id = self.run_id
        msg.step = self._rel(poll.step)
        msg.ts = float(self.device.ts)
        msg.window_steps = int(self.meter.bound)
        msg.window_min = int(self.meter.minimum)
        msg.measured_last = int(self.meter.last)
        msg.measured_max = int(self.meter.largest)
        msg.writes = int(self.meter.writes)
        msg.reference_known = bool(known)
        msg.reference = [float(ref[0]), float(ref[1])] if known else [math.nan, math.nan]
        msg.quantisation = [float(v) for v in self.quantisation]
        msg.command_known = snap is not None
        nan2 = [math.nan, math.nan]
        msg.command_x = nan2 if snap is None else [float(v) for v in snap.command_x]
        msg.command_reference = nan2 if snap is None else \
            [float(v) for v in snap.command_reference]
        self._pub_window.publish(msg)


def main(args=None) -> int:
    return run_node(DriverNode, args, specs=SPECS, name='driver')


if __name__ == '__main__':
    raise SystemExit(main())
