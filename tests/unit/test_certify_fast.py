"""``certify`` and ``achievable_mask`` decide exactly as before the speed work (issue 25).

Reference: ``tests/certify_reference.py``, a frozen copy of the nominal certificate (the box,
exact measurements, the default margin) as it was. On random gains, setpoints (the paper
domain and far outside it), initial states (the origin, the domain, near the setpoint) and
input types (lists, tuples, arrays), ``certify`` must give the same Certificate: every field,
the reason word for word, the binding and the witness (the compute time excepted).
``achievable_mask`` must give the reference's decision at every point.
"""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from certify_reference import certify_reference  # noqa: E402

from inv_certificate import achievable_mask, certify  # noqa: E402
from inv_certificate.domain import paper_domain  # noqa: E402
from inv_core import PlantParams, is_stabilising  # noqa: E402
from inv_core.defaults import DEFAULT_GAIN  # noqa: E402

P = PlantParams()
SHIPPED = np.array(DEFAULT_GAIN, dtype=float).reshape(2, 2)
_DOM = paper_domain()


def _gain(rng):
    while True:
        k = SHIPPED * rng.uniform(0.2, 3.0, (2, 2)) + rng.normal(0.0, 0.02, (2, 2))
        if is_stabilising(P, k, 1e-3):
            return k


def _case(rng, n):
    xr = _DOM[rng.choice(_DOM.shape[0], n)].copy()
    far = rng.random(n) < 0.2
    xr[far] = np.column_stack([rng.uniform(-4000, 7000, far.sum()),
                               rng.uniform(-3000, 1500, far.sum())])
    u = rng.random()
    if u < 0.4:
        x0 = np.zeros((n, 2))
    elif u < 0.7:
        x0 = _DOM[rng.choice(_DOM.shape[0], n)]
    else:
        x0 = xr + rng.normal(0.0, 300.0, (n, 2))
    return xr, x0


def _fields(cert):
    d = dataclasses.asdict(cert)
    d.pop('compute_time_s')
    return d


def _as(kind, v):
    if kind == 'list':
        return np.asarray(v).tolist()
    if kind == 'tuple':
        a = np.asarray(v)
        return tuple(map(tuple, a.tolist())) if a.ndim == 2 else tuple(a.tolist())
    return np.asarray(v)


@pytest.mark.parametrize('seed', range(8))
def test_certify_is_the_reference_field_by_field(seed):
    rng = np.random.default_rng(25000 + seed)
    k = SHIPPED if seed < 2 else _gain(rng)
    xr, x0 = _case(rng, 150)
    seen = set()
    for i in range(xr.shape[0]):
        kind = ('array', 'list', 'tuple')[i % 3]
        kw = {} if i % 2 else {'margin': 1e-6}           # the default margin, given
        got = certify(P, _as(kind, xr[i]), _as(kind, x0[i]), _as(kind, k), **kw)
        ref = certify_reference(P, xr[i], x0[i], k)
        g, r = _fields(got), _fields(ref)
        diff = {f: (g[f], r[f]) for f in r if g.get(f) != r[f]}
        assert not diff, f'seed {seed}, setpoint {xr[i].tolist()} from {x0[i].tolist()}: {diff}'
        seen.add((got.admitted, got.witness is None))
    assert (False, False) in seen, f'seed {seed}: no rejection with a witness in {seen}'
    if seed < 2:
        assert (True, True) in seen, f'seed {seed}: no admission in {seen}'


@pytest.mark.parametrize('seed', range(3))
def test_mask_is_the_reference_decision(seed):
    rng = np.random.default_rng(26000 + seed)
    k = SHIPPED if seed == 0 else _gain(rng)
    xr, x0 = _case(rng, 400)
    got = achievable_mask(P, xr, x0, k)
    ref = np.array([certify_reference(P, xr[i], x0[i], k).admitted for i in range(len(xr))])
    bad = np.flatnonzero(got != ref)
    assert bad.size == 0, (f'seed {seed}: the mask differs from the reference at '
                           f'{bad.size} setpoints, e.g. {xr[bad[0]].tolist()}')
    assert 0 < got.sum() < got.size, f'seed {seed}: {got.sum()} of {got.size} admitted'


def test_walks_past_the_fine_blocks_are_the_reference():
    """The blocks after step 80 (one array pass each) as well as the fine ones."""
    rng = np.random.default_rng(25)
    pts = _DOM[rng.choice(_DOM.shape[0], 400, replace=False)]
    long = 0
    for x in pts:
        got = certify(P, x, np.zeros(2), SHIPPED)
        if got.horizon_steps <= 80:
            continue
        long += 1
        g, r = _fields(got), _fields(certify_reference(P, x, np.zeros(2), SHIPPED))
        diff = {f: (g[f], r[f]) for f in r if g[f] != r[f]}
        assert not diff, f'setpoint {x.tolist()}: {diff}'
    assert long > 0, 'no setpoint of the sample walked past step 80'


@pytest.mark.parametrize('bad', [np.nan, np.inf, -np.inf, 2e6])
def test_array_fast_path_refuses_what_the_general_checks_refuse(bad):
    """The float64-array shortcut of the input checks lets no NaN, inf or out-of-range number
    through: a gain (2x2 or 4) and a setpoint/state array with one bad entry are refused
    with the reason, as lists are."""
    from inv_certificate import CertificateError
    for shape in ((2, 2), (4,)):
        k = SHIPPED.copy().reshape(shape)
        k.flat[3] = bad
        with pytest.raises(CertificateError, match='gain K'):
            certify(P, [500.0, 0.0], [0.0, 0.0], k)
    for arg in ('x_ref', 'x0'):
        v = np.array([500.0, bad * 1e3])
        args = {'x_ref': [500.0, 0.0], 'x0': [0.0, 0.0], arg: v}
        with pytest.raises(CertificateError, match=arg):
            certify(P, args['x_ref'], args['x0'], SHIPPED)
