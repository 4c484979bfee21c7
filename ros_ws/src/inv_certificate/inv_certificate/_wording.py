"""The words of a certificate's decision (ROS-free): where, which limit, the witness and the
reason of a rejection.
"""

from __future__ import annotations

from inv_certificate import _walk
from inv_certificate._walk import EPS
from inv_certificate.records import Witness

__all__ = []


def _ms(t):
    ms = t * 1e3
    return f'{ms:.1f} ms' if ms >= 1.0 or ms == 0.0 else f'{ms:.3g} ms'


def _where(step, t, kind):
    if step is None:
        return 'in steady state'
    if kind == 'continuous':
        return f'at t = {_ms(t)} (grid point {step})'
    return f'at step {step} ({_ms(t)})'


def _delayed_model_words(noise, x0_box, sep):
    """The sensor noise and the box around x0 of a delayed certificate in words, each after
    ``sep`` ('' for neither; the box's held command as the delayed walk takes it)."""
    out = ''
    if noise is not None:
        out += f'{sep}{noise.describe()}'
    if x0_box is not None:
        out += (f'{sep}from any state within +-({x0_box[0]:g} W, {x0_box[1]:g} var) of x0 (the '
                f'command in force holding one of them)')
    return out


def _limit_words(limit, u, p):
    if limit == 'upper':
        return f'reach {u:.4f} V, above the {p.u_max:.2f} V upper limit'
    return f'fall to {u:.4f} V, below the {p.u_min:.2f} V lower limit'

def _witness(params, res, h, s_lo, s_vg_lo, s_hi, s_vg_hi, eps=EPS):
    """A counterexample only where U exceeds a limit by more than the margin, else None."""
    ex_hi = float(res.phi[0]) - params.u_max
    ex_lo = params.u_min - float(res.plo[0])
    if max(ex_hi, ex_lo) > eps:
        if ex_hi >= ex_lo:
            k = int(res.phi_step[0])
            return Witness(k, k * h, float(res.phi_vg[0]), float(res.phi[0]), 'upper')
        k = int(res.plo_step[0])
        return Witness(k, k * h, float(res.plo_vg[0]), float(res.plo[0]), 'lower')
    return _steady_witness(params, s_lo, s_vg_lo, s_hi, s_vg_hi, eps)


def _steady_witness(params, s_lo, s_vg_lo, s_hi, s_vg_hi, eps=EPS):
    ex_hi, ex_lo = s_hi - params.u_max, params.u_min - s_lo
    if max(ex_hi, ex_lo) <= eps:
        return None
    if ex_hi >= ex_lo:
        return Witness(None, None, s_vg_hi, s_hi, 'upper')
    return Witness(None, None, s_vg_lo, s_lo, 'lower')


def _no_margin(params, u, limit, where, eps=EPS):
    lim = params.u_max if limit == 'upper' else params.u_min
    return (f'rejected: no margin: {where} the inverter voltage reaches {u:.10g} V, within '
            f'{eps:g} V of the {limit} limit {lim:.2f} V (admission needs a margin >= {eps:g} V); '
            f'no witness is claimed')


def _reject_reason(params, kind, why, witness, res, s_lo, s_vg_lo, s_hi, s_vg_hi, hi, lo,
                   tail, steps, h, eps=EPS):
    if witness is not None:
        held = 'held at' if kind == 'sampled' else 'at'
        return (f'rejected: {_where(witness.step, witness.time, kind)} with V_G {held} '
                f'{witness.vg:.2f} V the inverter voltage would '
                f'{_limit_words(witness.limit, witness.u, params)}')
    if why == _walk.WHY_STEADY:
        upper = params.u_max - s_hi <= s_lo - params.u_min
        u, vg = (s_hi, s_vg_hi) if upper else (s_lo, s_vg_lo)
        return _no_margin(params, u, 'upper' if upper else 'lower',
                          f'in steady state with V_G at {vg:.2f} V', eps)
    if why == _walk.WHY_STEP:
        p_hi, p_lo = float(res.phi[0]), float(res.plo[0])
        upper = params.u_max - p_hi <= p_lo - params.u_min
        margin = params.u_max - p_hi if upper else p_lo - params.u_min
        if kind == 'continuous' and margin >= eps:
            return (f'rejected (conservatively): no grid point comes within {eps:g} V of a '
                    f'limit, but the inter-sample bound cannot exclude U reaching '
                    f'[{lo:.4f}, {hi:.4f}] V between grid points (limits '
                    f'[{params.u_min:.2f}, {params.u_max:.2f}] V)')
        k = int(res.phi_step[0] if upper else res.plo_step[0])
        return _no_margin(params, p_hi if upper else p_lo, 'upper' if upper else 'lower',
                          _where(k, k * h, kind), eps)
    return (f'rejected (conservatively): the error decays too slowly to be certified '
            f'within {steps} steps; the tail bound is still {tail:.3g} V, '
            f'more than the margin left; no witness is claimed')
