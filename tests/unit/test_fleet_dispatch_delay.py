"""The dispatch of a fleet whose loops have one period of computation delay: every share is
certified under ``delay=1`` and the grid envelope of its own inverter (centred on that
inverter's measured V_G, widened over the steps to the switch), a share only the undelayed
certificate admits is never part of an answer, and a delay without a finite rate is refused
with the certificate's reason."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from inv_certificate import certify
from inv_certificate.envelope import GridEnvelope
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_fleet.dispatch import dispatch, with_bound
from inv_fleet.fleet_model import DispatchError, FleetModel, Unit

TS = DEFAULT_TS
P = PlantParams()
K = tuple(DEFAULT_GAIN)
RATE = 100.0             # V/s: the envelope of the table (110 V, 100 V/s, 20 steps)


def _unit(delay=1, rate=RATE, error=0.0, params=P):
    return Unit(params, K, TS, None, delay, rate, error)


def _env(vg, steps, error=0.0):
    return GridEnvelope(float(vg), RATE, int(steps), error)


def _nominal_only_setpoint(x0, vg, steps):
    """A setpoint from ``x0`` that the certificate under the envelope admits without delay
    and refuses with one period of delay (searched over a grid, first found)."""
    env = _env(vg, steps)
    for p, q in itertools.product(np.linspace(0.0, 3000.0, 16), np.linspace(-600.0, 300.0, 10)):
        if not certify(P, (p, q), x0, K, ts=TS, envelope=env).admitted:
            continue
        if not certify(P, (p, q), x0, K, ts=TS, envelope=env, delay=1).admitted:
            return np.array([p, q])
    raise AssertionError('no setpoint on the grid is admitted without delay and refused '
                         'with it: the test needs one')


def test_every_share_is_a_delay_certificate_under_its_own_inverters_envelope():
    units = [_unit(error=0.2), _unit(error=0.2), _unit(error=0.2)]
    model = FleetModel(units)
    x0s = np.array([[300.0, -50.0], [0.0, 0.0], [500.0, -80.0]])
    vg = np.array([109.0, 110.5, 111.0])
    steps = np.array([20, 26, 31])
    d = dispatch(model, x0s, [2400.0, -150.0], bound=False, vg=vg, steps=steps)
    assert d.achievable, d.reason
    assert 'certified under: nominal plant, delay 1 period, grid envelope 100 V/s' in d.reason, \
        d.reason
    np.testing.assert_allclose(d.shares.sum(axis=0), [2400.0, -150.0], atol=1e-6)
    for i, (c, s, x0) in enumerate(zip(d.certificates, d.shares, x0s)):
        assert c.admitted and c.delay == 1, (i, c.delay, c.reason)
        assert c.envelope == (vg[i], RATE, steps[i], 0.2), (i, c.envelope)
        # the same decision from certify called here with the envelope built here
        ref = certify(P, s, x0, K, ts=TS, envelope=_env(vg[i], steps[i], 0.2), delay=1)
        assert ref.admitted and ref.margin_upper == pytest.approx(c.margin_upper, abs=1e-12), \
            (i, ref.reason)


def test_a_share_only_the_undelayed_certificate_admits_is_not_answered():
    x0 = np.zeros(2)
    target = _nominal_only_setpoint(x0, 110.0, 20)
    grid = dict(vg=[110.0], steps=[20])
    undelayed = dispatch(FleetModel([_unit(delay=0)]), x0[None], target, bound=False, **grid)
    assert undelayed.achievable, undelayed.reason       # the envelope alone admits it
    d = dispatch(FleetModel([_unit()]), x0[None], target, bound=False, **grid)
    assert not d.achievable and d.alpha < 1.0, \
        f'{target} is refused by the delayed certificate but was answered: {d.reason}'
    assert d.shares is None or not np.allclose(d.shares[0], target), d.shares
    for c in d.certificates:
        assert c.delay == 1 and c.admitted, c.reason


def test_every_share_of_a_two_inverter_answer_is_admitted_under_the_delay():
    # two inverters at rest asked twice a setpoint the delay refuses for one inverter:
    # whatever split (or smaller total) is answered, every share is one the delayed
    # certificate admits, checked here by certify
    x0 = np.zeros(2)
    target = _nominal_only_setpoint(x0, 110.0, 20)
    model = FleetModel([_unit(), _unit()])
    d = dispatch(model, np.zeros((2, 2)), 2.0 * target, bound=False, vg=[110.0, 110.0],
                 steps=[20, 20])
    assert d.shares is not None, d.reason          # at least the current total (rest)
    for i, (c, s) in enumerate(zip(d.certificates, d.shares)):
        assert c.admitted and c.delay == 1, (i, c.reason)
        assert certify(P, s, x0, K, ts=TS, envelope=_env(110.0, 20), delay=1).admitted, (i, s)


def test_the_envelope_widens_over_the_steps_to_the_switch():
    # a setpoint the delayed certificate admits with the switch right at the measurement
    # and refuses 60 steps later (the band has widened by 6 V): asked with 60 steps to the
    # switch, it is not answered (searched over a grid, first found)
    x0 = np.zeros(2)
    target = None
    for p, q in itertools.product(np.linspace(0.0, 3000.0, 16), np.linspace(-600.0, 300.0, 10)):
        near = certify(P, (p, q), x0, K, ts=TS, envelope=_env(110.0, 0), delay=1)
        # with a margin the search's bisection resolves (a share at the margin's edge is
        # answered a little short of it)
        if near.admitted and min(near.margin_lower, near.margin_upper) >= 0.05 and \
                not certify(P, (p, q), x0, K, ts=TS, envelope=_env(110.0, 60), delay=1).admitted:
            target = np.array([p, q])
            break
    assert target is not None, 'no setpoint on the grid is admitted at 0 steps, refused at 60'
    model = FleetModel([_unit()])
    near = dispatch(model, x0[None], target, bound=False, vg=[110.0], steps=[0])
    assert near.achievable, near.reason
    far = dispatch(model, x0[None], target, bound=False, vg=[110.0], steps=[60])
    assert not far.achievable and far.alpha < 1.0, \
        f'{target} is refused 60 steps after the measurement but was answered: {far.reason}'
    assert far.certificates[0].envelope[2] == 60, far.certificates[0].envelope


def test_a_delay_without_a_finite_rate_is_refused_with_the_certificates_reason():
    with pytest.raises(DispatchError, match=r'needs a finite grid.rate.*vg_max\^2 / vg_min = '
                                            r'123.9 V at rest'):
        _unit(rate=float('inf'))
    with pytest.raises(DispatchError, match='grid.rate must be > 0'):
        _unit(rate=0.0)
    with pytest.raises(DispatchError, match='grid.measurement_error'):
        _unit(error=float('nan'))
    with pytest.raises(DispatchError, match='delay must be 0 or 1'):
        _unit(delay=2)


@pytest.mark.parametrize('vg, steps, what', [
    (None, None, "needs every inverter's measured V_G"),
    ([110.0], [20, 20], 'must have shape'),
    ([110.0, float('nan')], [20, 20], 'finite voltage'),
    ([110.0, 110.0], [20, -1], 'integers >= 0'),
    ([110.0, 110.0], [20.5, 20], 'integers >= 0'),
])
def test_an_envelope_without_good_measurements_is_a_dispatch_error(vg, steps, what):
    model = FleetModel([_unit(), _unit()])
    with pytest.raises(DispatchError, match=what):
        dispatch(model, np.zeros((2, 2)), [1000.0, 0.0], bound=False, vg=vg, steps=steps)


def test_without_an_envelope_the_measured_v_g_is_not_used():
    # the box model: the same answer with or without (even meaningless) V_G values
    model = FleetModel([_unit(delay=0, rate=float('inf'))] * 2)
    a = dispatch(model, np.zeros((2, 2)), [1500.0, 0.0], bound=False)
    b = dispatch(model, np.zeros((2, 2)), [1500.0, 0.0], bound=False, vg=[float('nan'), 0.0])
    assert a.achievable and np.array_equal(a.shares, b.shares), (a.reason, b.reason)
    assert all(c.envelope is None for c in b.certificates), b.certificates


def test_the_box_model_bound_is_not_claimed_under_an_envelope():
    model = FleetModel([_unit(), _unit()])
    d = dispatch(model, np.zeros((2, 2)), [1500.0, 0.0], bound=False, vg=[110.0, 110.0],
                 steps=[20, 20])
    b = with_bound(model, np.zeros((2, 2)), d)
    assert b.bound is None and b.request_bound is None, b.bound
    assert 'grid envelope' in b.bound_status, b.bound_status


def test_plans_under_delay_are_proved_under_the_delay_from_rest():
    # a total no one-step split reaches: without delay (the same envelope) the steady split
    # is certified share by share; with delay every share is planned under delay=1 from the
    # inverter's state at rest (what delay=1 requires) and the planner's reason is the
    # delayed certificate's: not answered
    x0s, total = np.zeros((3, 2)), [4500.0, -300.0]
    grid = dict(vg=[110.0] * 3, steps=[20] * 3)
    plain = dispatch(FleetModel([_unit(delay=0)] * 3), x0s, total, bound=False, plan=True,
                     **grid)
    assert plain.achievable, plain.reason
    d = dispatch(FleetModel([_unit()] * 3), x0s, total, bound=False, plan=True, **grid)
    assert not d.achievable and d.alpha < 1.0, d.reason
    planned = d.reason[d.reason.index('with plans'):]
    assert 'without a plan' in planned and 'with one period of computation delay' in planned, \
        planned
    for pl in d.plans:
        assert pl is None or pl.certificate.delay == 1, pl.reason
    for c in d.certificates:            # the one-step fallback
        assert c.admitted and c.delay == 1, c.reason


def test_the_dispatcher_takes_the_fleet_files_model_and_refuses_a_contradiction():
    pytest.importorskip('rclpy')
    from inv_fleet import parse_fleet
    from inv_fleet.dispatcher_node import SPECS, fleet_model_values
    fleet = parse_fleet({'fleet': {'inverters': [{'name': 'a'}], 'model': {'control.delay': 1},
                                   'envelope': {'rate': RATE}}}, 'f.yaml')
    defaults = {sp.name: sp.default for sp in SPECS}
    got = fleet_model_values(defaults, fleet)
    assert (got['control.delay'], got['grid.rate']) == (1, RATE), got
    same = fleet_model_values({**defaults, 'control.delay': 1}, fleet)
    assert same['grid.rate'] == RATE, same
    with pytest.raises(ValueError, match=r'grid.rate = 50.0 contradicts the fleet file'):
        fleet_model_values({**defaults, 'grid.rate': 50.0}, fleet)


@pytest.mark.parametrize('steps, stamps, switch_steps, lead, now, want', [
    # lockstep: the common step max(step) + switch_steps, minus each inverter's step
    ([100, 98, 100], [0, 0, 0], 30, 3.5, 0, [30, 32, 30]),
    # host-clock switch: ceil((now + lead - stamp) / ts), as the admission maps the time
    ([100, 98], [10_000_000_000, 9_998_000_000], 0, 0.5, 10_000_000_000, [500, 502]),
    ([7], [10_000_000_000], 0, 0.0105, 10_000_000_000, [11]),
    ([7], [10_000_000_000], 0, 0.010, 10_000_000_000, [10]),
])
def test_steps_to_the_switch_are_the_admissions(steps, stamps, switch_steps, lead, now, want):
    from inv_fleet.fleet_model import steps_to_switch
    got = steps_to_switch(steps, stamps, ts=1e-3, switch_steps=switch_steps, lead_s=lead,
                          now_ns=now)
    assert got.tolist() == want, got
