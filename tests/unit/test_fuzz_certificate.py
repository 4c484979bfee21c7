"""Fuzz certify / achievable_mask: only CertificateError or a valid answer, for any input.

Seeded random and extreme values (+-1e308, 1e200, 1e-308, huge and negative ts, NaN, inf,
empty and oversized arrays, strings, booleans, None, wrong types for params and gain). Any
other exception (UnboundLocalError, FloatingPointError, TypeError, a solver panic, ...) fails.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from inv_certificate import Certificate, CertificateError, achievable_mask, certify
from inv_core import PlantParams

P = PlantParams()
SHIPPED = [[0.0288, 0.0937], [0.0978, 0.3207]]
EXTREME = [0.0, -0.0, 1e308, -1e308, 1e200, -1e200, 1e154, 1.4e154, 1e-308, -1e-308, 5e-324,
           math.inf, -math.inf, math.nan, 1e9, 1e9 + 1, 3000.0, -611.0, 1e12]
WEIRD = ['1', 'abc', b'1', True, False, None, [], {}, object(), 1j, np.bool_(True),
         [1.0], [1.0, 2.0, 3.0], [[1.0, 2.0]], ['1', '2'], [True, 1.0], [None, 1.0],
         [1.0, '2'], np.array(['1', '2']), np.array([1 + 0j, 2]), [[1.0], [2.0, 3.0]]]


def _valid(c):
    assert isinstance(c, Certificate)
    assert isinstance(c.admitted, bool)
    for v in (c.u_min_worst, c.u_max_worst, c.margin_lower, c.margin_upper):
        assert math.isfinite(v)
    assert isinstance(c.reason, str) and c.reason
    assert (c.witness is None) or not c.admitted


def _call(fn, *args, **kwargs):
    try:
        out = fn(*args, **kwargs)
    except CertificateError as exc:
        # a reason that names the input, not the last-resort guard around an internal error
        assert str(exc) and 'could not be computed' not in str(exc), str(exc)
        return None
    return out


def _value(rng):
    r = rng.random()
    if r < 0.45:
        return float(rng.choice(EXTREME))
    if r < 0.55:
        return WEIRD[int(rng.integers(len(WEIRD)))]
    return float(rng.normal(0.0, 10.0 ** rng.integers(0, 6)))


def _vec(rng):
    r = rng.random()
    if r < 0.15:
        return WEIRD[int(rng.integers(len(WEIRD)))]
    if r < 0.25:
        return [_value(rng) for _ in range(int(rng.integers(0, 4)))]
    return [_value(rng), _value(rng)]


def _gain(rng):
    r = rng.random()
    if r < 0.3:
        return SHIPPED
    if r < 0.45:
        return WEIRD[int(rng.integers(len(WEIRD)))]
    if r < 0.6:
        return [_value(rng) for _ in range(4)]
    return [[_value(rng), _value(rng)], [_value(rng), _value(rng)]]


def _ts(rng):
    return rng.choice([1e-3, 1e-3, 5e-4, 0.0, -1e-3, 1e308, -1e308, 1e-308, 1e-7, 1e-6, 1.0,
                       1.5, math.nan, math.inf, '1e-3', True, None, 10 ** 400])


@pytest.mark.parametrize('seed', range(12))
def test_certify_fuzz(seed):
    rng = np.random.default_rng(seed)
    for _ in range(150):
        mode = str(rng.choice(['sampled', 'sampled', 'steady', 'continuous', 'bogus']))
        params = P if rng.random() < 0.9 else WEIRD[int(rng.integers(len(WEIRD)))]
        x_ref = _vec(rng)
        x0 = _vec(rng) if rng.random() < 0.5 else [0.0, 0.0]
        c = _call(certify, params, x_ref, x0, _gain(rng), ts=_ts(rng), mode=mode)
        if c is not None:
            _valid(c)


@pytest.mark.parametrize('x_ref', [(1e200, 0.0), (0.0, 1e200), (1.4e154, 0.0), (-1e308, 1e308),
                                   (1e-308, -1e-308), (1e9, -1e9)])
@pytest.mark.parametrize('mode', ['sampled', 'steady', 'continuous', 'paper'])
def test_certify_extreme_setpoints_regression(x_ref, mode):
    """Issue 9 item 2: (1e200, 0) raised UnboundLocalError in the walk."""
    c = _call(certify, P, x_ref, [0.0, 0.0], SHIPPED, mode=mode)
    if c is not None:
        _valid(c)
    c = _call(certify, P, [0.0, 0.0], x_ref, SHIPPED, mode='sampled')
    if c is not None:
        _valid(c)


def test_out_of_range_setpoint_refused_with_reason():
    with pytest.raises(CertificateError, match='out of range'):
        certify(P, (1e200, 0.0), (0.0, 0.0), SHIPPED)
    with pytest.raises(CertificateError, match='out of range'):
        certify(P, (0.0, 0.0), (1e10, 0.0), SHIPPED)
    with pytest.raises(CertificateError, match='out of range'):
        certify(P, (0.0, 0.0), (0.0, 0.0), [[1e7, 0.0], [0.0, 0.1]])


@pytest.mark.parametrize('bad', [True, False, '1', ['1', '2'], [True, 0.0], np.array([True, False]),
                                 [None, 0.0], np.array(['1.0', '2.0']), [1 + 2j, 0.0]])
def test_strings_and_booleans_are_not_numbers(bad):
    with pytest.raises(CertificateError):
        certify(P, bad, [0.0, 0.0], SHIPPED)
    with pytest.raises(CertificateError):
        certify(P, [500.0, 0.0], bad, SHIPPED)
    with pytest.raises(CertificateError):
        achievable_mask(P, [bad, bad], [0.0, 0.0], SHIPPED)
    with pytest.raises(CertificateError):
        certify(P, [500.0, 0.0], [0.0, 0.0], SHIPPED, ts=True)
    with pytest.raises(CertificateError):
        certify(P, [500.0, 0.0], [0.0, 0.0], [[True, 0.0], [0.0, 0.1]])


@pytest.mark.parametrize('seed', range(6))
def test_achievable_mask_fuzz(seed):
    rng = np.random.default_rng(1000 + seed)
    for _ in range(40):
        n = int(rng.choice([0, 1, 2, 7, 50]))
        r = rng.random()
        if r < 0.1:
            x_refs = WEIRD[int(rng.integers(len(WEIRD)))]
        elif r < 0.2:
            x_refs = rng.normal(0, 1000, (n, int(rng.integers(1, 4))))
        else:
            x_refs = np.array([[_value(rng) if rng.random() < 0.3 else rng.uniform(0, 5000),
                                _value(rng) if rng.random() < 0.3 else rng.uniform(-2000, 200)]
                               for _ in range(n)], dtype=object).reshape(n, 2) \
                if rng.random() < 0.3 else rng.uniform(-3000, 8000, (n, 2))
        x0 = [0.0, 0.0] if rng.random() < 0.6 else _vec(rng)
        mode = str(rng.choice(['sampled', 'steady', 'continuous']))
        m = _call(achievable_mask, P, x_refs, x0, _gain(rng), ts=_ts(rng), mode=mode)
        if m is not None:
            assert m.dtype == bool and m.shape == (np.asarray(x_refs).shape[0],)


def test_oversized_and_empty_arrays():
    from inv_certificate.certificate import MASK_MAX
    assert achievable_mask(P, np.zeros((0, 2)), [0, 0], SHIPPED).shape == (0,)
    with pytest.raises(CertificateError, match='more than'):
        achievable_mask(P, np.zeros((MASK_MAX + 1, 2)), [0, 0], SHIPPED, mode='steady')
    with pytest.raises(CertificateError):
        achievable_mask(P, np.zeros((3,)), [0, 0], SHIPPED)
    with pytest.raises(CertificateError):
        certify(P, np.zeros((0,)), [0, 0], SHIPPED)
    with pytest.raises(CertificateError):
        certify(P, np.zeros(10 ** 6), [0, 0], SHIPPED)
