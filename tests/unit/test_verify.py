"""The demo's verification must be able to say FAILED (issue 9): doctored runs.

Each check is fed a genuine run (PASSED) and copies with one thing wrong: a
recorded violation under an admitted setpoint, a witness that does not
reproduce (wrong U, a V_G that does not cross, the other limit), lost and
foreign messages, an empty run. Truth arrays are built here; the witness is
checked by replaying it in the simulator core, not by the certificate code.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from inv_bag.bagdata import RunData
from inv_bringup.verify import count_lines, replay_witness, verify_run
from inv_certificate import certify
from inv_core import PlantParams

P = PlantParams()
K = (0.08, 0.06, -0.02, 0.16)


def _run(n=200, admitted_from=100, u=None, violation=None) -> RunData:
    """A truth record of ``n`` steps, the hold setpoint then an admitted one."""
    run = RunData()
    steps = np.arange(n, dtype=np.int64)
    u_mag = np.full(n, 0.5 * (P.u_min + P.u_max)) if u is None else np.asarray(u, float)
    run.truth = {'step': steps, 'run_id': np.full(n, 7, dtype=np.int64),
                 'vg': np.full(n, 110.0), 'u_mag': u_mag,
                 'u_min': np.full(n, P.u_min), 'u_max': np.full(n, P.u_max),
                 'violation': np.zeros(n, bool) if violation is None else violation,
                 'cert': np.array([''] * admitted_from + ['c-1'] * (n - admitted_from),
                                  dtype=object)}
    return run


@pytest.fixture(scope='module')
def rejections():
    out = []
    for x_ref in ((900.0, 100.0), (3000.0, -611.0)):
        c = certify(P, x_ref, (0.0, 0.0), K)
        assert not c.admitted
        d = c.to_dict()
        assert d['witness'] and d['witness']['step'] >= 0
        out.append((x_ref[0], x_ref[1], d))
    return out


def _verify(run, rej, published=None, recorded=None):
    lines = []
    ok = verify_run(run, rej, published, recorded, log=lines.append)
    return ok, '\n'.join(lines)


def test_a_genuine_run_passes(rejections):
    ok, out = _verify(_run(), rejections, {'/a': 3}, {'/a': 3})
    assert ok, out
    assert out.count('crossed: OK') == 2 and 'FAIL' not in out


@pytest.mark.parametrize('where', ['above', 'below', 'flag'])
def test_a_violation_under_an_admitted_setpoint_fails(rejections, where):
    u = np.full(200, 110.0)
    viol = np.zeros(200, bool)
    if where == 'above':
        u[150] = P.u_max + 1e-3
    elif where == 'below':
        u[150] = P.u_min - 1e-3
    else:
        viol[150] = True            # the simulator's own flag, U in range
    ok, out = _verify(_run(u=u, violation=viol), rejections)
    assert not ok
    assert 'violations: 1 FAIL (first at step 150)' in out


def test_a_violation_under_the_hold_setpoint_is_counted_not_failed(rejections):
    u = np.full(200, 110.0)
    u[20] = P.u_max + 1.0
    ok, out = _verify(_run(u=u), rejections)
    assert ok, out
    assert 'steps under the hold setpoint (before any admission): 100, violations: 1' in out


def test_a_run_without_truth_fails(rejections):
    run = _run()
    run.truth = {k: v[:0] for k, v in run.truth.items()}
    ok, out = _verify(run, rejections)
    assert not ok and 'nothing to verify' in out


@pytest.mark.parametrize('doctor, needle', [
    (lambda w: w.update(u=w['u'] + 0.01), "not with the certificate's U: FAIL"),
    (lambda w: w.update(vg=110.0), 'NOT crossed: FAIL'),
    (lambda w: w.update(limit='lower'), 'NOT crossed: FAIL'),
    (lambda w: w.update(step=w['step'] + 400), 'FAIL'),
    (lambda w: w.pop('vg'), 'cannot be replayed'),
])
def test_a_witness_that_does_not_reproduce_fails(rejections, doctor, needle):
    bad = copy.deepcopy(rejections)
    doctor(bad[0][2]['witness'])
    ok, out = _verify(_run(), bad)
    assert not ok, out
    assert needle in out
    assert out.count('crossed: OK') == 1        # the other witness still reproduces


def test_the_genuine_witness_really_crosses_in_the_simulator(rejections):
    """Independent of the certificate: the replayed U is beyond the limit it names."""
    for _p, _q, cert in rejections:
        rep = replay_witness(cert)
        lim = P.u_max if rep.limit == 'upper' else P.u_min
        assert (rep.u_simulated - lim) * (1 if rep.limit == 'upper' else -1) > 0
        assert rep.u_simulated == pytest.approx(cert['witness']['u'], abs=1e-6)


def test_lost_and_foreign_messages_fail_and_are_named():
    ok, lines = count_lines({'/a': 5, '/b': 5}, {'/a': 5, '/b': 5})
    assert ok and not any('LOST' in x or 'EXTRA' in x for x in lines)
    ok, lines = count_lines({'/a': 5, '/b': 5}, {'/a': 4, '/b': 5})
    assert not ok and any(x.startswith('/a') and 'LOST 1' in x for x in lines)
    ok, lines = count_lines({'/a': 5}, {'/a': 7, '/c': 2})
    assert not ok
    a = next(x for x in lines if x.startswith('/a'))
    c = next(x for x in lines if x.startswith('/c'))
    assert 'LOST' not in a and '2 EXTRA' in a and 'outside this suite' in a
    assert '2 EXTRA' in c
    ok, out = _verify(_run(), [], {'/a': 5}, {'/a': 6})
    assert not ok and 'EXTRA' in out
