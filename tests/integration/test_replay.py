"""./run replay: republishing, --recertify / --audit on a reference bag generated here
(a short lockstep Suite scenario with recording; no committed binary), deliberately
altered copies that the checks must flag, a truncated file, --recover."""

from __future__ import annotations

import math
import threading

import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

from inv_bag import integrity, mcap_bag as mb  # noqa: E402
from inv_bag.bagdata import load_run  # noqa: E402
from inv_bag.replay import main as replay_main  # noqa: E402
from inv_bringup.suite import TOPICS, Suite, SuiteConfig  # noqa: E402
from inv_ros.spin import SpinThread  # noqa: E402
from inv_interfaces.msg import Command, Decision, VoltageTruth  # noqa: E402

STEPS = 600
REQUESTS = [(50, 500.0, 0.0, '', False),        # admitted, applied at step 70
            (150, 900.0, 100.0, '', False),     # rejected (witness, suggestion)
            (250, 3000.0, -611.0, 'steady', True),
            (300, math.nan, 0.0, '', False),    # refused
            (350, 300.0, -200.0, '', False)]



@pytest.fixture(scope='module')
def reference_bag(tmp_path_factory):
    """A recorded lockstep run: every published message recorded (checked)."""
    bag = tmp_path_factory.mktemp('replay') / 'reference.mcap'
    cfg = SuiteConfig(stop_at_step=0, record=str(bag), max_measurement_age=3600.0,
                      grid={'kind': 'random_walk', 'sigma': 0.4, 'seed': 5})
    with Suite(cfg) as s:
        for step, p, q, mode, dry in REQUESTS:
            s.run_to(step)
            s.request(p, q, mode, dry)
        s.run_to(STEPS - 1)
        published = s.published()
        assert wait_until(lambda: all(s.recorder.counts().get(t, 0) >= n
                                 for t, n in published.items()))
    with integrity.open_bag(bag) as b:
        assert b.counts() == published
    return bag, published


def _rewrite(src, dst, alter=None, chunk_size=None):
    """Copy a bag message by message with BagWriter; ``alter(topic, msg_bytes) -> bytes``."""
    kw = {} if chunk_size is None else {'chunk_size': chunk_size}
    with integrity.open_bag(src) as b, mb.BagWriter(dst, **kw) as w:
        types = b.topics()
        ids = {t: w.add_topic(t, ty) for t, ty in types.items()}
        for topic, _ty, log_ns, pub_ns, data in b.messages():
            if alter is not None:
                data = alter(topic, data)
            w.write(ids[topic], data, log_ns, pub_ns)
    return dst


def _run(capsys, *argv):
    rc = replay_main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out + out.err


def test_recertify_and_audit_pass_on_the_reference(reference_bag, capsys):
    bag, published = reference_bag
    rc, out = _run(capsys, bag, '--audit')
    assert rc == 0, out
    assert 'recertify: 4 certified decisions re-run, 0 mismatches' in out
    assert '1 refused requests carry no certificate' in out
    assert 'recertify: PASSED' in out and 'audit: PASSED' in out
    n_cmd = published['/inverter/command']
    assert f'commands match the control law: {n_cmd} checked, 0 failures' in out
    applied = sum(d['scheduled'] for d in load_run(bag).decisions)
    assert applied >= 1
    assert f'applied setpoints took effect at their start_step: {applied} checked, 0 failures' in out


def _alter_decision(seq, change):
    def alter(topic, data):
        if topic != '/inverter/decisions':
            return data
        m = deserialize_message(data, Decision)
        if m.request_seq != seq:
            return data
        change(m)
        return serialize_message(m)
    return alter


def _bump_u_max(m):
    m.certificate.u_max_worst += 1e-3


def _flip_admitted(m):
    m.certificate.admitted = True
    m.admitted = True


def _scale_command(step, factor):
    def alter(topic, data):
        if topic != '/inverter/command':
            return data
        m = deserialize_message(data, Command)
        if m.step == step:
            m.u_p *= factor
        return serialize_message(m)
    return alter


def _violation_at(step):
    def alter(topic, data):
        if topic != '/inverter/truth':
            return data
        m = deserialize_message(data, VoltageTruth)
        if m.step == step:
            m.u_mag = m.u_max + 0.5
            m.violation = True
        return serialize_message(m)
    return alter


@pytest.mark.parametrize('alter, recertify_rc, needle', [
    pytest.param(_alter_decision(1, _bump_u_max), 1, 'u_max_worst differs', id='u_max_worst'),
    pytest.param(_alter_decision(2, _flip_admitted), 1, 'decision differs', id='admitted-flag'),
    pytest.param(_scale_command(200, 1.001), 0, 'the law gives', id='command-u_p'),
    pytest.param(_violation_at(400), 0, 'outside [104.5, 115.5] V', id='truth-violation'),
])
def test_altered_copies_are_flagged(reference_bag, tmp_path, capsys, alter, recertify_rc, needle):
    bag, _ = reference_bag
    bad = _rewrite(bag, tmp_path / 'altered.mcap', alter)
    rc, out = _run(capsys, bad, '--recertify')
    assert rc == recertify_rc, out
    rc, out = _run(capsys, bad, '--audit')
    assert rc == 1, out
    assert needle in out and 'FAILED' in out, out
    # an unaltered copy made the same way passes: the flag comes from the alteration
    same = _rewrite(bag, tmp_path / 'same.mcap')
    assert _run(capsys, same, '--audit')[0] == 0


def test_replay_republishes_every_recorded_message(reference_bag, ros_context, capsys):
    bag, published = reference_bag
    node = rclpy.create_node('replay_listener', context=ros_context)
    got = {t: 0 for t in TOPICS}
    lock = threading.Lock()

    def counter(topic):
        def cb(_data):
            with lock:
                got[topic] += 1
        return cb
    import importlib
    for t, ty in TOPICS.items():
        pkg, ns, name = ty.split('/')
        cls = getattr(importlib.import_module(f'{pkg}.{ns}'), name)
        node.create_subscription(cls, t, counter(t),
                                 QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE),
                                 raw=True)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    spin = SpinThread(ex).start()
    result = {}
    try:
        th = threading.Thread(target=lambda: result.update(
            rc=replay_main([str(bag), '--rate', '2', '--wait', '15'])))
        th.start()
        th.join(timeout=60.0)
        assert not th.is_alive() and result.get('rc') == 0
        assert wait_until(lambda: got == published), (got, published)
    finally:
        spin.stop()
        node.destroy_node()
    out = capsys.readouterr().out
    assert f'published {sum(published.values())} of {sum(published.values())} messages' in out
    assert f'/inverter/measurement' in out


def test_truncated_bag_is_named_and_recovered(reference_bag, tmp_path, capsys):
    bag, published = reference_bag
    small = _rewrite(bag, tmp_path / 'small_chunks.mcap', chunk_size=8 * 1024)
    data = small.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) * 2 // 3])
    for flags in ((), ('--recertify',), ('--audit',)):
        rc, out = _run(capsys, cut, *flags)
        assert rc == 3, out
        assert 'truncated MCAP file' in out and '--recover' in out
    rec = tmp_path / 'recovered.mcap'
    rc, out = _run(capsys, cut, '--recover', rec)
    assert rc == 0 and 'recovered' in out, out
    assert integrity.check_bag(rec).complete
    run = load_run(rec)
    total = sum(run.counts.values())
    assert 0 < total < sum(published.values())
    # what was recovered is the start of the run, unchanged, and still passes the audit
    assert run.counts['/inverter/measurement'] > STEPS // 3
    rc, out = _run(capsys, rec, '--audit')
    assert rc == 0, out


def test_a_real_time_recorded_run_audits_clean(tmp_path, capfd):
    """The operator session of issue 9 item 7 in small: the suite in real time with
    recording, one admitted setpoint; --audit must pass, counting any late step apart."""
    bag = tmp_path / 'rt.mcap'
    cfg = SuiteConfig(mode='realtime', executor='events', record=str(bag),
                      grid={'kind': 'random_walk', 'sigma': 0.05, 'seed': 2})
    with Suite(cfg) as s:
        assert wait_until(lambda: s.admission.core.latest is not None, 15.0)
        resp = s.request(500.0, 0.0)
        assert resp.admitted, resp
        start = s.admission.core.latest.step
        # bounded, observable: the run goes on well past the switch
        assert wait_until(lambda: s.sim.sim.step > start + 800, 30.0)
    run = load_run(bag)
    assert len(run.truth['step']) > 800
    rc, out = _run(capfd, bag, '--audit')   # capfd: EventsExecutor needs a real stderr
    assert rc == 0, out
    assert 'audit: PASSED' in out and 'applied commands:' in out
    assert 'true U of every applied command' in out
