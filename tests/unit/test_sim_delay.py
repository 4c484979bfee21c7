"""The simulator core's true plant and computation delay (inv_sim.simulator), against the
independent loop of tests/robust_reference.py (matrices by scipy's expm of a block matrix,
the law written out). No ROS."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from inv_core import ControlLaw, PlantParams, feedforward_offset
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_sim.grid import GridProfileConfig
from inv_sim.simulator import Simulator

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from robust_reference import delayed_reference, discretised  # noqa: E402

NOMINAL = PlantParams()
TRUE = PlantParams(r=0.12 * 0.7, l=0.004 * 0.9)          # R -30 %, L -10 %
K = np.array(DEFAULT_GAIN, dtype=float).reshape(2, 2)
WALK = GridProfileConfig(kind='random_walk', vg=110.0, sigma=0.3, seed=3)


def _run(sim, law, x_ref, steps):
    """Run the nominal law on ``sim`` (exact measurements); (truths, commands, states)."""
    truths, cmds, xs = [], [], [(sim.p, sim.q)]
    for _ in range(steps):
        m = sim.measurement()
        u = law(m.p, m.q, x_ref[0], x_ref[1], m.vg * m.vg)
        cmds.append(u)
        truths.append(sim.apply(*u, tag=m.step))
        xs.append((sim.p, sim.q))
    return truths, np.array(cmds), np.array(xs)


def test_without_delay_the_command_of_a_step_acts_over_it_on_the_true_plant():
    sim = Simulator(TRUE, DEFAULT_TS, (0.0, 0.0), WALK)
    law = ControlLaw(NOMINAL, K)
    truths, cmds, xs = _run(sim, law, (900.0, 100.0), 60)
    phi, gb, ge = discretised(TRUE.r, TRUE.l, TRUE.omega, DEFAULT_TS)
    for k, t in enumerate(truths):
        assert t.tag == k, (k, t.tag)
        assert t.u_mag == pytest.approx(math.hypot(*cmds[k]) / t.vg, rel=1e-12), k
        want = phi @ xs[k] + gb @ cmds[k] + ge * t.vg ** 2
        assert xs[k + 1] == pytest.approx(want, rel=1e-9, abs=1e-6), k


def test_with_delay_one_each_command_acts_a_period_later_and_the_first_step_is_at_rest():
    x_ref = np.array([900.0, 100.0])
    sim = Simulator(TRUE, DEFAULT_TS, (0.0, 0.0), WALK, delay=1)
    law = ControlLaw(NOMINAL, K)
    truths, cmds, xs = _run(sim, law, x_ref, 80)
    vgs = np.array([t.vg for t in truths])
    # the independent delayed loop, from the command in force before: [V_G(0)^2, 0]
    w0 = feedforward_offset(NOMINAL, x_ref)
    ref_x, applied = delayed_reference(TRUE.r, TRUE.l, TRUE.omega, DEFAULT_TS, K, x_ref,
                                       np.asarray(w0), (0.0, 0.0), (vgs[0] ** 2, 0.0), vgs)
    assert np.allclose(xs, ref_x, rtol=1e-9, atol=1e-6), np.abs(xs - ref_x).max()
    assert truths[0].tag is None
    assert truths[0].u_mag == pytest.approx(vgs[0], rel=1e-12)      # |[V_G^2, 0]| / V_G
    for k in range(1, len(truths)):
        assert truths[k].tag == k - 1, (k, truths[k].tag)
        assert truths[k].u_mag == pytest.approx(math.hypot(*cmds[k - 1]) / vgs[k], rel=1e-12)
        assert applied[k] == pytest.approx(cmds[k - 1], rel=1e-12)


def test_the_delay_changes_the_trajectory_and_a_restart_restores_the_command_at_rest():
    x_ref = (900.0, 100.0)
    law = ControlLaw(NOMINAL, K)
    a = Simulator(NOMINAL, DEFAULT_TS, (0.0, 0.0), WALK)
    b = Simulator(NOMINAL, DEFAULT_TS, (0.0, 0.0), WALK, delay=1)
    _, _, xa = _run(a, law, x_ref, 40)
    _, _, xb = _run(b, law, x_ref, 40)
    assert np.abs(xa - xb).max() > 10.0, 'a period of delay must change the transient'
    b.restart(2)
    assert b.pending == b.rest_command() and b.pending[1] == 0.0
    _, _, xb2 = _run(b, law, x_ref, 40)
    assert np.allclose(xb, xb2), 'a restarted run is the same run'


def test_the_command_at_rest_holds_a_nonzero_initial_state_on_the_true_plant():
    sim = Simulator(TRUE, DEFAULT_TS, (800.0, -200.0), GridProfileConfig(kind='constant'),
                    delay=1)
    u_p, u_q, _ = sim.rest_command()
    for _ in range(5):
        sim.apply(u_p, u_q)
    assert (sim.p, sim.q) == pytest.approx((800.0, -200.0), abs=1e-6)


@pytest.mark.parametrize('bad', [2, -1, 0.5, True, '1', None])
def test_a_delay_other_than_0_or_1_is_refused_naming_the_parameter(bad):
    with pytest.raises(ValueError, match='control.delay must be 0 or 1'):
        Simulator(NOMINAL, DEFAULT_TS, (0.0, 0.0), WALK, delay=bad)
