"""``certify`` on the request path (ROS-free): mode sampled, the V_G box, exact measurements,
the nominal plant, the default margin (None, or :data:`EPS` given as a float: the plans' hold
proofs give it), on plainly typed input (floats, float64 arrays).

:func:`certify_nominal` gives the Certificate the general path of
:func:`inv_certificate.certificate.certify` gives, field by field (the reason word for word;
``tests/unit/test_certify_fast.py`` compares it with a frozen copy of that path), with less
around the walk: no conversion of plain input, the loop check once per cached loop, the walk of
:mod:`inv_certificate._walk_nominal`. Anything else returns None and the general path checks
and decides. :func:`checked_loop` is the loop check both paths use.
"""

from __future__ import annotations

import math
import time

import numpy as np

from inv_core import PlantParams

from inv_certificate import _walk, _walk_error, _walk_nominal
from inv_certificate._walk import EPS
from inv_certificate._wording import _reject_reason, _where, _witness
from inv_certificate.errors import CertificateError
from inv_certificate.inputs import K_MAX, TS_MAX, TS_MIN, X_MAX
from inv_certificate.records import _CERT_DEFAULTS, Binding, Certificate

__all__ = ['certify_nominal', 'checked_loop', 'BIND_TOL']

#: An extreme within this of the steady state's (V) is bound at its step, not at the steady state.
BIND_TOL = 1e-12


def checked_loop(params, k, mode, ts, key):
    """Cached loop data; raises CertificateError if the loop is unstable."""
    kind = 'continuous' if mode in ('continuous', 'paper') else 'sampled'
    ld = _walk.loop_data(params, key, kind, ts)
    if ld.unstable:
        if kind == 'sampled':
            raise CertificateError(
                f'gain K={k.tolist()} does not stabilise the sampled loop (ts = {ts:g} s): '
                f'spectral radius of phi - gamma B K is {ld.spectral_radius:.6g} (must be < 1)')
        raise CertificateError(
            f'gain K={k.tolist()} does not stabilise the loop: the largest real part of the '
            f'eigenvalues of A - B K is {ld.max_real:+.6g} 1/s (must be < 0)')
    if not ld.stable:
        loop = 'sampled' if kind == 'sampled' else 'continuous'
        raise CertificateError(
            f'gain K={k.tolist()} stabilises the {loop} loop (spectral radius '
            f'{ld.spectral_radius:.6g}, largest real part {ld.max_real:+.6g} 1/s), but the '
            f'Lyapunov tail bound cannot be built numerically: {ld.lyapunov_problem}; refused '
            f'(the loop is too close to the stability limit or badly conditioned)')
    if kind == 'sampled':
        eb = _walk_error.error_bound(ld)
        if not eb.bound <= EPS:
            raise CertificateError(
                f'gain K={k.tolist()}: the numerical error bound of the walk for this loop is '
                f'{eb.bound:.3g} V, more than the decision margin {EPS:g} V '
                f'(docs/certificate.md, "Numerical error of the walk"); refused')
    return ld

_F64 = np.dtype(float)
_FLOAT = float


def _pair(v):
    """``v`` as two finite Python floats within X_MAX when it is plainly that (a float64
    array of shape (2,), or a list/tuple of two floats), else None (the general checks)."""
    if v.__class__ is np.ndarray:
        if v.shape != (2,) or v.dtype != _F64:
            return None
        a, b = v.tolist()
    elif v.__class__ in (list, tuple) and len(v) == 2:
        a, b = v
        if a.__class__ is not _FLOAT or b.__class__ is not _FLOAT:
            return None
    else:
        return None
    if -X_MAX <= a <= X_MAX and -X_MAX <= b <= X_MAX:       # NaN fails both
        return a, b
    return None


def _gain_floats(gain):
    """The gain as its row-major float tuple when it is plainly a finite 2x2 (array of float64,
    nested or flat list/tuple of floats) within K_MAX, else None (the general checks)."""
    if gain.__class__ is np.ndarray:
        if gain.dtype != _F64 or gain.shape not in ((2, 2), (4,)):
            return None
        flat = tuple(gain.ravel().tolist())
    elif gain.__class__ in (list, tuple):
        if len(gain) == 2:
            r0, r1 = gain
            if r0.__class__ not in (list, tuple) or r1.__class__ not in (list, tuple) \
                    or len(r0) != 2 or len(r1) != 2:
                return None
            flat = (*r0, *r1)
        elif len(gain) == 4:
            flat = tuple(gain)
        else:
            return None
        for x in flat:
            if x.__class__ is not _FLOAT:
                return None
    else:
        return None
    for x in flat:
        if not -K_MAX <= x <= K_MAX:
            return None
    return flat


class _OneRow:
    """One row of a walk as :func:`_witness` and :func:`_reject_reason` read it."""

    __slots__ = ('phi', 'phi_step', 'phi_vg', 'plo', 'plo_step', 'plo_vg')

    def __init__(self, hi, hi_k, hi_vg, lo, lo_k, lo_vg):
        self.phi, self.phi_step, self.phi_vg = (hi,), (hi_k,), (hi_vg,)
        self.plo, self.plo_step, self.plo_vg = (lo,), (lo_k,), (lo_vg,)


def certify_nominal(params, x_ref, x0, gain, ts, t_start):
    """``certify`` in mode sampled for the box, exact measurements and the nominal plant, on
    plainly typed input (floats, float64 arrays): the same Certificate, field by field, as
    the general path below (tests/unit/test_certify_fast.py), with less around the walk.
    None for anything else (the general path then checks and decides)."""
    if params.__class__ is not PlantParams or ts.__class__ is not _FLOAT \
            or not TS_MIN <= ts <= TS_MAX:
        return None
    xr = _pair(x_ref)
    xs = _pair(x0)
    flat = _gain_floats(gain)
    if xr is None or xs is None or flat is None:
        return None
    ld = _walk.loop_data(params, flat, 'sampled', ts)        # the one loop cache
    if not ld.__dict__.get('_request_checked'):
        checked_loop(params, np.array(flat).reshape(2, 2), 'sampled', ts, flat)   # or raises
        ld._request_checked = True
    eps = EPS
    p_ref, q_ref = xr
    s_lo, s_vg_lo, s_hi, s_vg_hi, wi1, wi2 = _walk_nominal.steady_floats(ld, p_ref, q_ref)
    out = _walk_nominal.walk_box(ld, xs[0] - p_ref, xs[1] - q_ref, wi1, wi2, s_lo, s_hi, eps)
    if out is None:
        return None
    admitted, why, hi, hi_k, hi_vg, lo, lo_k, lo_vg, tail, steps, capped = out
    if not (math.isfinite(hi) and math.isfinite(lo) and math.isfinite(tail)):
        raise CertificateError('the walk produced non-finite voltages for this input; refused')
    h = ld.h
    u_max_worst = max(hi, s_hi)
    u_min_worst = min(lo, s_lo)
    m_lo, m_hi = u_min_worst - params.u_min, params.u_max - u_max_worst
    if m_lo < m_hi:                  # the binding limit, and where (the general path's rule)
        binding = (_binding(lo_k, lo_k * h, lo_vg, 'lower') if lo <= s_lo + BIND_TOL
                   else _binding(None, None, s_vg_lo, 'lower'))
    else:
        binding = (_binding(hi_k, hi_k * h, hi_vg, 'upper') if hi >= s_hi - BIND_TOL
                   else _binding(None, None, s_vg_hi, 'upper'))
    witness = None
    if admitted:
        where = _where(binding.step, binding.time, 'sampled')
        side = binding.limit
        m = m_lo if side == 'lower' else m_hi
        reason = (f'admitted: for every V_G in [{params.vg_min:.2f}, {params.vg_max:.2f}] V the '
                  f'inverter voltage stays within [{u_min_worst:.2f}, {u_max_worst:.2f}] V over '
                  f'the whole trajectory (limits [{params.u_min:.2f}, {params.u_max:.2f}] V); '
                  f'closest: {m:.3f} V from the {side} limit {where} with V_G = '
                  f'{binding.vg:.2f} V')
        if capped:
            reason += (f'; extremes known to within {tail:.2g} V only (the {steps}-step '
                       f'cap was reached, the decision is proved)')
    else:
        res = _OneRow(hi, hi_k, hi_vg, lo, lo_k, lo_vg)
        witness = _witness(params, res, h, s_lo, s_vg_lo, s_hi, s_vg_hi, eps)
        reason = _reject_reason(params, 'sampled', why, witness, res, s_lo, s_vg_lo, s_hi,
                                s_vg_hi, hi, lo, tail, steps, h, eps)
        if witness is None and abs(min(m_lo, m_hi)) <= eps and 'no margin' not in reason:
            reason = (f'rejected: no margin (the worst case is within {eps:g} V of a limit, '
                      f'no witness is claimed): ' + reason)
    cert = object.__new__(Certificate)
    d = cert.__dict__
    d.update(_CERT_DEFAULTS)
    d.update(admitted=admitted, u_min_worst=u_min_worst, u_max_worst=u_max_worst,
             margin_lower=m_lo, margin_upper=m_hi, binding=binding, witness=witness,
             reason=reason, horizon_steps=steps, tail_bound=tail, horizon_capped=capped,
             grid_step=h, compute_time_s=time.perf_counter() - t_start, mode='sampled',
             gain=(flat[:2], flat[2:]), ts=ts, x0=xs, x_ref=xr, params=params,
             steady_u_min=s_lo, steady_u_max=s_hi, margin=eps)
    return cert


def _binding(step, t, vg, limit):
    """A Binding without the frozen ``__init__``'s per-field ``object.__setattr__``; same object."""
    b = object.__new__(Binding)
    b.__dict__.update(step=step, time=t, vg=vg, limit=limit)
    return b
