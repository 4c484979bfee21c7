"""The certified set of a held reference under a plant box (inv_certificate.robust_tube) and
the plant alarm's trajectory check built on it (inv_identify.alarm.StateTube,
inv_admission.tube.certified_tube).

The reference is ``tests/robust_reference.py``: each plant's matrices by expm of its block
matrix, the law written out with the nominal model, the plant advanced with the full
``Phi x + Gamma (B u + E d)`` under a random V_G per step: nothing of the code under test.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from inv_admission.admission import Admission, AdmissionConfig
from inv_admission.tube import certified_tube
from inv_certificate import CertificateError, PlantUncertainty
from inv_certificate import robust_walk as rw
from inv_certificate.robust_tube import robust_tube
from inv_core import PlantParams, is_stabilising
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_identify.alarm import ERROR, OK, PlantAlarm, StateTube

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from delay_cases import random_gain  # noqa: E402
from robust_reference import plant_grid, schedule_states  # noqa: E402

P = PlantParams()
NOM = P.as_dict()
K0 = np.array(DEFAULT_GAIN).reshape(2, 2)
TS = DEFAULT_TS
BOX = PlantUncertainty.relative(P, r=0.3, l=0.1)


def _accepts(k):
    """The robust walk proves a contraction for this gain over BOX (else CertificateError)."""
    if not is_stabilising(P, k, TS):
        raise CertificateError('not stabilising')
    try:
        problem = rw.robust_loop(P, k, TS, BOX).problem
    except ValueError as exc:
        raise CertificateError(str(exc)) from None
    if problem is not None:
        raise CertificateError(problem)


def _random_gain(seed):
    return random_gain(seed, _accepts, 0.05)


def _excess(tube, states, steps):
    """Worst distance (W, var) of ``states`` (row j: step j after the start) outside the
    tube's union of discs: per step up to ``steps``, the tail after."""
    head = states[1:steps + 1, None, :]
    n = head.shape[0]
    d = np.min(np.linalg.norm(head - tube.centres[:n], axis=-1) - tube.radii[:n], axis=1)
    tail = states[steps + 1:, None, :]
    t = np.min(np.linalg.norm(tail - tube.tail_centres, axis=-1) - tube.tail_radii, axis=1)
    return float(np.max(np.concatenate([d, t])))


@pytest.mark.parametrize('gain_seed', [None, 3, 11])
def test_every_plant_of_the_box_stays_in_the_tube(gain_seed):
    """From random states toward random references, every plant of a 5 x 5 grid of the box
    (corners included) is inside the union of the cells' discs at every step of the tube
    and, for 800 steps more, inside the tail (after 3 steps the tail holds the transient)."""
    k = K0 if gain_seed is None else _random_gain(gain_seed)
    rng = np.random.default_rng(0 if gain_seed is None else gain_seed)
    plants = plant_grid(*BOX.r, *BOX.l, 5, 5)
    for steps in (3, 30, 120, 3, 30, 120):     # a short tube: its tail holds the transient
        x = rng.uniform([-2000.0, -1500.0], [6000.0, 1500.0])
        v = rng.uniform([-1000.0, -1500.0], [7000.0, 1500.0])
        tube = robust_tube(P, k, TS, BOX, x, v, steps)
        assert tube.centres.shape == (steps, rw.DEFAULT_CELLS[0] * rw.DEFAULT_CELLS[1], 2)
        for pl in plants:
            xs = schedule_states(NOM, pl, k, TS, [v], [0], x, steps + 800)[0]
            ex = _excess(tube, xs, steps)
            assert ex <= 0.0, (f'plant R={pl[0]:.4g} ohm, L={pl[1]:.4g} H from {x} toward '
                               f'{v}: {ex:.4g} W/var outside the tube')


def test_the_tube_is_not_vacuous():
    """A plant outside the box leaves it (L 25 % below nominal, box +-10 %), the nominal
    plant stays well inside the steady disc."""
    box = PlantUncertainty.relative(P, l=0.1)
    x, v = np.zeros(2), np.array([1400.0, -200.0])
    tube = robust_tube(P, K0, TS, box, x, v, 200)
    out = schedule_states(NOM, [P.r, 0.75 * P.l], K0, TS, [v], [0], x, 600)[0]
    assert _excess(tube, out, 200) > 100.0, 'a plant far outside the box stayed in the tube'
    nominal = schedule_states(NOM, [P.r, P.l], K0, TS, [v], [0], x, 600)[0]
    assert _excess(tube, nominal, 200) < 0.0
    assert np.max(tube.tail_radii) < 100.0, f'steady discs of {np.max(tube.tail_radii):.4g} ' \
                                            'W: too loose to show anything'


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match='steps'):
        robust_tube(P, K0, TS, BOX, (0.0, 0.0), (100.0, 0.0), 0)
    with pytest.raises(ValueError, match='steps'):
        robust_tube(P, K0, TS, BOX, (0.0, 0.0), (100.0, 0.0), 10 ** 6)
    for bad in ((np.nan, 0.0), (1.0, 2.0, 3.0), 'ab', None, (10 ** 400, 0)):
        with pytest.raises(ValueError, match='two finite numbers'):
            robust_tube(P, K0, TS, BOX, bad, (100.0, 0.0), 10)
    with pytest.raises(ValueError, match='two finite numbers'):
        robust_tube(P, K0, TS, BOX, (0.0, 0.0), (np.inf, 0.0), 10)


# --- the alarm's tube ---------------------------------------------------------------------

def test_a_state_tube_of_several_discs_per_step():
    c = np.array([[[0.0, 0.0], [10.0, 0.0]]])               # one step, two discs
    tube = StateTube(5, c, np.array([[1.0, 1.0]]), c[0], np.array([1.0, 2.0]), end_step=9,
                     run_id=7)
    assert tube.excess(5, 10.5, 0.0) == pytest.approx(-0.5)  # in the second disc
    assert tube.excess(5, 5.0, 0.0) == pytest.approx(4.0)    # between them
    assert tube.excess(6, 13.0, 0.0) == pytest.approx(1.0)   # the tail
    assert np.isnan(tube.excess(4, 0.0, 0.0))                # before it starts
    assert np.isnan(tube.excess(9, 99.0, 0.0))               # from its end on
    assert np.isnan(tube.excess(6, 99.0, 0.0, run_id=8))     # another run
    with pytest.raises(ValueError, match='one radius per disc'):
        StateTube(0, c, np.array([[1.0]]), c[0], np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match='finite'):
        StateTube(0, c, np.array([[1.0, np.inf]]), c[0], np.array([1.0, 2.0]))
    for bad in (10 ** 400, np.inf, np.nan, 2.7, -1, True, '3', None):
        with pytest.raises(ValueError, match='start_step'):
            StateTube(bad, c, np.array([[1.0, 1.0]]), c[0], np.array([1.0, 2.0]))
        if bad is not None:
            with pytest.raises(ValueError, match='end_step'):
                StateTube(0, c, np.array([[1.0, 1.0]]), c[0], np.array([1.0, 2.0]), end_step=bad)


def test_leaving_the_set_is_not_forgotten_with_the_next_tube():
    alarm = PlantAlarm(P, TS, None, window=400, every=10_000)
    alarm.set_tube(StateTube.from_states(0, np.zeros((3, 2)), 1.0))
    alarm.observe(step=1, run_id=1, p=5.0, q=0.0, vg=110.0)
    assert alarm.status().level == ERROR
    alarm.set_tube(StateTube.from_states(2, np.full((3, 2), 5.0), 1.0))
    st = alarm.status()
    assert st.level == ERROR and st.refuse and 'step 1' in st.message, st.message
    quiet = PlantAlarm(P, TS, None, window=400, every=10_000)
    quiet.set_tube(None, 'no plant box declared')
    assert quiet.status().values['trajectory_check'] == 'no plant box declared'


def _core(**kw):
    cfg = dict(params=P, gain=DEFAULT_GAIN, ts=TS, lead_steps=20, max_age_s=1e9,
               uncertainty=BOX.as_tuple())
    cfg.update(kw)
    core = Admission(AdmissionConfig(**cfg))
    return core


def test_the_admissions_tube_holds_the_loop_and_ends_at_the_next_switch():
    """From the latest measurement with the reference in force: the plants of the box stay
    inside it until the next scheduled switch; it says nothing from that step on."""
    core = _core()
    xs = schedule_states(NOM, [0.8 * P.r, 0.92 * P.l], K0, TS, [[0.0, 0.0], [1400.0, -200.0]],
                         [0, 30], (0.0, 0.0), 400)[0]
    for step in range(41):
        assert core.on_measurement(step, 1, xs[step][0], xs[step][1], 110.0, 0.0)
    core.schedule.entries[:] = [(30, (1400.0, -200.0), 'a'), (300, (900.0, -100.0), 'b')]
    tube, note = certified_tube(core)
    assert note == '' and tube.start_step == 41 and tube.end_step == 300, (note, tube)
    worst = max(tube.excess(s, *xs[s], run_id=1) for s in range(41, 300))
    assert worst <= 0.0, f'the box plant left its tube by {worst:.4g} W/var'
    assert np.isnan(tube.excess(300, *xs[300], run_id=1))
    shifted = [tube.excess(s, xs[s][0] + 200.0, xs[s][1], run_id=1) for s in range(41, 300)]
    assert max(shifted) > 0.0


@pytest.mark.parametrize('kw, why', [
    (dict(uncertainty=None), 'no plant box'),
    (dict(noise=(2.0, 2.0, 0.0)), 'sensor noise'),
    (dict(write_window=True), 'device'),
])
def test_no_tube_where_the_walk_does_not_give_one(kw, why):
    core = _core(**kw)
    core.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    tube, note = certified_tube(core)
    assert tube is None and why in note, note


def test_no_tube_before_a_measurement_or_next_to_a_switch():
    core = _core()
    assert certified_tube(core) == (None, 'no measurement yet')
    core.on_measurement(10, 1, 0.0, 0.0, 110.0, 0.0)
    core.schedule.entries[:] = [(11, (100.0, 0.0), 'a')]
    tube, note = certified_tube(core)
    assert tube is None and 'too close' in note, note


def test_alarm_level_stays_ok_on_a_plant_in_the_box():
    core = _core()
    alarm = PlantAlarm(P, TS, BOX, window=400, every=10_000)
    xs = schedule_states(NOM, [1.3 * P.r, 1.1 * P.l], K0, TS, [[900.0, 300.0]], [0],
                         (0.0, 0.0), 900)[0]
    core.on_measurement(0, 1, 0.0, 0.0, 110.0, 0.0)
    core.schedule.entries[:] = [(0, (900.0, 300.0), 'a')]
    alarm.set_tube(*certified_tube(core))
    for s in range(1, 900):
        alarm.observe(step=s, run_id=1, p=xs[s][0], q=xs[s][1], vg=110.0)
    st = alarm.status()
    assert st.level == OK and float(st.values['trajectory_excess']) <= 0.0, st.message
