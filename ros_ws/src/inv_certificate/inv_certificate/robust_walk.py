"""The robust walk: mode ``sampled`` without delay, for every plant of a box (ROS-free).

(Over 600 lines on purpose: the cells' data, the per-block propagation and the decision are
one proof whose bounds refer to each other, and this docstring is that proof; the witness
search is :mod:`inv_certificate.robust_witness`, the certificate :mod:`inv_certificate.robust`.)

Question: the controller computes its law with the nominal ``params``,
``u_k = -K (x_k - x_ref) + w0(x_ref) + [d_k, 0]``, ``w0 = -B0^-1 A0 x_ref``; the true plant is
any constant ``(R, L, omega)`` of a :class:`~inv_certificate.uncertainty.PlantUncertainty`;
V_G is any value of ``[vg_min, vg_max]`` at every step. Is every step's inverter voltage
within ``[u_min, u_max]``? The name says what it is: the one walk of :mod:`_walk` (block
schedule, per-step closed-form worst case over V_G, tail) run over the cells of the box
on a set around a centre trajectory; it is meant to be merged into that walk.

Model
-----
For a plant ``p``, ``x_{k+1} = Phi_p x_k + G_p w_k`` (``G = Gamma B``; the V_G feedforward
cancels ``E d`` on every plant, ``B^-1 E = -e1`` for every L) with the offset
``w_k = c - K x_k``, ``c = w0 + K x_ref``. So ``x_{k+1} = M_p x_k + G_p c``,
``M_p = Phi_p - G_p K``, ``x_0 = x0`` for every plant, and the steady state
``x_inf(p) = (I - M_p)^-1 G_p c`` is not ``x_ref`` off the nominal plant (no integral action).

Method, per cell (:func:`robust_loop`, :func:`robust_walk`)
-----------------------------------------------------------
Parameters ``theta = (a, m[, omega])``, ``a = R/L``, ``m = 1/L``; a cell of the (R, L, omega)
box lies in ``|theta_i - theta_c,i| <= rho_i``. :func:`~inv_certificate.uncertainty.
cell_linearisation` gives float centres ``Phi_c``, ``G_c``, derivatives ``Phi_i``, ``G_i`` and
proved bounds: ``|Phi_p - Phi_c| <= rho_phi``, ``|G_p - G_c| <= rho_gb`` (zero order) and
``|Phi_p - Phi_c - sum_i dtheta_i Phi_i| <= nu_phi``, the same for G with ``nu_gb``
(second order); complex moduli are the spectral norms of these rotation-scaling matrices.
``M = fl(Phi_c - G_c K)``, ``M_i = fl(Phi_i - G_i K)`` (their rounding ``fl_m``, ``fl_mi``
bounded elementwise).

*Contraction.* ``||v||_W = ||R v||`` with ``R`` the Cholesky factor of the centre's discrete
Lyapunov matrix (``M^T P M - P = -I``), ``q_c >= ||R M R^-1||``,
``mu = ||R|| ||R^-1|| (rho_phi + fl_m) + ||R|| rho_gb ||K R^-1|| >= ||M_p - M||_W`` and
``q = q_c + mu >= ||M_p||_W`` for every plant of the cell. ``q < 1``: every plant of the cell is
Schur stable and contracts in ``W`` (uniform over the box once every cell has ``q < 1``).

*Centre and sensitivities.* With the float powers ``P_k`` of ``M`` and the float sequence
``Q^i_0 = 0``, ``Q^i_{k+1} = fl(M Q^i_k + M_i P_k)`` (its rounding bounded by
``3 u (|M| |Q^i_k| + |M_i| |P_k|)``), per setpoint: ``y = fl`` solution of
``(I - M) y = G_c c``, ``s^i = fl`` solution of ``(I - M) s^i = M_i y + G_i c``,
``e0 = fl(x0 - y)``, and the (exact-valued) sequences

    y_k = y + P_k e0,      s^i_k = s^i - P_k s^i + Q^i_k e0

(``y_0 = x0`` up to the rounding of ``e0``; ``s^i_0 = 0``): the centre's trajectory and its
first-order sensitivities, the latter solving ``s_{k+1} = M s_k + M_i y_k + G_i c`` up to the
residuals ``r_y = M y + G_c c - y``, ``r_i = M s^i + M_i y + G_i c - s^i`` and the powers'
rounding.

*Remainder.* ``E_k = x_k(p) - y_k - sum_i dtheta_i s^i_k`` obeys

    E_{k+1} = M_p E_k + (M_p - M) L_k + (Phi_p - Phi_c - sum dtheta_i Phi_i) y_k
              + (G_p - G_c - sum dtheta_i G_i)(c - K y_k) + (fl terms)
              - eps^y_k - sum dtheta_i eps^i_k

(``L_k = sum_i dtheta_i s^i_k``; ``eps`` the residuals above), so ``||E_k||_W <= n_e(k)``,
``n_e(0) = ||R|| ||rounding of e0||`` and

    n_e(k+1) = q n_e(k) + ||R|| ((rho_phi + fl_m) sum rho_i ||s^i_k|| + rho_gb sum rho_i ||K s^i_k||
               + (nu_phi + fl_m + sum rho_i fl_mi) ||y_k|| + nu_gb ||c - K y_k||
               + ||r_y|| + f_k ||e0|| + sum rho_i (||r_i|| + f_k ||s^i|| + fq^i_k ||e0||)).

The steady state: ``x_inf(p) = y + sum dtheta_i s^i + E_inf``, ``||E_inf||_W <= n_inf`` = the
same bracket at ``y``, ``s^i`` without the powers' terms, over ``1 - q`` (the fixed-point
equations directly).

*Sets.* At step k every plant's offset ``w_k(p) = c - K x_k(p)`` lies in the zonotope of centre
``fl(c - K y_k)``, generators ``rho_i K s^i_k`` and the disc ``kri n_e(k) + s`` (V^2,
``kri >= ||K R^-1||``); at ``k = 0`` the generators vanish (every plant starts at ``x0``).
After step k, for every ``j >= k`` (``||x_j(p) - x_inf(p)||_W <= ||x_k(p) - x_inf(p)||_W``):
the zonotope of centre ``fl(c - K y)``, generators ``rho_i K s^i`` and the disc
``kri (n_inf + ||R P_k e0|| + ||R|| sum rho_i ||s^i_k - s^i|| + n_e(k) + n_inf) + s``. The steady
set: the same zonotope with the disc ``kri n_inf + s``.

Each set is judged with the one closed form :func:`inv_certificate._voltage.extremes` and its
additive radius: the upper bound at the zonotope's vertices (the largest U over V_G and the
disc is convex in the offset, so its maximum over the set is at a vertex: exact for the set),
the lower bound on the disc enclosing the set (sound). A setpoint is admitted iff, in every
cell, every step before some block end ``k`` has margin ``>= eps`` to both limits and the tail
set at ``k`` has too. The steady set failing rejects at once (``why = 2``); a failing step
``why = 1``; the step cap ``why = 3``; a cell whose contraction is not proved (``q >= 1``)
``why = 4`` for every setpoint.

Floating point: every product or sum of the walk's expressions is covered by ``8 u`` times the
magnitudes that enter it (``s``: the centre's and the generators' evaluation, the vertices;
the norms used in ``n_e``); 2x2 norms are computed in float and multiplied by ``1 + 1e-10``;
the inverse of ``R`` is a float inverse, so a cell whose ``cond(R)`` exceeds ``1e4`` is
refused as not proved. The margin ``eps`` (:data:`EPS`) covers the rounding of the
closed form itself, as in the nominal walk. Assumed: numpy's ``exp``, ``expm1``, ``sin``,
``cos`` and the 2x2 solve/eigen/SVD routines are accurate to a few ulp (the Lyapunov matrix
and the solves need not be: residuals are bounded, not assumed zero). No sampled plant is ever
called a proof: witnesses (below) only reject.

Sensor noise and a box around x0: :mod:`inv_certificate.robust_noise` (discs added to the
sets; ``noise_rad=``, ``x0_rad=``).

Witness (:func:`inv_certificate.robust_witness.find_witness`)
--------------------------------------------------------------
For a rejection, the corners of the box, its centre and each cell's centre plant are
simulated exactly (``inv_core.discretise`` of that plant, the law with the nominal params);
the one that crosses a limit by the most at some step (with the V_G of the closed form's
extreme) names the plant, the step and the V_G. Otherwise the rejection says it could not
prove it. :func:`inv_certificate.robust_witness.robust_decision` puts one setpoint's
decision in those words.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from inv_core import PlantParams, as_gain, feedforward_offset

from inv_certificate._voltage import extremes
from inv_certificate._walk import EPS
from inv_certificate.robust_noise import noise_block as _noise_block
from inv_certificate.robust_noise import noise_gain as _noise_gain
from inv_certificate.uncertainty import (U_ROUND, PlantUncertainty, cell_linearisation,
                                         rotation_scaling)

__all__ = ['RobustLoop', 'RobustWalk', 'robust_loop', 'robust_walk',
           'offset_discs', 'DEFAULT_CELLS', 'MAX_STEPS',
           'WHY_ADMITTED', 'WHY_STEP', 'WHY_STEADY', 'WHY_CAP', 'WHY_CONTRACTION']

#: Cells per side (R, L, omega) by default.
DEFAULT_CELLS = (4, 4, 1)
#: Steps a cell's walk may take (the powers of M are stored up to it).
MAX_STEPS = 2048
WHY_ADMITTED, WHY_STEP, WHY_STEADY, WHY_CAP, WHY_CONTRACTION = 0, 1, 2, 3, 4
_NORM_SLACK = 1.0 + 1e-10
_U8 = 8 * U_ROUND
_COND_MAX = 1e4
_COLS = 1 << 14          # columns per array pass
_CACHE: OrderedDict = OrderedDict()
_CACHE_SIZE = 6


def _norm2(m):
    """Spectral norms of (..., 2, 2) matrices, rounded up by the norm slack."""
    return np.linalg.norm(m, ord=2, axis=(-2, -1)) * _NORM_SLACK


def _frob(m):
    return np.sqrt(np.sum(m * m, axis=(-2, -1)))


def _flat(a):
    """(C, H+1, 2, 2) -> (4, C, H+1): the entries 00, 01, 10, 11, each contiguous."""
    c, h = a.shape[:2]
    return np.ascontiguousarray(a.reshape(c, h, 4).transpose(2, 0, 1))


@dataclass
class RobustLoop:
    """The cells of one (params, gain, ts, uncertainty, cells) with everything per cell.

    Arrays over the C cells and the np parameters (``a``, ``m`` and, with an omega band,
    ``omega``): ``cells`` (C, 3, 2); ``lin`` the linearisation; ``m`` (C, 2, 2) the centre
    closed loop, ``mi`` (C, np, 2, 2), ``g`` and ``gi`` the centre ``Gamma B`` and its
    derivatives; ``r``/``rinv`` the weight; ``n_r``, ``kri``, ``q_c``, ``mu``, ``q``, ``rho``
    (C, np); per step (4, C, H+1) entries of ``P_k``, ``K P_k`` and (np, 4, C, H+1) of
    ``Q^i_k``, ``K Q^i_k``; ``b_k`` ``q^k``, ``f_k``, ``fq_k`` rounding bounds, ``pw_norm``,
    ``kp_norm``, ``q_norm``, ``kq_norm`` Frobenius norms; ``c_*`` coefficients of ``n_e``;
    ``problem`` None or why the contraction is not proved.
    """

    params: PlantParams
    k: np.ndarray
    ts: float
    uncertainty: PlantUncertainty
    cells: np.ndarray
    lin: object
    m: np.ndarray
    mi: np.ndarray
    g: np.ndarray
    gi: np.ndarray
    r: np.ndarray
    n_r: np.ndarray
    kri: np.ndarray
    q_c: np.ndarray
    mu: np.ndarray
    q: np.ndarray
    rho: np.ndarray
    pw: np.ndarray
    kp: np.ndarray
    qw: np.ndarray
    kq: np.ndarray
    b_k: np.ndarray
    f_k: np.ndarray
    fq_k: np.ndarray
    pw_norm: np.ndarray
    kp_norm: np.ndarray
    q_norm: np.ndarray
    kq_norm: np.ndarray
    c_s: np.ndarray
    c_ks: np.ndarray
    c_y: np.ndarray
    c_w: np.ndarray
    problem: str | None


def robust_loop(params: PlantParams, gain, ts: float, uncertainty: PlantUncertainty, *,
                cells=DEFAULT_CELLS, max_steps: int = MAX_STEPS) -> RobustLoop:
    """Per-cell data of the robust walk (cached, LRU of 8).

    Raises
    ------
    ValueError
        If the gain does not stabilise the centre plant of some cell (a plant of the box:
        not a decision, an error, as for the nominal plant).
    """
    k = as_gain(gain)
    cells = tuple(int(c) for c in cells) + (1,) * (3 - len(tuple(cells)))
    key = (params, tuple(k.ravel().tolist()), float(ts), uncertainty, cells, int(max_steps))
    rl = _CACHE.get(key)
    if rl is not None:
        _CACHE.move_to_end(key)
        return rl
    rl = _build(params, k, float(ts), uncertainty, cells, int(max_steps))
    _CACHE[key] = rl
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return rl


def _build(params, k, ts, unc, cells, max_steps):
    box = unc.cells(params, *cells)
    lin = cell_linearisation(box, ts)
    enc = lin.enc
    n = box.shape[0]
    npar = 3 if unc.omega is not None else 2
    phi = rotation_scaling(enc.phi)
    g = rotation_scaling(enc.gamma_b)
    m = phi - g @ k
    fl_m = _frob(3.0 * U_ROUND * (np.abs(phi) + np.abs(g) @ np.abs(k))) * (1 + 1e-6)
    phii = rotation_scaling(lin.dphi[:, :npar])                      # (C, np, 2, 2)
    gi = rotation_scaling(lin.dgb[:, :npar])
    mi = phii - gi @ k
    fl_mi = _frob(3.0 * U_ROUND * (np.abs(phii) + np.abs(gi) @ np.abs(k))) * (1 + 1e-6)
    rho = lin.rho[:, :npar]
    rad = np.max(np.abs(np.linalg.eigvals(m)), axis=-1)
    if np.any(rad >= 1.0):
        i = int(np.argmax(rad))
        rc, lc = enc.a[i] / enc.m[i], 1.0 / enc.m[i]
        raise ValueError(f'gain K={k.tolist()} does not stabilise the sampled loop of the plant '
                         f'R = {rc:.6g} ohm, L = {lc:.6g} H of the box (spectral radius '
                         f'{rad[i]:.6f} >= 1)')
    r = np.empty((n, 2, 2))
    problem = None
    for i in range(n):
        p = solve_discrete_lyapunov(m[i].T, np.eye(2))
        p = 0.5 * (p + p.T)
        try:
            r[i] = np.linalg.cholesky(p).T
        except np.linalg.LinAlgError:
            r[i] = np.eye(2)
            problem = problem or f'the Lyapunov matrix of cell {i} is not positive definite'
    rinv = np.linalg.inv(r)
    n_r = _norm2(r)
    n_ri = _norm2(rinv)
    if np.any(n_r * n_ri > _COND_MAX):
        i = int(np.argmax(n_r * n_ri))
        problem = problem or (f'the weight of cell {i} is ill-conditioned '
                              f'(cond {n_r[i] * n_ri[i]:.3g} > {_COND_MAX:g})')
    kri = _norm2(k @ rinv)
    q_c = _norm2(r @ m @ rinv)
    mu = (n_r * n_ri * (enc.rho_phi + fl_m) + n_r * enc.rho_gb * kri) * _NORM_SLACK
    q = (q_c + mu) * _NORM_SLACK
    if problem is None and np.any(q >= 1.0):
        i = int(np.argmax(q))
        problem = (f'the contraction of every plant of cell {i} (R in {box[i, 0].tolist()} ohm, '
                   f'L in {box[i, 1].tolist()} H) is not proved: q = {q[i]:.6f} >= 1; '
                   f'use more cells')
    h = max_steps
    pw = np.empty((h + 1, n, 2, 2))
    qw = np.empty((npar, h + 1, n, 2, 2))
    pw[0] = np.eye(2)
    qw[:, 0] = 0.0
    f_k = np.zeros((n, h + 1))
    fq_k = np.zeros((npar, n, h + 1))
    am, ami = np.abs(m), np.abs(mi)
    for j in range(h):
        pw[j + 1] = m @ pw[j]
        f_k[:, j] = 2.0 * U_ROUND * _frob(am @ np.abs(pw[j])) * (1 + 1e-6)
        for i in range(npar):
            qw[i, j + 1] = m @ qw[i, j] + mi[:, i] @ pw[j]
            fq_k[i, :, j] = 3.0 * U_ROUND * _frob(am @ np.abs(qw[i, j])
                                                  + ami[:, i] @ np.abs(pw[j])) * (1 + 1e-6)
    pw_c = pw.transpose(1, 0, 2, 3)                                   # (C, H+1, 2, 2)
    qw_c = qw.transpose(0, 2, 1, 3, 4)                                # (np, C, H+1, 2, 2)
    kp_c = np.einsum('ij,ckjl->ckil', k, pw_c)
    kq_c = np.einsum('ij,pckjl->pckil', k, qw_c)
    with np.errstate(under='ignore'):
        qk = np.power(q[:, None], np.arange(h + 1)) * (1 + 1e-12)
    # n_e's coefficients (per cell): (rho_phi + fl_m), rho_gb, the y term and the c - K y term
    c_s = n_r * (enc.rho_phi + fl_m)
    c_ks = n_r * enc.rho_gb
    c_y = n_r * (lin.nu_phi + fl_m + np.sum(rho * fl_mi, axis=1))
    c_w = n_r * lin.nu_gb
    return RobustLoop(params=params, k=k, ts=ts, uncertainty=unc, cells=box, lin=lin, m=m,
                      mi=mi, g=g, gi=gi, r=r, n_r=n_r, kri=kri, q_c=q_c, mu=mu, q=q, rho=rho,
                      pw=_flat(pw_c), kp=_flat(kp_c),
                      qw=np.stack([_flat(x) for x in qw_c]),
                      kq=np.stack([_flat(x) for x in kq_c]), b_k=qk, f_k=f_k, fq_k=fq_k,
                      pw_norm=_frob(pw_c) * (1 + 1e-6), kp_norm=_frob(kp_c) * (1 + 1e-6),
                      q_norm=_frob(qw_c) * (1 + 1e-6), kq_norm=_frob(kq_c) * (1 + 1e-6),
                      c_s=c_s, c_ks=c_ks, c_y=c_y, c_w=c_w, problem=problem)


@dataclass
class RobustWalk:
    """Per-setpoint outcome of :func:`robust_walk` (arrays of shape (N,)).

    ``admitted``; ``why`` (module docstring); ``hi``/``lo``: the largest upper and smallest
    lower bound of U (V) over the steps and cells walked (bounds, not values of a plant);
    ``cell`` and ``step`` where a rejection was decided (-1: none); ``steps``: the largest
    block end walked; ``steady_hi``/``steady_lo``: the steady sets' bounds (V) over the cells.
    """

    admitted: np.ndarray
    why: np.ndarray
    hi: np.ndarray
    lo: np.ndarray
    cell: np.ndarray
    step: np.ndarray
    steps: np.ndarray
    steady_hi: np.ndarray
    steady_lo: np.ndarray
    cell_ok: np.ndarray | None = None
    cell_hi: np.ndarray | None = None
    cell_lo: np.ndarray | None = None
    cell_steady_hi: np.ndarray | None = None
    cell_steady_lo: np.ndarray | None = None


def _schedule(offset):
    if offset < 80:
        return 16
    return 64 if offset < 512 else 256


def _hyp(v):
    return np.hypot(v[..., 0], v[..., 1])


def _mv(a, v):
    """``a @ v`` for (..., 2, 2) matrices and (..., 2) vectors, broadcast, elementwise."""
    v0, v1 = v[..., 0], v[..., 1]
    return np.stack([a[..., 0, 0] * v0 + a[..., 0, 1] * v1,
                     a[..., 1, 0] * v0 + a[..., 1, 1] * v1], axis=-1)


@dataclass
class _Row:
    """Per (cell, setpoint) constants, arrays (C, N[, 2]) or (np, C, N[, 2])."""

    y: np.ndarray
    wi: np.ndarray
    s: np.ndarray
    ks: np.ndarray
    e0: np.ndarray
    n_e0: np.ndarray
    n_inf: np.ndarray
    const: np.ndarray
    n_s: np.ndarray
    slack: np.ndarray
    x0w: np.ndarray | None = None


def _rows(rl, x_refs, x0, x0_rad=None):
    """The per (cell, setpoint) constants of the module docstring."""
    k = rl.k
    w0 = feedforward_offset(rl.params, x_refs)                        # (N, 2)
    c = w0 + x_refs @ k.T
    nc_ = _hyp(c)
    eye = np.eye(2)
    ima = eye - rl.m                                                  # (C, 2, 2)
    # float solutions by a float inverse: any inaccuracy is in the residuals, which are bounded
    inv = np.linalg.inv(ima)[:, None]                                 # (C, 1, 2, 2)
    gc = _mv(rl.g[:, None], c[None])                                  # (C, N, 2)
    y = _mv(inv, gc)
    r_y = _mv(rl.m[:, None], y) + gc - y
    ny = _hyp(y)
    mf, gf = _frob(rl.m)[:, None], _frob(rl.g)[:, None]
    n_ry = _hyp(r_y) + _U8 * (mf * ny + gf * nc_ + ny)
    mi = rl.mi.transpose(1, 0, 2, 3)[:, :, None]                      # (np, C, 1, 2, 2)
    gi = rl.gi.transpose(1, 0, 2, 3)[:, :, None]
    rhs = _mv(mi, y[None]) + _mv(gi, c[None, None])                   # (np, C, N, 2)
    s = _mv(inv[None], rhs)
    r_s = _mv(rl.m[None, :, None], s) + rhs - s
    ns = _hyp(s)
    mif = _frob(rl.mi).T[:, :, None]                                  # (np, C, 1)
    gif = _frob(rl.gi).T[:, :, None]
    n_rs = _hyp(r_s) + _U8 * (mf[None] * ns + mif * ny[None] + gif * nc_[None] + ns)
    ks = _mv(k, s)
    nks = _hyp(ks)
    wi = c[None] - _mv(k, y)                                          # (C, N, 2)
    nwi = _hyp(wi)
    kf = float(np.sqrt(np.sum(k * k)))
    x0c = x0 if x0.ndim == 3 else x0[None]                            # per cell or shared
    e0 = x0c - y
    ne0 = _hyp(e0)
    nx0 = _hyp(x0c)
    n_r = rl.n_r[:, None]
    rho = rl.rho.T[:, :, None]                                        # (np, C, 1)
    n_e0 = n_r * U_ROUND * (nx0 + ny) * 2.0                           # ||R|| |rounding of e0|
    # the bracket of n_e without its per-step terms (residuals) and at the steady state
    const = n_r * (n_ry + np.sum(rho * n_rs, axis=0))
    ws_ = nwi + _U8 * (nc_ + kf * ny)                                 # >= ||c - K y||
    br_inf = (rl.c_s[:, None] * np.sum(rho * ns, axis=0)
              + rl.c_ks[:, None] * np.sum(rho * nks, axis=0)
              + rl.c_y[:, None] * ny + rl.c_w[:, None] * ws_ + const)
    n_inf = br_inf * _NORM_SLACK / (1.0 - rl.q)[:, None]
    # evaluation of centres, generators and vertices: 8 u times what enters them
    kpm = np.max(rl.kp_norm, axis=1)[:, None]
    kqm = np.max(rl.kq_norm, axis=2)[:, :, None]                      # (np, C, 1)
    gen_mag = np.sum(rho * (nks + kpm[None] * ns + kqm * ne0[None]), axis=0)
    slack = _U8 * 4 * (nc_ + _hyp(w0)[None] + kf * (ny + _hyp(x_refs)[None] + nx0) + nwi
                       + kpm * ne0 + gen_mag)
    # a set of initial states (the disc of radius x0_rad around x0): every plant's deviation
    # from the trajectory out of x0 is M_p^k (x0' - x0), of W norm <= q^k ||R|| x0_rad
    if x0_rad is not None:
        x0_rad = np.asarray(x0_rad, dtype=float)
        x0_rad = x0_rad if x0_rad.ndim == 2 else x0_rad[None]
    x0w = None if x0_rad is None else n_r * x0_rad * _NORM_SLACK
    return _Row(y=y, wi=wi, s=s, ks=ks, e0=e0, n_e0=n_e0, n_inf=n_inf, const=const, n_s=ns,
                slack=slack, x0w=x0w)


@dataclass
class _Cols:
    """The (cell, setpoint) columns of a walk pass, arrays (cols,) or (np, cols)."""

    cc: np.ndarray
    rr: np.ndarray
    w1: np.ndarray
    w2: np.ndarray
    y1: np.ndarray
    y2: np.ndarray
    ea: np.ndarray
    eb: np.ndarray
    nea: np.ndarray
    s1: np.ndarray
    s2: np.ndarray
    ks1: np.ndarray
    ks2: np.ndarray
    ns: np.ndarray
    n_inf: np.ndarray
    const: np.ndarray
    slack: np.ndarray
    ne: np.ndarray
    x0w: np.ndarray | None = None
    nz: np.ndarray | None = None

    @classmethod
    def gather(cls, row, cc, rr):
        e0 = row.e0[cc, rr]
        return cls(cc=cc, rr=rr, w1=row.wi[cc, rr, 0], w2=row.wi[cc, rr, 1],
                   y1=row.y[cc, rr, 0], y2=row.y[cc, rr, 1], ea=e0[:, 0], eb=e0[:, 1],
                   nea=_hyp(e0), s1=row.s[:, cc, rr, 0], s2=row.s[:, cc, rr, 1],
                   ks1=row.ks[:, cc, rr, 0], ks2=row.ks[:, cc, rr, 1], ns=row.n_s[:, cc, rr],
                   n_inf=row.n_inf[cc, rr], const=row.const[cc, rr], slack=row.slack[cc, rr],
                   ne=row.n_e0[cc, rr].copy(),
                   x0w=None if row.x0w is None else row.x0w[cc, rr])

    def take(self, keep):
        out = {}
        for f in self.__dataclass_fields__:
            v = getattr(self, f)
            out[f] = None if v is None else v[:, keep] if v.ndim == 2 else v[keep]
        return _Cols(**out)


def _block(rl, col, k0, s, ne_all=False):
    """Steps ``k0 .. k0 + s - 1`` of the columns and the tail after them (module docstring).

    Returns ``(o1, o2, gens, rad, t_rad, ne_next)``: the zonotope centres (s, cols), its
    generators (a list of (g1, g2) pairs, (s, cols) each), the disc radius (s, cols), the
    tail's disc radius after the block (cols,) and ``n_e`` at step ``k0 + s`` (``ne_all``:
    ``n_e`` at every step ``k0 .. k0 + s``, (s + 1, cols), the same numbers).
    """
    cc = col.cc
    ks = slice(k0, k0 + s + 1)
    p00, p01, p10, p11 = (rl.pw[j][cc, ks].T for j in range(4))
    k00, k01, k10, k11 = (rl.kp[j][cc, ks].T for j in range(4))
    ea, eb = col.ea, col.eb
    z1 = p00 * ea + p01 * eb
    z2 = p10 * ea + p11 * eb
    kz1 = k00 * ea + k01 * eb
    kz2 = k10 * ea + k11 * eb
    pwn = rl.pw_norm[cc, ks].T
    kpn = rl.kp_norm[cc, ks].T
    yk = np.hypot(col.y1 + z1, col.y2 + z2) + _U8 * (np.hypot(col.y1, col.y2) + pwn * col.nea)
    wk = np.hypot(col.w1 - kz1, col.w2 - kz2) + _U8 * (np.hypot(col.w1, col.w2)
                                                        + kpn * col.nea) + col.slack
    bracket = rl.c_y[cc] * yk + rl.c_w[cc] * wk + col.const + (
        rl.n_r[cc] * rl.f_k[cc, ks].T * col.nea)
    gens = []
    dsum = 0.0
    for i in range(rl.mi.shape[1]):
        q00, q01, q10, q11 = (rl.qw[i, j][cc, ks].T for j in range(4))
        c00, c01, c10, c11 = (rl.kq[i, j][cc, ks].T for j in range(4))
        s1, s2, t1, t2 = col.s1[i], col.s2[i], col.ks1[i], col.ks2[i]
        # s^i_k - s^i = Q e0 - P s^i ; K s^i_k = K s^i + K Q e0 - K P s^i
        d1 = (q00 * ea + q01 * eb) - (p00 * s1 + p01 * s2)
        d2 = (q10 * ea + q11 * eb) - (p10 * s1 + p11 * s2)
        g1 = t1 + ((c00 * ea + c01 * eb) - (k00 * s1 + k01 * s2))
        g2 = t2 + ((c10 * ea + c11 * eb) - (k10 * s1 + k11 * s2))
        mag_s = col.ns[i] * (1.0 + pwn) + rl.q_norm[i, cc, ks].T * col.nea
        nd = np.hypot(d1, d2) + _U8 * mag_s
        nsk = np.hypot(s1 + d1, s2 + d2) + _U8 * (col.ns[i] + mag_s)
        nksk = np.hypot(g1, g2) + _U8 * (np.hypot(t1, t2) + rl.kq_norm[i, cc, ks].T * col.nea
                                         + kpn * col.ns[i])
        rho = rl.rho[cc, i]
        bracket = bracket + (rl.c_s[cc] * rho * nsk + rl.c_ks[cc] * rho * nksk
                             + rl.n_r[cc] * rho * (rl.f_k[cc, ks].T * col.ns[i]
                                                   + rl.fq_k[i, cc, ks].T * col.nea))
        dsum = dsum + rho * nd
        gens.append((rho * g1[:s], rho * g2[:s]))
    beta = bracket * _NORM_SLACK
    q = rl.q[cc]
    ne = np.empty_like(beta)
    acc = col.ne
    for i in range(s + 1):
        ne[i] = acc
        acc = q * acc + beta[i]
    ne *= 1.0 + 1e-9
    kri = rl.kri[cc]
    rad = kri * ne[:s] + col.slack
    r = rl.r[cc]
    rz = (np.hypot(r[:, 0, 0] * z1[s] + r[:, 0, 1] * z2[s], r[:, 1, 1] * z2[s]) * _NORM_SLACK
          + _U8 * rl.n_r[cc] * (np.hypot(z1[s], z2[s]) + pwn[s] * col.nea))
    t_rad = kri * (2.0 * col.n_inf + rz + rl.n_r[cc] * dsum[s] + ne[s]) + col.slack
    if col.x0w is not None:            # the set of initial states, contracted by q^k
        qk = rl.b_k[cc, ks].T * col.x0w
        rad = rad + kri * qk[:s] * _NORM_SLACK
        t_rad = t_rad + kri * qk[s] * _NORM_SLACK
    return col.w1 - kz1[:s], col.w2 - kz2[:s], gens, rad, t_rad, ne if ne_all else ne[s]


def _zono_extremes(w1, w2, gens, rad, d_min, d_max):
    """Bounds of U (V) over the offsets ``w + sum_i t_i g_i + n``, ``|t_i| <= 1``, ``||n|| <= rad``.

    Upper: the largest over V_G and ``n`` is convex in the offset (a supremum of convex
    functions), so its maximum over the zonotope is at a vertex: the closed form with the
    radius at every vertex. Lower: the closed form's sound lower bound on the disc of radius
    ``rad + sum ||g_i||`` around ``w``.
    """
    hi = None
    for signs in np.ndindex(*(2,) * len(gens)):
        v1, v2 = w1, w2
        for sg, (g1, g2) in zip(signs, gens):
            v1 = v1 + g1 if sg else v1 - g1
            v2 = v2 + g2 if sg else v2 - g2
        v = extremes(v1, v2, d_min, d_max, rad)[0]
        hi = v if hi is None else np.maximum(hi, v)
    glen = sum(np.hypot(g1, g2) for g1, g2 in gens)
    lo = extremes(w1, w2, d_min, d_max, rad + glen)[2]
    return hi, lo


def offset_discs(rl: RobustLoop, x_refs, x0, steps: int):
    """Discs enclosing the sets the walk judges, for tests and reports (C cells x N setpoints).

    Returns
    -------
    centre : ndarray (C, N, steps, 2)
        Centre offsets ``w_k`` (V^2), k < steps.
    radius : ndarray (C, N, steps)
        Every plant of the cell has its offset of step k within it (V^2): the set's disc
        plus the lengths of its generators.
    tail : ndarray (C, N, steps)
        Every plant's offset at every step ``j >= k`` is within ``tail[..., k]`` of
        ``steady_centre``.
    steady_centre : ndarray (C, N, 2); steady_radius : ndarray (C, N)
        The steady sets' discs (``k -> infinity``).
    """
    x_refs = np.atleast_2d(np.asarray(x_refs, dtype=float))
    n = x_refs.shape[0]
    x0 = np.broadcast_to(np.asarray(x0, dtype=float), (n, 2))
    row = _rows(rl, x_refs, x0)
    nc = rl.cells.shape[0]
    cc = np.repeat(np.arange(nc), n)
    rr = np.tile(np.arange(n), nc)
    col = _Cols.gather(row, cc, rr)
    o1, o2, gens, rad, _, _ = _block(rl, col, 0, steps)
    disc = rad + sum(np.hypot(g1, g2) for g1, g2 in gens)
    glen = np.sum(rl.rho[cc].T * np.hypot(col.ks1, col.ks2), axis=0)
    tails = np.empty((steps, cc.size))
    for k in range(steps):                 # the tail after the first k steps: every j >= k
        tails[k] = _block(rl, col, 0, k)[4] + glen
    shape = (steps, nc, n)
    centre = np.stack([o1.reshape(shape), o2.reshape(shape)], axis=-1).transpose(1, 2, 0, 3)
    steady_r = (rl.kri[:, None] * row.n_inf + row.slack
                + np.sum(rl.rho.T[:, :, None] * _hyp(row.ks), axis=0))
    return (centre, disc.reshape(shape).transpose(1, 2, 0),
            tails.reshape(shape).transpose(1, 2, 0), row.wi, steady_r)


def _band(d, box, offset, s):
    """Squared V_G bounds (V^2) of steps ``offset .. offset + s - 1``, shape (s, 1): the band
    ``d`` where it is given, the box value ``box`` after it (or everywhere for None)."""
    out = np.full((s, 1), box)
    if d is not None and offset < d.shape[0]:
        m = min(s, d.shape[0] - offset)
        out[:m, 0] = d[offset:offset + m]
    return out


def robust_walk(rl: RobustLoop, x_refs, x0, *, eps: float = EPS, d_lo=None,
                d_hi=None, x0_rad=None, horizon=None, cell_mask=None,
                noise_rad=None) -> RobustWalk:
    """Decide many setpoints at once for every plant of the box (module docstring).

    Parameters
    ----------
    rl : RobustLoop
        From :func:`robust_loop`.
    x_refs : ndarray, shape (N, 2)
        Setpoints [P, Q] (W, var).
    x0 : ndarray, shape (2,), (N, 2) or (C, N, 2)
        Initial state(s) (W, var); (C, N, 2): one per cell (a plan's switch sets: every
        plant of cell c starts in its own set).
    eps : float
        Decision margin (V).
    d_lo, d_hi : ndarray (M,), optional
        A grid envelope's band (V^2, :func:`inv_certificate.envelope.band_sq`): V_G^2 at step
        ``k < M`` in ``[d_lo[k], d_hi[k]]``, the box after it; the tail and the steady state
        are judged on the box. Sound without delay: the state does not depend on V_G.
    x0_rad : ndarray (N,) or (C, N), optional
        The initial state is any point of the disc of radius ``x0_rad`` (W, var) around
        ``x0`` (a plan's switch set, :mod:`inv_certificate.robust_plan`): every plant's
        trajectory out of it differs from the one out of ``x0`` by ``M_p^k (x0' - x0)``,
        of W norm ``<= q^k ||R|| x0_rad``; each step's disc and the tail's grow by ``kri``
        times that (Minkowski sum: sound). None: ``x0`` exactly (the walk without it).
    horizon : int, optional
        Decide the steps ``< horizon`` only (a plan's segment before its next switch): a
        row whose steps before ``horizon`` all keep the margin is admitted for them (the
        steady set is not required; a tail that closes earlier admits it too). Must not
        exceed the loop's cap. None: every step (the walk without it).
    cell_mask : ndarray (C, N) of bool, optional
        Per-cell mode (the adaptive refinement of :func:`inv_certificate.robust._walks`): walk
        only the (cell, row) pairs selected, each to its own end (a failing cell does not stop
        the other cells of its row), and return ``cell_ok`` (the pair is proved: every step
        and the tail, or every step before ``horizon``), ``cell_hi``/``cell_lo`` and
        ``cell_steady_hi``/``cell_steady_lo`` (C, N) per pair; a row is admitted iff every
        selected pair is proved. None: every cell, a row stopped at its first failure.
    noise_rad : ndarray (M,), optional
        Sensor noise: ``||z_k|| <= noise_rad[k]`` (V^2) for the error the measurements put
        into the command of step k (``z_k = -K n_k + [delta^m_k, 0]``), the last entry for
        every later step (:func:`inv_certificate.robust_noise.noise_bounds`); each step's disc,
        the tail's and the steady set's grow by what it moves every plant's offset (module
        docstring of :mod:`inv_certificate.robust_noise`). None: exact measurements (the walk
        without it).
    """
    x_refs = np.atleast_2d(np.asarray(x_refs, dtype=float))
    n = x_refs.shape[0]
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim < 3:
        x0 = np.broadcast_to(x0, (n, 2))
    p = rl.params
    d_min, d_max = p.d_min, p.d_max
    u_min, u_max = p.u_min, p.u_max
    out = RobustWalk(admitted=np.zeros(n, dtype=bool), why=np.full(n, WHY_CAP, dtype=np.int8),
                     hi=np.full(n, -np.inf), lo=np.full(n, np.inf), cell=np.full(n, -1),
                     step=np.full(n, -1), steps=np.zeros(n, dtype=np.int64),
                     steady_hi=np.full(n, -np.inf), steady_lo=np.full(n, np.inf))
    if rl.problem is not None:
        out.why[:] = WHY_CONTRACTION
        return out
    row = _rows(rl, x_refs, x0, x0_rad)
    nc = rl.cells.shape[0]
    rho = rl.rho.T[:, :, None]
    steady_gens = [(rho[i] * row.ks[i, ..., 0], rho[i] * row.ks[i, ..., 1])
                   for i in range(rho.shape[0])]
    steady_rad = rl.kri[:, None] * row.n_inf + row.slack
    if noise_rad is not None:
        z = np.asarray(noise_rad, dtype=float)
        z_last = float(z[-1])
        h_all = rl.b_k.shape[1] + 1
        z = np.concatenate([z[:h_all], np.full(max(0, h_all - z.size), z_last)])
        z_after = np.maximum.accumulate(z[::-1])[::-1]          # sup over every later step
        gz = _noise_gain(rl)
        steady_rad = steady_rad + ((rl.kri * gz * z_last / (1.0 - rl.q))[:, None]
                                   + z_last) * _NORM_SLACK
    s_hi, s_lo = _zono_extremes(row.wi[..., 0], row.wi[..., 1], steady_gens,
                                steady_rad, d_min, d_max)
    out.steady_hi = s_hi.max(axis=0)
    out.steady_lo = s_lo.min(axis=0)
    bad = ~((u_max - s_hi >= eps) & (s_lo - u_min >= eps))            # (C, N)
    if horizon is not None:            # a finite segment: the steady set does not decide
        bad[:] = False
    per_cell = cell_mask is not None
    if per_cell:
        cell_mask = np.asarray(cell_mask, dtype=bool)
        bad &= cell_mask
        out.cell_ok = np.zeros((nc, n), dtype=bool)
        out.cell_hi = np.full((nc, n), -np.inf)
        out.cell_lo = np.full((nc, n), np.inf)
        out.cell_steady_hi, out.cell_steady_lo = s_hi, s_lo
        cell_fail = bad.copy()
    rejected = bad.any(axis=0)
    out.why[rejected] = WHY_STEADY
    out.cell[rejected] = np.argmax(bad, axis=0)[rejected]
    if per_cell:
        ci, ri = np.nonzero(cell_mask & ~bad)
    else:
        ci, ri = np.nonzero(~np.broadcast_to(rejected, (nc, n)))
    h = rl.b_k.shape[1] - 1
    if horizon is not None:
        if not 0 < horizon <= h:
            raise ValueError(f'horizon {horizon!r} must be in [1, {h}] (the loop\'s cap)')
        h = int(horizon)
    for c0 in range(0, ci.size, _COLS):
        cc, rr = ci[c0:c0 + _COLS], ri[c0:c0 + _COLS]
        keep = np.ones(cc.size, dtype=bool) if per_cell else ~rejected[rr]
        col = _Cols.gather(row, cc[keep], rr[keep])
        if noise_rad is not None:
            col.nz = np.zeros(col.cc.size)
        offset = 0
        while col.cc.size and offset < h:
            s = min(_schedule(offset), h - offset)
            o1, o2, gens, rad, t_rad, ne = _block(rl, col, offset, s)
            if noise_rad is not None:
                rad, t_rad, nz = _noise_block(rl, col, offset, s, rad, t_rad, z, z_after)
            hi, lo = _zono_extremes(o1, o2, gens, rad, _band(d_lo, d_min, offset, s),
                                    _band(d_hi, d_max, offset, s))
            vh, vl = hi.max(axis=0), lo.min(axis=0)
            rr = col.rr
            np.maximum.at(out.hi, rr, vh)
            np.minimum.at(out.lo, rr, vl)
            fail = ~((u_max - vh >= eps) & (vl - u_min >= eps))
            if per_cell:
                np.maximum.at(out.cell_hi, (col.cc, rr), vh)
                np.minimum.at(out.cell_lo, (col.cc, rr), vl)
                cell_fail[col.cc[fail], rr[fail]] = True
            offset += s
            if np.any(fail):
                fr = rr[fail]
                new = ~rejected[fr]
                fr_new = fr[new]
                rejected[fr_new] = True
                out.why[fr_new] = WHY_STEP
                out.cell[fr_new] = col.cc[fail][new]
                bad_step = offset - s + np.argmax(
                    ~((u_max - hi >= eps) & (lo - u_min >= eps)), axis=0)
                out.step[fr_new] = bad_step[fail][new]
            # the tail after this block, for every later step
            rc = rl.rho[col.cc].T
            t_gens = [(rc[i] * col.ks1[i], rc[i] * col.ks2[i]) for i in range(rc.shape[0])]
            t_hi, t_lo = _zono_extremes(col.w1, col.w2, t_gens, t_rad, d_min, d_max)
            closed = (u_max - t_hi >= eps) & (t_lo - u_min >= eps)
            # a closed column's bounds hold for every later step: part of its U range
            np.maximum.at(out.hi, rr[closed], t_hi[closed])
            np.minimum.at(out.lo, rr[closed], t_lo[closed])
            np.maximum.at(out.steps, rr, offset)
            col.ne = ne
            if noise_rad is not None:
                col.nz = nz
            if per_cell:
                ok = closed & ~fail
                out.cell_ok[col.cc[ok], rr[ok]] = True
                np.maximum.at(out.cell_hi, (col.cc[ok], rr[ok]), t_hi[ok])
                np.minimum.at(out.cell_lo, (col.cc[ok], rr[ok]), t_lo[ok])
                col = col.take(~(closed | fail))
                continue
            col = col.take(~(closed | rejected[rr]))
        rr = col.rr
        if per_cell:
            if horizon is not None:         # reached the horizon without a failure
                out.cell_ok[col.cc, rr] = True
            else:
                cell_fail[col.cc, rr] = True
                capped = rr[~rejected[rr]]
                rejected[capped] = True
                out.why[capped] = WHY_CAP
            continue
        if horizon is None:
            # columns left at the cap: their rows are not proved
            capped = rr[~rejected[rr]]
            rejected[capped] = True
            out.why[capped] = WHY_CAP
    if per_cell:
        rejected = (cell_mask & ~out.cell_ok).any(axis=0)
    out.admitted = ~rejected
    out.why[out.admitted] = WHY_ADMITTED
    return out
