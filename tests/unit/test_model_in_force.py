"""The model a certificate proves, through the suite (issue 22 item 4), ROS-free parts.

* ``plant.uncertainty.*`` / ``control.delay`` values -> the box and delay
  (:func:`inv_core.loop_model_from`), each bad value refused naming its parameter;
* the controller's core (:class:`inv_control.LoopModel`, :class:`Reverifier`) refuses a
  certificate of another model than the one in force, and re-proves under the model in
  force (the robust certificate, not the nominal one);
* the signed setpoint covers the model: version 1 bytes for the nominal model, version 2
  with the box and the delay otherwise, and a setpoint whose model was changed after
  signing does not verify;
* the admission core certifies under the declared model; the dispatcher's per-inverter
  model; the bag's re-certification re-proves under the recorded model; a scenario's
  ``true_plant`` and ``uncertainty``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.signed import SETPOINT, SETPOINT_MODEL, SetpointFields, sign, signed_bytes
from inv_auth.verifiers import SetpointVerifier
from inv_certificate import PlantUncertainty, certify
from inv_control import LoopModel, MeasuredState, Reverifier, SetpointOrder
from inv_core import PlantParams, loop_model_from, model_box
from inv_core.defaults import DEFAULT_GAIN

P = PlantParams()
K = np.reshape(DEFAULT_GAIN, (2, 2))
TS = 1e-3
L10 = ((P.r, P.r), (P.l * 0.9, P.l * 1.1), None)      # L +- 10 %, R exact
#: admitted by the exact certificate from the origin, rejected for L in [3.6, 4.4] mH
EXACT_ONLY = (1900.0, -250.0)
ROBUST_OK = (1400.0, -200.0)


# ------------------------------------------------------------------ parameters
def test_unset_bounds_are_the_nominal_plant_and_all_unset_is_no_box():
    assert loop_model_from({}, P) == (None, 0)
    assert loop_model_from({'plant.uncertainty.l_lo': P.l * 0.9,
                            'plant.uncertainty.l_hi': P.l * 1.1}, P) == (L10, 0)
    box, _ = loop_model_from({'plant.uncertainty.omega_lo': 310.0,
                              'plant.uncertainty.omega_hi': 318.0}, P)
    assert box == ((P.r, P.r), (P.l, P.l), (310.0, 318.0))
    # the nominal values written out are the nominal plant: no box
    assert model_box(P, r=(P.r, P.r), l=(P.l, P.l)) is None
    assert loop_model_from({'control.delay': 1}, P) == (None, 1)


@pytest.mark.parametrize('values,words', [
    ({'plant.uncertainty.l_lo': 0.005, 'plant.uncertainty.l_hi': 0.004}, 'l_lo = 0.005 H exceeds'),
    ({'plant.uncertainty.l_lo': 0.005}, 'exceeds plant.uncertainty.l_hi = 0.004 H'),
    ({'plant.uncertainty.r_hi': -1.0}, 'plant.uncertainty.r_hi must be a finite number >= 0'),
    ({'plant.uncertainty.r_lo': math.nan}, 'plant.uncertainty.r_lo must be a finite number'),
    ({'plant.uncertainty.l_hi': '0.004'}, 'plant.uncertainty.l_hi must be a finite number'),
    ({'control.delay': 2}, 'control.delay must be one of [0, 1]'),
    ({'control.delay': True}, 'control.delay must be one of [0, 1]'),
])
def test_a_bad_model_parameter_is_refused_naming_it(values, words):
    with pytest.raises(ValueError) as exc:
        loop_model_from(values, P)
    assert words in str(exc.value), str(exc.value)


@pytest.mark.parametrize('kw,words', [
    (dict(delay=1), 'control.delay = 1 needs a finite grid.rate'),
    (dict(uncertainty=((0.1, 0.05), (P.l, P.l), None)), 'plant.uncertainty'),
    (dict(delay=3, grid_rate=100.0), 'control.delay must be one of'),
])
def test_a_loop_model_no_certificate_proves_is_refused_with_the_reason(kw, words):
    with pytest.raises(ValueError) as exc:
        LoopModel.build(P, K, TS, **kw)
    assert words in str(exc.value), str(exc.value)


# ------------------------------------------------------------------ the controller's core
def _order(ref, **kw):
    base = dict(p_ref=float(ref[0]), q_ref=float(ref[1]), start_step=5, run_id=1,
                certificate_id='c-1', admitted=True, gain=tuple(np.ravel(K)), ts=TS, params=P,
                pairing_token='pair')
    base.update(kw)
    return SetpointOrder(**base)


def _rv(**kw):
    return Reverifier(LoopModel.build(P, K, TS, **kw), pairing_token='pair')


STATE = MeasuredState(5, 0.0, 0.0, 110.0, 1)


@pytest.mark.parametrize('in_force,order_model', [
    (dict(uncertainty=L10), dict()),                                   # nominal certificate
    (dict(), dict(uncertainty=L10)),                                   # robust on a nominal loop
    (dict(uncertainty=L10), dict(uncertainty=((P.r, P.r), (P.l * 0.95, P.l * 1.05), None))),
    (dict(delay=1, grid_rate=100.0), dict()),                          # delay not proved
    (dict(grid_rate=100.0), dict(delay=1)),
])
def test_a_certificate_of_another_model_is_refused_and_nothing_applied(in_force, order_model):
    v = _rv(**in_force).check(_order((500.0, 0.0), **order_model), STATE)
    assert not v.ok and v.certificate is None, v
    assert 'certificate proves another plant model' in v.reason and 'not applied' in v.reason


def test_the_re_verification_is_the_robust_proof_of_the_model_in_force():
    # the exact model admits it, the box does not: the controller refuses it from the state
    assert certify(P, EXACT_ONLY, (0.0, 0.0), K, ts=TS).admitted
    v = _rv(uncertainty=L10).check(_order(EXACT_ONLY, uncertainty=L10), STATE)
    assert not v.ok and v.certificate is not None, v
    assert v.certificate.uncertainty == L10 and not v.certificate.admitted
    assert v.certificate.witness.plant is not None
    ok = _rv(uncertainty=L10).check(_order(ROBUST_OK, uncertainty=L10), STATE)
    assert ok.ok and ok.certificate.uncertainty == L10, ok.reason


def test_a_delayed_loop_is_re_proved_with_its_delay_under_the_envelope():
    m = dict(delay=1, grid_rate=100.0)
    v = _rv(**m).check(_order((500.0, 0.0), delay=1), STATE)
    assert v.ok, v.reason
    assert v.certificate.delay == 1 and v.certificate.envelope is not None


@pytest.mark.parametrize('model, order_model', [
    (dict(delay=1, grid_rate=100.0), dict(delay=1)),
    (dict(uncertainty=L10), dict(uncertainty=L10)),
    (dict(uncertainty=L10, delay=1, grid_rate=100.0), dict(uncertainty=L10, delay=1)),
])
def test_a_model_with_sensor_noise_is_re_proved_with_it(model, order_model):
    """A box, a delay or both with sensor noise: the re-verification proves it with the noise
    and the state box around the measurement."""
    noise = (1.0, 1.0, 0.0)
    v = _rv(noise=noise, **model).check(_order((500.0, 0.0), **order_model), STATE)
    assert v.ok, v.reason
    c = v.certificate
    assert c.delay == order_model.get('delay', 0)
    assert c.uncertainty == order_model.get('uncertainty')
    assert c.noise == noise and c.x0_box == (1.0, 1.0), c


# ------------------------------------------------------------------ the signed bytes
def _fields(**kw):
    return SetpointFields.single(p_ref=1400.0, q_ref=-200.0, namespace='/inverter',
                                 pairing_token='pair', certificate_id='c-1', admitted=True,
                                 run_id=1, start_step=5, gain=tuple(np.ravel(K)), ts=TS,
                                 params=P, sequence=7, stamp_ns=time.time_ns(), **kw)


def test_the_nominal_model_signs_version_1_and_any_other_version_2():
    key = ed25519.Ed25519PrivateKey.from_private_bytes(bytes(range(32)))
    nominal, robust = sign(key, _fields()), sign(key, _fields(uncertainty=L10))
    delayed = sign(key, _fields(delay=1))
    assert nominal.fields.signed_layout is SETPOINT and SETPOINT.version == 1
    assert robust.fields.signed_layout is SETPOINT_MODEL and SETPOINT_MODEL.version == 2
    b1 = signed_bytes(nominal.fields, nominal.key_id)
    b2 = signed_bytes(robust.fields, robust.key_id)
    assert b1[:len(b'INV-SUITE/SETPOINT') + 3] != b2[:len(b'INV-SUITE/SETPOINT') + 3]
    assert signed_bytes(delayed.fields, delayed.key_id) != b1


@pytest.mark.parametrize('signed_kw,changed_kw', [
    (dict(uncertainty=L10), dict(uncertainty=None)),                        # box dropped
    (dict(), dict(uncertainty=L10)),                                        # box added
    (dict(uncertainty=L10), dict(uncertainty=((P.r, P.r), (P.l * 0.5, P.l * 1.5), None))),
    (dict(delay=1), dict(delay=0)),
    (dict(), dict(delay=1)),
])
def test_a_setpoint_whose_model_changed_after_signing_does_not_verify(signed_kw, changed_kw):
    key = ed25519.Ed25519PrivateKey.generate()
    s = sign(key, _fields(**signed_kw))
    ver = SetpointVerifier(key.public_key(), 5.0, namespace='/inverter', pairing_token='pair')
    assert ver.verify(s.fields, s.key_id, s.signature, time.time_ns(), consume=False) is None
    forged = dataclasses.replace(s.fields, **changed_kw)
    why = ver.verify(forged, s.key_id, s.signature, time.time_ns(), consume=False)
    assert why is not None and why.code == 'bad_signature', why


# ------------------------------------------------------------------ admission, fleet, bags
def test_the_admission_core_certifies_under_the_declared_model():
    from inv_admission.admission import Admission, AdmissionConfig, validate_config
    cfg = AdmissionConfig(params=P, gain=tuple(np.ravel(K)), ts=TS, uncertainty=L10,
                          max_age_s=3600.0)
    adm = Admission(cfg)
    adm.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    out = adm.request(*EXACT_ONLY, now_s=0.0)
    assert not out.refused and not out.admitted, out
    assert out.certificate.uncertainty == L10
    ok = adm.request(*ROBUST_OK, now_s=0.0)
    assert ok.admitted and ok.scheduled and ok.certificate.uncertainty == L10, ok
    errs = validate_config(dataclasses.replace(cfg, delay=1))
    assert any('control.delay = 1 needs a finite grid.rate' in e for e in errs), errs
    # the box, the delay and sensor noise together are certified (docs/certificate.md)
    assert not validate_config(dataclasses.replace(cfg, delay=1, grid_rate=100.0,
                                                   noise=(1.0, 0.0, 0.0)))
    assert not validate_config(dataclasses.replace(cfg, noise=(1.0, 0.0, 0.0)))
    # the box with sensor noise: the reverification proves it (noise and the state box)
    noisy = Admission(dataclasses.replace(cfg, noise=(1.0, 1.0, 0.0)))
    noisy.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    got = noisy.request(*ROBUST_OK, now_s=0.0)
    assert got.certificate.uncertainty == L10 and got.certificate.noise == (1.0, 1.0, 0.0), got


def test_the_dispatcher_proves_each_share_under_the_fleet_s_box():
    from types import SimpleNamespace
    from inv_fleet.dispatcher_node import fleet_unit, fleet_unit_model
    spec = SimpleNamespace(name='inv1', params=P, gain=tuple(np.ravel(K)))
    v = {'plant.uncertainty.l_lo': P.l * 0.9, 'plant.uncertainty.l_hi': P.l * 1.1}
    assert fleet_unit_model(v, spec) == (L10, 0)
    # a delay needs the envelope's finite rate (the certificate's reason, U at rest)
    with pytest.raises(ValueError, match=r"inverter 'inv1'.*needs a finite grid.rate.*123.9 V"):
        fleet_unit({'control.delay': 1}, spec, TS)
    u = fleet_unit({'control.delay': 1, 'grid.rate': 100.0}, spec, TS)
    assert (u.delay, u.grid_rate) == (1, 100.0), u
    with pytest.raises(ValueError, match="inverter 'inv1': its nominal plant"):
        fleet_unit_model({'plant.uncertainty.l_lo': 0.005, 'plant.uncertainty.l_hi': 0.006},
                         spec)
    from inv_fleet.fleet_model import Unit
    u = Unit(P, tuple(np.ravel(K)), TS, L10)
    assert u.model_kw()['uncertainty'].as_tuple() == L10


def test_recertify_re_proves_under_the_recorded_model():
    from inv_bag.recertify import proved_under, recertify
    c = certify(P, EXACT_ONLY, (0.0, 0.0), K, ts=TS, uncertainty=PlantUncertainty(*L10))
    assert proved_under(c)['uncertainty'].as_tuple() == L10
    dec = dict(seq=1, p=EXACT_ONLY[0], q=EXACT_ONLY[1], certificate=c, admitted=False)
    assert recertify([dec]).ok
    # the same record with its model dropped is the nominal decision: a mismatch
    nominal = dataclasses.replace(c, uncertainty=None)
    rep = recertify([dict(dec, certificate=nominal)])
    assert not rep.ok and 'decision differs' in ' '.join(rep.mismatches[0].problems)


def test_a_scenario_names_the_true_plant_and_the_box(tmp_path):
    from inv_bringup.scenario import load_scenario
    shipped = Path(__file__).parents[2] / 'ros_ws/src/inv_bringup/scenarios/robust.yaml'
    scn = load_scenario(shipped)
    assert scn.true_params.l == pytest.approx(P.l * 0.9) and scn.true_params.r == P.r
    box, delay = loop_model_from(scn.uncertainty, scn.params)
    assert box == ((P.r, P.r), (0.0036, 0.0044), None) and delay == 0
    # the true plant is a corner of the box, and the shipped requests are what they say
    assert box[1][0] == scn.true_params.l
    first, second = (r for r in scn.requests)
    assert certify(P, (first.p, first.q), (0.0, 0.0), K, ts=TS).admitted
    assert not certify(P, (first.p, first.q), (0.0, 0.0), K, ts=TS,
                       uncertainty=PlantUncertainty(*box)).admitted
    assert certify(P, (second.p, second.q), (0.0, 0.0), K, ts=TS,
                   uncertainty=PlantUncertainty(*box)).admitted
    bad = tmp_path / 'bad.yaml'
    bad.write_text('uncertainty: {l_lo: 0.005, l_hi: 0.004}\n')
    with pytest.raises(ValueError, match='uncertainty: plant.uncertainty.l_lo'):
        load_scenario(bad)
    bad.write_text('true_plant: {u_max: 120}\n')
    with pytest.raises(ValueError, match='true_plant: unknown key'):
        load_scenario(bad)


def test_a_recorded_setpoint_of_a_robust_certificate_verifies_in_the_bag_audit():
    """The setpoint message -> the recorder's record -> the signature audit: the model
    fields are in the record and the version-2 signature verifies; changed, it does not."""
    pytest.importorskip('rclpy')
    from inv_auth.signature_audit import verify_bag_signatures
    from inv_auth.signed import SetpointFields, read_fields, write_signature
    from inv_bag.bagdata import _setpoint_auth
    from inv_interfaces.msg import Setpoint
    from inv_ros.conversions import certificate_to_msg
    key = ed25519.Ed25519PrivateKey.generate()
    c = certify(P, ROBUST_OK, (0.0, 0.0), K, ts=TS, uncertainty=PlantUncertainty(*L10))
    m = Setpoint(start_step=5, run_id=1, pairing_token='pair')
    certificate_to_msg(c, m.certificate, cert_id='c-1', start_step=5)
    f = read_fields(SetpointFields, m, namespace='/inverter', sequence=3,
                    stamp_ns=time.time_ns())
    assert f.uncertainty == L10 and f.signed_layout is SETPOINT_MODEL
    write_signature(m, sign(key, f))
    rec = dict(_setpoint_auth(m), applied=True)
    assert rec['uncertainty'] == L10 and rec['delay'] == 0
    assert verify_bag_signatures([rec], admission_keys=key.public_key()).ok
    m.certificate.uncertainty = [0.12, 0.12, 0.0036, 0.0048, math.nan, math.nan]
    bad = dict(_setpoint_auth(m), applied=True)
    audit = verify_bag_signatures([bad], admission_keys=key.public_key())
    assert not audit.ok and audit.items[0].code == 'bad_signature', audit.summary()


def test_a_fleet_reservation_proves_its_share_under_the_declared_model():
    from inv_admission.admission import Admission, AdmissionConfig
    from inv_admission.planning import share_at
    adm = Admission(AdmissionConfig(params=P, gain=tuple(np.ravel(K)), ts=TS, uncertainty=L10,
                                    max_age_s=3600.0))
    adm.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    ok = share_at(adm, *ROBUST_OK, 'sampled', 20, plan=False)
    assert ok.status == 'direct' and ok.certificate.uncertainty == L10, ok
    planned = share_at(adm, *EXACT_ONLY, 'sampled', 20, plan=True)
    assert planned.certificate.uncertainty == L10, planned
    assert planned.status == 'planned', planned.reason      # proved under the box
    from inv_admission.planning import recheck_plan
    assert planned.certificate.verified and len(planned.plan.segments) > 1
    cert, why = recheck_plan(adm, planned.plan, adm.predict(20), 20)  # COMMIT: re-proved alike
    assert why is None and cert.uncertainty == L10, why
