"""Issue 20 item 1: each reproducer of a raw exception, a hang or a silent truncation in the
public API of the cores, and what it returns now (a CertificateError, a ValueError where
the entry point documents one, or a refusal), plus the accepted forms (integral floats,
numpy integers, subnormal rates) and their results against independent references.

g = (1000.0, -100.0), K0 the shipped gain, P paper Table I (as in the issue).
"""

from __future__ import annotations

import math
import time
from decimal import Decimal

import numpy as np
import pytest

from inv_admission.admission import Admission, AdmissionConfig
from inv_certificate import (CertificateError, GridEnvelope, SensorNoise, certify,
                             plan_certificate, plan_transition)
from inv_certificate import plan as _plan
from inv_certificate.plan import predict_states
from inv_control import Controller, SetpointOrder
from inv_core import PlantParams, closed_loop_matrix
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

P = PlantParams()
K0 = np.array(DEFAULT_GAIN).reshape(2, 2)
G = (1000.0, -100.0)
HUGE = 10 ** 400
PLAN_STEPS_LIMIT = getattr(_plan, 'PLAN_STEPS_LIMIT', 10_000)
MAX_STEPS = 1 << 20          # inv_core.checks.MAX_STEPS


# --------------------------------------------------------------------------- plan_certificate

@pytest.mark.parametrize('segments, match', [
    (((0, G), (1e200, G)), 'segment 1 start step'),          # was OverflowError (int64)
    (((0, G), (math.inf, G)), 'segment 1 start step'),       # was OverflowError
    (((0, G), (math.nan, G)), 'segment 1 start step'),       # was ValueError
    (((0, G), (2.7, G)), 'not truncated'),                   # was silently step 2
    (((0, G), (HUGE, G)), 'segment 1 start step'),
    (((0, (HUGE, 0.0)),), 'segment 0 P_ref'),                # was OverflowError
    (((0, (1j, 0.0)),), 'segment 0 P_ref'),
    (((0, ('nan', 0.0)),), 'segment 0 P_ref'),
    (((0, (None, 0.0)),), 'segment 0 P_ref'),
    (((0, (Decimal('1'), 0.0)),), 'segment 0 P_ref'),
    (((0, (True, 0.0)),), 'segment 0 P_ref'),
    (((-1, G),), 'segment 0 start step'),
    (((True, G),), 'segment 0 start step'),
    ('abc', 'segments must be'),
    (None, 'segments must be'),
])
def test_plan_certificate_refuses_bad_segments(segments, match):
    with pytest.raises(CertificateError, match=match):
        plan_certificate(P, segments, (0.0, 0.0), K0)


def test_a_non_integral_switch_step_is_refused_not_truncated():
    # before: ((0, g), (2.7, h)) was proved as ((0, g), (2, h)): a different plan
    h = (3000.0, -500.0)
    with pytest.raises(CertificateError, match='2.7'):
        plan_certificate(P, ((0, G), (2.7, h)), (0.0, 0.0), K0)
    a = plan_certificate(P, ((0, G), (3.0, h)), (0.0, 0.0), K0)      # integral float: step 3
    b = plan_certificate(P, ((0, G), (np.int64(3), h)), (0.0, 0.0), K0)
    c = plan_certificate(P, ((0, G), (3, h)), (0.0, 0.0), K0)
    assert a.segments == b.segments == c.segments == ((0, G), (3, h))
    assert a.admitted == b.admitted == c.admitted
    assert a.u_max_worst == c.u_max_worst


@pytest.mark.parametrize('fb', [math.nan, math.inf, 0.5, -1, 2, HUGE, '0', None, True])
def test_fallback_steps_refused(fb):
    with pytest.raises(CertificateError, match='fallback_steps'):
        plan_certificate(P, ((0, G), (1, G)), (0.0, 0.0), K0, fallback_steps=fb)


def test_fallback_steps_integral_float_and_numpy_accepted():
    a = plan_certificate(P, ((0, G), (1, G)), (0.0, 0.0), K0, fallback_steps=1.0)
    b = plan_certificate(P, ((0, G), (1, G)), (0.0, 0.0), K0, fallback_steps=np.int32(1))
    assert a.fallback_steps == b.fallback_steps == 1


# --------------------------------------------------------------------------- plan_transition

@pytest.mark.parametrize('max_steps', [2.5, -1e200, -1, math.nan, math.inf, HUGE,
                                       PLAN_STEPS_LIMIT + 1, '10', None, True])
def test_plan_transition_refuses_bad_max_steps(max_steps):
    # before: 2.5 and -1e200 raised TypeError from range()
    with pytest.raises(CertificateError, match='max_steps'):
        plan_transition(P, (5000.0, -1500.0), (0.0, 0.0), K0, max_steps=max_steps)


def test_plan_transition_integral_float_max_steps_is_the_int():
    a = plan_transition(P, (5000.0, -1500.0), (0.0, 0.0), K0, max_steps=300.0)
    b = plan_transition(P, (5000.0, -1500.0), (0.0, 0.0), K0, max_steps=np.int64(300))
    assert a.status == b.status and a.segments == b.segments


# --------------------------------------------------------------------------- predict_states

def test_predict_states_steps_capped():
    # before: steps=1e9 + 1 allocated a (1e9 + 2, 2) array and looped over it
    t0 = time.perf_counter()
    with pytest.raises(CertificateError, match=f'steps must be in \\[0, {MAX_STEPS}\\]'):
        predict_states(P, ((0, G),), (0.0, 0.0), K0, steps=1e9 + 1)
    assert time.perf_counter() - t0 < 5.0
    for bad in (2.5, -1, math.nan, HUGE, 'x', 1j):
        with pytest.raises(CertificateError, match='steps'):
            predict_states(P, ((0, G),), (0.0, 0.0), K0, steps=bad)


def test_predict_states_against_the_closed_loop_matrix():
    m = closed_loop_matrix(P, K0, DEFAULT_TS)
    xs = predict_states(P, ((0, G),), (0.0, 0.0), K0, steps=5.0)
    e = np.array([0.0, 0.0]) - np.array(G)
    ref = np.array(G) + np.linalg.matrix_power(m, 5) @ e
    np.testing.assert_allclose(xs[-1], ref, rtol=1e-12, atol=1e-9)
    assert xs.shape == (6, 2)


# --------------------------------------------------------------------------- envelopes

@pytest.mark.parametrize('rate', [0.0, 5e-324, 1e-320, 1e-310, 1e-300])
def test_tiny_rates_behave_like_zero(rate):
    # before: 5e-324 -> "could not be computed (ZeroDivisionError)" in certify and a raw
    # ZeroDivisionError in plan_transition; 1e-320 -> OverflowError (ceil of inf)
    env = GridEnvelope(110.0, rate, 0)
    ref = certify(P, G, (0.0, 0.0), K0, envelope=GridEnvelope(110.0, 0.0, 0))
    c = certify(P, G, (0.0, 0.0), K0, envelope=env)
    assert c.admitted == ref.admitted
    assert c.u_max_worst == pytest.approx(ref.u_max_worst, abs=1e-9)
    assert c.u_min_worst == pytest.approx(ref.u_min_worst, abs=1e-9)
    plan = plan_transition(P, (5000.0, -1500.0), (0.0, 0.0), K0, envelope=env)
    assert plan.status in ('direct', 'planned', 'not_found', 'unreachable')


def test_box_step_of_tiny_rates_is_the_cap():
    from inv_certificate.envelope import BAND_MAX
    for rate in (0.0, 5e-324, 1e-320, 1e-300):
        assert GridEnvelope(110.0, rate, 0).box_step(P, DEFAULT_TS) == BAND_MAX
    # a rate that covers the box after a known number of steps (independent count)
    env = GridEnvelope(110.0, 100.0, 0, 0.0)       # 0.1 V per step, need 4.4 V
    k = next(k for k in range(1000)
             if 110.0 - 100.0 * (k * DEFAULT_TS) <= P.vg_min
             and 110.0 + 100.0 * (k * DEFAULT_TS) >= P.vg_max)
    assert env.box_step(P, DEFAULT_TS) == k


@pytest.mark.parametrize('kwargs', [
    dict(vg_measured=HUGE), dict(vg_measured=1j), dict(vg_measured='nan'),
    dict(vg_measured=None), dict(vg_measured=Decimal('110')), dict(vg_measured=True),
    dict(rate=HUGE), dict(rate=math.nan), dict(rate=-1.0), dict(rate='inf'),
    dict(steps_since_measurement=2.5), dict(steps_since_measurement=HUGE),
    dict(steps_since_measurement=-1), dict(steps_since_measurement=math.nan),
    dict(measurement_error=HUGE), dict(measurement_error=math.inf),
])
def test_grid_envelope_refuses(kwargs):
    args = dict(vg_measured=110.0, rate=1.0, steps_since_measurement=0, measurement_error=0.0)
    args.update(kwargs)
    with pytest.raises(CertificateError, match='envelope'):
        GridEnvelope(**args)


def test_grid_envelope_accepts_numpy_and_integral_floats():
    e = GridEnvelope(np.float32(110.0), np.int64(2), 3.0, np.float64(0.1))
    assert e.as_tuple() == (110.0, 2.0, 3, pytest.approx(0.1))
    assert type(e.steps_since_measurement) is int


@pytest.mark.parametrize('bad', [HUGE, 1j, 'nan', None, Decimal('1'), True, math.nan,
                                 math.inf, -1.0, 1e7])
def test_sensor_noise_refuses(bad):
    for name in ('p', 'q', 'vg'):
        with pytest.raises(CertificateError, match=f'noise: {name}'):
            SensorNoise(**{name: bad})


# --------------------------------------------------------------------------- nodes' cores

def _admission():
    cfg = AdmissionConfig(params=P, gain=DEFAULT_GAIN, ts=DEFAULT_TS)
    adm = Admission(cfg)
    assert adm.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    return adm


@pytest.mark.parametrize('p, q', [(HUGE, 0.0), (0.0, HUGE), (1j, 0.0), ('nan', 0.0),
                                  (None, 0.0), (Decimal('1'), 0.0), (True, 0.0),
                                  (math.nan, 0.0), pytest.param(10 ** 5000, 0.0, id='10**5000')])
def test_admission_request_refuses_never_raises(p, q):
    # before: Admission.request(10**400, 0.0) raised OverflowError
    out = _admission().request(p, q, now_s=0.0)
    assert out.refused and out.certificate is None
    assert 'P_ref' in out.error or 'Q_ref' in out.error


@pytest.mark.parametrize('kw', [dict(now_s=HUGE), dict(now_s='0'), dict(mode=3),
                                dict(dry_run='yes'), dict(plan=1)])
def test_admission_request_refuses_bad_arguments(kw):
    out = _admission().request(1000.0, -100.0, **{'now_s': 0.0, **kw})
    assert out.refused


def test_admission_request_accepts_numpy_numbers():
    a = _admission().request(np.float32(1000.0), np.int64(-100), now_s=np.float64(0.0))
    b = _admission().request(1000.0, -100.0, now_s=0.0)
    assert not a.refused and a.admitted == b.admitted
    assert a.certificate.u_max_worst == b.certificate.u_max_worst


@pytest.mark.parametrize('bad', [HUGE, 1j, 'nan', None, Decimal('1'), [HUGE, 0, 0, 0]])
def test_admission_set_gain_refuses(bad):
    adm = _admission()
    with pytest.raises(ValueError):
        adm.set_gain(bad)
    assert adm.gain.tolist() == K0.tolist()
    with pytest.raises(ValueError, match='from_step'):
        adm.set_gain(K0, from_step=2.5)


def _controller():
    return Controller(P, K0, DEFAULT_TS)


@pytest.mark.parametrize('bad', [HUGE, 1j, 'nan', None, Decimal('1'), math.nan, math.inf])
def test_controller_on_measurement_refuses(bad):
    for i in range(3):
        ctl = _controller()
        args = [0.0, 0.0, 110.0]
        args[i] = bad
        with pytest.raises(ValueError):
            ctl.on_measurement(0, 1, *args)
        assert ctl.last is None                # nothing changed
        assert isinstance(ctl.implausible(0, 1, *args), str)
    for step in (2.5, -1, HUGE, 'x', None):
        with pytest.raises(ValueError, match='step'):
            _controller().on_measurement(step, 1, 0.0, 0.0, 110.0)


def test_controller_on_measurement_accepts_numpy_and_integral_floats():
    a = _controller().on_measurement(np.int64(0), np.int32(1), np.float32(0.0), 0, 110)
    b = _controller().on_measurement(0.0, 1, 0.0, 0.0, 110.0)
    assert a[:2] == b[:2]


@pytest.mark.parametrize('field, bad', [('p_ref', HUGE), ('p_ref', 1j), ('q_ref', 'nan'),
                                        ('q_ref', None), ('p_ref', Decimal('1')),
                                        ('ts', HUGE), ('gain', (HUGE, 0, 0, 0)),
                                        ('gain', None), ('start_step', 2.7),
                                        ('run_id', 'x'), ('segments', None)])
def test_controller_offer_refuses_with_an_ack(field, bad):
    kw = dict(p_ref=1000.0, q_ref=-100.0, start_step=1, run_id=1, certificate_id='c',
              admitted=True, gain=DEFAULT_GAIN, ts=DEFAULT_TS, params=P)
    kw[field] = bad
    ack = _controller().offer(SetpointOrder(**kw))
    assert ack is not None and not ack.accepted and ack.reason


@pytest.mark.parametrize('bad', [HUGE, 1j, 'nan', None, Decimal('1'), [[HUGE, 0], [0, 0]]])
def test_controller_schedule_gain_refuses(bad):
    ctl = _controller()
    with pytest.raises(ValueError):
        ctl.schedule_gain(bad)
    assert ctl.pending_gain is None


# --------------------------------------------------------------------------- inv_core

@pytest.mark.parametrize('field', ['r', 'l', 'omega', 'vg_min', 'vg_max', 'u_min', 'u_max'])
@pytest.mark.parametrize('bad', [HUGE, 1j, 'nan', None, Decimal('1'), True, 1e13, 0.0])
def test_plant_params_refuse(field, bad):
    with pytest.raises(ValueError, match=f'PlantParams.{field}'):
        PlantParams(**{field: bad})
