"""The achievability certificate of a power setpoint (pure Python, no rclpy).

Question: with the law ``u = -K (x - x_ref) - B^-1 A x_ref - B^-1 E d`` (paper
eq. 10), started from ``x_0``, does the inverter voltage ``U = ||u|| / V_G``
stay in ``[u_min, u_max]`` at every instant and for every grid voltage
``V_G in [vg_min, vg_max]``? Write ``u = w + [d, 0]`` with the offset
``w = w_inf - K e``, ``w_inf = -B^-1 A x_ref`` and ``e = x - x_ref``.

Modes (see ``docs/certificate.md``):

``steady``
    Only the steady state ``w = w_inf`` (a necessary condition, K-independent).
``sampled`` (default)
    The ZOH loop the nodes run, every step ``k >= 0`` (``k = 0`` is the first
    command, computed from ``x_0``): ``e_{k+1} = (phi - gamma B K) e_k``. Exact
    for the simulated plant; finite horizon closed by a Lyapunov tail bound.
``continuous``
    The paper's continuous-time loop, every ``t >= 0``, on a grid of step
    ``ts / 100`` with a rigorous inter-sample bound (conservative).
``paper``
    The paper's SDPs P1/P2 verbatim (cvxpy, Clarabel by default). Reported as
    the paper defines it; not a sound test for K != 0 (see the docs).

The worst case over V_G is closed form (:func:`worst_case_voltage`).
"""

from __future__ import annotations

import math
import time

import numpy as np

from inv_core import PlantParams, checks, feedforward_offset

from inv_certificate import _walk, delay as _delay, robust, robust_delay
from inv_certificate._loop_check import BIND_TOL as _BIND_TOL
from inv_certificate._loop_check import checked_loop as _loop
from inv_certificate._wording import (_limit_words, _no_margin, _reject_reason, _steady_witness,
                                      _where, _witness)
from inv_certificate import envelope as _envelope
from inv_certificate._grid import _grid_arrays, _grid_model, _grid_words
from inv_certificate._voltage import extremes as _extremes
from inv_certificate._walk import EPS, LEGACY_EPS
from inv_certificate.errors import CertificateError
from inv_certificate.inputs import (MASK_MAX, X_MAX, _check_margin, _check_model,
                                    _check_params, _check_solver, _check_ts, _gain, _guarded,
                                    _numeric, _vector)
from inv_certificate.records import (LOOP_MODES, MODES, Binding, Certificate, Witness,
                                     _make_certificate)

__all__ = [
    'MODES',
    'LOOP_MODES',
    'EPS',
    'LEGACY_EPS',
    'proves_running_loop',
    'CertificateError',
    'Binding',
    'Witness',
    'Certificate',
    'certify',
    'achievable_mask',
    'worst_case_voltage',
    'steady_state_voltage',
]

# --------------------------------------------------------------------------- checks

def _check_mode(mode):
    if not isinstance(mode, str) or mode not in MODES:
        raise CertificateError(f'unknown certificate mode {mode!r}; expected one of {MODES}')


# --------------------------------------------------------------------------- public helpers

def worst_case_voltage(params: PlantParams, w):
    """Extremes of U (V) over every V_G in bounds, for offsets ``w`` (..., 2) V^2.

    Returns ``(u_lo, vg_lo, u_hi, vg_hi)``, each of shape (...): the smallest U
    and the V_G reaching it (``sqrt(clamp(||w||, d_min, d_max))``), the largest
    U and its V_G (``vg_min`` or ``vg_max``). The one closed form
    (:func:`inv_certificate._voltage.extremes`) over the box.

    Raises
    ------
    CertificateError
        If ``params`` is not a PlantParams or ``w`` is not real numbers of shape
        (..., 2) (:mod:`inv_core.checks`); never any other exception. NaN/inf
        entries propagate.
    """
    _check_params(params)
    w = checks.pairs('w', w, error=CertificateError)
    u_hi, at_hi, u_lo, d_lo = _extremes(w[..., 0], w[..., 1], params.d_min, params.d_max)
    return u_lo, np.sqrt(d_lo), u_hi, np.where(at_hi, params.vg_max, params.vg_min)


def steady_state_voltage(params: PlantParams, x_refs):
    """Steady-state extremes ``(u_lo, u_hi)`` (V) for setpoints (..., 2); raises
    CertificateError as :func:`worst_case_voltage` (never any other exception)."""
    _check_params(params)
    x_refs = checks.pairs('x_refs', x_refs, error=CertificateError)
    u_lo, _, u_hi, _ = worst_case_voltage(params, feedforward_offset(params, x_refs))
    return u_lo, u_hi


def proves_running_loop(mode_or_certificate) -> bool:
    """True iff a decision of this mode (or this Certificate's mode) proves the
    loop the nodes run (the ZOH loop): only the modes in :data:`LOOP_MODES`.

    Nothing may be applied on a decision for which this is False. Never raises
    (anything that is not a loop mode, or has none, is False).
    """
    mode = getattr(mode_or_certificate, 'mode', mode_or_certificate)
    return isinstance(mode, str) and mode in LOOP_MODES


def _steady_ok(params, s_lo, s_hi, eps=EPS):
    """The one decision rule on steady-state margins (elementwise)."""
    return (params.u_max - s_hi >= eps) & (s_lo - params.u_min >= eps)


# --------------------------------------------------------------------------- certify

@_guarded
def certify(params: PlantParams, x_ref, x0, gain, *, ts: float = 1e-3,
            mode: str = 'sampled', solver: str | None = None, envelope=None, noise=None,
            x0_box=None, margin=None, uncertainty=None, delay: int = 0) -> Certificate:
    """Certify the setpoint ``x_ref`` reached from ``x0`` under ``gain``.

    Parameters
    ----------
    params : PlantParams
    x_ref, x0 : array_like, shape (2,)
        Setpoint and initial state [P, Q] (W, var), finite, ``|.| <= X_MAX``.
    gain : array_like, shape (2, 2) (or 4 numbers row-major)
        K of ``u = -K (x - x_ref) + ...`` (V^2 per W), ``|K_ij| <= K_MAX``.
    ts : float
        Sample period (s) of the ZOH loop, in ``[TS_MIN, TS_MAX]``; mode
        continuous uses a grid of ``ts / 100``.
    mode : str
        One of :data:`MODES`. Only :data:`LOOP_MODES` prove the loop the
        nodes run (:func:`proves_running_loop`).
    solver : str, optional
        Mode paper only: ``'CLARABEL'`` (default) or ``'SCS'``.
    envelope : GridEnvelope, optional
        What V_G can do during the trajectory (:mod:`inv_certificate.envelope`);
        None or ``rate = inf``: the box. Mode sampled only (others refuse a
        finite rate).
    noise : SensorNoise, optional
        Per-step bounds on the controller's measurement errors; None or zero:
        exact measurements. Mode sampled only.
    x0_box : (float, float), optional
        Half widths (W, var) of a box around ``x0`` the true initial state
        lies in (``x0`` is a measurement). Mode sampled only.
    margin : float, optional
        The decision margin (V), in ``[MARGIN_MIN, MARGIN_MAX]``; default
        :data:`EPS`, which covers the walk's numerical error bound
        (docs/certificate.md). A smaller one is for re-deciding a recorded
        certificate with the margin it was decided with
        (:data:`LEGACY_EPS` for certificates recorded before the margin was).
    uncertainty : PlantUncertainty, optional
        The box of constant (R, L[, omega]) the true plant lies in; the law keeps
        computing with the nominal ``params``. None: the nominal plant exactly (the
        walk without it, bit-identical). Mode sampled, with sensor noise and a box
        around x0 too; the proof is :mod:`inv_certificate.robust_walk`, a rejection
        names a plant of the box (``Witness.plant``) when one is found. With an
        envelope each step is judged on its band (the state does not depend on V_G).
    delay : int
        Periods of computation delay: 0 (the command of step k acts over step k) or 1
        (it acts over step k + 1). 1 needs a V_G envelope with a finite rate (refused in
        the box model, where nothing is certifiable); it takes sensor noise and a box around
        x0 (:func:`inv_certificate.delay.delayed_walk`), and ``uncertainty=`` with or without
        them (:mod:`inv_certificate.robust_delay`); see docs/certificate.md.

    Returns
    -------
    Certificate
        Admitted iff both margins are ``>= margin`` (default :data:`EPS`,
        1e-6 V), see the docs; ``Certificate.margin`` records it.
        With no envelope (or the box), no noise and no box around ``x0`` the
        walk is exactly the one without these arguments (bit-identical).

    Raises
    ------
    CertificateError
        For any input it cannot decide on (bad type, shape, non-finite or
        out-of-range numbers, unknown mode or solver, bad ts, a gain that does
        not stabilise the loop), and never any other exception.
    """
    t_start = time.perf_counter()
    _check_params(params)
    _check_mode(mode)
    ts = _check_ts(ts)
    eps = _check_margin(margin)
    x_ref = _vector('x_ref', x_ref)
    x0 = _vector('x0', x0)
    k, kkey = _gain(gain)
    _check_solver(solver, mode)
    unc, delay = _check_model(uncertainty, delay, mode, envelope, noise, x0_box, params)
    grid = prep = None
    # an envelope alone: everything it needs is computed once per (envelope, params, ts)
    env_only = (envelope is not None and noise is None and x0_box is None
                and mode == 'sampled' and envelope.__class__ is _envelope.GridEnvelope)
    if not env_only and (envelope is not None or noise is not None or x0_box is not None):
        grid = _grid_model(envelope, noise, x0_box, mode)
    ld = _loop(params, k, mode, ts, kkey)
    if env_only:
        prep = _envelope.prepared(envelope, params, ts)
    p_ref, q_ref = float(x_ref[0]), float(x_ref[1])
    steady = _walk.steady_one(ld, p_ref, q_ref)
    s_lo, s_vg_lo, s_hi, s_vg_hi = steady
    kl = k.tolist()
    common = dict(mode=mode, gain=(tuple(kl[0]), tuple(kl[1])), ts=ts,
                  x0=(float(x0[0]), float(x0[1])), x_ref=(p_ref, q_ref),
                  params=params, steady_u_min=s_lo, steady_u_max=s_hi, margin=eps)
    vg_lo = vg_hi = rad = None
    if prep is not None:
        vg_lo, vg_hi = prep.vg_lo, prep.vg_hi
        common.update(prep.fields)
    elif grid is not None:
        vg_lo, vg_hi, rad = _grid_arrays(grid, ld, params, ts)
        common.update(grid[3])
    steady_ok = (params.u_max - s_hi >= eps) and (s_lo - params.u_min >= eps)
    m_lo, m_hi = s_lo - params.u_min, params.u_max - s_hi
    if mode in ('steady', 'paper'):
        return _certify_steady(params, mode, x_ref, k, solver, s_lo, s_vg_lo, s_hi, s_vg_hi,
                               steady_ok, m_lo, m_hi, common, t_start, eps)
    if unc is not None and delay == 1:
        return robust_delay.robust_delayed_certificate(params, x_ref, x0, k, ts, unc, envelope,
                                                       eps, common, t_start,
                                                       *(grid[1:3] if grid else ()))
    if unc is not None:
        return robust.robust_certificate(params, ld, x_ref, x0, k, ts, unc, eps, common,
                                         t_start, envelope,
                                         *((None,) + grid[1:3] if grid else ()))
    if delay == 1:
        return _delay.delayed_certificate(params, x_ref, x0, k, ts, envelope, eps, common,
                                          t_start, *(grid[1:3] if grid else (None, None)))

    # sampled / continuous: the one walk
    narrowed = vg_lo is not None or rad is not None
    if ld.kind == 'sampled' and not narrowed:
        res = _walk.walk_one(ld, float(x0[0]), float(x0[1]), p_ref, q_ref, extremes=True,
                             steady=steady, eps=eps)
    elif ld.kind == 'sampled' and rad is None:      # a band only: the fast path with it
        if prep is None:
            prep = _envelope.prepared(grid[0], params, ts)
        res = _walk.walk_one(ld, float(x0[0]), float(x0[1]), p_ref, q_ref, extremes=True,
                             steady=steady, d_lo=prep.d_lo, d_hi=prep.d_hi, eps=eps)
    else:
        res = _walk.walk(ld, x0[None, :], x_ref[None, :], vg_lo=vg_lo, vg_hi=vg_hi,
                         radius=rad, extremes=True, eps=eps)
    if rad is not None:         # the steady state as the walk judged it (noise tail)
        nt = float(res.noise_tail[0])
        s_lo, s_hi = s_lo - nt, s_hi + nt
    h = ld.h
    hi, lo, tail = float(res.hi[0]), float(res.lo[0]), float(res.tail[0])
    hi_k, lo_k = int(res.hi_step[0]), int(res.lo_step[0])
    hi_vg, lo_vg = float(res.hi_vg[0]), float(res.lo_vg[0])
    steps, capped = int(res.steps[0]), bool(res.capped[0])
    why = int(res.why[0])
    admitted = bool(res.admitted[0])
    if not (math.isfinite(hi) and math.isfinite(lo) and math.isfinite(tail)):
        raise CertificateError('the walk produced non-finite voltages for this input; refused')
    u_max_worst = max(hi, s_hi)
    u_min_worst = min(lo, s_lo)
    if hi >= s_hi - _BIND_TOL:
        b_hi = Binding(hi_k, hi_k * h, hi_vg, 'upper')
    else:
        b_hi = Binding(None, None, s_vg_hi, 'upper')
    if lo <= s_lo + _BIND_TOL:
        b_lo = Binding(lo_k, lo_k * h, lo_vg, 'lower')
    else:
        b_lo = Binding(None, None, s_vg_lo, 'lower')
    m_lo, m_hi = u_min_worst - params.u_min, params.u_max - u_max_worst
    binding = b_lo if m_lo < m_hi else b_hi
    witness = None
    kind = ld.kind
    if admitted:
        where = _where(binding.step, binding.time, kind)
        side = 'lower' if binding is b_lo else 'upper'
        m = m_lo if binding is b_lo else m_hi
        if narrowed:
            words = prep.words if grid is None else _grid_words(grid, params, ts)
            reason = (f'admitted: for every V_G {words} the inverter '
                      f'voltage stays within [{u_min_worst:.2f}, {u_max_worst:.2f}] V over '
                      f'the whole trajectory (limits [{params.u_min:.2f}, {params.u_max:.2f}] V); '
                      f'closest: {m:.3f} V from the {side} limit {where}')
        else:
            reason = (f'admitted: for every V_G in [{params.vg_min:.2f}, {params.vg_max:.2f}] V the '
                  f'inverter voltage stays within [{u_min_worst:.2f}, {u_max_worst:.2f}] V over '
                  f'the whole trajectory (limits [{params.u_min:.2f}, {params.u_max:.2f}] V); '
                      f'closest: {m:.3f} V from the {side} limit {where} with V_G = '
                      f'{binding.vg:.2f} V')
        if capped:
            reason += (f'; extremes known to within {tail:.2g} V only (the {steps}-step '
                       f'cap was reached, the decision is proved)')
    elif rad is not None:
        witness, reason = _noisy_rejection(params, ld, x0, x_ref, steady, vg_lo, vg_hi, grid,
                                           ts, hi, lo, s_lo, s_hi, tail, steps, eps)
    else:
        witness = _witness(params, res, h, s_lo, s_vg_lo, s_hi, s_vg_hi, eps)
        reason = _reject_reason(params, kind, why, witness, res, s_lo, s_vg_lo, s_hi, s_vg_hi,
                                hi, lo, tail, steps, h, eps)
        if witness is None and abs(min(m_lo, m_hi)) <= eps and 'no margin' not in reason:
            reason = (f'rejected: no margin (the worst case is within {eps:g} V of a limit, '
                      f'no witness is claimed): ' + reason)
        if narrowed:
            words = prep.words if grid is None else _grid_words(grid, params, ts)
            reason += f' (assuming V_G {words})'
    return _make_certificate(admitted=admitted, u_min_worst=u_min_worst, u_max_worst=u_max_worst,
                             margin_lower=m_lo, margin_upper=m_hi, binding=binding,
                             witness=witness, reason=reason, horizon_steps=steps, tail_bound=tail,
                             horizon_capped=capped, grid_step=h,
                             compute_time_s=time.perf_counter() - t_start, **common)



def _certify_steady(params, mode, x_ref, k, solver, s_lo, s_vg_lo, s_hi, s_vg_hi, steady_ok,
                    m_lo, m_hi, common, t_start, eps=EPS):
    b_lo = Binding(None, None, s_vg_lo, 'lower')
    b_hi = Binding(None, None, s_vg_hi, 'upper')
    binding = b_lo if m_lo < m_hi else b_hi
    witness = None if steady_ok else _steady_witness(params, s_lo, s_vg_lo, s_hi, s_vg_hi, eps)
    extra = {}
    box = f'[{params.vg_min:.2f}, {params.vg_max:.2f}] V'
    if mode == 'steady':
        admitted = steady_ok
        if admitted:
            reason = (f'admitted (steady state only): for every V_G in {box} the steady-state '
                      f'inverter voltage lies in [{s_lo:.2f}, {s_hi:.2f}] V, inside the '
                      f'limits [{params.u_min:.2f}, {params.u_max:.2f}] V; the transient '
                      f'is not checked in this mode')
        elif witness is not None:
            reason = (f'rejected: in steady state with V_G at {witness.vg:.2f} V the '
                      f'inverter voltage would {_limit_words(witness.limit, witness.u, params)}')
        else:
            upper = m_hi <= m_lo
            reason = _no_margin(params, s_hi if upper else s_lo, 'upper' if upper else 'lower',
                                f'in steady state with V_G at '
                                f'{(s_vg_hi if upper else s_vg_lo):.2f} V', eps)
    else:
        # on demand: cvxpy and its solvers (about 1 s), mode paper only
        from inv_certificate import paper_sdp
        try:
            sol = paper_sdp.solve_p1_p2(params, x_ref, k, solver=solver)
        except ValueError as exc:
            raise CertificateError(str(exc)) from None
        admitted = sol.admitted and steady_ok
        extra = dict(solver=sol.solver, solver_status=sol.status, multipliers=sol.multipliers)
        st = f'P1 {sol.status[0]}, P2 {sol.status[1]} ({sol.solver})'
        if sol.note:
            st += f' [{sol.note}]'
        lam = ', '.join('n/a' if v is None else f'{v:.6g}' for v in sol.multipliers)
        figures = (f'the figures are the steady state only (U in [{s_lo:.4f}, {s_hi:.4f}] V for '
                   f'V_G in {box}); x0 is ignored by this mode and the transient is not checked')
        if admitted:
            reason = (f"admitted by the paper's S-lemma test: {st}, multipliers {lam}; "
                      f'this test is exact only for K = 0 (see docs/certificate.md); {figures}')
        else:
            why = ''
            if not steady_ok:
                why = (' and its steady state already violates a limit' if witness else
                       f' and its steady state has no margin >= {eps:g} V')
            reason = (f"rejected by the paper's S-lemma test: {st}; both must be "
                      f"'optimal'{why}; {figures}")
    return _make_certificate(admitted=bool(admitted), u_min_worst=s_lo, u_max_worst=s_hi,
                             margin_lower=m_lo, margin_upper=m_hi, binding=binding,
                             witness=witness if not admitted else None, reason=reason,
                             horizon_steps=0, tail_bound=0.0,
                             compute_time_s=time.perf_counter() - t_start, **common, **extra)


def _noisy_rejection(params, ld, x0, x_ref, steady, vg_lo, vg_hi, grid, ts, hi, lo, s_lo,
                     s_hi, tail, steps, eps=EPS):
    """Witness and reason of a rejection under a noise bound.

    The noise bound is an outer set: a witness is claimed only if the noise-free
    loop (same envelope) already violates a limit; otherwise the rejection is
    conservative and says so.
    """
    res0 = _walk.walk(ld, x0[None, :], x_ref[None, :], vg_lo=vg_lo, vg_hi=vg_hi,
                      extremes=True, eps=eps)
    s = steady
    witness = _witness(params, res0, ld.h, s[0], s[1], s[2], s[3], eps)
    words = _grid_words(grid, params, ts)
    if witness is not None:
        reason = _reject_reason(params, 'sampled', int(res0.why[0]), witness, res0, s[0], s[1],
                                s[2], s[3], float(res0.hi[0]), float(res0.lo[0]),
                                float(res0.tail[0]), int(res0.steps[0]), ld.h, eps)
        return witness, reason + f' even without sensor noise (assuming V_G {words})'
    u_hi, u_lo = max(hi, s_hi), min(lo, s_lo)
    return None, (f'rejected (conservatively): for V_G {words} the inverter voltage is only '
                  f'known to stay within [{u_lo:.4f}, {u_hi:.4f}] V (limits '
                  f'[{params.u_min:.2f}, {params.u_max:.2f}] V, margin >= {eps:g} V needed); '
                  f'the noise-free loop keeps the limits, so no witness is claimed')


# --------------------------------------------------------------------------- maps

@_guarded
def achievable_mask(params: PlantParams, x_refs, x0, gain, *, ts: float = 1e-3,
                    mode: str = 'sampled', solver: str | None = None, envelope=None,
                    noise=None, x0_box=None, margin=None, uncertainty=None,
                    delay: int = 0) -> np.ndarray:
    """Decision of :func:`certify` for many setpoints at once.

    Parameters
    ----------
    params : PlantParams
    x_refs : array_like, shape (N, 2)
        Setpoints [P, Q] (W, var), ``N <= MASK_MAX``.
    x0 : array_like, shape (2,) or (N, 2)
        Initial state(s).
    gain, ts, mode, solver, envelope, noise, x0_box, margin, uncertainty, delay
        As for :func:`certify` (one envelope, noise, box, margin and plant model for
        every point).

    Returns
    -------
    ndarray of bool, shape (N,)
        Exactly the decision :func:`certify` gives at each point (the same
        walk, bit-identical per-row arithmetic, the same margin rule).

    Raises
    ------
    CertificateError
        As :func:`certify`, and never any other exception.
    """
    _check_params(params)
    _check_mode(mode)
    ts = _check_ts(ts)
    eps = _check_margin(margin)
    k, kkey = _gain(gain)
    xr = _numeric('x_refs', x_refs, 'an (N, 2) array of setpoints [P, Q] (W, var)')
    xs = _numeric('x0', x0, 'a state [P, Q] or an (N, 2) array of states (W, var)')
    if xr.ndim != 2 or xr.shape[1] != 2:
        raise CertificateError(f'x_refs must have shape (N, 2), got {xr.shape}')
    if xr.shape[0] > MASK_MAX:
        raise CertificateError(f'x_refs has {xr.shape[0]} setpoints, more than the {MASK_MAX} '
                               f'one call accepts; split it')
    if xs.shape not in ((2,), xr.shape):
        raise CertificateError(f'x0 must have shape (2,) or {xr.shape}, got {xs.shape}')
    if not (np.all(np.isfinite(xr)) and np.all(np.isfinite(xs))):
        raise CertificateError('x_refs and x0 must be finite')
    if (xr.size and np.max(np.abs(xr)) > X_MAX) or np.max(np.abs(xs)) > X_MAX:
        raise CertificateError(f'x_refs and x0 must satisfy |P|, |Q| <= {X_MAX:g} (W, var)')
    _check_solver(solver, mode)
    unc, delay = _check_model(uncertainty, delay, mode, envelope, noise, x0_box, params)
    grid = None
    if envelope is not None or noise is not None or x0_box is not None:
        grid = _grid_model(envelope, noise, x0_box, mode)
    ld = _loop(params, k, mode, ts, kkey)
    f00, f01, f10, f11 = ld.ff_floats
    w = np.column_stack([xr[:, 0] * f00 + xr[:, 1] * f10, xr[:, 0] * f01 + xr[:, 1] * f11])
    s_lo, _, s_hi, _ = worst_case_voltage(params, w)
    steady_ok = _steady_ok(params, s_lo, s_hi, eps)
    if mode == 'steady' or xr.shape[0] == 0:
        return steady_ok
    if mode == 'paper':
        # on demand: cvxpy and its solvers (about 1 s), mode paper only
        from inv_certificate import paper_sdp
        try:
            return paper_sdp.admitted_many(params, xr, k, solver=solver) & steady_ok
        except ValueError as exc:
            raise CertificateError(str(exc)) from None
    x0s = np.array(np.broadcast_to(xs, xr.shape))
    if unc is not None and delay == 1:
        return robust_delay.robust_delayed_mask(params, k, ts, unc, envelope, xr, x0s, eps,
                                                *(grid[1:3] if grid else ()))
    if unc is not None:
        return robust.robust_mask(params, ld, k, ts, unc, xr, x0s, eps, envelope,
                                  *(grid[1:3] if grid else ()))
    if delay == 1:
        return _delay.delayed_walk(params, k, ts, envelope, xr, x0s, eps=eps,
                                   **(dict(noise=grid[1], x0_box=grid[2]) if grid else {})
                                   ).admitted
    if grid is not None:
        vg_lo, vg_hi, rad = _grid_arrays(grid, ld, params, ts)
        return _walk.walk(ld, x0s, xr[:, None, :], vg_lo=vg_lo, vg_hi=vg_hi,
                          radius=rad, eps=eps).admitted
    # the walk rejects a row whose steady state has no margin without walking it (the same
    # rule on the same numbers: steady_ok above), so only the others are walked; a row's
    # numbers do not depend on the rows walked with it (docs/certificate.md)
    out = np.zeros(xr.shape[0], dtype=bool)
    idx = np.flatnonzero(steady_ok)
    if idx.size:
        out[idx] = _walk.walk(ld, x0s[idx], xr[idx, None, :], eps=eps).admitted
    return out
