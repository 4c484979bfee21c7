"""A device's write window through the suite, ROS-free parts (docs/device.md).

* the signed setpoint covers the window: version 3 bytes with it (versions 1 and 2 without
  it unchanged), and a window dropped, added or shortened after signing does not verify;
* the driver's re-verification (:func:`inv_control.reverification.reverify_window`, through
  :mod:`inv_driver.setpoint_check`) refuses a certificate without a window or with one shorter
  than the measured, re-proves over the certificate's window from the polled state, refuses
  plans and a device file's delay with the window certificate's reason;
* the driver's window meter; the admission core in ``write_window`` mode certifies from the
  box over the driver's window, waits for one, makes no plans.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.signed import (SETPOINT, SETPOINT_MODEL, SETPOINT_WINDOW, SetpointFields, sign,
                             signed_bytes)
from inv_auth.verifiers import SetpointVerifier
from inv_certificate.window import certify_window
from inv_control import SetpointOrder
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN

P = PlantParams()
K = tuple(DEFAULT_GAIN)
TS = 1e-3
Q = (0.05, 0.05)
STAMP = time.time_ns()


def _fields(**kw):
    kw.setdefault('stamp_ns', STAMP)
    return SetpointFields.single(p_ref=400.0, q_ref=-100.0, namespace='/inverter',
                                 pairing_token='pair', certificate_id='c-1', admitted=True,
                                 run_id=1, start_step=5, gain=K, ts=TS, params=P, sequence=7,
                                 **kw)


def test_a_window_signs_version_3_and_leaves_versions_1_and_2_unchanged():
    key = ed25519.Ed25519PrivateKey.from_private_bytes(bytes(range(32)))
    plain, model, win = (sign(key, _fields(**kw)) for kw in ({}, {'delay': 1}, {'window': 50}))
    assert plain.fields.signed_layout is SETPOINT and model.fields.signed_layout is SETPOINT_MODEL
    assert win.fields.signed_layout is SETPOINT_WINDOW and SETPOINT_WINDOW.version == 3
    assert SETPOINT_WINDOW.fields[:len(SETPOINT_MODEL.fields)] == SETPOINT_MODEL.fields
    b = signed_bytes(win.fields, win.key_id)
    assert b != signed_bytes(plain.fields, plain.key_id)
    assert signed_bytes(dataclasses.replace(win.fields, window=None), win.key_id) == \
        signed_bytes(plain.fields, plain.key_id), 'without a window the bytes are version 1'


@pytest.mark.parametrize('signed_kw,changed_kw', [
    (dict(window=50), dict(window=None)),        # window dropped: the exact switch claimed
    (dict(), dict(window=50)),                   # window added
    (dict(window=50), dict(window=49)),          # window shortened
])
def test_a_setpoint_whose_window_changed_after_signing_does_not_verify(signed_kw, changed_kw):
    key = ed25519.Ed25519PrivateKey.generate()
    s = sign(key, _fields(stamp_ns=time.time_ns(), **signed_kw))     # fresh: not expired
    ver = SetpointVerifier(key.public_key(), 5.0, namespace='/inverter', pairing_token='pair')
    assert ver.verify(s.fields, s.key_id, s.signature, time.time_ns(), consume=False) is None
    forged = dataclasses.replace(s.fields, **changed_kw)
    why = ver.verify(forged, s.key_id, s.signature, time.time_ns(), consume=False)
    assert why is not None and why.code == 'bad_signature', why


def _order(p_ref=400.0, q_ref=-100.0, **kw):
    base = dict(p_ref=p_ref, q_ref=q_ref, start_step=0, run_id=1, certificate_id='c-1',
                admitted=True, gain=K, ts=TS, params=P, pairing_token='pair', window=50)
    base.update(kw)
    return SetpointOrder(**base)


def _verifier(**kw):
    from inv_driver.setpoint_check import Reverifier
    return Reverifier(P, K, TS, pairing_token='pair', quantisation=Q, **kw)


def test_the_driver_re_proves_over_the_certificate_s_window_from_the_polled_state():
    rv = _verifier()
    x, ref = (380.0, -95.0), (400.0, -100.0)          # moving toward the reference in force
    ok, reason, cert = rv.verify(_order(800.0, -200.0), run_id=1, step=10, x=x, vg=110.0,
                                 reference=ref, window=40)
    assert ok, reason
    assert cert.window == (50, x, ref, Q), 'the proof is over the certificate\'s 50 periods'
    want = certify_window(P, (800.0, -200.0), x, ref, K, ts=TS, steps=50, quantisation=Q)
    assert (cert.x0, cert.x0_box, cert.margin_lower) == (want.x0, want.x0_box, want.margin_lower)


@pytest.mark.parametrize('order_kw,window,words', [
    (dict(window=None), 20, 'assumes the exact switch step'),
    (dict(window=19), 20, 'window of 19 control periods, the device\'s is 20'),
    (dict(segments=((0, (200.0, -50.0)), (30, (400.0, -100.0)))), 20, 'exact switch step'),
    (dict(admitted=False), 20, 'does not admit'),
    (dict(run_id=2), 20, 'run 2'),
])
def test_the_driver_refuses_what_its_window_proof_does_not_cover(order_kw, window, words):
    ok, reason, _ = _verifier().verify(_order(**order_kw), run_id=1, step=0, x=(0.0, 0.0),
                                       vg=110.0, reference=(0.0, 0.0), window=window)
    assert not ok and words in reason, reason


def test_a_setpoint_the_window_box_does_not_admit_is_refused_with_the_reason():
    # admitted from the exact state at a known switch, not from every state of the window
    # (the device 5 periods into a step from the origin toward the reference in force)
    from inv_certificate.domain import paper_domain
    from inv_certificate.plan_proof import predict_states
    ref = (2000.0, -300.0)
    x = tuple(map(float, predict_states(P, ((0, ref),), (0.0, 0.0), K, ts=TS, steps=5)[-1]))
    target = next(tuple(t) for t in paper_domain()[::13]
                  if certify_window(P, t, x, ref, K, ts=TS, steps=0).admitted
                  and not certify_window(P, t, x, ref, K, ts=TS, steps=50,
                                         quantisation=Q).admitted)
    ok, reason, cert = _verifier().verify(_order(*target), run_id=1, step=0, x=x, vg=110.0,
                                          reference=ref, window=50)
    assert not ok and 'over the write window' in reason and cert is not None, reason


def test_a_device_file_delay_is_refused_with_the_reason_of_certify():
    rv = _verifier(delay=1)
    ok, reason, _ = rv.verify(_order(delay=1), run_id=1, step=0, x=(0.0, 0.0), vg=110.0,
                              reference=(0.0, 0.0), window=50)
    assert not ok and 'write window needs a box of states around x0' in reason, reason
    assert 'delay=1' in reason, reason


def test_the_driver_re_proves_a_delay_from_the_snapshot_s_command_in_force():
    """Under a delay with a snapshot and an envelope: the delayed window certificate from the
    command in force (the same as certify_window's); without the snapshot refused with the
    reason; a certificate of the undelayed loop refused (another plant model)."""
    from inv_certificate.envelope import GridEnvelope
    from inv_certificate.window import CommandInForce
    q = (0.005, 0.005)
    rv = _verifier(delay=1, grid_rate=20.0, grid_measurement_error=0.01, snapshot=True)
    assert rv.refusal is None, rv.refusal
    x, cmd = (380.0, -95.0), ((375.0, -93.0), (400.0, -100.0))
    ok, reason, cert = rv.verify(_order(800.0, -200.0, delay=1), run_id=1, step=10, x=x,
                                 vg=110.0, reference=(400.0, -100.0), window=40,
                                 quantisation=q, command=cmd)
    assert ok, reason
    assert cert.delay == 1 and cert.window == (50, x, (400.0, -100.0), q)
    want = certify_window(P, (800.0, -200.0), x, (400.0, -100.0), K, ts=TS, steps=50,
                          quantisation=q, delay=1, command=CommandInForce(*cmd, q),
                          envelope=GridEnvelope(110.0, 20.0, 0, 0.01))
    assert (cert.x0, cert.x0_box, cert.margin_lower) == (want.x0, want.x0_box, want.margin_lower)
    ok, reason, _ = rv.verify(_order(800.0, -200.0, delay=1), run_id=1, step=10, x=x,
                              vg=110.0, reference=None, window=40, quantisation=q)
    assert not ok and 'the command in flight does too' in reason, reason
    ok, reason, _ = rv.verify(_order(800.0, -200.0), run_id=1, step=10, x=x, vg=110.0,
                              reference=(400.0, -100.0), window=40, quantisation=q,
                              command=cmd)
    assert not ok and 'another plant model' in reason, reason
    blind = _verifier(delay=1, grid_rate=20.0)
    assert 'SunSpec does not expose it' in blind.refusal, blind.refusal


def test_the_window_meter_is_the_largest_recent_span_and_counts_breaches():
    from inv_driver.write_window import WindowMeter, wall_span
    m = WindowMeter(20, history=3)
    assert (m.bound, m.writes, m.breaches) == (20, 0, 0)
    assert m.observe(12, proved=40) and m.bound == 20
    assert not m.observe(45, proved=40) and (m.bound, m.breaches, m.last) == (45, 1, 45)
    m.observe(3, 60), m.observe(4, 60), m.observe(5, 60)
    assert m.bound == 20 and m.largest == 5, 'the bound is over the recent spans only'
    assert wall_span(0.0, 1e-3) == 1 and wall_span(0.0101, 1e-3) == 12
    with pytest.raises(ValueError, match='least write window'):
        WindowMeter(-1)


def _admission(**kw):
    from inv_admission.admission import Admission, AdmissionConfig
    cfg = AdmissionConfig(params=P, gain=K, ts=TS, max_age_s=3600.0, write_window=True, **kw)
    adm = Admission(cfg)
    adm.on_measurement(100, 7, 380.0, -95.0, 110.0, 0.0)
    return adm


def test_the_admission_core_certifies_over_the_driver_s_window():
    adm = _admission()
    out = adm.request(800.0, -200.0, now_s=0.0)
    assert out.refused and 'no write window' in out.error, out
    assert adm.on_write_window(6, 50, (400.0, -100.0), Q) is None
    assert adm.request(800.0, -200.0, now_s=0.0).refused, 'a window of another session is used'
    assert adm.on_write_window(7, 50, (400.0, -100.0), Q) is None
    out = adm.request(800.0, -200.0, now_s=0.0)
    assert out.admitted and out.scheduled, out
    c = out.certificate
    assert c.window == (50, (380.0, -95.0), (400.0, -100.0), Q)
    want = certify_window(P, (800.0, -200.0), (380.0, -95.0), (400.0, -100.0), K, ts=TS,
                          steps=50, quantisation=Q)
    assert (c.x0, c.x0_box, c.margin_lower, c.margin_upper) == \
        (want.x0, want.x0_box, want.margin_lower, want.margin_upper)
    plan = adm.request(7000.0, -2000.0, now_s=0.0, plan=True)
    assert plan.plan is None and plan.plan_status in ('not_found', '') and not plan.admitted, plan
    assert adm.on_write_window(7, -1, None, Q).startswith('write window ignored')


def test_the_admission_core_refuses_a_delay_over_a_window_with_the_reason():
    """Without the command in force (a driver that publishes no snapshot's command) a delay
    over a window is refused with the reason."""
    adm = _admission(delay=1, grid_rate=100.0)
    adm.on_write_window(7, 50, (400.0, -100.0), Q)
    out = adm.request(800.0, -200.0, now_s=0.0)
    assert out.refused and 'the command in flight does too' in out.error, out


def test_the_admission_core_certifies_a_delay_over_the_window_from_the_command_in_force():
    """With the window's command in force (of the latest measurement's poll) the admission
    certifies the delayed window, the same certificate as certify_window's; a command of
    another poll is refused."""
    adm = _admission(delay=1, grid_rate=100.0)
    cmd = ((378.0, -94.0), (400.0, -100.0))
    assert adm.on_write_window(7, 5, (400.0, -100.0), Q, cmd, 99) is None
    out = adm.request(800.0, -200.0, now_s=0.0)
    assert out.refused and 'another poll' in out.error, out
    assert adm.on_write_window(7, 5, (400.0, -100.0), Q, cmd, 100) is None
    out = adm.request(450.0, -110.0, now_s=0.0)
    assert not out.refused, out.error
    c = out.certificate
    assert c.admitted and c.delay == 1 and c.window is not None, c.reason
    want = certify_window(P, (450.0, -110.0), (380.0, -95.0), (400.0, -100.0), K, ts=TS,
                          steps=5, quantisation=Q, command=adm.device_window.command,
                          **adm.window_assumptions())
    assert (c.admitted, c.x0, c.x0_box, c.margin_lower, c.margin_upper) == \
        (want.admitted, want.x0, want.x0_box, want.margin_lower, want.margin_upper)


def test_a_window_under_a_delay_carries_the_command_in_force_checked():
    from inv_admission.device_window import DeviceWindow
    dw = DeviceWindow.of(7, 50, None, Q, command=((390.0, -97.0), (400.0, -100.0)), step=12)
    assert dw.step == 12 and dw.command.x == (390.0, -97.0)
    assert dw.command.reference == (400.0, -100.0) and dw.command.quantisation == Q
    assert DeviceWindow.of(7, 50, None, Q).command is None
    for bad in (((1.0,), (2.0, 3.0)), ((1.0, float('nan')), (2.0, 3.0)), 'x', 5):
        with pytest.raises(ValueError):
            DeviceWindow.of(7, 50, None, Q, command=bad, step=12)
    with pytest.raises(ValueError, match='command step'):
        DeviceWindow.of(7, 50, None, Q, command=((1.0, 2.0), (3.0, 4.0)), step=-1)


def test_the_admission_core_certifies_a_plant_box_over_the_window():
    """With a plant box (a device file's uncertainty) the admission certifies over the window
    from the box of the states of every plant of it: the robust certificate, the same as
    certify_window's, and wider than the nominal window's."""
    from inv_certificate import PlantUncertainty
    box = PlantUncertainty.relative(P, r=0.3, l=0.1)
    adm = _admission(uncertainty=(box.r, box.l, None))
    assert adm.on_write_window(7, 50, (400.0, -100.0), Q) is None
    out = adm.request(800.0, -200.0, now_s=0.0)
    assert out.admitted and out.scheduled, out
    c = out.certificate
    assert c.uncertainty is not None, 'the certificate should say which box it proved'
    want = certify_window(P, (800.0, -200.0), (380.0, -95.0), (400.0, -100.0), K, ts=TS,
                          steps=50, quantisation=Q, uncertainty=box)
    assert (c.x0, c.x0_box, c.margin_lower) == (want.x0, want.x0_box, want.margin_lower)
    nominal = certify_window(P, (800.0, -200.0), (380.0, -95.0), (400.0, -100.0), K, ts=TS,
                             steps=50, quantisation=Q)
    assert c.x0_box[0] > nominal.x0_box[0], (c.x0_box, nominal.x0_box)


def test_the_grid_monitor_watches_a_window_certificate_from_its_poll():
    """A certificate over a write window assumes V_G within the envelope from the poll it was
    measured at: a ramp at 90 % of the declared rate from that poll is no break of it (the
    grid monitor anchored at the start step flagged it)."""
    adm = _admission(grid_rate=100.0)
    assert adm.on_write_window(7, 50, (400.0, -100.0), Q) is None
    out = adm.request(800.0, -200.0, now_s=0.0)
    assert out.admitted and out.scheduled, out
    for j in range(1, 60):
        adm.on_measurement(100 + j, 7, 380.0, -95.0, 110.0 + 0.09 * j, 0.0)
    st = adm.monitor.status
    assert st.level == 0 and not st.flagged, (st.level, st.flagged, st.message)
    # and a ramp beyond the rate is one
    for j in range(60, 70):
        adm.on_measurement(100 + j, 7, 380.0, -95.0, 110.0 + 0.09 * 59 + 0.5 * (j - 59), 0.0)
    assert adm.monitor.status.level == 2, 'a V_G faster than the declared rate was not flagged'
