"""The SunSpec driver node against the simulated device (in process; Modbus TCP on a free
localhost port, the test's own ROS domain and context).

A signed, certified setpoint reaches 704 in one write and the device's P, Q follow it with no
violation in the device's truth; pysunspec2 reads what the driver wrote. Faults: a device that
disconnects (refusals with the reason, ERROR on /diagnostics, reconnection with backoff, no
write of a proof from before the reconnection), Modbus exceptions, a device that ignores
writes (read-back mismatch), a slow device, a read-only driver, an unsigned setpoint. The
write window: certificates over the window the driver publishes (``write_window``), a
certificate without a window or with a shorter one refused, the device's own apply step
within the measured span, and a setpoint applied while the device is still moving.
"""

from __future__ import annotations

import threading

import pytest
from signing import sign_setpoint_msg
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from inv_certificate.certificate import certify  # noqa: E402
from inv_core import PlantParams  # noqa: E402
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS  # noqa: E402
from inv_device.config import DeviceConfig  # noqa: E402
from inv_device.device_server import DeviceServer  # noqa: E402
from inv_certificate import PlantUncertainty  # noqa: E402
from inv_certificate.envelope import GridEnvelope  # noqa: E402
from inv_certificate.window import CommandInForce, certify_window  # noqa: E402
from inv_interfaces.msg import Measurement, Setpoint, SetpointAck, WriteWindow  # noqa: E402
from inv_ros.conversions import certificate_to_msg  # noqa: E402
from inv_sunspec.client import SunSpecClient  # noqa: E402
from inv_sunspec.der import read_setpoint  # noqa: E402

RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
ACK_QOS = QoSProfile(depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL)


class Rig:
    def __init__(self, ctx, test_keys, *, read_only=False, window=0.2, cfg=None, device_file=''):
        from inv_driver.driver_node import DriverNode
        self.keys = test_keys
        self.dev = DeviceServer(cfg or DeviceConfig(), port=0).start()
        self.driver = DriverNode(context=ctx, parameter_overrides=[
            rclpy.parameter.Parameter('device.port', value=self.dev.port),
            rclpy.parameter.Parameter('poll_hz', value=50.0),
            rclpy.parameter.Parameter('read_only', value=read_only),
            rclpy.parameter.Parameter('window', value=window),
            rclpy.parameter.Parameter('backoff_min', value=0.05),
            rclpy.parameter.Parameter('backoff_max', value=0.4),
            rclpy.parameter.Parameter('device_file', value=str(device_file))])
        self.node = rclpy.create_node('driver_test', context=ctx)
        self.meas, self.acks, self.diags = [], [], []
        self.node.create_subscription(Measurement, '/inverter/measurement', self.meas.append,
                                      RELIABLE)
        self.node.create_subscription(SetpointAck, '/inverter/setpoint_ack', self.acks.append,
                                      ACK_QOS)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append, 10)
        self.windows = []
        self.node.create_subscription(WriteWindow, '/inverter/write_window', self.windows.append,
                                      QoSProfile(depth=1,
                                                 durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.pub = self.node.create_publisher(Setpoint, '/inverter/setpoint', RELIABLE)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.driver)
        self.ex.add_node(self.node)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._spin, daemon=True)
        self._t.start()
        assert wait_until(lambda: len(self.meas) >= 3, timeout=30), 'no measurement published'
        assert wait_until(lambda: self.windows, timeout=30), 'no write window published'
        assert wait_until(lambda: self.pub.get_subscription_count() >= 1, timeout=30)

    def _spin(self):
        while not self._stop.is_set():
            self.ex.spin_once(timeout_sec=0.05)

    def close(self):
        self._stop.set()
        self._t.join(5.0)
        self.ex.shutdown()
        self.driver.destroy_node()
        self.node.destroy_node()
        self.dev.stop()

    def send(self, p, q, cid, *, signed=True, run_id=None, admitted=None, segments=(),
             window='published', gain=DEFAULT_GAIN, uncertainty=None, delay=None):
        """Certify [p, q] as the admission node does against a device (over twice the window
        the driver publishes, from the latest measurement under the reference it publishes;
        ``window`` None: the exact switch step, a number: that window; ``delay`` a
        GridEnvelope rate and error: one period of delay from the command in force the window
        carries, with the measurement of its step), sign and publish."""
        m, w = self.meas[-1], self.windows[-1]
        if delay is not None:
            assert wait_until(lambda: self.windows[-1].command_known and any(
                x.step == self.windows[-1].step for x in self.meas[-50:]), timeout=30), \
                'no write window with the command in force and its measurement'
            w = self.windows[-1]
            m = next(x for x in reversed(self.meas) if x.step == w.step)
            ref = tuple(w.reference) if w.reference_known else None
            cert = certify_window(
                PlantParams(), (p, q), (m.p, m.q), ref, gain, ts=DEFAULT_TS,
                steps=2 * w.window_steps if window == 'published' else int(window),
                quantisation=tuple(w.quantisation), delay=1,
                command=CommandInForce(tuple(w.command_x), tuple(w.command_reference),
                                       tuple(w.quantisation)),
                envelope=GridEnvelope(m.vg, delay[0], 0, delay[1]))
        elif window is None:
            cert = certify(PlantParams(), (p, q), (m.p, m.q), gain, ts=DEFAULT_TS,
                           mode='sampled')
        else:
            ref = tuple(w.reference) if w.reference_known else (m.p, m.q)
            steps = 2 * w.window_steps if window == 'published' else int(window)
            cert = certify_window(PlantParams(), (p, q), (m.p, m.q), ref, gain,
                                  ts=DEFAULT_TS, steps=steps, quantisation=tuple(w.quantisation),
                                  uncertainty=uncertainty)
        msg = Setpoint()
        msg.start_step = int(m.step) + 1
        msg.run_id = int(m.run_id if run_id is None else run_id)
        certificate_to_msg(cert, msg.certificate, cert_id=cid, start_step=msg.start_step)
        if admitted is not None:
            msg.certificate.admitted = admitted
        from inv_interfaces.msg import PlanSegment
        msg.segments = [PlanSegment(start_step=k, p_ref=sp, q_ref=sq) for k, sp, sq in segments]
        if signed:
            sign_setpoint_msg(msg, self.keys.admission)
        self.pub.publish(msg)
        return cert

    def ack(self, cid):
        assert wait_until(lambda: any(a.certificate_id == cid for a in self.acks), timeout=30), \
            f'no ack for {cid}'
        return next(a for a in self.acks if a.certificate_id == cid)

    def diag(self, level):
        return wait_until(lambda: any(s.level == level for d in self.diags for s in d.status),
                          timeout=30)

    def registers(self):
        c = SunSpecClient('127.0.0.1', self.dev.port)
        c.connect()
        try:
            c.scan()
            return read_setpoint(c.read_model(704))
        finally:
            c.close()


@pytest.fixture
def rig_factory(ros_context, test_keys):
    made = []

    def make(**kw):
        r = Rig(ros_context, test_keys, **kw)
        made.append(r)
        return r
    yield make
    for r in made:
        r.close()


def test_a_certified_setpoint_reaches_the_device(rig_factory):
    r = rig_factory()
    m = r.meas[-1]
    assert m.header.frame_id == 'sunspec' and m.vg == pytest.approx(110.0, abs=0.02)
    cert = r.send(400.0, -100.0, 'ok')
    assert cert.admitted, cert.reason
    a = r.ack('ok')
    assert a.accepted, a.reason
    assert a.reason.startswith('applied at device step')
    assert (a.p_ref, a.q_ref) == (400.0, -100.0)
    assert r.registers() == (400.0, -100.0), 'our client reads another setpoint'
    import sunspec2.modbus.client as ss_client      # an independent SunSpec client
    d = ss_client.SunSpecModbusClientDeviceTCP(slave_id=1, ipaddr='127.0.0.1', ipport=r.dev.port,
                                               timeout=5)
    try:
        d.scan()
        m = d.models[704][0]
        m.read()
        got = (m.WSetEna.value, m.WSetMod.value, m.WSet.cvalue, m.VarSetEna.value,
               m.VarSetMod.value, m.VarSet.cvalue)
    finally:
        d.close()
    assert got == (1, 1, 400.0, 1, 4, -100.0), f'pysunspec2 reads {got}'
    assert wait_until(lambda: abs(r.meas[-1].p - 400.0) < 0.2 and abs(r.meas[-1].q + 100.0) < 0.2,
                      timeout=30), f'measured P, Q {r.meas[-1].p}, {r.meas[-1].q}'
    assert r.dev.loop.violation_count == 0
    assert r.dev.loop.applied[-1][1:] == (400.0, -100.0)
    # an inadmissible one leaves the registers untouched
    r.send(5000.0, 0.0, 'big')
    a = r.ack('big')
    assert not a.accepted
    assert r.registers() == (400.0, -100.0)
    assert len(r.dev.loop.applied) == 1
    assert r.diag(DiagnosticStatus.OK)


def test_unsigned_and_uncertified_setpoints_are_never_written(rig_factory):
    r = rig_factory()
    r.send(500.0, 0.0, 'unsigned', signed=False)
    a = r.ack('unsigned')
    assert not a.accepted and a.reason.startswith('not authorized'), a.reason
    r.send(500.0, 0.0, 'claims-no', admitted=False)
    a = r.ack('claims-no')
    assert not a.accepted and 'does not admit' in a.reason, a.reason
    assert r.dev.loop.applied == [] and r.registers() == (None, None)


def test_read_only_never_writes(rig_factory):
    r = rig_factory(read_only=True)
    r.send(500.0, 0.0, 'ro')
    a = r.ack('ro')
    assert not a.accepted and 'read-only' in a.reason
    assert r.dev.loop.applied == [] and r.registers() == (None, None)


def test_disconnect_backoff_and_no_write_of_an_old_proof(rig_factory):
    r = rig_factory()
    earlier_run = r.meas[-1].run_id
    r.dev.stop_server()
    assert r.diag(DiagnosticStatus.ERROR), 'no ERROR on /diagnostics while disconnected'
    err = [s for d in r.diags for s in d.status if s.level == DiagnosticStatus.ERROR][-1]
    assert err.message.startswith('disconnected')
    r.send(500.0, 0.0, 'while-down')
    a = r.ack('while-down')
    assert not a.accepted and 'disconnected' in a.reason, a.reason
    attempts = r.driver.link.attempts
    assert wait_until(lambda: r.driver.link.attempts >= attempts + 2, timeout=30)
    assert r.driver.link.backoff > r.driver.link.backoff_min, 'no backoff between attempts'
    r.dev.start_server()
    assert wait_until(lambda: r.meas[-1].run_id != earlier_run, timeout=30), 'no new session'
    r.send(500.0, 0.0, 'stale-proof', run_id=earlier_run)
    a = r.ack('stale-proof')
    assert not a.accepted and 'run' in a.reason, a.reason
    assert r.dev.loop.applied == []
    assert wait_until(lambda: len(r.meas) >= 2 and r.meas[-2].run_id == r.meas[-1].run_id)
    r.send(500.0, 0.0, 'fresh')
    assert r.ack('fresh').accepted, r.ack('fresh').reason


def test_modbus_exception_on_write_is_a_write_failure(rig_factory):
    r = rig_factory()
    r.dev.faults.write_exception = 4
    r.send(500.0, 0.0, 'exc')
    a = r.ack('exc')
    assert not a.accepted and a.reason.startswith('write failed') and 'exception 4' in a.reason
    assert r.dev.loop.applied == []


def test_a_device_ignoring_writes_is_a_read_back_refusal(rig_factory):
    r = rig_factory()
    r.dev.faults.ignore_writes = True
    r.send(500.0, 0.0, 'ignored')
    a = r.ack('ignored')
    assert not a.accepted and 'read-back mismatch' in a.reason, a.reason
    assert r.dev.loop.applied == []


def test_a_point_not_implemented_is_a_clear_refusal(rig_factory):
    r = rig_factory()
    with r.dev.lock:
        r.dev.bank.set_point(704, 'WSet_SF', None)
    assert wait_until(lambda: r.driver.link.m704 is not None
                      and r.driver.link.m704.raw('WSet_SF') is None, timeout=30)
    r.send(500.0, 0.0, 'no-sf')
    a = r.ack('no-sf')
    assert not a.accepted and 'cannot be written' in a.reason and 'not implemented' in a.reason, \
        a.reason
    assert r.dev.loop.applied == []


def test_a_value_out_of_the_register_range_is_refused_before_writing():
    from inv_driver.link import REFUSED, DeviceLink
    dev = DeviceServer(DeviceConfig(), port=0).start()
    link = DeviceLink('127.0.0.1', dev.port)
    try:
        assert link.ensure(), link.last_error
        res = link.write_setpoint(3e7, 0.0)       # int32 WSet with WSet_SF -2: 2.1e7 W at most
        assert res.outcome == REFUSED and 'does not fit' in res.reason, res
        assert dev.requests > 0 and dev.loop.applied == []
    finally:
        link.close()
        dev.stop()


def test_a_slow_device_is_refused_not_applied_late(rig_factory):
    r = rig_factory(window=0.05)
    r.dev.faults.slow_s = 0.03          # each request; a poll is 2-3 requests
    assert wait_until(lambda: r.driver.last_poll is not None and r.driver.last_poll.latency > 0.05,
                      timeout=30)
    r.send(500.0, 0.0, 'slow')
    a = r.ack('slow')
    assert not a.accepted and 'too slow' in a.reason, a.reason
    assert r.dev.loop.applied == []


def test_modbus_exception_on_read_is_an_error_and_a_refusal(rig_factory):
    r = rig_factory()
    r.dev.faults.read_exception = 6          # server device busy, to every read
    assert r.diag(DiagnosticStatus.ERROR), 'no ERROR on /diagnostics'
    err = [s for d in r.diags for s in d.status if s.level == DiagnosticStatus.ERROR][-1]
    assert 'exception 6' in err.message or 'SunS' in err.message, err.message
    r.send(500.0, 0.0, 'busy')
    a = r.ack('busy')
    assert not a.accepted and ('disconnected' in a.reason or 'poll failed' in a.reason), a.reason
    assert r.dev.loop.applied == []
    r.dev.faults.read_exception = 0
    assert wait_until(lambda: r.driver.link.connected, timeout=30), 'no reconnection'


@pytest.mark.parametrize('text,words', [
    ('delay: 1\n', 'needs a bound on the rate of V_G'),
    ('delay: 1\ngrid: {rate: 100.0}\n', 'SunSpec does not expose it'),
])
def test_a_loop_the_re_verification_does_not_cover_is_refused(rig_factory, tmp_path, text,
                                                               words):
    """A delay without a grid envelope, or without a snapshot of the command in force (a real
    device: SunSpec has none), is refused with the reason."""
    f = tmp_path / 'device.yaml'
    f.write_text(text)
    r = rig_factory(device_file=f)
    r.send(400.0, -100.0, 'uncovered')
    a = r.ack('uncovered')
    assert not a.accepted and 'delay 1' in a.reason and words in a.reason, a.reason
    assert r.dev.loop.applied == []


DELAY_FILE = 'delay: 1\nsnapshot: model_64900\ngrid: {rate: 20.0, measurement_error: 0.01}\n'


def test_a_device_with_a_delay_takes_the_delayed_window_certificate(rig_factory, tmp_path):
    """A device with one period of computation delay, its V_G moving (a 0.5 V sine at 5 Hz,
    16 V/s, within the file's 20 V/s): a certificate proved without the delay is refused
    (another plant model); the delayed window certificate from the snapshot (the state and
    the command in force of one step) is applied, read back, P, Q reach the target, twice
    (the second from the reference 704 holds), with no violation in the device's truth."""
    from inv_sunspec.device_file import load_device_file
    f = tmp_path / 'device.yaml'
    f.write_text(DELAY_FILE)
    cfg = DeviceConfig(device=load_device_file(f), vg_amplitude=0.5, vg_frequency=5.0)
    r = rig_factory(cfg=cfg, device_file=f)
    w = r.windows[-1]
    assert tuple(w.quantisation) == pytest.approx((0.005, 0.005)), 'the snapshot\'s Sn_SF -2'
    assert wait_until(lambda: r.windows[-1].command_known, timeout=30), \
        'the write window does not carry the command in force'
    r.send(400.0, -100.0, 'undelayed')
    a = r.ack('undelayed')
    assert not a.accepted and 'another plant model' in a.reason, a.reason
    assert r.dev.loop.applied == []
    for i, target in enumerate(((400.0, -100.0), (700.0, -150.0))):
        cert = r.send(*target, f'delayed-{i}', delay=(20.0, 0.01 + 0.5 * 1e-4 * 2 ** 0.5))
        assert cert.admitted and cert.delay == 1, cert.reason
        a = r.ack(f'delayed-{i}')
        assert a.accepted, a.reason
        assert a.certificate.delay == 1 and a.certificate.has_window, \
            'the re-verification is not the delayed window certificate'
        assert 'one period of delay' in a.certificate.reason, a.certificate.reason
        assert r.registers() == target, 'the device holds another setpoint'
        assert wait_until(lambda: abs(r.meas[-1].p - target[0]) < 1.0
                          and abs(r.meas[-1].q - target[1]) < 1.0, timeout=30), \
            f'measured P, Q {r.meas[-1].p}, {r.meas[-1].q}'
    assert len(r.dev.loop.applied) == 2
    t = r.dev.loop.truth
    assert max(t.vg) - min(t.vg) > 0.5, 'V_G did not move'
    assert r.dev.loop.violation_count == 0, 'a violation in the device\'s truth'


def test_a_device_with_a_plant_box_takes_only_a_certificate_of_that_box(rig_factory,
                                                                       tmp_path):
    """A device file with an R, L box: a certificate of the nominal plant is refused (another
    model), the robust one over the window (every plant of the box) is applied."""
    from inv_sunspec.device_file import load_device_file
    f = tmp_path / 'device.yaml'
    f.write_text('uncertainty: {r: 0.3, l: 0.1}\n')
    box = PlantUncertainty(*load_device_file(f).box())
    r = rig_factory(device_file=f)
    r.send(400.0, -100.0, 'nominal')
    a = r.ack('nominal')
    assert not a.accepted and 'another plant model' in a.reason, a.reason
    assert r.dev.loop.applied == []
    cert = r.send(400.0, -100.0, 'robust', uncertainty=box)
    assert cert.admitted and cert.uncertainty is not None, cert.reason
    a = r.ack('robust')
    assert a.accepted, a.reason
    assert wait_until(lambda: r.dev.loop.applied, timeout=10), 'the device never took it'
    assert r.registers() == (400.0, -100.0)


def test_a_measurement_point_not_implemented_is_an_error_and_a_refusal(rig_factory):
    r = rig_factory()
    with r.dev.lock:
        r.dev.bank.set_point(701, 'W_SF', None)
    assert wait_until(lambda: any(s.level == DiagnosticStatus.ERROR and 'W_SF' in s.message
                                  for d in r.diags for s in d.status), timeout=30), \
        'no ERROR naming W_SF on /diagnostics'
    r.send(400.0, -100.0, 'no-w')
    a = r.ack('no-w')
    assert not a.accepted and 'W_SF' in a.reason, a.reason
    assert r.dev.loop.applied == []


def test_the_quantised_value_is_certified_and_written(rig_factory):
    r = rig_factory()
    r.send(400.004, -99.996, 'fine')         # WSet_SF = VarSet_SF = -2: 400.00, -100.00
    a = r.ack('fine')
    assert a.accepted, a.reason
    assert (a.p_ref, a.q_ref) == (400.0, -100.0)
    assert tuple(a.certificate.x_ref) == (400.0, -100.0), 'the re-verification certified ' \
        f'{tuple(a.certificate.x_ref)}, not the written value'
    assert r.registers() == (400.0, -100.0)
    assert r.dev.loop.applied[-1][1:] == (400.0, -100.0)


def test_a_plan_is_refused_on_a_device(rig_factory):
    r = rig_factory()
    r.send(400.0, -100.0, 'plan', segments=((0, 200.0, -50.0), (30, 400.0, -100.0)))
    a = r.ack('plan')
    assert not a.accepted and 'plans need an exact switch step' in a.reason, a.reason
    assert r.dev.loop.applied == []


def test_the_write_window_is_measured_and_the_device_applies_within_it(rig_factory):
    r = rig_factory()
    w0 = r.windows[-1]
    assert w0.window_steps == w0.window_min == 50 and w0.writes == 0, w0
    assert tuple(w0.quantisation) == pytest.approx((0.05, 0.05)), 'W_SF = Var_SF = -1'
    assert not w0.reference_known, 'a fresh device holds no setpoint (704 disabled)'
    r.send(400.0, -100.0, 'win')
    a = r.ack('win')
    assert a.accepted, a.reason
    c = a.certificate
    assert c.has_window and c.window_steps >= 50, 'the re-verification has no write window'
    assert 'write window' in a.reason, a.reason
    assert wait_until(lambda: r.windows[-1].writes == 1 and r.windows[-1].reference_known,
                      timeout=30), 'the window after the write was not published'
    w1 = r.windows[-1]
    assert tuple(w1.reference) == (400.0, -100.0)
    span = w1.measured_last
    assert w1.window_steps == max(50, span)
    # the device's own first step of the write (its truth) lies in the measured window
    k_apply = r.dev.loop.applied[-1][0] - r.driver.step0
    assert 0 <= k_apply - a.applied_step <= span, (
        f'the device applied at session step {k_apply}, the poll was step {a.applied_step}, '
        f'the measured span {span}')


def test_certificates_without_a_window_or_with_a_shorter_one_are_refused(rig_factory):
    r = rig_factory()
    r.send(400.0, -100.0, 'exact', window=None)
    a = r.ack('exact')
    assert not a.accepted and 'exact switch step' in a.reason, a.reason
    r.send(400.0, -100.0, 'short', window=r.windows[-1].window_steps - 1)
    a = r.ack('short')
    assert not a.accepted and 'shorter window' in a.reason, a.reason
    assert r.dev.loop.applied == []


def test_a_setpoint_is_applied_while_the_device_is_moving(rig_factory, tmp_path):
    """Two setpoints back to back: the second is re-verified from a poll of the device still
    moving toward the first (the driver writes one setpoint per poll), over the window box
    of states under the first; the device's truth has no violation."""
    slow = tuple(0.3 * k for k in DEFAULT_GAIN)        # a slower loop: moves for ~0.1 s
    f = tmp_path / 'device.yaml'
    f.write_text(f'gain: [[{slow[0]!r}, {slow[1]!r}], [{slow[2]!r}, {slow[3]!r}]]\n')
    from inv_sunspec.device_file import load_device_file
    r = rig_factory(cfg=DeviceConfig(device=load_device_file(f)), device_file=f)
    pairs = (((400.0, -100.0), (600.0, -150.0)), ((300.0, -75.0), (500.0, -125.0)))
    for attempt in range(3):
        base = len(r.dev.loop.applied)
        a_ref, b_ref = pairs[attempt % 2]
        r.send(*a_ref, f'first-{attempt}', gain=slow)
        r.send(*b_ref, f'second-{attempt}', gain=slow)
        a, b = r.ack(f'first-{attempt}'), r.ack(f'second-{attempt}')
        assert a.accepted, a.reason
        assert b.accepted, b.reason
        assert len(r.dev.loop.applied) == base + 2
        k_b = r.dev.loop.applied[-1][0]
        t = r.dev.loop.truth
        moved = max(abs(t.p[k_b] - a_ref[0]), abs(t.q[k_b] - a_ref[1]))
        if moved > 2.0:
            break
    assert moved > 2.0, (f'the second setpoint found the device at rest in 3 attempts '
                         f'({moved:.3g} W / var from the first reference)')
    # the device's true state at the switch lies in the box the driver proved from
    c = b.certificate
    x_k = (t.p[k_b], t.q[k_b])
    assert c.has_window and all(abs(x_k[i] - c.x0[i]) <= c.x0_box[i] for i in (0, 1)), (
        f'the device switched at {x_k}, outside the proved box {list(c.x0)} +- '
        f'{list(c.x0_box)}')
    assert r.dev.loop.violation_count == 0, 'a violation in the device\'s truth'


def test_a_write_beyond_its_proved_window_is_said_counted_and_raises_the_window(rig_factory):
    """A device that applies a write 100 ms after it is sent (polls answered at once): the
    driver writes within the window of 50 periods of 1 ms it proved, the write lands about
    100 periods after the poll: the ack says so, /diagnostics warns, the window grows to the
    measured span, and a certificate over the old window is then refused."""
    r = rig_factory()
    r.dev.faults.slow_write_s = 0.1
    r.send(400.0, -100.0, 'late-window', window=50)
    a = r.ack('late-window')
    assert a.accepted and 'applied OUTSIDE the proved window' in a.reason, a.reason
    assert r.driver.meter.breaches == 1
    assert wait_until(lambda: any(s.level == DiagnosticStatus.WARN and 'beyond the window'
                                  in s.message for d in r.diags for s in d.status), timeout=30)
    assert wait_until(lambda: r.windows[-1].window_steps > 90, timeout=30), \
        'the window did not grow to the measured span'
    r.send(300.0, -75.0, 'old-window', window=50)
    a = r.ack('old-window')
    assert not a.accepted and 'shorter window' in a.reason, a.reason


def test_a_device_whose_writes_take_effect_later_has_a_wider_window(rig_factory, tmp_path):
    """A device file's write_delay (a write in force that many periods after the next control
    period; the simulated device plays it): the measured span includes it, and the device's
    own apply step (its truth) lies within it."""
    f = tmp_path / 'device.yaml'
    f.write_text('write_delay: 25\n')
    from inv_sunspec.device_file import load_device_file
    r = rig_factory(cfg=DeviceConfig(device=load_device_file(f)), device_file=f)
    r.send(400.0, -100.0, 'delayed-write')
    a = r.ack('delayed-write')
    assert a.accepted, a.reason
    assert wait_until(lambda: r.windows[-1].writes == 1, timeout=30)
    span = r.windows[-1].measured_last
    assert wait_until(lambda: r.dev.loop.applied, timeout=30), 'the device never applied it'
    k_apply = r.dev.loop.applied[-1][0] - r.driver.step0
    assert 25 <= k_apply - a.applied_step <= span, (
        f'the device applied {k_apply - a.applied_step} periods after the poll, the measured '
        f'span is {span} (with the write delay of 25)')


# alone: two setpoints a poll apart on a 1 kHz device, each re-proved over the delayed window
# within that window's 100 ms: on two busy cores the re-proof overruns it (refused as too slow)
@pytest.mark.alone
def test_a_delay_device_moving_switches_inside_the_box_it_was_proved_from(rig_factory,
                                                                         tmp_path):
    """Under a delay, two setpoints back to back on a slower loop: the second is re-verified
    from a snapshot of the device still moving toward the first; the device's true state and
    the state its command in force holds at the switch (its truth) lie in the proved box, and
    its truth has no violation."""
    import numpy as np
    from inv_core import feedforward_offset
    from inv_sunspec.device_file import load_device_file
    slow = tuple(0.3 * k for k in DEFAULT_GAIN)
    f = tmp_path / 'device.yaml'
    f.write_text(DELAY_FILE + f'gain: [[{slow[0]!r}, {slow[1]!r}], [{slow[2]!r}, {slow[3]!r}]]\n')
    dev = load_device_file(f)
    r = rig_factory(cfg=DeviceConfig(device=dev), device_file=f)
    env = (20.0, 0.01 + 0.5 * 1e-4 * 2 ** 0.5)
    # small steps: the box holds the state and the state the command in force holds (a
    # period behind), so its size is of the order of the step still under way
    pairs = (((100.0, -25.0), (200.0, -50.0)), ((150.0, -40.0), (250.0, -60.0)))
    moved = 0.0
    for attempt in range(10):
        base = len(r.dev.loop.applied)
        a_ref, b_ref = pairs[attempt % 2]
        r.send(*a_ref, f'first-{attempt}', gain=slow, delay=env)
        r.send(*b_ref, f'second-{attempt}', gain=slow, delay=env)
        a, b = r.ack(f'first-{attempt}'), r.ack(f'second-{attempt}')
        # two documented refusals that depend on timing only, then try again: the second
        # re-verified at a poll before the first write was in force (704 holds it, the
        # snapshot's command is of the reference before), or a re-proof slower than the
        # window on a loaded machine ("refused, not applied late")
        transient = ('a write not in force yet', 'too slow')
        if not (a.accepted and b.accepted):
            for ack in (a, b):
                assert ack.accepted or any(w in ack.reason for w in transient), ack.reason
            continue
        assert len(r.dev.loop.applied) == base + 2
        k_b = r.dev.loop.applied[-1][0]
        t = r.dev.loop.truth
        moved = max(abs(t.p[k_b] - a_ref[0]), abs(t.q[k_b] - a_ref[1]))
        if moved > 2.0:
            break
    assert moved > 2.0, (f'the second setpoint found the device at rest (or was refused) in '
                         f'10 attempts ({moved:.3g} W / var from the first reference)')
    c = b.certificate
    assert c.has_window and c.delay == 1
    wff = feedforward_offset(dev.plant, np.eye(2)).T
    ref = np.array([t.p_ref[k_b - 1], t.q_ref[k_b - 1]])
    w_held = wff @ ref - np.asarray(slow).reshape(2, 2) @ (
        np.array([t.p[k_b - 1], t.q[k_b - 1]]) - ref)
    held = np.linalg.solve(wff, w_held)
    for what, pt in (('state', (t.p[k_b], t.q[k_b])), ('held state', tuple(held))):
        assert all(abs(pt[i] - c.x0[i]) <= c.x0_box[i] for i in (0, 1)), (
            f'the device switched with its {what} at {pt}, outside the proved box '
            f'{list(c.x0)} +- {list(c.x0_box)}')
    assert r.dev.loop.violation_count == 0, 'a violation in the device\'s truth'


def test_a_delay_device_with_a_write_not_in_force_yet_is_refused(rig_factory, tmp_path):
    """Under a delay, a write that takes effect 150 periods later (the file's write_delay):
    a second setpoint re-verified while the first is not in force yet (704 holds it, the
    snapshot's command was computed under the reference before) is refused, not proved
    under the wrong reference."""
    from inv_sunspec.device_file import load_device_file
    f = tmp_path / 'device.yaml'
    f.write_text(DELAY_FILE + 'write_delay: 150\n')
    r = rig_factory(cfg=DeviceConfig(device=load_device_file(f)), device_file=f)
    env = (20.0, 0.01 + 0.5 * 1e-4 * 2 ** 0.5)
    pairs = (((100.0, -25.0), (150.0, -40.0)), ((50.0, -10.0), (120.0, -30.0)))
    for attempt in range(3):        # the second poll comes within 150 periods of the first
        a_ref, b_ref = pairs[attempt % 2]
        r.send(*a_ref, f'first-{attempt}', delay=env, window=300)
        r.send(*b_ref, f'second-{attempt}', delay=env, window=300)
        a, b = r.ack(f'first-{attempt}'), r.ack(f'second-{attempt}')
        assert a.accepted, a.reason
        if not b.accepted:
            break
        # a loaded machine: the second poll came after the first took effect (then proved
        # under the reference in force); the next attempt after this one has landed
        assert wait_until(lambda: len(r.dev.loop.applied) >= 2 * (attempt + 1), timeout=30)
    assert not b.accepted and 'a write not in force yet' in b.reason, b.reason
    assert r.registers() == a_ref, 'the refused setpoint reached the device'
    assert r.dev.loop.violation_count == 0
