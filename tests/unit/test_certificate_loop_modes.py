"""Which modes prove the loop the nodes run (issue 9 item 3): LOOP_MODES and proves_running_loop.

Regression: with the shipped gain, mode continuous admits 7 paper-domain points from the
origin that violate in the sampled (ZOH) loop, e.g. [1150, -75]: an independent simulation of
the sampled loop (inv_core's law and plant, V_G held at 114.4 V) crosses 115.5 V at step 3.
"""

from __future__ import annotations

import numpy as np
import pytest

import inv_certificate
from inv_certificate import LOOP_MODES, MODES, achievable_mask, certify, proves_running_loop
from inv_certificate.domain import paper_domain
from inv_core import PlantParams, control_input, discretise, inverter_voltage, plant_step

P = PlantParams()
SHIPPED = np.array([[0.0288, 0.0937], [0.0978, 0.3207]])


def _sampled_u(x_ref, vg, n=200):
    """(smallest, largest) U of the ZOH loop from the origin with V_G held at ``vg``."""
    disc = discretise(P, 1e-3)
    x = np.zeros(2)
    us = []
    for _ in range(n):
        u = control_input(P, x, x_ref, vg ** 2, SHIPPED)
        us.append(float(inverter_voltage(u, vg)))
        x = plant_step(disc, x, u, vg ** 2)
    return min(us), max(us)


def _sampled_max_u(x_ref, vg):
    return _sampled_u(x_ref, vg)[1]


def test_only_sampled_proves_the_running_loop():
    assert LOOP_MODES == ('sampled',)
    assert set(LOOP_MODES) <= set(MODES)
    assert inv_certificate.LOOP_MODES is LOOP_MODES
    for mode in MODES:
        assert proves_running_loop(mode) is (mode == 'sampled')
        c = certify(P, [500.0, 0.0], [0.0, 0.0], SHIPPED, mode=mode)
        assert proves_running_loop(c) is (mode == 'sampled')
    for other in (None, 3, 'SAMPLED', ['sampled'], object()):
        assert proves_running_loop(other) is False


def test_continuous_admission_is_no_proof_for_the_sampled_loop():
    c = certify(P, [1150.0, -75.0], [0.0, 0.0], SHIPPED, mode='continuous')
    s = certify(P, [1150.0, -75.0], [0.0, 0.0], SHIPPED, mode='sampled')
    assert c.admitted and not proves_running_loop(c)
    assert not s.admitted and s.witness is not None and s.witness.step == 3
    assert _sampled_max_u(np.array([1150.0, -75.0]), P.vg_max) > P.u_max
    assert s.witness.u == pytest.approx(_sampled_max_u(np.array([1150.0, -75.0]),
                                                       s.witness.vg), abs=1e-9)


def test_every_point_continuous_admits_but_sampled_rejects_violates_in_simulation():
    dom = paper_domain()
    cont = achievable_mask(P, dom, [0.0, 0.0], SHIPPED, mode='continuous')
    samp = achievable_mask(P, dom, [0.0, 0.0], SHIPPED, mode='sampled')
    only = dom[cont & ~samp]
    assert len(only) == 7
    for x in only:
        c = certify(P, x, [0.0, 0.0], SHIPPED)
        assert c.witness is not None
        lo, hi = _sampled_u(x, c.witness.vg)
        if c.witness.limit == 'upper':
            assert hi > P.u_max + 1e-9 and hi == pytest.approx(c.witness.u, abs=1e-9)
        else:
            assert lo < P.u_min - 1e-9 and lo == pytest.approx(c.witness.u, abs=1e-9)


def test_paper_reason_says_figures_are_steady_state_and_x0_is_ignored():
    for x0 in ([0.0, 0.0], [3000.0, -600.0]):
        c = certify(P, [500.0, 0.0], x0, np.zeros((2, 2)), mode='paper')
        assert 'steady state only' in c.reason and 'x0 is ignored' in c.reason
        s = certify(P, [500.0, 0.0], [0.0, 0.0], np.zeros((2, 2)), mode='steady')
        assert (c.u_min_worst, c.u_max_worst) == (s.u_min_worst, s.u_max_worst)
        assert f'[{s.u_min_worst:.4f}, {s.u_max_worst:.4f}] V' in c.reason


@pytest.mark.parametrize('kind, broken, words', [
    ('sampled', lambda p: -p, 'not positive definite'),
    ('sampled', lambda p: np.full_like(p, np.nan), 'not finite'),
    ('continuous', lambda p: -p, 'not positive definite'),
])
def test_lyapunov_error_names_the_real_cause(monkeypatch, kind, broken, words):
    """A stabilising gain whose numerical Lyapunov matrix is unusable: the error says that
    (not "does not stabilise"); an unstable gain says "does not stabilise"."""
    from inv_certificate import CertificateError, _loop
    name = 'solve_discrete_lyapunov' if kind == 'sampled' else 'solve_continuous_lyapunov'
    real = getattr(_loop, name)
    monkeypatch.setattr(_loop, name, lambda *a: broken(real(*a)))
    monkeypatch.setattr(_loop, '_CACHE', type(_loop._CACHE)())
    mode = 'sampled' if kind == 'sampled' else 'continuous'
    with pytest.raises(CertificateError, match=words) as err:
        certify(P, [500.0, 0.0], [0.0, 0.0], SHIPPED, mode=mode)
    assert 'stabilises' in str(err.value) and 'does not stabilise' not in str(err.value)
    with pytest.raises(CertificateError, match='does not stabilise'):
        certify(P, [500.0, 0.0], [0.0, 0.0], -np.array([[0.08, 0.06], [-0.02, 0.16]]), mode=mode)
