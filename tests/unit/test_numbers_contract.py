"""The exception contract of every public entry point of the cores (docs/architecture.md,
"Exceptions of the cores"), checked with hostile values.

A seeded property test: for each entry point, each argument in turn (and then several at
once) is replaced by values drawn from a pool of hostile ones (integers beyond the float
range, inf, NaN, complex, strings such as 'nan', None, Decimal, Fraction, booleans,
subnormals, non-integral and negative counts, ragged or wrongly shaped arrays, objects);
the call must either return or raise one of the exceptions the table documents for it,
and return within a bounded time (no hang). The table below is the documentation's table
(``CONTRACT``): a test also checks that docs/architecture.md lists every entry point of
it with the same exceptions.
"""

from __future__ import annotations

import math
import re
import time
from decimal import Decimal
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

import inv_certificate
import inv_core
from inv_admission.admission import Admission, AdmissionConfig
from inv_certificate import (CertificateError, GridEnvelope, PlantUncertainty, SensorNoise,
                             achievable_mask,
                             certify, fallback_plan, plan_certificate, plan_transition,
                             proves_running_loop, steady_state_voltage, worst_case_voltage)
from inv_certificate.plan import predict_states
from inv_certificate.window import certify_window, window_box
from inv_control import (Controller, LoopModel, MeasuredState, PlanRunner, Reverifier,
                         SetpointOrder)
from inv_core import (ControlLaw, PlantParams, SampledPlant, as_gain, check_gain,
                      closed_loop_matrix, control_input, damping_ratio, discretise,
                      feedforward_offset, grid_voltage_vector, inverter_voltage,
                      is_stabilising, physical_voltage, plant_params_from, plant_step,
                      plausible_grid_band, loop_model_from, model_box,
                      spectral_radius, state_matrices)
from inv_core import checks
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_identify.alarm import PlantAlarm
from inv_identify.estimate import IdentificationError, identify, identify_recording
from inv_identify.samples import regression_samples

ROOT = Path(__file__).resolve().parents[2]
P = PlantParams()
K0 = np.array(DEFAULT_GAIN).reshape(2, 2)
G = (1000.0, -100.0)
SEED = 20

HOSTILE = [10 ** 400, -10 ** 400, 10 ** 5000, math.inf, -math.inf, math.nan, 1j,
           complex(1, 0), 'nan', '1', '', None, Decimal('1'), Decimal('nan'), Fraction(1, 3),
           True, False, np.bool_(True), 5e-324, -5e-324, 1e-320, 1e308, -1e308, 2.7, -1, 0,
           -1e200, 1e9 + 1, np.int64(2 ** 62), np.float32('nan'), np.float64(-0.0), [], [1],
           [[1, 2], [3]], [1, 2, 3], object(), {'a': 1}, b'x', np.array([1j, 2]),
           np.array(['a', 'b']), np.array([True, False]), (math.nan, 0.0), (10 ** 400, 0),
           (1e300, 1e300), (1e9, -1e9), [[math.inf, 0], [0, 0]], np.zeros((3, 3)),
           ((0, (1.0, 2.0)), (2.7, (1.0, 2.0))), ((0, ('x', 1)),), ((0,),)]

CE = (CertificateError,)
VE = (ValueError,)


def _admission():
    adm = Admission(AdmissionConfig(params=P, gain=DEFAULT_GAIN, ts=DEFAULT_TS))
    adm.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    return adm


def _order(**kw):
    base = dict(p_ref=1000.0, q_ref=-100.0, start_step=1, run_id=1, certificate_id='c',
                admitted=True, gain=DEFAULT_GAIN, ts=DEFAULT_TS, params=P)
    base.update(kw)
    return SetpointOrder(**base)


def _controller():
    return Controller(P, K0, DEFAULT_TS)


def _ctl_running():
    ctl = _controller()
    ctl.on_measurement(0, 1, 0.0, 0.0, 110.0)
    return ctl


def _reverifier():
    return Reverifier(LoopModel.build(P, K0, DEFAULT_TS))


STATE = MeasuredState(1, 0.0, 0.0, 110.0, 1)


def _recording(n=120):
    """Measurement and command columns of a short closed loop with a setpoint step."""
    law, plant = ControlLaw(P, K0), SampledPlant(P, DEFAULT_TS)
    rng = np.random.default_rng(0)
    x, meas, cmd = (0.0, 0.0), [], []
    for k in range(n):
        ref = (500.0, 50.0) if k < n // 2 else (1500.0, -200.0)
        p, q = x[0] + rng.uniform(-1, 1), x[1] + rng.uniform(-1, 1)
        u = law(p, q, ref[0], ref[1], 110.0 ** 2)
        meas.append((k, 1, p, q, 110.0))
        cmd.append((k, 1, u[0], u[1]))
        x = plant.step(x[0], x[1], u[0], u[1], 110.0 ** 2)
    m, c = np.array(meas), np.array(cmd)
    return ({'step': m[:, 0], 'run_id': m[:, 1], 'p': m[:, 2], 'q': m[:, 3], 'vg': m[:, 4]},
            {'step': c[:, 0], 'run_id': c[:, 1], 'u_p': c[:, 2], 'u_q': c[:, 3]})


MEAS, CMD = _recording()
IE = (IdentificationError,)
NEVER = ()
# name: (call(**args), good args, exceptions it documents, hostile draws per argument)
CONTRACT = {
    # inv_certificate
    'certify': (lambda **a: certify(**a),
                dict(params=P, x_ref=G, x0=(0.0, 0.0), gain=K0, ts=DEFAULT_TS, mode='sampled',
                     envelope=None, noise=None, x0_box=None, margin=None, uncertainty=None,
                     delay=0), CE, 12),
    'achievable_mask': (lambda **a: achievable_mask(**a),
                        dict(params=P, x_refs=[G, (2000.0, 0.0)], x0=(0.0, 0.0), gain=K0,
                             ts=DEFAULT_TS, mode='sampled', envelope=None, noise=None,
                             x0_box=None, margin=None, uncertainty=None, delay=0), CE, 12),
    'plan_certificate': (lambda **a: plan_certificate(**a),
                         dict(params=P, segments=((0, G), (3, (2000.0, -300.0))), x0=(0.0, 0.0),
                              gain=K0, ts=DEFAULT_TS, fallback_steps=0, envelope=None,
                              noise=None, x0_box=None, margin=None), CE, 12),
    'plan_transition': (lambda **a: plan_transition(**a),
                        dict(params=P, target=(5000.0, -1500.0), x0=(0.0, 0.0), gain=K0,
                             ts=DEFAULT_TS, reference=None, max_steps=300, suggest=False,
                             envelope=None), CE, 4),
    'predict_states': (lambda **a: predict_states(**a),
                       dict(params=P, segments=((0, G),), x0=(0.0, 0.0), gain=K0,
                            ts=DEFAULT_TS, steps=5), CE, 12),
    'window_box': (lambda **a: window_box(**a),
                   dict(params=P, x=(100.0, 0.0), reference=G, gain=K0, ts=DEFAULT_TS,
                        steps=5, quantisation=(0.05, 0.05)), CE, 12),
    'certify_window': (lambda **a: certify_window(**a),
                       dict(params=P, x_ref=G, x=(100.0, 0.0), reference=G, gain=K0,
                            ts=DEFAULT_TS, steps=5, quantisation=(0.05, 0.05), mode='sampled',
                            envelope=None, noise=None, margin=None, uncertainty=None,
                            delay=0), CE, 8),
    'fallback_plan': (lambda **a: fallback_plan(**a),
                      dict(params=P, x0=(3000.0, -2000.0), gain=K0, ts=DEFAULT_TS, hold=None),
                      CE, 4),
    'GridEnvelope': (lambda **a: GridEnvelope(**a),
                     dict(vg_measured=110.0, rate=1.0, steps_since_measurement=0,
                          measurement_error=0.0), CE, 20),
    'SensorNoise': (lambda **a: SensorNoise(**a), dict(p=1.0, q=1.0, vg=0.01), CE, 20),
    'PlantUncertainty': (lambda **a: PlantUncertainty(**a),
                         dict(r=(0.1, 0.15), l=(3.6e-3, 4.4e-3), omega=None), VE, 20),
    'worst_case_voltage': (lambda **a: worst_case_voltage(**a),
                           dict(params=P, w=[[12000.0, -500.0]]), CE, 20),
    'steady_state_voltage': (lambda **a: steady_state_voltage(**a),
                             dict(params=P, x_refs=[G]), CE, 20),
    'proves_running_loop': (lambda **a: proves_running_loop(**a),
                            dict(mode_or_certificate='sampled'), NEVER, 20),
    # inv_core
    'PlantParams': (lambda **a: PlantParams(**a), P.as_dict(), VE, 6),
    'plant_params_from': (lambda **a: plant_params_from(**a),
                          dict(values={f'plant.{k}': v for k, v in P.as_dict().items()}), VE, 20),
    'loop_model_from': (lambda **a: loop_model_from(**a),
                        dict(values={'plant.uncertainty.l_lo': 3.6e-3,
                                     'plant.uncertainty.l_hi': 4.4e-3, 'control.delay': 0},
                             params=P), VE, 20),
    'model_box': (lambda **a: model_box(**a),
                  dict(params=P, r=(0.1, 0.15), l=(3.6e-3, 4.4e-3), omega=(0.0, 0.0)), VE, 20),
    'plausible_grid_band': (lambda **a: plausible_grid_band(**a),
                            dict(vg_min=105.6, vg_max=114.4), VE, 20),
    'state_matrices': (lambda **a: state_matrices(**a), dict(params=P), (TypeError,), 20),
    'discretise': (lambda **a: discretise(**a), dict(params=P, ts=DEFAULT_TS),
                   (ValueError, TypeError), 20),
    'plant_step': (lambda **a: plant_step(**a),
                   dict(disc=discretise(P, DEFAULT_TS), x=(1.0, 2.0), u=(12000.0, 0.0),
                        d=12000.0), (ValueError, TypeError), 12),
    'grid_voltage_vector': (lambda **a: grid_voltage_vector(**a), dict(vg=110.0, theta=0.3),
                            VE, 20),
    'physical_voltage': (lambda **a: physical_voltage(**a),
                         dict(u=(12000.0, 10.0), vg=110.0, theta=0.3), VE, 15),
    'inverter_voltage': (lambda **a: inverter_voltage(**a), dict(u=(12000.0, 10.0), vg=110.0),
                         VE, 20),
    'as_gain': (lambda **a: as_gain(**a), dict(gain=K0), VE, 20),
    'feedforward_offset': (lambda **a: feedforward_offset(**a), dict(params=P, x_ref=G),
                           (ValueError, TypeError), 20),
    'control_input': (lambda **a: control_input(**a),
                      dict(params=P, x=(0.0, 0.0), x_ref=G, d=12000.0, gain=K0),
                      (ValueError, TypeError), 12),
    'closed_loop_matrix': (lambda **a: closed_loop_matrix(**a),
                           dict(params=P, gain=K0, ts=DEFAULT_TS), (ValueError, TypeError), 15),
    'spectral_radius': (lambda **a: spectral_radius(**a), dict(m=np.eye(2) * 0.5), VE, 20),
    'is_stabilising': (lambda **a: is_stabilising(**a), dict(params=P, gain=K0, ts=DEFAULT_TS),
                       (ValueError, TypeError), 15),
    'damping_ratio': (lambda **a: damping_ratio(**a), dict(params=P, gain=K0),
                      (ValueError, TypeError), 15),
    'check_gain': (lambda **a: check_gain(**a), dict(params=P, gain=K0, ts=DEFAULT_TS),
                   (TypeError,), 15),
    'ControlLaw': (lambda **a: ControlLaw(**a), dict(params=P, gain=K0),
                   (ValueError, TypeError), 20),
    'SampledPlant': (lambda **a: SampledPlant(**a), dict(params=P, ts=DEFAULT_TS),
                     (ValueError, TypeError), 20),
    # the nodes' cores
    'Admission.request': (lambda **a: _admission().request(**a),
                          dict(p_ref=1000.0, q_ref=-100.0, mode='sampled', dry_run=True,
                               now_s=0.0, plan=False), NEVER, 12),
    'Admission.set_gain': (lambda **a: _admission().set_gain(**a),
                           dict(gain=K0, from_step=0), VE, 15),
    'Admission.on_measurement': (lambda **a: _admission().on_measurement(**a),
                                 dict(step=1, run_id=1, p=0.0, q=0.0, vg=110.0, now_s=0.001),
                                 NEVER, 12),
    'Controller.on_measurement': (lambda **a: _controller().on_measurement(**a),
                                  dict(step=0, run_id=1, p=0.0, q=0.0, vg=110.0), VE, 12),
    'Controller.implausible': (lambda **a: _controller().implausible(**a),
                               dict(step=0, run_id=1, p=0.0, q=0.0, vg=110.0), NEVER, 12),
    'Controller.offer': (lambda **a: _ctl_running().offer(_order(**a)),
                         dict(p_ref=1000.0, q_ref=-100.0, start_step=1, run_id=1,
                              certificate_id='c', admitted=True, gain=DEFAULT_GAIN,
                              ts=DEFAULT_TS, params=P, pairing_token='', segments=(),
                              uncertainty=None, delay=0),
                         NEVER, 6),
    'Controller.schedule_gain': (lambda **a: _ctl_running().schedule_gain(**a),
                                 dict(gain=K0), VE, 30),
    'Controller': (lambda **a: Controller(**a),
                   dict(params=P, gain=K0, ts=DEFAULT_TS, hold_ref=(0.0, 0.0),
                        gain_lead_steps=20, pairing_token='', grid_rate=math.inf,
                        grid_measurement_error=0.0, noise=(0.0, 0.0, 0.0),
                        switch_tolerance=(0.01, 0.01), anchor_ahead_steps=10,
                        max_start_delay_steps=1000), (ValueError, TypeError), 6),
    # inv_control: what a node that writes setpoints to a plant calls
    'LoopModel.build': (lambda **a: LoopModel.build(**a),
                        dict(params=P, gain=K0, ts=DEFAULT_TS, grid_rate=math.inf,
                             grid_measurement_error=0.0, noise=(0.0, 0.0, 0.0), mode='sampled',
                             uncertainty=((0.12, 0.12), (3.6e-3, 4.4e-3), None), delay=0),
                        (ValueError, TypeError), 12),
    'MeasuredState': (lambda **a: MeasuredState(**a),
                      dict(step=1, p=0.0, q=0.0, vg=110.0, run_id=1), VE, 20),
    'Reverifier': (lambda **a: Reverifier(**a),
                   dict(model=LoopModel.build(P, K0, DEFAULT_TS), pairing_token='', auth=None),
                   (TypeError,), 12),
    'Reverifier.check': (lambda **a: _reverifier().check(_order(**a), STATE),
                         dict(p_ref=1000.0, q_ref=-100.0, start_step=1, run_id=1,
                              certificate_id='c', admitted=True, gain=DEFAULT_GAIN,
                              ts=DEFAULT_TS, params=P, pairing_token='', segments=(),
                              uncertainty=None, delay=0),
                         NEVER, 6),
    'PlanRunner': (lambda **a: PlanRunner(**a),
                   dict(hold_ref=(0.0, 0.0), pairing_token='', switch_tolerance=(0.01, 0.01),
                        anchor_ahead_steps=10, max_start_delay_steps=1000), VE, 12),
    # the identification (inv_identify)
    'regression_samples': (lambda **a: regression_samples(**a),
                           dict(meas=MEAS, cmd=CMD, delay=0), VE, 30),
    'identify': (lambda **a: identify(**a),
                 dict(samples=regression_samples(MEAS, CMD, 0), ts=DEFAULT_TS, omega=P.omega,
                      confidence=0.95, nominal=P), IE, 15),
    'identify_recording': (lambda **a: identify_recording(**a),
                           dict(meas=MEAS, cmd=CMD, ts=DEFAULT_TS, omega=P.omega, delay=None,
                                confidence=0.95, nominal=P), IE, 12),
    'PlantAlarm': (lambda **a: PlantAlarm(**a),
                   dict(nominal=P, ts=DEFAULT_TS, declared=None, delay=0, window=100,
                        every=50, confidence=0.95, noise=(1.0, 1.0)), VE, 20),
}

# The hot-path float arithmetic of inv_core.fast is unchecked by design (the nodes
# validate a measurement before the law sees it): documented as such, tested apart.
FAST_UNCHECKED = {'ControlLaw.__call__', 'SampledPlant.step'}

#: A call must return within this (s); the slowest entry point (plan_transition with a
#: hostile grid model) takes well under it on a quiet machine.
CALL_LIMIT_S = 60.0


def _draws(rng, n):
    idx = rng.choice(len(HOSTILE), size=min(n, len(HOSTILE)), replace=False)
    return [HOSTILE[i] for i in idx]


def _call(name, args):
    fn, _, allowed, _ = CONTRACT[name]
    t0 = time.perf_counter()
    try:
        with np.errstate(all='ignore'):       # NaN/inf propagating through IEEE arithmetic
            fn(**args)
    except allowed:
        pass
    except BaseException as exc:  # noqa: BLE001
        shown = ', '.join(f'{k}={checks.show(v, 40)}' for k, v in args.items())
        pytest.fail(f'{name}({shown:.400}) raised {type(exc).__name__}: {exc!s:.200}; its '
                    f'contract allows {[e.__name__ for e in allowed] or "nothing"}')
    took = time.perf_counter() - t0
    assert took < CALL_LIMIT_S, f'{name} took {took:.1f} s'


@pytest.mark.parametrize('name', list(CONTRACT))
def test_good_arguments_return(name):
    fn, good, _, _ = CONTRACT[name]
    fn(**good)


@pytest.mark.parametrize('name', list(CONTRACT))
def test_hostile_values_raise_only_the_documented_exceptions(name):
    _, good, _, per_arg = CONTRACT[name]
    rng = np.random.default_rng([SEED, sum(map(ord, name))])
    for arg in good:
        for v in _draws(rng, per_arg):
            _call(name, {**good, arg: v})
    for _ in range(per_arg):                  # several hostile arguments at once
        names = list(good)
        chosen = rng.choice(len(names), size=min(2, len(names)), replace=False)
        args = dict(good)
        for i in chosen:
            args[names[i]] = _draws(rng, 1)[0]
        _call(name, args)


def test_fast_paths_are_unchecked_float_arithmetic():
    law = ControlLaw(P, K0)
    plant = SampledPlant(P, DEFAULT_TS)
    for bad in ('nan', None, object()):
        with pytest.raises(TypeError):
            law(bad, 0.0, 0.0, 0.0, 12000.0)
        with pytest.raises(TypeError):
            plant.step(bad, 0.0, 0.0, 0.0, 12000.0)
    with pytest.raises(OverflowError):
        law(10 ** 400, 0.0, 0.0, 0.0, 12000.0)
    assert all(math.isnan(v) for v in law(math.nan, 0.0, 0.0, 0.0, 12000.0))


def _doc_table():
    text = (ROOT / 'docs' / 'architecture.md').read_text()
    sect = text.split('## Exceptions of the cores', 1)[1].split('\n## ', 1)[0]
    rows = {}
    for line in sect.splitlines():
        m = re.match(r'\|\s*`([^`]+)`\s*\|([^|]*)\|', line)
        if m:
            names = set(re.findall(r'`(\w+)`', m.group(2)))
            rows[m.group(1)] = names or ({'nothing'} if 'nothing' in m.group(2) else set())
    return rows


#: Exceptions the table lists beyond what the hostile fields can cause: offer's TypeError is
#: for an argument that is not a SetpointOrder at all (every SetpointOrder, however
#: malformed, is answered; see test_offer_takes_only_orders).
DOC_EXTRA = {'Controller.offer': {'TypeError'}, 'Reverifier.check': {'TypeError'}}


def test_offer_takes_only_orders():
    with pytest.raises(TypeError, match='SetpointOrder'):
        _ctl_running().offer(None)


def test_the_documentation_table_is_this_contract():
    rows = _doc_table()
    for name, (_, _, allowed, _) in CONTRACT.items():
        assert name in rows, f'docs/architecture.md does not list {name}'
        want = ({e.__name__ for e in allowed} | DOC_EXTRA.get(name, set())) or {'nothing'}
        assert rows[name] == want, f'{name}: docs say {rows[name]}, the contract {want}'
    for name in FAST_UNCHECKED:
        assert name in rows


def test_every_public_name_of_the_cores_is_in_the_contract():
    # the public functions and classes (constants and data classes excepted)
    # (and the waiting helpers: they take a predicate and a timeout, no plant numbers)
    covered = set(CONTRACT) | {'ParamSpec', 'Discretisation', 'Binding', 'Witness',
                               'Certificate', 'CertificateError', 'Plan', 'PlanCertificate',
                               'wait_until', 'wait_while_progressing'}
    for mod in (inv_core, inv_certificate):
        for n in mod.__all__:
            obj = getattr(mod, n)
            if callable(obj) and not n.isupper():
                assert n in covered, f'{mod.__name__}.{n} has no row in the contract'
