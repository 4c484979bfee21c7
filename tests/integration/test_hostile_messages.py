"""Malformed messages on every topic of a running, recording suite (bytes no schema
decodes: empty, shorter than a header, random): every node keeps working (the loop steps,
a request is certified and applied, no violation), the recorder records each as it came,
and the bag stays readable: load_run skips and counts them, the audit passes."""

from __future__ import annotations

import random

import pytest
from waiting import wait_until

rclpy = pytest.importorskip('rclpy')
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from inv_bag.audit import audit  # noqa: E402
from inv_bag.bagdata import load_run  # noqa: E402
from inv_bringup.names import recorded_topics  # noqa: E402
from inv_bringup.suite import Suite, SuiteConfig  # noqa: E402

K = (0.08, 0.06, -0.02, 0.16)
PAYLOADS = [b'', b'\x00', b'\x00\x01\x00\x00', b'\x00\x01\x00\x00' + b'\xff' * 7,
            b'\x00\x01\x00\x00' + bytes(random.Random(1).randrange(256) for _ in range(300)),
            b'\x00\x01\x00\x00' + b'\xff\xff\xff\x7f' * 50]


def _msg_class(type_name):
    import importlib
    pkg, _, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


def test_malformed_messages_on_every_topic(ros_context, tmp_path):
    bag = tmp_path / 'hostile.mcap'
    cfg = SuiteConfig(gain=K, record=str(bag), max_measurement_age=3600.0,
                      grid={'kind': 'constant', 'vg': 110.0})
    topics = recorded_topics()
    with Suite(cfg, context=ros_context) as s:
        s.run_to(20)
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        pubs = {t: s.operator.create_publisher(_msg_class(ty), t, qos) for t, ty in topics.items()}
        assert wait_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()),
                          15.0)
        before = dict(s.recorder.counts())
        for p in pubs.values():
            for data in PAYLOADS:
                p.publish(data)
        # the recorder took every one of them, as it came
        assert wait_until(lambda: all(s.recorder.counts().get(t, 0) - before.get(t, 0)
                                      >= len(PAYLOADS) for t in topics), 30.0), \
            (before, s.recorder.counts())
        # every node still works: the loop steps, a request is certified and applied
        step = s.sim.sim.step
        s.run_to(step + 30)
        r = s.request(500.0, 0.0)
        assert r.scheduled, r.error or r.certificate.reason
        s.run_to(r.certificate.start_step + 50)
        assert s.controller.core.active[:2] == (500.0, 0.0)
        assert s.sim.sim.violation_count == 0
        assert s.spin.error is None
    run = load_run(bag, s.namespace)
    assert run.undecodable == {t: len(PAYLOADS) for t in topics}, run.undecodable
    assert len(run.truth['step']) > 50
    rep = audit(run)
    assert rep.ok, str(rep)
