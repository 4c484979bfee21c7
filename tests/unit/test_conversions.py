"""One encoding of a certificate in messages: typed fields, one converter each way.

Round trips Certificate -> inv_interfaces/Certificate -> Certificate through an
rclpy message and through the CDR bytes decoded by ``mcap_ros2``'s own dynamic
decoder (what bag readers get), for every mode and for admitted and rejected
certificates (witness or none, paper's solver fields).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from inv_core import PlantParams
from inv_certificate.certificate import Certificate, certify

pytest.importorskip('rclpy')
from rclpy.serialization import serialize_message  # noqa: E402
from inv_interfaces.msg import Certificate as CertificateMsg  # noqa: E402
from inv_ros.conversions import (certificate_from_msg, certificate_ref,  # noqa: E402
                                 certificate_to_msg)

P = PlantParams()
K = ((0.08, 0.06), (-0.02, 0.16))

CASES = [
    ((500.0, 0.0), (0.0, 0.0), 'sampled'),         # admitted
    ((900.0, 100.0), (0.0, 0.0), 'sampled'),       # rejected with a step witness
    ((3000.0, -611.0), (100.0, 5.0), 'sampled'),
    ((500.0, 0.0), (0.0, 0.0), 'steady'),          # steady-state binding (step None)
    ((50000.0, 0.0), (0.0, 0.0), 'steady'),        # steady-state witness
    ((500.0, 0.0), (0.0, 0.0), 'continuous'),      # grid_step ts/100
    ((500.0, 0.0), (0.0, 0.0), 'paper'),           # solver, statuses, multipliers
]


def _same(a, b) -> bool:
    """Equal plain values (NaN equals NaN; floats bit-for-bit otherwise)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    return type(a) is type(b) and a == b


def _mcap_decode(msg):
    """Decode the CDR bytes of ``msg`` with mcap_ros2's dynamic decoder (schema text)."""
    from mcap_ros2._dynamic import generate_dynamic
    from inv_bag.msg_schemas import schema_text
    name = 'inv_interfaces/msg/Certificate'
    decoders = generate_dynamic(name, schema_text(name))
    return decoders[name](serialize_message(msg))


@pytest.fixture(scope='module', params=CASES, ids=lambda c: f'{c[2]}-{c[0]}')
def cert(request):
    x_ref, x0, mode = request.param
    return certify(P, x_ref, x0, np.array(K), ts=1e-3, mode=mode)


@pytest.mark.parametrize('decode', ['rclpy', 'mcap_ros2'])
def test_round_trip(cert, decode):
    msg = certificate_to_msg(cert, CertificateMsg(), cert_id='abc-000001', start_step=42)
    src = msg if decode == 'rclpy' else _mcap_decode(msg)
    back = certificate_from_msg(src)
    assert isinstance(back, Certificate)
    assert _same(back.to_dict(), cert.to_dict()), (back.to_dict(), cert.to_dict())
    assert certificate_ref(src) == ('abc-000001', 42)


def test_every_dataclass_field_has_a_typed_field():
    from dataclasses import fields
    names = set(CertificateMsg.get_fields_and_field_types())
    assert 'json' not in names
    flat = {'binding': ('binding_step', 'binding_time', 'binding_vg', 'binding_limit'),
            'witness': ('has_witness', 'witness_step', 'witness_time', 'witness_vg',
                        'witness_u', 'witness_limit'),
            'window': ('has_window', 'window_steps', 'window_x', 'window_reference',
                       'window_quantisation')}
    for f in fields(Certificate):
        assert set(flat.get(f.name, (f.name,))) <= names, f.name
    assert {'uncertainty', 'delay', 'witness_plant'} <= names


from inv_certificate import GridEnvelope, PlantUncertainty  # noqa: E402

ROBUST = [
    # (x_ref, uncertainty, delay): admitted and rejected (with a plant witness) under a box,
    # with and without an omega band, and a delayed loop under an envelope
    ((500.0, 0.0), PlantUncertainty.relative(P, r=0.3, l=0.1), 0),
    ((1150.0, -75.0), PlantUncertainty.relative(P, l=0.1), 0),
    ((500.0, 0.0), PlantUncertainty.relative(P, l=0.05, omega=0.01), 0),
    ((500.0, 0.0), None, 1),
]


@pytest.mark.parametrize('decode', ['rclpy', 'mcap_ros2'])
@pytest.mark.parametrize('case', ROBUST, ids=lambda c: f'{c[0]}-{c[2]}-{c[1] is not None}')
def test_the_model_proved_round_trips(case, decode):
    x_ref, unc, delay = case
    env = GridEnvelope(110.0, 100.0, 20, 0.0) if delay else None
    cert = certify(P, x_ref, (0.0, 0.0), np.array(K), ts=1e-3, uncertainty=unc, delay=delay,
                   envelope=env)
    assert cert.uncertainty == (unc.as_tuple() if unc else None) and cert.delay == delay
    msg = certificate_to_msg(cert, CertificateMsg(), cert_id='m-1')
    back = certificate_from_msg(msg if decode == 'rclpy' else _mcap_decode(msg))
    assert _same(back.to_dict(), cert.to_dict()), (back.to_dict(), cert.to_dict())
    assert back.uncertainty == cert.uncertainty and back.delay == cert.delay
    if cert.witness is not None:
        assert back.witness.plant == cert.witness.plant


@pytest.mark.parametrize('decode', ['rclpy', 'mcap_ros2'])
def test_a_write_window_round_trips_and_its_absence_is_the_exact_switch(decode):
    from types import SimpleNamespace
    from inv_certificate.window import certify_window
    from inv_ros.conversions import window_from_msg
    cert = certify_window(P, (800.0, -200.0), (380.0, -95.0), (400.0, -100.0), np.array(K),
                          ts=1e-3, steps=50, quantisation=(0.05, 0.05))
    msg = certificate_to_msg(cert, CertificateMsg(), cert_id='w-1')
    assert msg.has_window and msg.window_steps == 50
    back = certificate_from_msg(msg if decode == 'rclpy' else _mcap_decode(msg))
    assert back.window == cert.window == (50, (380.0, -95.0), (400.0, -100.0), (0.05, 0.05))
    assert back.x0_box == cert.x0_box and _same(back.to_dict(), cert.to_dict())
    plain = certificate_to_msg(certify(P, (500.0, 0.0), (0.0, 0.0), np.array(K), ts=1e-3),
                               CertificateMsg(), cert_id='n')
    assert not plain.has_window and certificate_from_msg(plain).window is None
    assert window_from_msg(SimpleNamespace()) is None, 'recorded before the field: no window'
    msg.window_x = [math.nan, 0.0]
    with pytest.raises(ValueError, match='window_x'):
        certificate_from_msg(msg)


def test_a_nominal_message_and_one_without_the_model_fields_are_the_nominal_model():
    from types import SimpleNamespace
    cert = certify(P, (500.0, 0.0), (0.0, 0.0), np.array(K), ts=1e-3)
    msg = certificate_to_msg(cert, CertificateMsg(), cert_id='n')
    assert all(math.isnan(v) for v in msg.uncertainty) and msg.delay == 0
    back = certificate_from_msg(msg)
    assert back.uncertainty is None and back.delay == 0
    old = SimpleNamespace(**{n: getattr(msg, n) for n in msg.get_fields_and_field_types()
                             if n not in ('uncertainty', 'delay', 'witness_plant')})
    back = certificate_from_msg(old)
    assert back.uncertainty is None and back.delay == 0


@pytest.mark.parametrize('field,value', [('uncertainty', [0.1, 0.05, 1e-3, 1e-3, math.nan,
                                                          math.nan]),
                                         ('uncertainty', [0.1, 0.2, -1e-3, 1e-3, math.nan,
                                                          math.nan]),
                                         ('delay', 2)])
def test_a_bad_model_field_is_a_value_error(field, value):
    cert = certify(P, (500.0, 0.0), (0.0, 0.0), np.array(K), ts=1e-3)
    msg = certificate_to_msg(cert, CertificateMsg(), cert_id='x')
    setattr(msg, field, value)
    with pytest.raises(ValueError):
        certificate_from_msg(msg)


def test_a_bad_field_is_a_value_error():
    cert = certify(P, (500.0, 0.0), (0.0, 0.0), np.array(K), ts=1e-3)
    msg = certificate_to_msg(cert, CertificateMsg(), cert_id='x')
    msg.params.l = -1.0
    with pytest.raises(ValueError):
        certificate_from_msg(msg)
