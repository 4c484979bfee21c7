"""A robust walk (prototype): mode ``sampled`` without delay, for every plant of a box.

Question: the controller computes its law with the nominal ``params``,
``u_k = -K (x_k - x_ref) + w0(x_ref) + [d_k, 0]``, ``w0 = -B0^-1 A0 x_ref``; the true plant is
any constant ``(R, L, omega)`` of a :class:`~inv_certificate.uncertainty.PlantUncertainty`;
V_G is any value of ``[vg_min, vg_max]`` at every step. Is every step's inverter voltage
within ``[u_min, u_max]``? The name says what it is: the one walk of :mod:`_walk` (block
schedule, per-step closed-form worst case over V_G, tail) run over the cells of the box
with a radius around a centre trajectory; it is meant to be merged into that walk.

Model
-----
For a plant ``p``, ``x_{k+1} = Phi_p x_k + G_p w_k`` (``G = Gamma B``; the V_G feedforward
cancels ``E d`` on every plant) with the offset ``w_k = c - K x_k``, ``c = w0 + K x_ref``. So
``x_{k+1} = M_p x_k + G_p c``, ``M_p = Phi_p - G_p K``, and the steady state
``x_inf(p) = (I - M_p)^-1 G_p c`` is not ``x_ref`` off the nominal plant.

Method, per cell (:func:`robust_loop`, :func:`robust_walk`)
-----------------------------------------------------------
:func:`~inv_certificate.uncertainty.cell_enclosure` gives float centres ``Phi_c``, ``G_c``
and radii with ``|Phi_p - Phi_c| <= rho_phi``, ``|G_p - G_c| <= rho_gb`` for every plant of
the cell (complex moduli = spectral norms). ``M = fl(Phi_c - G_c K)`` (a float matrix; its
rounding ``fl_m`` is bounded elementwise). The weighted norm ``||v||_W = ||R v||``, ``R`` the
Cholesky factor of the centre's discrete Lyapunov matrix (``M^T P M - P = -I``), makes
``M`` contract: ``q_c >= ||R M R^-1||``. For every plant of the cell

    mu = ||R|| ||R^-1|| (rho_phi + fl_m) + ||R|| rho_gb ||K R^-1|| >= ||M_p - M||_W,
    q = q_c + mu >= ||M_p||_W.

If ``q < 1`` every plant of the cell is Schur stable and contracts in ``W`` (a contraction
bound per cell, so uniform over the box once every cell has one).

Steady state, exactly: the fixed point of ``x = Phi_p x + G_p (c - K x)`` satisfies
``(N_p + K) x_inf(p) = c`` with
``N_p = G_p^-1 (I - Phi_p) = -B_p^-1 A_p = [[R, X], [-X, R]] / 1.5``,
``X = omega L`` (the sampled and continuous steady states coincide), linear in ``(R, X)``.
With the cell's centre ``(R_c, X_c)``, ``S = (N_c + K)^-1``, the float ``x_c ~ S c`` and its
exact residual ``res = c - (N_c + K) x_c``, ``D = N_p - N_c``
(``||D|| <= hypot(rho_R, rho_X) / 1.5``):

    x_inf(p) - x_c = -S D x_c + [(N_p + K)^-1 D S D x_c + (N_p + K)^-1 res]

(an identity), ``||(N_p + K)^-1|| <= 1 / (sigma_min(N_c + K) - ||D||)``. The first term is
``dR v_R + dX v_X`` (two generators, ``|dR| <= rho_R``, ``|dX| <= rho_X``), the bracket a
remainder quadratic in the cell's size: ``x_inf(p) - x_c = t_R gen_R + t_X gen_X + n`` with
``|t| <= 1``, ``||n|| <= rem``, and ``||x_inf(p) - x_c||_W <= n_dx``, for every plant of the cell.

Transient, per setpoint with ``e0 = fl(x0 - x_c)`` (rounding ``f``) and ``P_k`` the float powers
of ``M``: ``x_k(p) = x_inf(p) + M_p^k (e0 + f - (x_inf(p) - x_c))``. The deviation
``T_k = M_p^k e0 - P_k e0`` obeys ``T_{k+1} = M_p T_k + (M_p - M) P_k e0 + (M P_k - P_{k+1}) e0``,
so ``||T_k||_W <= n_t(k)`` with ``n_t(0) = 0`` and

    n_t(k+1) = q n_t(k) + ||R|| ((rho_phi + fl_m) ||P_k e0|| + rho_gb ||K P_k e0|| + fl_k ||e0||)

(``fl_k`` the rounding of the product ``fl(M P_k)``, elementwise bound ``2 u |M| |P_k|``). With
``D_x = x_inf(p) - x_c``: ``(I - M_p^k) D_x = (I - P_k)(t_R gen_R + t_X gen_X + n)
- (M_p^k - P_k) D_x`` and ``||M_p^k - P_k||_W <= a_k = q^k - q_c^k + eps_k`` (telescoping:
``sum_j q^(k-1-j) mu q_c^j = q^k - q_c^k``; ``eps_k`` the powers' rounding). Hence:

* step k: every plant's offset ``w_k(p) = c - K x_k(p)`` lies in the parallelogram
  ``w_k + t_R K (P_k - I) gen_R + t_X K (P_k - I) gen_X`` (centre
  ``w_k = fl(c - K x_c) - fl(K P_k) e0``) plus the disc of radius
  ``kri (n_t(k) + q^k ||f||_W + a_k n_dx) + (||K|| + ||K P_k||) rem + s`` (V^2),
  ``kri >= ||K R^-1||``. At ``k = 0`` the generators vanish: every plant starts at ``x0``.
* tail after step k: ``||x_j(p) - x_inf(p)||_W <= ||x_k(p) - x_inf(p)||_W`` for ``j >= k``, so
  every later offset lies in ``fl(c - K x_c) - t_R K gen_R - t_X K gen_X`` plus the disc
  ``kri (||R P_k e0|| + n_t(k) + q^k (||f||_W + n_dx)) + ||K|| rem + s``;
* steady set (``k -> infinity``): the same parallelogram plus the disc ``||K|| rem + s``.

Each set is judged with the one closed form :func:`inv_certificate._voltage.extremes` and
its additive radius: the upper bound at the four vertices of the parallelogram (the largest U
over V_G and the disc is convex in the offset, so this is its maximum over the set), the
lower bound on the disc enclosing the set (sound). A setpoint is admitted iff, in every cell,
every step before some block end ``k`` has margin ``>= eps`` to both limits and the tail
set at ``k`` has too. The steady set failing rejects at once (``why = 2``); a failing step
``why = 1``; the step cap ``why = 3``; a cell whose contraction is not proved (``q >= 1``)
``why = 4`` for every setpoint.

Floating point: ``s = 1e-13 (1 + kri ||R||) S`` with ``S`` the sum of the magnitudes entering
the offsets (``||c||``, ``||w0||``, ``||K||_F (||x_c|| + ||x_ref|| + ||x0||)``, ``||K P_k||_F
||e0||``; plus ``8 u`` times the generators and the centre, for the vertices): above 100
times the rounding bound of those expressions of a few operations each.
Norms of 2x2 matrices are computed in float and multiplied by ``1 + 1e-10``; the inverse of
``R`` is a float inverse (relative error ``<= cond(R) u`` per entry), so a cell whose
``cond(R)`` exceeds ``1e4`` is refused as not proved. The margin ``eps`` (:data:`EPS`, 1e-9 V)
covers the rounding of the closed form itself, as in the nominal walk. Assumed: numpy's
``exp``, ``expm1``, ``sin``, ``cos`` and the 2x2 eigen/SVD routines are accurate to a few ulp;
nothing else. No sampled plant is ever called a proof: witnesses (below) only reject.

Witness (:func:`find_witness`)
------------------------------
For a rejection, the corners of the box, its centre and each cell's centre plant are
simulated exactly (``inv_core.discretise`` of that plant, the law with the nominal params);
the one that crosses a limit by the most at some step (with the V_G of the closed form's
extreme) names the plant, the step and the V_G. Otherwise the rejection says it could not prove it.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from inv_core import PlantParams, as_gain, discretise, feedforward_offset

from inv_certificate._voltage import extremes
from inv_certificate._walk import EPS
from inv_certificate.uncertainty import (U_ROUND, PlantUncertainty, cell_enclosure,
                                         rotation_scaling)

__all__ = ['RobustLoop', 'RobustWalk', 'RobustWitness', 'robust_loop', 'robust_walk',
           'offset_discs', 'find_witness', 'witness_plants', 'DEFAULT_CELLS', 'MAX_STEPS',
           'WHY_ADMITTED', 'WHY_STEP', 'WHY_STEADY', 'WHY_CAP', 'WHY_CONTRACTION']

#: Cells per side (R, L, omega) by default.
DEFAULT_CELLS = (4, 4, 1)
#: Steps a cell's walk may take (the powers of M are stored up to it).
MAX_STEPS = 2048
WHY_ADMITTED, WHY_STEP, WHY_STEADY, WHY_CAP, WHY_CONTRACTION = 0, 1, 2, 3, 4
_NORM_SLACK = 1.0 + 1e-10
_FL_SLACK = 1e-13
_COND_MAX = 1e4
_COLS = 1 << 14          # columns per array pass (with a block of steps: ~ 0.25 M elements)
_CACHE: OrderedDict = OrderedDict()
_CACHE_SIZE = 8


def _norm2(m):
    """Spectral norms of (..., 2, 2) matrices, rounded up by the norm slack."""
    return np.linalg.norm(m, ord=2, axis=(-2, -1)) * _NORM_SLACK


def _frob(m):
    return np.sqrt(np.sum(m * m, axis=(-2, -1)))


@dataclass
class RobustLoop:
    """The cells of one (params, gain, ts, uncertainty, cells) with everything per cell.

    Arrays over the C cells: ``cells`` (C, 3, 2) (R, L, omega intervals), ``m`` (C, 2, 2) the
    centre closed loop, ``g`` (C, 2, 2) the centre ``Gamma B``, ``r``/``rinv`` the weight and
    its float inverse, ``n_r``, ``kri``, ``q_c``, ``mu``, ``q``, ``rho_phi``, ``rho_gb``,
    ``fl_m``; per cell and step: ``kp`` and ``pw`` (4, C, H+1) the entries of ``K P_k`` and
    ``P_k``, ``b_k`` (C, H+1) ``q^k``, ``a_k`` (C, H+1) ``>= ||M_p^k - P_k||_W``; ``c_z``,
    ``c_kz`` (C,) and ``c_e`` (C, H+1) the
    coefficients of the deviation recursion; ``problem`` None or why the contraction is not
    proved.
    """

    params: PlantParams
    k: np.ndarray
    ts: float
    uncertainty: PlantUncertainty
    cells: np.ndarray
    enc: object
    m: np.ndarray
    g: np.ndarray
    r: np.ndarray
    rinv: np.ndarray
    n_r: np.ndarray
    kri: np.ndarray
    q_c: np.ndarray
    mu: np.ndarray
    q: np.ndarray
    fl_m: np.ndarray
    kp: np.ndarray
    pw: np.ndarray
    kp_norm: np.ndarray
    a_k: np.ndarray
    b_k: np.ndarray
    c_z: np.ndarray
    c_kz: np.ndarray
    c_e: np.ndarray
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
    enc = cell_enclosure(box, ts)
    n = box.shape[0]
    phi = rotation_scaling(enc.phi)
    g = rotation_scaling(enc.gamma_b)
    gk = g @ k
    m = phi - gk
    # rounding of fl(phi - fl(g K)) elementwise: 3 u (|phi| + |g| |K|), as a spectral bound
    fl_m = _frob(3.0 * U_ROUND * (np.abs(phi) + np.abs(g) @ np.abs(k))) * (1 + 1e-6) + 1e-300
    rho = np.max(np.abs(np.linalg.eigvals(m)), axis=-1)
    if np.any(rho >= 1.0):
        i = int(np.argmax(rho))
        rc, lc = enc.a[i] / enc.m[i], 1.0 / enc.m[i]
        raise ValueError(f'gain K={k.tolist()} does not stabilise the sampled loop of the plant '
                         f'R = {rc:.6g} ohm, L = {lc:.6g} H of the box (spectral radius '
                         f'{rho[i]:.6f} >= 1)')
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
    # float powers P_k of M, k = 0..H (sequential: P_{k+1} = fl(M P_k)) and their rounding
    h = max_steps
    pw = np.empty((h + 1, n, 2, 2))
    pw[0] = np.eye(2)
    fk = np.zeros((n, h + 1))
    eps_k = np.zeros((n, h + 1))
    amat = np.abs(m)
    gain_w = n_r * n_ri
    for j in range(h):
        pw[j + 1] = m @ pw[j]
        fk[:, j] = 2.0 * U_ROUND * _frob(amat @ np.abs(pw[j])) * (1 + 1e-6)
        eps_k[:, j + 1] = (q_c * eps_k[:, j] + gain_w * fk[:, j]) * _NORM_SLACK
    kp = np.einsum('ij,kcjl->ckil', k, pw)                       # (C, H+1, 2, 2)
    kp_norm = _frob(kp) * (1 + 1e-6)
    pw_c = pw.transpose(1, 0, 2, 3)                              # (C, H+1, 2, 2)
    pw_norm = _frob(pw_c) * (1 + 1e-6)
    with np.errstate(under='ignore'):
        qk = np.power(q[:, None], np.arange(h + 1)) * (1 + 1e-12)
        qck = np.power(q_c[:, None], np.arange(h + 1)) * (1 - 1e-12)
    a_k = np.maximum(qk - qck, 0.0) * (1 + 1e-12) + eps_k     # >= ||M_p^k - P_k||_W
    enc_ = enc
    # beta_k = c_z ||z_k|| + c_kz ||K z_k|| + c_e ||e0||: the step's new deviation (docstring)
    c_z = n_r * (enc_.rho_phi + fl_m)
    c_kz = n_r * enc_.rho_gb
    c_e = n_r[:, None] * fk + 4 * U_ROUND * (c_z[:, None] * pw_norm + c_kz[:, None] * kp_norm)
    return RobustLoop(params=params, k=k, ts=ts, uncertainty=unc, cells=box, enc=enc, m=m, g=g,
                      r=r, rinv=rinv, n_r=n_r, kri=kri, q_c=q_c, mu=mu, q=q, fl_m=fl_m,
                      kp=np.ascontiguousarray(kp.reshape(n, h + 1, 4).transpose(2, 0, 1)),
                      pw=np.ascontiguousarray(pw_c.reshape(n, h + 1, 4).transpose(2, 0, 1)),
                      kp_norm=kp_norm, a_k=a_k, b_k=qk, c_z=c_z, c_kz=c_kz, c_e=c_e,
                      problem=problem)


@dataclass
class RobustWalk:
    """Per-setpoint outcome of :func:`robust_walk` (arrays of shape (N,)).

    ``admitted``; ``why`` (module docstring); ``hi``/``lo``: the largest upper and smallest
    lower bound of U (V) over the steps and cells walked (bounds, not values of a plant);
    ``cell`` and ``step`` where a rejection was decided (-1: none); ``steps``: the largest
    block end walked; ``steady_hi``/``steady_lo``: the steady disc's bounds (V) over the
    cells.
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


def _schedule(offset):
    if offset < 80:
        return 16
    return 64 if offset < 512 else 256


def _steady_enclosure(rl, c):
    """Centre steady state and its enclosure over each cell (module docstring), arrays (C, N).

    ``(N_p + K) x_inf(p) = c`` with ``N_p = -B_p^-1 A_p = [[R, X], [-X, R]] / 1.5``,
    ``X = omega L``. Returns ``x_c`` (C, N, 2); the generators ``gen_r = rho_R v_R``,
    ``gen_x = rho_X v_X`` (C, N, 2, W and var) and the remainder ``rem`` (C, N) with
    ``x_inf(p) - x_c = t_r gen_r + t_x gen_x + n``, ``|t| <= 1``, ``||n|| <= rem``; and the
    W-norm bound ``n_dx >= ||x_inf(p) - x_c||_W``.
    """
    k = rl.k
    cells = rl.cells
    r_lo, r_hi = cells[:, 0, 0], cells[:, 0, 1]
    x_lo = np.nextafter(cells[:, 2, 0] * cells[:, 1, 0], -np.inf)
    x_hi = np.nextafter(cells[:, 2, 1] * cells[:, 1, 1], np.inf)
    r_c, x_cc = 0.5 * (r_lo + r_hi), 0.5 * (x_lo + x_hi)
    rho_r = np.nextafter(np.maximum(r_hi - r_c, r_c - r_lo), np.inf)
    rho_x = np.nextafter(np.maximum(x_hi - x_cc, x_cc - x_lo), np.inf)
    nc = np.empty((cells.shape[0], 2, 2))
    nc[:, 0, 0] = nc[:, 1, 1] = r_c / 1.5
    nc[:, 0, 1] = x_cc / 1.5
    nc[:, 1, 0] = -x_cc / 1.5
    a = nc + k          # the centre is a - K (exact); against [[R_c, X_c], ..] / 1.5 it errs by
    fl_n = 4 * U_ROUND * (_frob(nc) + _frob(a))     # the rounding of nc and of the sum
    s_inv = np.linalg.inv(a)                                            # (C, 2, 2)
    sigma = np.linalg.svd(a, compute_uv=False)[:, -1] / _NORM_SLACK
    e_res = np.eye(2) - a @ s_inv
    n_e_res = _norm2(e_res) + 8 * U_ROUND * _frob(np.abs(a) @ np.abs(s_inv))
    n_s_hat = _norm2(s_inv)
    n_s = n_s_hat / np.maximum(1.0 - n_e_res, 1e-300)                # ||S|| (exact inverse)
    ds_err = n_s * n_e_res                                              # ||S_hat - S||
    x_c = np.einsum('cij,nj->cni', s_inv, c)                           # (C, N, 2)
    res = c[None] - np.einsum('cij,cnj->cni', a, x_c)
    nxc = np.hypot(x_c[..., 0], x_c[..., 1])
    nc_ = np.hypot(c[:, 0], c[:, 1])
    n_res = (np.hypot(res[..., 0], res[..., 1])
             + 8 * U_ROUND * (nc_[None] + _frob(a)[:, None] * nxc))
    # first-order generators in x: dR -> -S x_c / 1.5, dX -> S J x_c / 1.5
    v_r = -np.einsum('cij,cnj->cni', s_inv, x_c) / 1.5
    jx = np.stack([-x_c[..., 1], x_c[..., 0]], axis=-1)
    v_x = np.einsum('cij,cnj->cni', s_inv, jx) / 1.5
    d_norm = (np.hypot(rho_r, rho_x) / 1.5 + fl_n) * _NORM_SLACK
    margin = sigma - d_norm
    if np.any(margin <= 0.0):
        return None
    rem = (((d_norm * d_norm * n_s)[:, None] * nxc + n_res) / margin[:, None]
           + (ds_err * d_norm + n_s * fl_n)[:, None] * nxc)
    rem = rem * _NORM_SLACK + 16 * U_ROUND * (np.hypot(v_r[..., 0], v_r[..., 1]) * rho_r[:, None]
                                              + np.hypot(v_x[..., 0], v_x[..., 1])
                                              * rho_x[:, None])
    rv_r = np.einsum('cij,cnj->cni', rl.r, v_r)
    rv_x = np.einsum('cij,cnj->cni', rl.r, v_x)
    n_dx = ((rho_r[:, None] * np.hypot(rv_r[..., 0], rv_r[..., 1])
             + rho_x[:, None] * np.hypot(rv_x[..., 0], rv_x[..., 1])) * _NORM_SLACK
            + rl.n_r[:, None] * rem)
    return x_c, rho_r[:, None, None] * v_r, rho_x[:, None, None] * v_x, rem, n_dx


def _row_constants(rl, x_refs, x0):
    """Per (cell, row) constants (arrays (C, N)) of the module docstring."""
    p = rl.params
    k = rl.k
    w0 = feedforward_offset(p, x_refs)                                # (N, 2)
    c = w0 + x_refs @ k.T
    st = _steady_enclosure(rl, c)
    if st is None:
        return None
    y, gen_r, gen_x, rem, n_dx = st
    ny = np.hypot(y[..., 0], y[..., 1])
    nc = np.hypot(c[:, 0], c[:, 1])
    wi = c[None, :, :] - np.einsum('ij,cnj->cni', k, y)               # (C, N, 2)
    nwi = np.hypot(wi[..., 0], wi[..., 1])
    e0 = x0[None, :, :] - y
    re0 = np.einsum('cij,cnj->cni', rl.r, e0)
    n_e = np.hypot(re0[..., 0], re0[..., 1]) * _NORM_SLACK
    nx0 = np.hypot(x0[:, 0], x0[:, 1])
    n_r = rl.n_r[:, None]
    kri = rl.kri[:, None]
    n_f = n_r * (2 * U_ROUND) * (nx0 + ny) * _NORM_SLACK
    kf = float(np.sqrt(np.sum(k * k)))
    s_mag = (nc + np.hypot(w0[:, 0], w0[:, 1])
             + kf * (ny + np.hypot(x_refs[:, 0], x_refs[:, 1]) + nx0)
             + nwi + np.max(rl.kp_norm, axis=1)[:, None] * np.hypot(e0[..., 0], e0[..., 1]))
    slack = _FL_SLACK * (1.0 + kri * n_r) * s_mag
    kg_r = np.einsum('ij,cnj->cni', k, gen_r)
    kg_x = np.einsum('ij,cnj->cni', k, gen_x)
    kn = float(np.linalg.norm(k, 2)) * _NORM_SLACK
    ng = (np.hypot(gen_r[..., 0], gen_r[..., 1]) + np.hypot(gen_x[..., 0], gen_x[..., 1]))
    nkg = (np.hypot(kg_r[..., 0], kg_r[..., 1]) + np.hypot(kg_x[..., 0], kg_x[..., 1]))
    # rounding of the generators K (I - P_k) gen (and of the vertices): a few operations
    slack = slack + 8 * U_ROUND * (nkg + np.max(rl.kp_norm, axis=1)[:, None] * ng
                                   + np.hypot(wi[..., 0], wi[..., 1]))
    return Row(wi=wi, e0=e0, n_e=n_e, n_f=n_f, n_dx=n_dx, gen_r=gen_r, gen_x=gen_x, kg_r=kg_r,
               kg_x=kg_x, rem=rem, kn=kn, slack=slack)


@dataclass
class Row:
    """Per (cell, setpoint) constants of the walk, arrays (C, N) or (C, N, 2)."""

    wi: np.ndarray
    e0: np.ndarray
    n_e: np.ndarray
    n_f: np.ndarray
    n_dx: np.ndarray
    gen_r: np.ndarray
    gen_x: np.ndarray
    kg_r: np.ndarray
    kg_x: np.ndarray
    rem: np.ndarray
    kn: float
    slack: np.ndarray


def _transient(rl, cc, k0, s, ea, eb, ne_abs, nt0):
    """Steps ``k0 .. k0 + s`` (s + 1 rows) of the columns ``cc`` (cells) with error ``e0``:
    ``n_t >= ||M_p^k e0 - P_k e0||_W`` for every plant of the cell, ``rz >= ||R P_k e0||``,
    ``kz1, kz2 = K P_k e0`` (V^2), and ``n_t`` at step ``k0 + s + 1`` (the recursion of the
    module docstring, ``nt0`` its value at ``k0``)."""
    ks = slice(k0, k0 + s + 1)
    p00, p01, p10, p11 = (rl.pw[j][cc, ks].T for j in range(4))
    k00, k01, k10, k11 = (rl.kp[j][cc, ks].T for j in range(4))
    z1 = p00 * ea + p01 * eb
    z2 = p10 * ea + p11 * eb
    kz1 = k00 * ea + k01 * eb
    kz2 = k10 * ea + k11 * eb
    beta = (rl.c_z[cc] * np.hypot(z1, z2) + rl.c_kz[cc] * np.hypot(kz1, kz2)
            + rl.c_e[cc, ks].T * ne_abs) * _NORM_SLACK
    q = rl.q[cc]
    n_t = np.empty_like(beta)
    acc = nt0
    for i in range(s + 1):
        n_t[i] = acc
        acc = q * acc + beta[i]
    n_t *= 1.0 + 1e-9
    r = rl.r[cc]
    rz = (np.hypot(r[:, 0, 0] * z1 + r[:, 0, 1] * z2, r[:, 1, 1] * z2) * _NORM_SLACK
          + 4 * U_ROUND * rl.n_r[cc] * np.hypot(z1, z2))
    return n_t, rz, kz1, kz2, acc


@dataclass
class _Cols:
    """The (cell, setpoint) columns of a walk pass: gathered constants, arrays (cols,)."""

    cc: np.ndarray
    rr: np.ndarray
    w1: np.ndarray
    w2: np.ndarray
    ea: np.ndarray
    eb: np.ndarray
    nea: np.ndarray
    n_f: np.ndarray
    n_dx: np.ndarray
    gr1: np.ndarray
    gr2: np.ndarray
    gx1: np.ndarray
    gx2: np.ndarray
    kgr1: np.ndarray
    kgr2: np.ndarray
    kgx1: np.ndarray
    kgx2: np.ndarray
    rem: np.ndarray
    slack: np.ndarray
    kri: np.ndarray
    nt: np.ndarray

    @classmethod
    def gather(cls, rl, row, cc, rr):
        return cls(cc=cc, rr=rr, w1=row.wi[cc, rr, 0], w2=row.wi[cc, rr, 1],
                   ea=row.e0[cc, rr, 0], eb=row.e0[cc, rr, 1],
                   nea=np.hypot(row.e0[cc, rr, 0], row.e0[cc, rr, 1]),
                   n_f=row.n_f[cc, rr], n_dx=row.n_dx[cc, rr],
                   gr1=row.gen_r[cc, rr, 0], gr2=row.gen_r[cc, rr, 1],
                   gx1=row.gen_x[cc, rr, 0], gx2=row.gen_x[cc, rr, 1],
                   kgr1=row.kg_r[cc, rr, 0], kgr2=row.kg_r[cc, rr, 1],
                   kgx1=row.kg_x[cc, rr, 0], kgx2=row.kg_x[cc, rr, 1],
                   rem=row.rem[cc, rr], slack=row.slack[cc, rr], kri=rl.kri[cc],
                   nt=np.zeros(cc.size))

    def take(self, keep):
        return _Cols(**{f: getattr(self, f)[keep] for f in self.__dataclass_fields__})


def _block_sets(rl, row, col, k0, s):
    """The sets of steps ``k0 .. k0 + s - 1`` and the tail after them (module docstring).

    Returns ``(o1, o2, ga, gb, rad, t_rad, nt_next)``: centres (s, cols), the two generators
    ``ga = (ga1, ga2)``, ``gb`` of the steady deviation propagated to each step, the disc
    radius ``rad`` (s, cols), the tail's disc radius after the block (cols,) (its centre
    ``w_inf`` and generators ``K gen``), and the recursion's value at ``k0 + s``.
    """
    cc = col.cc
    n_t, rz, kz1, kz2, _ = _transient(rl, cc, k0, s, col.ea, col.eb, col.nea, col.nt)
    ks = slice(k0, k0 + s)
    k00, k01, k10, k11 = (rl.kp[j][cc, ks].T for j in range(4))
    # -K (I - P_k) gen = K P_k gen - K gen
    ga1 = (k00 * col.gr1 + k01 * col.gr2) - col.kgr1
    ga2 = (k10 * col.gr1 + k11 * col.gr2) - col.kgr2
    gb1 = (k00 * col.gx1 + k01 * col.gx2) - col.kgx1
    gb2 = (k10 * col.gx1 + k11 * col.gx2) - col.kgx2
    a_k = rl.a_k[cc, ks].T
    b_k = rl.b_k[cc, k0:k0 + s + 1].T
    kpn = rl.kp_norm[cc, ks].T
    rad = (col.kri * (n_t[:s] + b_k[:s] * col.n_f + a_k * col.n_dx)
           + (row.kn + kpn) * col.rem + col.slack)
    t_rad = (col.kri * (rz[s] + n_t[s] + b_k[s] * (col.n_f + col.n_dx))
             + row.kn * col.rem + col.slack)
    return col.w1 - kz1[:s], col.w2 - kz2[:s], (ga1, ga2), (gb1, gb2), rad, t_rad, n_t[s]


def _zono_extremes(w1, w2, ga, gb, rad, d_min, d_max):
    """Bounds of U (V) over the offsets ``w + t_a ga + t_b gb + n``, ``|t| <= 1``, ``||n|| <= rad``.

    Upper: the largest over V_G and ``n`` is convex in the offset (a supremum of convex
    functions), so its maximum over the parallelogram is at a vertex: the closed form with
    the radius at the four vertices (exact). Lower: the closed form's sound lower bound on
    the disc ``rad + ||ga|| + ||gb||`` around ``w``.
    """
    hi = None
    for sa, sb in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)):
        v = extremes(w1 + (sa * ga[0] + sb * gb[0]), w2 + (sa * ga[1] + sb * gb[1]),
                     d_min, d_max, rad)[0]
        hi = v if hi is None else np.maximum(hi, v)
    lo = extremes(w1, w2, d_min, d_max,
                  rad + np.hypot(ga[0], ga[1]) + np.hypot(gb[0], gb[1]))[2]
    return hi, lo


def offset_discs(rl: RobustLoop, x_refs, x0, steps: int):
    """Discs enclosing the sets the walk judges, for tests and reports (C cells x N setpoints).

    Returns
    -------
    centre : ndarray (C, N, steps, 2)
        Centre offsets ``w_k`` (V^2), k < steps.
    radius : ndarray (C, N, steps)
        Every plant of the cell has its offset of step k within it (V^2): the set's disc
        plus the lengths of its two generators.
    tail : ndarray (C, N, steps)
        Every plant's offset at every step ``j >= k`` is within ``tail[..., k]`` of
        ``steady_centre`` (the tail's disc plus its generators' lengths).
    steady_centre : ndarray (C, N, 2); steady_radius : ndarray (C, N)
        The steady discs (``k -> infinity``).
    """
    x_refs = np.atleast_2d(np.asarray(x_refs, dtype=float))
    n = x_refs.shape[0]
    x0 = np.broadcast_to(np.asarray(x0, dtype=float), (n, 2))
    row = _row_constants(rl, x_refs, x0)
    nc = rl.cells.shape[0]
    cc = np.repeat(np.arange(nc), n)
    rr = np.tile(np.arange(n), nc)
    col = _Cols.gather(rl, row, cc, rr)
    o1, o2, ga, gb, rad, _, _ = _block_sets(rl, row, col, 0, steps)
    disc = rad + np.hypot(*ga) + np.hypot(*gb)
    tails = np.empty((steps, cc.size))
    for k in range(steps):                 # the tail after the first k steps: every j >= k
        tails[k] = _block_sets(rl, row, col, 0, k)[5]
    kg = np.hypot(col.kgr1, col.kgr2) + np.hypot(col.kgx1, col.kgx2)
    tails = tails + kg[None]
    shape = (steps, nc, n)
    centre = np.stack([o1.reshape(shape), o2.reshape(shape)], axis=-1).transpose(1, 2, 0, 3)
    steady_r = (row.kn * row.rem + row.slack
                + np.hypot(row.kg_r[..., 0], row.kg_r[..., 1])
                + np.hypot(row.kg_x[..., 0], row.kg_x[..., 1]))
    return (centre, disc.reshape(shape).transpose(1, 2, 0),
            tails.reshape(shape).transpose(1, 2, 0), row.wi, steady_r)


def robust_walk(rl: RobustLoop, x_refs, x0, *, eps: float = EPS) -> RobustWalk:
    """Decide many setpoints at once for every plant of the box (module docstring).

    Parameters
    ----------
    rl : RobustLoop
        From :func:`robust_loop`.
    x_refs : ndarray, shape (N, 2)
        Setpoints [P, Q] (W, var).
    x0 : ndarray, shape (2,) or (N, 2)
        Initial state(s) (W, var).
    eps : float
        Decision margin (V).
    """
    x_refs = np.atleast_2d(np.asarray(x_refs, dtype=float))
    n = x_refs.shape[0]
    x0 = np.broadcast_to(np.asarray(x0, dtype=float), (n, 2))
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
    row = _row_constants(rl, x_refs, x0)
    if row is None:
        out.why[:] = WHY_CONTRACTION
        return out
    nc = rl.cells.shape[0]
    # the steady sets (k -> infinity)
    s_hi, s_lo = _zono_extremes(row.wi[..., 0], row.wi[..., 1],
                                (row.kg_r[..., 0], row.kg_r[..., 1]),
                                (row.kg_x[..., 0], row.kg_x[..., 1]),
                                row.kn * row.rem + row.slack, d_min, d_max)
    out.steady_hi = s_hi.max(axis=0)
    out.steady_lo = s_lo.min(axis=0)
    bad = ~((u_max - s_hi >= eps) & (s_lo - u_min >= eps))            # (C, N)
    rejected = bad.any(axis=0)
    out.why[rejected] = WHY_STEADY
    out.cell[rejected] = np.argmax(bad, axis=0)[rejected]
    # columns: (cell, row) pairs of the rows still open, decided column by column
    ci, ri = np.nonzero(~np.broadcast_to(rejected, (nc, n)))
    h = rl.b_k.shape[1] - 1
    for c0 in range(0, ci.size, _COLS):
        cc, rr = ci[c0:c0 + _COLS], ri[c0:c0 + _COLS]
        keep = ~rejected[rr]
        col = _Cols.gather(rl, row, cc[keep], rr[keep])
        offset = 0
        while col.cc.size and offset < h:
            s = min(_schedule(offset), h - offset)
            o1, o2, ga, gb, rad, t_rad, nt = _block_sets(rl, row, col, offset, s)
            hi, lo = _zono_extremes(o1, o2, ga, gb, rad, d_min, d_max)
            vh, vl = hi.max(axis=0), lo.min(axis=0)
            rr = col.rr
            np.maximum.at(out.hi, rr, vh)
            np.minimum.at(out.lo, rr, vl)
            fail = ~((u_max - vh >= eps) & (vl - u_min >= eps))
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
            t_hi, t_lo = _zono_extremes(col.w1, col.w2, (-col.kgr1, -col.kgr2),
                                        (-col.kgx1, -col.kgx2), t_rad, d_min, d_max)
            closed = (u_max - t_hi >= eps) & (t_lo - u_min >= eps)
            np.maximum.at(out.steps, rr, offset)
            col.nt = nt
            col = col.take(~(closed | rejected[rr]))
        rr = col.rr
        # columns left at the cap: their rows are not proved
        capped = rr[~rejected[rr]]
        rejected[capped] = True
        out.why[capped] = WHY_CAP
    out.admitted = ~rejected
    out.why[out.admitted] = WHY_ADMITTED
    return out


@dataclass(frozen=True)
class RobustWitness:
    """A concrete plant of the box whose loop crosses a limit.

    ``r`` (ohm), ``l`` (H), ``omega`` (rad/s) the plant; at ``step`` with V_G held at ``vg``
    (V) the command gives ``u`` (V) beyond ``limit`` (``'lower'``/``'upper'``);
    ``step`` None: the plant's steady state.
    """

    r: float
    l: float
    omega: float
    step: int | None
    vg: float
    u: float
    limit: str


def witness_plants(rl: RobustLoop) -> np.ndarray:
    """Candidate plants ``[R, L, omega]``: the box's corners, its centre, each cell's centre."""
    unc, p = rl.uncertainty, rl.params
    w = unc.omega_band(p)
    centre = [[0.5 * sum(unc.r), 0.5 * sum(unc.l), 0.5 * sum(w)]]
    cells = rl.cells.mean(axis=2)
    return np.concatenate([unc.corners(p), np.array(centre), cells])


def find_witness(rl: RobustLoop, x_ref, x0, *, plants=None, steps: int = 2000):
    """The first candidate plant that crosses a limit from ``x0`` toward ``x_ref``, or None.

    Exact simulation of each plant (``inv_core.discretise`` of ``PlantParams`` with its R, L,
    omega; the law with the nominal params), every step ``< steps`` and the steady state,
    the worst V_G of each step from the closed form. A plant with the most negative margin
    is returned.
    """
    p, k = rl.params, rl.k
    x_ref = np.asarray(x_ref, dtype=float)
    x = np.asarray(x0, dtype=float)
    if plants is None:
        plants = witness_plants(rl)
    w0 = feedforward_offset(p, x_ref)
    best = None
    for r_, l_, om in plants:
        pp = PlantParams(r=float(r_), l=float(l_), omega=float(om), vg_min=p.vg_min,
                         vg_max=p.vg_max, u_min=p.u_min, u_max=p.u_max)
        disc = discretise(pp, rl.ts)
        mcl = disc.phi - disc.gamma_b @ k
        c = w0 + k @ x_ref
        xs = np.empty((steps, 2))
        xk = x.copy()
        for j in range(steps):
            xs[j] = xk
            xk = mcl @ xk + disc.gamma_b @ c
        x_inf = np.linalg.solve(np.eye(2) - mcl, disc.gamma_b @ c)
        xs = np.vstack([xs, x_inf])
        w = c - xs @ k.T
        hi, at_hi, lo, ds = extremes(w[:, 0], w[:, 1], p.d_min, p.d_max)
        m_hi, m_lo = p.u_max - hi, lo - p.u_min
        j_hi, j_lo = int(np.argmin(m_hi)), int(np.argmin(m_lo))
        for j, margin, limit in ((j_hi, m_hi[j_hi], 'upper'), (j_lo, m_lo[j_lo], 'lower')):
            if margin < 0.0 and (best is None or margin < best[0]):
                vg = (p.vg_max if at_hi[j] else p.vg_min) if limit == 'upper' else float(
                    np.sqrt(ds[j]))
                u = float(hi[j] if limit == 'upper' else lo[j])
                best = (margin, RobustWitness(r=float(r_), l=float(l_), omega=float(om),
                                              step=None if j == steps else j, vg=float(vg),
                                              u=u, limit=limit))
    return None if best is None else best[1]
