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
from dataclasses import MISSING, dataclass, fields

import numpy as np

from inv_core import PlantParams, as_gain, feedforward_offset

from . import scan_frozen as _scan
from .voltage_frozen import worst_case_voltage as _worst_case

__all__ = [
    'MODES',
    'CertificateError',
    'Binding',
    'Witness',
    'Certificate',
    'certify',
    'achievable_mask',
    'worst_case_voltage',
    'steady_state_voltage',
]

#: The certificate modes, in order of strength of the model.
MODES = ('steady', 'sampled', 'continuous', 'paper')

_BIND_TOL = 1e-12


class CertificateError(ValueError):
    """Input the certificate cannot decide on (bad shape, non-finite, unknown
    mode or solver, bad ts, a gain that does not stabilise the loop)."""


@dataclass(frozen=True)
class Binding:
    """Where the worst-case voltage comes closest to a limit.

    ``step``/``time`` are None when the extreme is the steady state (reached
    only as k -> infinity). ``time`` in s, ``vg`` in V, ``limit`` is
    ``'lower'`` or ``'upper'``.
    """

    step: int | None
    time: float | None
    vg: float
    limit: str


@dataclass(frozen=True)
class Witness:
    """A counterexample: at ``step`` (``time`` s), with V_G held at ``vg`` (V),
    the command gives an inverter voltage ``u`` (V) beyond ``limit``.

    ``step``/``time`` are None for a steady-state witness (modes ``steady``,
    ``paper``).
    """

    step: int | None
    time: float | None
    vg: float
    u: float
    limit: str


@dataclass(frozen=True)
class Certificate:
    """Decision and evidence for one setpoint.

    Attributes
    ----------
    admitted : bool
    mode : str
        One of :data:`MODES`.
    u_min_worst, u_max_worst : float
        Extremes of U (V) over the whole trajectory (every step, or every t in
        mode continuous, where they are rigorous bounds) and every V_G in
        bounds. Modes steady and paper: the steady state.
    margin_lower, margin_upper : float
        ``u_min_worst - u_min`` and ``u_max - u_max_worst`` (V).
    binding : Binding
        The limit with the smaller margin, and where.
    witness : Witness or None
        None when admitted.
    reason : str
        One sentence for the operator.
    horizon_steps : int
        Steps (grid points in mode continuous) examined explicitly.
    tail_bound : float
        Bound (V) on ``|U - U_steady|`` over everything after the horizon.
    horizon_capped : bool
        The step cap ended the walk before the extremes were resolved.
    steady_u_min, steady_u_max : float
        Steady-state extremes of U (V).
    grid_step : float or None
        Step of the walk (s): ts (sampled) or ts/100 (continuous).
    solver, solver_status, multipliers
        Mode paper: the solver name, the statuses of (P1, P2) as cvxpy's
        status strings, and (lambda_1, lambda_2) (None if not solved).
    """

    admitted: bool
    mode: str
    u_min_worst: float
    u_max_worst: float
    margin_lower: float
    margin_upper: float
    binding: Binding
    witness: Witness | None
    reason: str
    horizon_steps: int
    tail_bound: float
    gain: tuple
    ts: float
    x0: tuple
    x_ref: tuple
    compute_time_s: float
    params: PlantParams
    steady_u_min: float
    steady_u_max: float
    horizon_capped: bool = False
    grid_step: float | None = None
    solver: str | None = None
    solver_status: tuple | None = None
    multipliers: tuple | None = None

    def to_dict(self) -> dict:
        """Plain JSON-serialisable dict (lists, floats, str, bool, None)."""
        out = {}
        for f in fields(self):
            out[f.name] = _plain(getattr(self, f.name))
        return out


def _plain(v):
    if isinstance(v, PlantParams):
        return v.as_dict()
    if isinstance(v, (Binding, Witness)):
        return {f.name: _plain(getattr(v, f.name)) for f in fields(v)}
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    return v


# --------------------------------------------------------------------------- checks

def _check_params(params):
    if not isinstance(params, PlantParams):
        raise CertificateError(f'params must be an inv_core.PlantParams, got {type(params).__name__}')


def _check_mode(mode):
    if mode not in MODES:
        raise CertificateError(f'unknown certificate mode {mode!r}; expected one of {MODES}')


def _check_ts(ts):
    try:
        ts = float(ts)
    except (TypeError, ValueError):
        raise CertificateError(f'sample period ts must be a number, got {ts!r}') from None
    if not math.isfinite(ts) or ts <= 0.0 or ts > 1.0:
        raise CertificateError(f'sample period ts must be finite, > 0 and <= 1 s, got {ts!r} s')
    return ts


def _vector(name, v, unit='W, var'):
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise CertificateError(f'{name} must be 2 numbers [P, Q] ({unit}), got {v!r}') from None
    if a.shape != (2,):
        raise CertificateError(f'{name} must have shape (2,) = [P, Q] ({unit}), got shape {a.shape}')
    if not (math.isfinite(a[0]) and math.isfinite(a[1])):
        raise CertificateError(f'{name} must be finite, got {a.tolist()}')
    return a


def _gain(gain):
    try:
        k = np.asarray(gain, dtype=float)
        if k.shape == (2, 2):
            v = tuple(k.ravel().tolist())
            if all(map(math.isfinite, v)):
                return k, v
        k = as_gain(gain)
        return k, tuple(k.ravel().tolist())
    except (TypeError, ValueError) as exc:
        raise CertificateError(str(exc)) from None


_CERT_DEFAULTS = {f.name: f.default for f in fields(Certificate) if f.default is not MISSING}
_CERT_FIELDS = frozenset(f.name for f in fields(Certificate))


def _make_certificate(**kw) -> Certificate:
    """Build a Certificate without the per-field ``object.__setattr__`` of the
    frozen ``__init__`` (the hot path of a 100 us budget); same object."""
    if kw.keys() - _CERT_FIELDS:
        raise TypeError(f'unknown Certificate fields {sorted(kw.keys() - _CERT_FIELDS)}')
    cert = object.__new__(Certificate)
    d = cert.__dict__
    d.update(_CERT_DEFAULTS)
    d.update(kw)
    return cert


def _loop(params, k, mode, ts, key):
    """Cached loop data; raises CertificateError if the loop is unstable."""
    kind = 'continuous' if mode in ('continuous', 'paper') else 'sampled'
    ld = _scan.loop_data(params, key, kind, ts)
    if not ld.stable:
        if kind == 'sampled':
            raise CertificateError(
                f'gain K={k.tolist()} does not stabilise the sampled loop (ts = {ts:g} s): '
                f'spectral radius of phi - gamma B K is {ld.spectral_radius:.6g} (must be < 1)')
        raise CertificateError(
            f'gain K={k.tolist()} does not stabilise the loop: the largest real part of the '
            f'eigenvalues of A - B K is {ld.max_real:+.6g} 1/s (must be < 0)')
    return ld


# --------------------------------------------------------------------------- public helpers

def worst_case_voltage(params: PlantParams, w):
    """Extremes of U (V) over every V_G in bounds, for offsets ``w`` (..., 2) V^2.

    Returns ``(u_lo, vg_lo, u_hi, vg_hi)``, each of shape (...): the smallest U
    and the V_G reaching it (``sqrt(clamp(||w||, d_min, d_max))``), the largest
    U and its V_G (``vg_min`` or ``vg_max``).
    """
    u_lo, d_lo, u_hi, at_max = _worst_case(params.d_min, params.d_max, w)
    return u_lo, np.sqrt(d_lo), u_hi, np.where(at_max, params.vg_max, params.vg_min)


def steady_state_voltage(params: PlantParams, x_refs):
    """Steady-state extremes ``(u_lo, u_hi)`` (V) for setpoints (..., 2)."""
    u_lo, _, u_hi, _ = _worst_case(params.d_min, params.d_max,
                                   feedforward_offset(params, x_refs))
    return u_lo, u_hi


def _steady_one(params, w1, w2):
    """Closed-form extremes for one offset, in floats: (u_lo, vg_lo, u_hi, vg_hi)."""
    d_min, d_max = params.d_min, params.d_max
    nw = math.hypot(w1, w2)
    if nw * nw <= d_min * d_max:
        u_hi, vg_hi = math.hypot(w1 + d_max, w2) / params.vg_max, params.vg_max
    else:
        u_hi, vg_hi = math.hypot(w1 + d_min, w2) / params.vg_min, params.vg_min
    ds = min(max(nw, d_min), d_max)
    return math.hypot(w1 + ds, w2) / math.sqrt(ds), math.sqrt(ds), u_hi, vg_hi


# --------------------------------------------------------------------------- wording

def _ms(t):
    ms = t * 1e3
    return f'{ms:.1f} ms' if ms >= 1.0 or ms == 0.0 else f'{ms:.3g} ms'


def _where(step, t, kind):
    if step is None:
        return 'in steady state'
    if kind == 'continuous':
        return f'at t = {_ms(t)} (grid point {step})'
    return f'at step {step} ({_ms(t)})'


def _limit_words(limit, u, p):
    if limit == 'upper':
        return f'reach {u:.2f} V, above the {p.u_max:.2f} V upper limit'
    return f'fall to {u:.2f} V, below the {p.u_min:.2f} V lower limit'


# --------------------------------------------------------------------------- certify

def certify(params: PlantParams, x_ref, x0, gain, *, ts: float = 1e-3,
            mode: str = 'sampled', solver: str | None = None) -> Certificate:
    """Certify the setpoint ``x_ref`` reached from ``x0`` under ``gain``.

    Parameters
    ----------
    params : PlantParams
    x_ref, x0 : array_like, shape (2,)
        Setpoint and initial state [P, Q] (W, var).
    gain : array_like, shape (2, 2) (or 4 numbers row-major)
        K of ``u = -K (x - x_ref) + ...`` (V^2 per W).
    ts : float
        Sample period (s) of the ZOH loop; mode continuous uses a grid of
        ``ts / 100``.
    mode : str
        One of :data:`MODES`.
    solver : str, optional
        Mode paper only: ``'CLARABEL'`` (default) or ``'SCS'``.

    Returns
    -------
    Certificate

    Raises
    ------
    CertificateError
        Misshaped or non-finite input, unknown mode or solver, bad ts, or a
        gain that does not stabilise the loop.
    """
    t_start = time.perf_counter()
    _check_params(params)
    _check_mode(mode)
    ts = _check_ts(ts)
    x_ref = _vector('x_ref', x_ref)
    x0 = _vector('x0', x0)
    k, kkey = _gain(gain)
    if solver is not None and mode != 'paper':
        raise CertificateError(f'solver= only applies to mode "paper", not {mode!r}')
    ld = _loop(params, k, mode, ts, kkey)
    # w_inf = feedforward_offset(params, x_ref), which is linear: x_ref @ ff
    f00, f01, f10, f11 = ld.ff_floats
    p_ref, q_ref = float(x_ref[0]), float(x_ref[1])
    w_inf = (p_ref * f00 + q_ref * f10, p_ref * f01 + q_ref * f11)
    s_lo, s_vg_lo, s_hi, s_vg_hi = _steady_one(params, w_inf[0], w_inf[1])
    kl = k.tolist()
    common = dict(mode=mode, gain=(tuple(kl[0]), tuple(kl[1])), ts=ts,
                  x0=(float(x0[0]), float(x0[1])), x_ref=(p_ref, q_ref),
                  params=params, steady_u_min=s_lo, steady_u_max=s_hi)
    steady_ok = s_lo > params.u_min and s_hi < params.u_max

    if mode in ('steady', 'paper'):
        b_lo = Binding(None, None, s_vg_lo, 'lower')
        b_hi = Binding(None, None, s_vg_hi, 'upper')
        m_lo, m_hi = s_lo - params.u_min, params.u_max - s_hi
        binding = b_lo if m_lo < m_hi else b_hi
        witness = None
        if not steady_ok:
            if m_lo < m_hi:
                witness = Witness(None, None, s_vg_lo, s_lo, 'lower')
            else:
                witness = Witness(None, None, s_vg_hi, s_hi, 'upper')
        extra = {}
        if mode == 'steady':
            admitted = steady_ok
            if admitted:
                reason = (f'admitted (steady state only): for every V_G in '
                          f'[{params.vg_min:.2f}, {params.vg_max:.2f}] V the steady-state '
                          f'inverter voltage lies in [{s_lo:.2f}, {s_hi:.2f}] V, inside the '
                          f'limits [{params.u_min:.2f}, {params.u_max:.2f}] V; the transient '
                          f'is not checked in this mode')
            else:
                reason = (f'rejected: in steady state with V_G at {witness.vg:.2f} V the '
                          f'inverter voltage would {_limit_words(witness.limit, witness.u, params)}')
        else:
            raise CertificateError("mode paper is not part of the frozen copy")
            try:
                sol = paper_sdp.solve_p1_p2(params, x_ref, k, solver=solver)
            except ValueError as exc:
                raise CertificateError(str(exc)) from None
            admitted = sol.admitted
            extra = dict(solver=sol.solver, solver_status=sol.status, multipliers=sol.multipliers)
            st = f'P1 {sol.status[0]}, P2 {sol.status[1]} ({sol.solver})'
            lam = ', '.join('n/a' if v is None else f'{v:.6g}' for v in sol.multipliers)
            if admitted:
                reason = (f"admitted by the paper's S-lemma test: {st}, multipliers {lam}; "
                          f'this test is exact only for K = 0 (see docs/certificate.md)')
            else:
                why = ' and its steady state already violates a limit' if witness else ''
                reason = (f"rejected by the paper's S-lemma test: {st}; both must be "
                          f"'optimal'{why}")
        return _make_certificate(admitted=bool(admitted), u_min_worst=s_lo, u_max_worst=s_hi,
                           margin_lower=m_lo, margin_upper=m_hi, binding=binding,
                           witness=witness if not admitted else None, reason=reason,
                           horizon_steps=0, tail_bound=0.0,
                           compute_time_s=time.perf_counter() - t_start, **common, **extra)

    # sampled / continuous: walk the trajectory
    e0 = x0 - x_ref
    h = ld.h
    if ld.kind == 'sampled':
        w_hi, hi_k, w_lo, lo_k, tail, steps, capped = _scan.scan_one_sampled(
            ld, w_inf, e0, s_lo, s_hi)
        _, _, hi, hi_vg = _steady_one(params, w_hi[0], w_hi[1])
        lo, lo_vg, _, _ = _steady_one(params, w_lo[0], w_lo[1])
        pt = (hi, hi_k, hi_vg, lo, lo_k, lo_vg)
    else:
        res = _scan.scan(ld, np.array([w_inf]), e0[None, :], np.array([s_lo]),
                         np.array([s_hi]), extremes=True)
        hi, lo, tail = float(res.hi[0]), float(res.lo[0]), float(res.tail[0])
        hi_k, lo_k = int(res.hi_step[0]), int(res.lo_step[0])
        hi_vg, lo_vg = float(res.hi_vg[0]), float(res.lo_vg[0])
        steps, capped = int(res.steps[0]), bool(res.capped[0])
        pt = (float(res.phi[0]), int(res.phi_step[0]), float(res.phi_vg[0]),
              float(res.plo[0]), int(res.plo_step[0]), float(res.plo_vg[0]))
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
    admitted = (steady_ok and max(hi, s_hi + tail) <= params.u_max
                and min(lo, s_lo - tail) >= params.u_min)
    witness = None
    kind = ld.kind
    if admitted:
        where = _where(binding.step, binding.time, kind)
        side = 'lower' if binding is b_lo else 'upper'
        m = m_lo if binding is b_lo else m_hi
        reason = (f'admitted: for every V_G in [{params.vg_min:.2f}, {params.vg_max:.2f}] V the '
                  f'inverter voltage stays within [{u_min_worst:.2f}, {u_max_worst:.2f}] V over '
                  f'the whole trajectory (limits [{params.u_min:.2f}, {params.u_max:.2f}] V); '
                  f'closest: {m:.3f} V from the {side} limit {where} with V_G = {binding.vg:.2f} V')
        if capped:
            reason += (f'; extremes known to within {tail:.2g} V only (the {steps}-step '
                       f'cap was reached, the decision is proved)')
    else:
        p_hi, p_hi_k, p_hi_vg, p_lo, p_lo_k, p_lo_vg = pt
        v_hi = p_hi - params.u_max
        v_lo = params.u_min - p_lo
        if v_hi >= v_lo:
            witness = Witness(p_hi_k, p_hi_k * h, p_hi_vg, p_hi, 'upper')
        else:
            witness = Witness(p_lo_k, p_lo_k * h, p_lo_vg, p_lo, 'lower')
        held = 'held at' if kind == 'sampled' else 'at'
        if max(v_hi, v_lo) > 0.0:
            reason = (f'rejected: {_where(witness.step, witness.time, kind)} with V_G {held} '
                      f'{witness.vg:.2f} V the inverter voltage would '
                      f'{_limit_words(witness.limit, witness.u, params)}')
        elif not steady_ok:
            lim = 'upper' if params.u_max - s_hi <= s_lo - params.u_min else 'lower'
            u_s, vg_s = (s_hi, s_vg_hi) if lim == 'upper' else (s_lo, s_vg_lo)
            reason = (f'rejected: in steady state with V_G at {vg_s:.2f} V the inverter voltage '
                      f'would be {u_s:.4f} V, no strictly positive margin to the '
                      f'{lim} limit ({params.u_max if lim == "upper" else params.u_min:.2f} V)')
        elif capped:
            reason = (f'rejected (conservatively): the error decays too slowly to be certified '
                      f'within {steps} steps; the tail bound is still {tail:.3g} V, '
                      f'more than the margin left')
        else:
            reason = (f'rejected (conservatively): no grid point violates a limit, but the '
                      f'inter-sample bound cannot exclude U reaching '
                      f'[{lo:.4f}, {hi:.4f}] V between grid points (limits '
                      f'[{params.u_min:.2f}, {params.u_max:.2f}] V)')
    return _make_certificate(admitted=bool(admitted), u_min_worst=u_min_worst, u_max_worst=u_max_worst,
                       margin_lower=m_lo, margin_upper=m_hi, binding=binding, witness=witness,
                       reason=reason, horizon_steps=int(steps), tail_bound=tail,
                       horizon_capped=capped, grid_step=h,
                       compute_time_s=time.perf_counter() - t_start, **common)


# --------------------------------------------------------------------------- maps

def achievable_mask(params: PlantParams, x_refs, x0, gain, *, ts: float = 1e-3,
                    mode: str = 'sampled', solver: str | None = None) -> np.ndarray:
    """Decision of :func:`certify` for many setpoints at once.

    Parameters
    ----------
    params : PlantParams
    x_refs : array_like, shape (N, 2)
        Setpoints [P, Q] (W, var).
    x0 : array_like, shape (2,) or (N, 2)
        Initial state(s).
    gain, ts, mode, solver
        As for :func:`certify`.

    Returns
    -------
    ndarray of bool, shape (N,)
        True where :func:`certify` would admit. Vectorised over setpoints for
        modes steady, sampled and continuous (each setpoint walks only as far
        as its decision needs); mode paper loops over the compiled SDPs.
    """
    _check_params(params)
    _check_mode(mode)
    ts = _check_ts(ts)
    k, kkey = _gain(gain)
    try:
        xr = np.asarray(x_refs, dtype=float)
        xs = np.asarray(x0, dtype=float)
    except (TypeError, ValueError):
        raise CertificateError('x_refs and x0 must be numeric arrays') from None
    if xr.ndim != 2 or xr.shape[1] != 2:
        raise CertificateError(f'x_refs must have shape (N, 2), got {xr.shape}')
    if xs.shape not in ((2,), xr.shape):
        raise CertificateError(f'x0 must have shape (2,) or {xr.shape}, got {xs.shape}')
    if not (np.all(np.isfinite(xr)) and np.all(np.isfinite(xs))):
        raise CertificateError('x_refs and x0 must be finite')
    if solver is not None and mode != 'paper':
        raise CertificateError(f'solver= only applies to mode "paper", not {mode!r}')
    ld = _loop(params, k, mode, ts, kkey)
    w_inf = feedforward_offset(params, xr)
    s_lo, _, s_hi, _ = _worst_case(params.d_min, params.d_max, w_inf)
    steady_ok = (s_lo > params.u_min) & (s_hi < params.u_max)
    if mode == 'steady' or xr.shape[0] == 0:
        return steady_ok
    if mode == 'paper':
        raise CertificateError("mode paper is not part of the frozen copy")
        try:
            return paper_sdp.admitted_many(params, xr, k, solver=solver)
        except ValueError as exc:
            raise CertificateError(str(exc)) from None
    e0 = np.broadcast_to(xs, xr.shape) - xr
    if mode == 'sampled':
        return _scan.decide_sampled(ld, w_inf, e0, s_lo, s_hi)
    res = _scan.scan(ld, w_inf, e0, s_lo, s_hi, extremes=False)
    return (steady_ok & (np.maximum(res.hi, s_hi + res.tail) <= params.u_max)
            & (np.minimum(res.lo, s_lo - res.tail) >= params.u_min))
