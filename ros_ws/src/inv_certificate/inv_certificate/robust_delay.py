"""One period of computation delay for every plant of a box (``uncertainty=`` with ``delay=1``,
ROS-free): the delayed walk of :mod:`inv_certificate.delay` run over the cells of the robust
walk (:mod:`inv_certificate.robust_walk`), whose steady sets it reuses.

(Over 600 lines on purpose: the cells' data, the per-step propagation with its switches and
the discs of the V_G changes, the noise and the box around x0 are one proof whose bounds refer
to each other, and this docstring is that proof.)

Model
-----
The law computes with the nominal ``params``; the command computed from the measurement of
step k, ``u_k = c - K x_k + [d_k, 0]`` (``c = w0(x_ref) + K x_ref``), acts over step k + 1, the
command in force over step 0 is the one holding ``x0`` (``w_inf(x0)``, as in
:mod:`inv_certificate.delay`); the true plant is any constant ``p = (R, L[, omega])`` of the
box; V_G obeys the envelope (band per step, ``|V_k - V_{k-1}| <= rate ts``). With
``om_k = u_{k-1} - [d_{k-1}, 0]`` the augmented state ``X = [x, om]`` of plant p obeys

    X_{k+1} = F_p X_k + N c + H_p delta_k,   F_p = [[Phi_p, G_p], [-K, 0]],  N = [0; I],
    H_p = [G_p e1; 0],  delta_k = d_{k-1} - d_k,

and U over step k is ``||om_k + [delta_k, 0] + [d_k, 0]|| / V_k``. Its equilibrium is the
undelayed loop's, ``X_inf(p) = [x_inf(p), c - K x_inf(p)]``: so ``om_inf(p)`` lies in the robust
walk's steady zonotope of the cell (centre ``wi = c - K y``, generators ``rho_i K s^i``, disc
``kri n_inf + slack``; :func:`inv_certificate.robust_walk._rows`, proved there).

Method, per cell of the robust split and setpoint
-------------------------------------------------
``F_c`` the float centre matrix (``Phi_c``, ``G_c`` of the cell's enclosure, whose radii
``rho_phi``, ``rho_gb`` cover every plant of the cell and the centres' rounding), ``R4`` the
Cholesky factor of its discrete Lyapunov matrix, ``||v||_4 = ||R4 v||``. Since
``F_p - F_c = E1 [Phi_p - Phi_c, G_p - G_c]`` (``E1 = [I; 0]``),
``||F_p - F_c||_4 <= mu4 = ||R4 E1|| (rho_phi ||R4^-1[:2]|| + rho_gb ||R4^-1[2:]||)`` and
``q4 = ||R4 F_c R4^-1|| + mu4 >= ||F_p||_4`` for every plant of the cell; ``q4 < 1`` is required
(else the cell is not proved). The deviation from the plant's own equilibrium,
``xi_k(p) = X_k(p) - X_inf(p)``, is expanded to first order in the parameters
``theta = (R/L, 1/L[, omega])``, ``|dtheta_i| <= rho_i`` on the cell (as the robust walk
does in two dimensions): ``xi_k(p) = v_k + sum_i dtheta_i S^i_k + E_k`` with the float
sequences

    v_0 = [x0 - y, w_inf(x0) - wi],        v_{k+1} = fl(F_c v_k),
    S^i_0 = [-s^i, K s^i],                 S^i_{k+1} = fl(F_c S^i_k + F_i v_k),

``F_i = E1 [Phi_i, G_i]`` the float derivatives of the cell's linearisation (``x_inf(p) = y +
sum dtheta_i s^i + E_inf`` from the robust walk's rows, so ``S^i_0`` is the first-order spread
of the initial deviation and ``E_0 = [-E_inf, K E_inf]``). The remainder obeys
``E_{k+1} = F_p E_k + (F_p - F_c) L_k + (F_p - F_c - sum dtheta_i F_i) v_k - r_k``
(``L_k = sum dtheta_i S^i_k``, ``r_k`` the products' rounding), so ``||E_k||_4 <= n_k``,
``n_0 = ||R4 E1|| ||R^-1|| n_inf + ||R4 [0; I]|| ||K R^-1|| n_inf`` (plus the rounding of the
initial vectors) and

    n_{k+1} = q4 n_k + ||R4 E1|| (rho_phi sum rho_i ||S^{i,x}_k|| + rho_gb sum rho_i ||S^{i,w}_k||
              + nu_phi ||v^x_k|| + nu_gb ||v^w_k||) + 8 u ||R4|| (||F_c|| ||v_k||
              + sum rho_i (||F_c|| ||S^i_k|| + ||F_i|| ||v_k||))

(``nu`` the linearisation's proved second-order remainders; Frobenius norms for the
rounding). The offset judged at step k is
``om_inf(p) + C xi_k(p) + C xi^d_k + [delta_k, 0]`` (``C = [0 I]``, ``xi^d`` the response to
the V_G changes, below), with ``om_inf(p) = wi - sum dtheta_i K s^i - K E_inf``: it lies in the
zonotope of centre ``wi + v^w_k``, generators ``rho_i (C S^i_k - K s^i)`` (zero at step 0:
every plant starts from the same state and command) and the disc
``kri n_inf + slack + ||C R4^-1|| n_k`` plus the V_G changes' radius, judged with the one closed
form on step k's band (:func:`inv_certificate.robust_walk._zono_extremes`: upper exact for the
set, lower sound).

The V_G changes: ``xi^d_{k+1} = F_p xi^d_k + H_p delta_k`` is the centre's response ``xi^dc``
(``||C xi^dc_k|| <= sum_{i<k} ||C F_c^(k-1-i) H_c|| Delta_i``, as in the nominal delayed walk,
per cell) plus ``pi^d``, ``pi^d_{k+1} = F_p pi^d_k + (F_p - F_c) xi^dc_k + (H_p - H_c) delta_k``,
``||pi^d_k||_4 <= nd_k`` by the same kind of recursion; with ``Delta_k`` itself the radius the
V_G changes add at step k (row-independent, per cell).

Tail after a block ending at k: for ``j >= k`` the transient's ``||F_p^(j-k) xi_k||_4 <=
A = ||R4 v_k|| + sum rho_i ||R4 S^i_k|| + n_k`` (``q4 < 1``), the V_G changes' share at most
``Delta_sup (1 + sum_m ||C F_c^m H_c||)`` (the sum's terms past the stored ones through the
Lyapunov norm) plus ``||C R4^-1|| max(nd_k, nd_sup)`` (``nd_sup`` the recursion's fixed point
for the largest forcing; a convex combination of the two bounds every later value), so every
later offset lies in the steady zonotope (centre ``wi``, generators ``rho_i K s^i``) with the
disc grown by ``||C R4^-1|| A`` and those, judged on the whole box of V_G; the steady set
without ``A``. A setpoint is admitted iff in every cell every
walked step keeps the margin and the tail closes; the 4 x 4 split first, then 8 x 8 and
16 x 16 (each a proof on its own) for the setpoints the coarser ones do not prove. When the box holds the
nominal plant, a setpoint the nominal delayed walk rejects is rejected (nothing can be proved
for every plant that is not proved for that one; certify and the mask apply the same rule).

Plans
-----
A schedule (``starts``): at a switch from ``v`` to ``v'`` the state and the command in force
are continuous, so every plant's deviation from its own equilibrium jumps by
``X_inf(p; v) - X_inf(p; v')``; with ``x_inf(p; v) = y + sum dtheta_i s^i + E_inf`` (the robust
walk's rows of each reference) the centre transient gains ``[y - y', wi - wi']``, each
sensitivity ``[s^i - s'^i, K (s'^i - s^i)]``, and the remainder bound
``||R4 E1|| ||R^-1|| (n_inf + n_inf') + ||R4 [0; I]|| ||K R^-1|| (n_inf + n_inf')`` (plus the
rounding of the sums); from then on the set is judged around the new equilibria (same
absolute offsets: the centre, the generators and the disc only change coordinates, the disc
grows by the remainders). The V_G changes' response does not depend on the reference (linear
loop). The steady set and the tail are the last reference's, the tail judged only after the
last switch.

Noise and a box around x0
-------------------------
Sensor noise puts ``z_k`` (``||z_k|| <= zr_k``, :func:`inv_certificate.robust_noise.noise_bounds`)
into the command computed at step k, which is in force over step k + 1: every plant's
augmented state moves by ``xi^z``, ``xi^z_0 = N z_{-1}`` (the command in force before step 0 was
measured too, within step 1's band), ``xi^z_{k+1} = F_p xi^z_k + N z_k``, so
``||xi^z_k||_4 <= nz_k``, ``nz_{k+1} = q4 nz_k + ||R4 N|| zr_k``, and the offset judged at step k by
``||C R4^-1|| nz_k``; every later step by ``||C R4^-1|| max(nz_k, ||R4 N|| zs / (1 - q4))`` (a convex
combination of the two), the steady set by the latter. A box around x0 (the true state
``x0 + a``, the command in force the one holding ``x0 + b``, any ``a``, ``b`` of the box, as in
:mod:`inv_certificate.delay`): ``xi_0`` moves by ``T1 a + T2 b``, every plant's deviation by
``F_p^k (T1 a + T2 b)``, of W4 norm ``<= q4^k (max_c ||R4 T1 c|| + max_c ||R4 T2 c||)`` (corner
maxima), the offset by ``||C R4^-1||`` times that at step k and every later step. Both are
discs added to the sets (sound, conservative as a disc); when the box holds the nominal plant
the nominal delayed walk with the same noise and box filters first. A witness is V_G held with
exact measurements from x0 itself on the nominal plant: a point of the model.

Conservative: the V_G changes' response by the triangle inequality over its terms (as the
nominal delayed walk), a disc for the remainders, and the tail's transient by its W4 norm. The rounding of the closed
form is covered by the margin, as in the other walks; the centre's impulse response norms
``||C F_c^m H_c||`` are float powers inflated by ``1 + 1e-9`` (not separately proved, as in
:mod:`inv_certificate.delay`).
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from inv_core import feedforward_offset

from inv_certificate import delay as _delay
from inv_certificate import robust_walk as _rw
from inv_certificate._wording import _delayed_model_words, _limit_words
from inv_certificate.records import Binding, _make_certificate
from inv_certificate.robust_noise import noise_bounds
from inv_certificate.uncertainty import U_ROUND, rotation_scaling

__all__ = ['RobustDelayLoop', 'robust_delay_loop', 'robust_delayed_walk', 'robust_delayed_mask',
           'robust_delayed_certificate', 'robust_delayed_plan_walk', 'SPLITS', 'MAX_STEPS']

#: The splits tried, in order (cells per side of R, L, omega).
SPLITS = ((4, 4, 1), (8, 8, 1), (16, 16, 1))
#: Steps a cell's walk may take before it gives up (conservatively).
MAX_STEPS = 1024
_SLACK = 1.0 + 1e-10
_COND_MAX = 1e8
_INV_SLACK = 1.0 + 1e-6
_U8 = 8 * U_ROUND
_CACHE: dict = {}


def _weight(f, rad, rho_phi, rho_gb):
    """An upper-triangular ``R4`` of a Lyapunov matrix of ``F / s`` (so that
    ``||R4 F R4^-1|| < s``), ``s`` among a few values between the spectral radius and 1, the one
    giving the least ``||C R4^-1|| ||R4 E1|| / (1 - q4)`` (what the recursions cost; any
    invertible weight is sound: the choice only tightens)."""
    best, best_q = np.zeros((4, 4)), np.inf
    for s in (1.0, min(1.0, rad + 0.02), min(1.0, rad + 0.01), min(1.0, rad + 0.005)):
        p = solve_discrete_lyapunov((f / s).T, np.eye(4))
        p = 0.5 * (p + p.T)
        try:
            r = np.linalg.cholesky(p).T
        except np.linalg.LinAlgError:
            continue
        ri = np.linalg.inv(r)
        if not np.all(np.isfinite(ri)) or np.linalg.cond(r) > _COND_MAX:
            continue
        nrm = lambda m: float(np.linalg.norm(m, 2))    # noqa: E731
        q = nrm(r @ f @ ri) + nrm(r[:, :2]) * (rho_phi * nrm(ri[:2]) + rho_gb * nrm(ri[2:]))
        if q >= 1.0:
            continue
        q = nrm(ri[2:]) * nrm(r[:, :2]) / (1.0 - q)       # what the recursions cost
        if q < best_q:
            best, best_q = r, q
    return best


class RobustDelayLoop:
    """Per cell of one split: the robust loop (steady sets), ``F_c`` (C, 4, 4), the weight
    ``R4``, ``q4``, the norms of the method (module docstring) and ``problem`` (None or why
    a cell is not proved)."""

    def __init__(self, params, k, ts, unc, cells):
        self.rl = rl = _rw.robust_loop(params, k, ts, unc, cells=cells, max_steps=MAX_STEPS)
        enc = rl.lin.enc
        n = rl.cells.shape[0]
        f = np.zeros((n, 4, 4))
        f[:, :2, :2] = rotation_scaling(enc.phi)
        f[:, :2, 2:] = rl.g
        f[:, 2:, :2] = -k
        self.f = f
        self.problem = rl.problem
        r4 = np.empty((n, 4, 4))
        for i in range(n):
            rad = float(np.max(np.abs(np.linalg.eigvals(f[i]))))
            if not rad < 1.0:
                r4[i] = np.eye(4)
                self.problem = self.problem or (f'the delayed loop of the centre plant of cell '
                                                f'{i} is not stable (spectral radius {rad:.6f})')
                continue
            r4[i] = _weight(f[i], rad, enc.rho_phi[i], enc.rho_gb[i])
            if r4[i, 0, 0] == 0.0:
                r4[i] = np.eye(4)
                self.problem = self.problem or f'no Lyapunov weight for cell {i}'
        r4i = np.linalg.inv(r4)
        # r4i is a float inverse: its error is about cond(R4) u relative, covered by the
        # inflation below while cond(R4) <= _COND_MAX (else the cell is not proved)
        cond = np.linalg.cond(r4)
        if self.problem is None and np.any(cond > _COND_MAX):
            self.problem = (f'the weight of cell {int(np.argmax(cond))} is ill-conditioned '
                            f'(cond {float(np.max(cond)):.3g} > {_COND_MAX:g})')
        nrm = lambda m: np.linalg.norm(m, ord=2, axis=(-2, -1)) * _INV_SLACK   # noqa: E731
        self.r4 = r4
        self.n_r4 = nrm(r4)
        self.n_r4x = nrm(r4[:, :, :2])                     # ||R4 E1||
        self.n_r4w = nrm(r4[:, :, 2:])                     # ||R4 [0; I]||
        self.c_r4i = nrm(r4i[:, 2:, :])                    # ||C R4^-1||
        mu4 = self.n_r4x * (enc.rho_phi * nrm(r4i[:, :2, :]) + enc.rho_gb * nrm(r4i[:, 2:, :]))
        f_fro = np.sqrt(np.sum(f * f, axis=(-2, -1)))
        self.q4 = (nrm(r4 @ f @ r4i) + mu4 + 16 * U_ROUND * self.n_r4 * f_fro * nrm(r4i)) * _SLACK
        if self.problem is None and np.any(self.q4 >= 1.0):
            i = int(np.argmax(self.q4))
            self.problem = (f'the delayed loop of every plant of cell {i} is not proved to '
                            f'contract: q = {self.q4[i]:.6f} >= 1')
        self.rho_phi, self.rho_gb = enc.rho_phi, enc.rho_gb
        self.f_abs = np.sqrt(np.sum(f * f, axis=(-2, -1))) * _SLACK
        # first order in the parameters: F_i = E1 [Phi_i, G_i], the remainder nu (proved)
        npar = rl.mi.shape[1]
        self.phii = rotation_scaling(rl.lin.dphi[:, :npar])             # (C, np, 2, 2)
        self.gi = rl.gi                                                 # (C, np, 2, 2)
        self.fi_abs = np.sqrt(np.sum(self.phii ** 2, axis=(-2, -1))
                              + np.sum(self.gi ** 2, axis=(-2, -1))) * _SLACK   # (C, np)
        self.nu_phi, self.nu_gb = rl.lin.nu_phi, rl.lin.nu_gb
        # the centre's impulse response to the V_G change: ||C F_c^m H_c||, ||E1^T F_c^m H_c||
        h = np.zeros((n, 4))
        h[:, :2] = rl.g[:, :, 0]
        resp_w = np.empty((n, MAX_STEPS))
        resp_x = np.empty((n, MAX_STEPS))
        for m in range(MAX_STEPS):
            resp_x[:, m] = np.hypot(h[:, 0], h[:, 1])
            resp_w[:, m] = np.hypot(h[:, 2], h[:, 3])
            h = np.einsum('cij,cj->ci', f, h)
        gc = nrm(r4 @ f @ r4i)
        tail = self.c_r4i * gc ** MAX_STEPS / (1.0 - np.minimum(gc, 1.0 - 1e-12))
        tail_h = np.linalg.norm(np.einsum('cij,cj->ci', r4[:, :, :2], rl.g[:, :, 0]), axis=1)
        self.resp_w = resp_w * (1.0 + 1e-9)
        self.resp_x = resp_x * (1.0 + 1e-9)
        # sum over every m (the rest through the Lyapunov norm: ||F_c^m v||_4 <= gc^m ||v||_4)
        self.s_w = (np.sum(resp_w, axis=1) + tail * tail_h) * (1.0 + 1e-9)
        self.s_x = (np.sum(resp_x, axis=1) + tail * tail_h * nrm(r4i[:, :2, :])
                    / self.c_r4i) * (1.0 + 1e-9)
        self._f, self._tail, self._nrm, self._r4i = f, tail, nrm, r4i
        self._noise = None

    @property
    def noise_resp(self):
        """``(||C F_c^m N||, ||E1^T F_c^m N||)`` (C, MAX_STEPS) per cell, ``N = [0; I]`` (the
        centre's response to an error of the command in force), built on first use."""
        if self._noise is None:
            f, n = self._f, self._f.shape[0]
            v = np.zeros((n, 4, 2))
            v[:, 2:, :] = np.eye(2)
            nw = np.empty((n, MAX_STEPS))
            nx = np.empty((n, MAX_STEPS))
            for m in range(MAX_STEPS):
                nw[:, m] = np.linalg.norm(v[:, 2:, :], ord=2, axis=(-2, -1))
                nx[:, m] = np.linalg.norm(v[:, :2, :], ord=2, axis=(-2, -1))
                v = f @ v
            nw *= _INV_SLACK
            nx *= _INV_SLACK
            # the sums over every m (the rest through the Lyapunov norm, as for the V_G changes)
            rest = self._tail * self.n_r4w
            sums = np.stack([np.sum(nw, axis=1) + rest,
                             np.sum(nx, axis=1) + rest * self._nrm(self._r4i[:, :2, :])
                             / self.c_r4i]) * (1.0 + 1e-9)
            self._noise = (nw, nx, sums)
        return self._noise[:2]

    @property
    def noise_sum(self):
        """``(sum_m ||C F_c^m N||, sum_m ||E1^T F_c^m N||)`` (2, C) over every m."""
        self.noise_resp
        return self._noise[2]


def robust_delay_loop(params, k, ts, unc, cells):
    """:class:`RobustDelayLoop`, cached (the last few)."""
    key = (params, tuple(np.asarray(k, dtype=float).ravel().tolist()), float(ts), unc, cells)
    got = _CACHE.get(key)
    if got is None:
        if len(_CACHE) >= 4:
            _CACHE.clear()
        got = _CACHE[key] = RobustDelayLoop(params, np.asarray(k, dtype=float), ts, unc, cells)
    return got


def robust_delayed_walk(dl, params, ts, envelope, x_refs, x0s, *, eps, trace=None,
                        starts=None, noise=None, x0_box=None):
    """Decide rows for every plant of the box with one period of delay (module docstring).

    ``starts`` (J,) with ``x_refs`` (N, J, 2): a plan's schedule (``x_refs[:, j]`` in force for
    the commands computed at steps ``starts[j] <= k < starts[j+1]``, each acting one step
    later; ``starts[0] = 0``; module docstring, "Plans"); the steady sets and the tail are the
    last reference's, the tail judged only after the last switch. None: one reference per row.

    ``noise`` (a :class:`~inv_certificate.envelope.SensorNoise`) and ``x0_box`` (half widths,
    W and var), None or non-zero: discs added to every step's set, the tail's and the steady
    set (module docstring, "Noise and a box around x0"); None: the walk without them.

    ``trace`` (a dict, for tests and reports): filled with the columns' cells ``'cc'``, the
    centre transient's offset part ``'vw'`` (steps, cols, 2), its deviation bound ``'n'``
    (steps, cols) while every column is walked, ``'wi'`` (cols, 2), per cell the radius the
    V_G changes add at each step ``'d_step'`` (C, steps; ``Delta_k`` and the response) and
    ``'dd'`` the ``Delta_k`` (steps,).

    Returns ``(admitted, hi, lo, steps)`` arrays (N,): the decision, bounds of U (V) over the
    cells and steps walked (and the tail of the admitted), the largest block end walked.
    """
    rl = dl.rl
    sched = None
    if starts is not None and len(starts) > 1:
        sched = np.asarray(x_refs, dtype=float)
        starts = [int(v) for v in starts]
        x_refs = sched[:, 0]
    elif starts is not None:
        x_refs = np.asarray(x_refs, dtype=float)[:, 0]
    n = x_refs.shape[0]
    admitted = np.zeros(n, dtype=bool)
    hi_out = np.full(n, -np.inf)
    lo_out = np.full(n, np.inf)
    steps_out = np.zeros(n, dtype=np.int64)
    if dl.problem is not None or n == 0:
        return admitted, hi_out, lo_out, steps_out
    u_min, u_max = params.u_min, params.u_max
    d_min, d_max = params.d_min, params.d_max
    lo_b, hi_b = _delay._bands(params, envelope, ts, MAX_STEPS)
    dd = _delay._changes(lo_b, hi_b, envelope.rate * ts)              # Delta_k
    d_sup = float(_delay._changes(np.array([params.vg_min, params.vg_min]),
                                  np.array([params.vg_max, params.vg_max]),
                                  envelope.rate * ts)[0])
    row = _rw._rows(rl, x_refs, x0s)
    nc = rl.cells.shape[0]
    # a schedule: the rows of every reference (the first is ``row``), the steady set the last's
    rows_j = [row] if sched is None else [row] + [_rw._rows(rl, sched[:, j], x0s)
                                                  for j in range(1, len(starts))]
    last_row = rows_j[-1]
    last = 0 if sched is None else starts[-1]
    jumps = {} if sched is None else {st: j for j, st in enumerate(starts) if j > 0}
    # the steady zonotope per (cell, row) and the spread of x_inf(p), om_inf(p) around y, wi
    rho = rl.rho.T[:, :, None]                                        # (np, C, 1)
    gens = [(rho[i] * last_row.ks[i, ..., 0], rho[i] * last_row.ks[i, ..., 1])
            for i in range(rho.shape[0])]
    n_ri = np.linalg.norm(np.linalg.inv(rl.r), ord=2, axis=(-2, -1))[:, None] * _SLACK
    s_disc = rl.kri[:, None] * last_row.n_inf + last_row.slack
    discs = [rl.kri[:, None] * r_.n_inf + r_.slack for r_ in rows_j]
    # the V_G changes' response per cell: the centre's exactly in norm (rw_k, rx_k), the
    # deviation of every plant of the cell from it by a recursion (nd_k), all row-independent
    nk_c = dl.f.shape[0]
    rw = np.zeros((nk_c, MAX_STEPS))
    rx = np.zeros((nk_c, MAX_STEPS))
    for c in range(nk_c):
        rw[c, 1:] = np.convolve(dl.resp_w[c], dd)[:MAX_STEPS - 1]
        rx[c, 1:] = np.convolve(dl.resp_x[c], dd)[:MAX_STEPS - 1]
    rw *= 1.0 + 1e-9
    rx *= 1.0 + 1e-9
    nd = np.zeros((nk_c, MAX_STEPS + 1))
    for k in range(MAX_STEPS):
        nd[:, k + 1] = (dl.q4 * nd[:, k] + dl.n_r4x * (dl.rho_phi * rx[:, k] + dl.rho_gb * rw[:, k]
                                                       + dl.rho_gb * dd[k])) * (_SLACK + 1e-9)
    nd_sup = (dl.n_r4x * (dl.rho_phi * d_sup * dl.s_x + dl.rho_gb * d_sup * (dl.s_w + 1.0))
              / (1.0 - dl.q4)) * _SLACK
    # per step: the change itself, the centre's response, the deviation's
    d_step = (dd[None, :] + rw + dl.c_r4i[:, None] * nd[:, :MAX_STEPS]) * _SLACK    # (C, M)
    d_tail = d_sup * (1.0 + dl.s_w)                                   # (C,): every later step
    steady_extra = ((d_tail + dl.c_r4i * nd_sup) * _SLACK)[:, None]
    # sensor noise and a box around x0: their share of every plant's deviation, per cell
    zx_step, zx_tail, zx_sup = _noise_and_box(dl, params, ts, envelope, noise, x0_box)
    if zx_step is not None:
        d_step = (d_step + zx_step) * _SLACK
        steady_extra = ((steady_extra[:, 0] + zx_sup) * _SLACK)[:, None]
    s_hi, s_lo = _rw._zono_extremes(last_row.wi[..., 0], last_row.wi[..., 1], gens,
                                    s_disc + steady_extra, d_min, d_max)
    hi_out[:] = s_hi.max(axis=0)
    lo_out[:] = s_lo.min(axis=0)
    live = ((u_max - s_hi >= eps) & (s_lo - u_min >= eps)).all(axis=0)
    # columns: (cell, row) pairs of the rows still live
    cc, rr = np.nonzero(np.broadcast_to(live, (nc, n)))
    w_x0 = feedforward_offset(params, x0s)
    y = row.y[cc, rr]
    wi = row.wi[cc, rr]
    v = np.column_stack([x0s[rr] - y, w_x0[rr] - wi])                 # v_0, (cols, 4)
    mag0 = (np.hypot(*x0s[rr].T) + np.hypot(*y.T) + np.hypot(*w_x0[rr].T) + np.hypot(*wi.T))
    # first order: S^i_0 = [-s^i, K s^i] (x_inf(p) = y + sum dtheta_i s^i + E_inf), so every
    # plant's transient is v_k + sum dtheta_i S^i_k + E_k with ||E_0||_4 from E_inf alone
    npar = rho.shape[0]
    sv = np.concatenate([-row.s[:, cc, rr], row.ks[:, cc, rr]], axis=-1)      # (np, cols, 4)
    ks_c = row.ks[:, cc, rr].copy()                                           # (np, cols, 2)
    rho_c = rl.rho[cc].T                                                      # (np, cols)
    mag_s = np.sum(rho_c * (_rw._hyp(row.s[:, cc, rr]) + _rw._hyp(ks_c)), axis=0)
    ne = (dl.n_r4x[cc] * n_ri[cc, 0] * row.n_inf[cc, rr]
          + dl.n_r4w[cc] * rl.kri[cc] * row.n_inf[cc, rr]
          + dl.n_r4[cc] * 2.0 * U_ROUND * (mag0 + mag_s)) * _SLACK
    g = [(g1[cc, rr], g2[cc, rr]) for g1, g2 in gens]               # the last reference's
    disc0 = discs[0][cc, rr].copy()
    wi = wi.copy()
    f = [[dl.f[cc, i, j] for j in range(4)] for i in range(4)]
    q4, c4 = dl.q4[cc], dl.c_r4i[cc]
    ok = np.ones(cc.size, dtype=bool)            # the column has not failed
    closed = np.zeros(cc.size, dtype=bool)
    col_hi = np.full(cc.size, -np.inf)
    col_lo = np.full(cc.size, np.inf)
    act = np.arange(cc.size)
    if trace is not None:
        trace.update(cc=cc, wi=wi, d_step=d_step, dd=dd)
    k0 = 0
    while act.size and k0 < MAX_STEPS:
        blk = min(16 if k0 < 80 else 64 if k0 < 512 else 256, MAX_STEPS - k0)
        c_ = cc[act]
        va = v[act]
        nk = ne[act]
        sa = sv[:, act]
        rc = rho_c[:, act]
        gk = [(np.empty((blk, act.size)), np.empty((blk, act.size))) for _ in range(npar)]
        phii = [[[dl.phii[c_, i, a, b] for b in range(2)] for a in range(2)] for i in range(npar)]
        gii = [[[dl.gi[c_, i, a, b] for b in range(2)] for a in range(2)] for i in range(npar)]
        o1 = np.empty((blk, act.size))
        o2 = np.empty((blk, act.size))
        rad = np.empty((blk, act.size))
        fa = [[m[act] for m in fr] for fr in f]
        n_seq = np.empty((blk, act.size))
        for s in range(blk):
            k = k0 + s
            j = jumps.get(k)
            if j is not None:
                # a switch: X and the command in force are continuous; the deviation is
                # re-expressed around the plants' new equilibria (module docstring, "Plans")
                ro, rn = rows_j[j - 1], rows_j[j]
                cr = rr[act]
                y_o, y_n, wi_n = ro.y[c_, cr], rn.y[c_, cr], rn.wi[c_, cr]
                wi_o = wi[act]
                va = va + np.column_stack([y_o - y_n, wi_o - wi_n])
                mag = (_rw._hyp(y_o) + _rw._hyp(y_n) + _rw._hyp(wi_o) + _rw._hyp(wi_n))
                for i in range(npar):
                    s_o, s_n = ro.s[i, c_, cr], rn.s[i, c_, cr]
                    k_o, k_n = ro.ks[i, c_, cr], rn.ks[i, c_, cr]
                    sa[i] = sa[i] + np.column_stack([s_o - s_n, k_n - k_o])
                    ks_c[i, act] = k_n
                    mag = mag + rc[i] * (_rw._hyp(s_o) + _rw._hyp(s_n) + _rw._hyp(k_o)
                                         + _rw._hyp(k_n))
                ni = ro.n_inf[c_, cr] + rn.n_inf[c_, cr]
                nk = nk + (dl.n_r4x[c_] * n_ri[c_, 0] * ni + dl.n_r4w[c_] * rl.kri[c_] * ni
                           + dl.n_r4[c_] * _U8 * mag) * _SLACK
                wi[act] = wi_n
                disc0[act] = discs[j][c_, cr]
            n_seq[s] = nk
            o1[s] = wi[act, 0] + va[:, 2]
            o2[s] = wi[act, 1] + va[:, 3]
            gmag = 0.0
            for i in range(npar):
                gk[i][0][s] = rc[i] * (sa[i, :, 2] - ks_c[i, act, 0])
                gk[i][1][s] = rc[i] * (sa[i, :, 3] - ks_c[i, act, 1])
                gmag = gmag + rc[i] * (np.abs(sa[i, :, 2]) + np.abs(sa[i, :, 3])
                                       + np.abs(ks_c[i, act, 0]) + np.abs(ks_c[i, act, 1]))
            rad[s] = ((disc0[act] + c4[c_] * nk + d_step[c_, k]) * _SLACK
                      + _U8 * (np.abs(wi[act, 0]) + np.abs(wi[act, 1]) + np.abs(va[:, 2])
                               + np.abs(va[:, 3]) + gmag))
            nx = np.hypot(va[:, 0], va[:, 1])
            nw = np.hypot(va[:, 2], va[:, 3])
            nv = np.sqrt(nx * nx + nw * nw)
            lx = lw = fl_s = 0.0
            for i in range(npar):
                sx = np.hypot(sa[i, :, 0], sa[i, :, 1])
                sw_ = np.hypot(sa[i, :, 2], sa[i, :, 3])
                lx = lx + rc[i] * sx
                lw = lw + rc[i] * sw_
                fl_s = fl_s + rc[i] * (dl.f_abs[c_] * np.sqrt(sx * sx + sw_ * sw_)
                                       + dl.fi_abs[c_, i] * nv)
            nk = (q4[c_] * nk + dl.n_r4x[c_] * (dl.rho_phi[c_] * lx + dl.rho_gb[c_] * lw
                                                 + dl.nu_phi[c_] * nx + dl.nu_gb[c_] * nw)
                  + _U8 * dl.n_r4[c_] * (dl.f_abs[c_] * nv + fl_s)) * (_SLACK + 1e-9)
            # S^i <- F_c S^i + E1 (Phi_i v^x + G_i v^w), then v <- F_c v (elementwise)
            new_s = np.empty_like(sa)
            for i in range(npar):
                si = sa[i]
                for a in range(4):
                    new_s[i, :, a] = (fa[a][0] * si[:, 0] + fa[a][1] * si[:, 1]
                                      + fa[a][2] * si[:, 2] + fa[a][3] * si[:, 3])
                for a in range(2):
                    new_s[i, :, a] += (phii[i][a][0] * va[:, 0] + phii[i][a][1] * va[:, 1]
                                       + gii[i][a][0] * va[:, 2] + gii[i][a][1] * va[:, 3])
            sa = new_s
            va = np.column_stack([fa[i][0] * va[:, 0] + fa[i][1] * va[:, 1] + fa[i][2] * va[:, 2]
                                  + fa[i][3] * va[:, 3] for i in range(4)])
        if trace is not None and act.size == cc.size:
            trace.setdefault('vw', []).append(np.stack([o1 - wi[act, 0], o2 - wi[act, 1]], -1))
            trace.setdefault('n', []).append(n_seq)
        band = slice(k0 + 1, k0 + blk + 1)
        ga = [(g1[act], g2[act]) for g1, g2 in g]
        hi, lo = _rw._zono_extremes(o1, o2, gk, rad, (lo_b[band] ** 2)[:, None],
                                    (hi_b[band] ** 2)[:, None])
        vh, vl = hi.max(axis=0), lo.min(axis=0)
        col_hi[act] = np.maximum(col_hi[act], vh)
        col_lo[act] = np.minimum(col_lo[act], vl)
        fail = ~((u_max - vh >= eps) & (vl - u_min >= eps))
        k0 += blk
        steps_out[rr[act]] = np.maximum(steps_out[rr[act]], k0)
        v[act] = va
        ne[act] = nk
        sv[:, act] = sa
        ok[act[fail]] = False
        # the tail after k0 steps
        r4 = dl.r4[c_]
        rv = np.einsum('cij,cj->ci', r4, va)
        a_ = np.sqrt(np.sum(rv * rv, axis=1)) * _SLACK + nk
        for i in range(npar):
            rs = np.einsum('cij,cj->ci', r4, sa[i])
            a_ = a_ + rc[i] * np.sqrt(np.sum(rs * rs, axis=1)) * _SLACK
        t_rad = (disc0[act] + c4[c_] * (a_ + np.maximum(nd[c_, k0], nd_sup[c_]))
                 + d_tail[c_]) * _SLACK
        if zx_tail is not None:
            t_rad = (t_rad + zx_tail[c_, k0]) * _SLACK
        t_hi, t_lo = _rw._zono_extremes(wi[act, 0], wi[act, 1], ga, t_rad, d_min, d_max)
        shut = ~fail & (u_max - t_hi >= eps) & (t_lo - u_min >= eps) & (k0 > last)
        closed[act[shut]] = True
        col_hi[act[shut]] = np.maximum(col_hi[act[shut]], t_hi[shut])
        col_lo[act[shut]] = np.minimum(col_lo[act[shut]], t_lo[shut])
        # a row with a failed column is decided: drop all its columns
        bad_rows = np.zeros(n, dtype=bool)
        bad_rows[rr[~ok]] = True
        act = act[~(shut | fail) & ~bad_rows[rr[act]]]
    good = np.zeros(n, dtype=bool)
    good[live] = True
    col_ok = ok & closed
    np.logical_and.at(good, rr, col_ok)
    np.maximum.at(hi_out, rr, col_hi)
    np.minimum.at(lo_out, rr, col_lo)
    return good, hi_out, lo_out, steps_out


def _noise_and_box(dl, params, ts, envelope, noise, x0_box):
    """``(per_step (C, M), tail (C, M + 1), sup (C,))`` (V^2): what sensor noise and a box
    around x0 add to the offset of every plant of each cell (module docstring, "Noise and a
    box around x0"), or ``(None, None, None)`` for neither. ``per_step[:, k]`` at step k,
    ``tail[:, k]`` at every step ``>= k``, ``sup`` at every step (the steady set)."""
    if noise is None and x0_box is None:
        return None, None, None
    q4, c4 = dl.q4, dl.c_r4i
    nc = q4.size
    per = np.zeros((nc, MAX_STEPS + 1))
    sup = np.zeros(nc)
    tail = np.zeros((nc, MAX_STEPS + 1))
    if noise is not None:
        z = noise_bounds(params, ts, dl.rl.k, envelope, noise)      # ||z_k||, last: every later
        zk = np.append(z[:MAX_STEPS], np.full(max(0, MAX_STEPS - z.size), z[-1]))
        z_sup = float(np.max(z))
        # z_{-1} (the command in force before step 0 was measured too: its band, width
        # |j - 1| rate ts, is within step 1's), z_0, z_1, ...
        z_ext = np.concatenate([[max(zk[0], zk[1])], zk])
        # the centre's response: xi^zc_k = sum_m F_c^m N z_{k-1-m}, its parts' norms bounded
        # term by term (spectral norms of C F_c^m N and E1^T F_c^m N)
        nw, nx = dl.noise_resp
        rzw = np.stack([np.convolve(nw[c], z_ext)[:MAX_STEPS + 1] for c in range(nc)])
        rzx = np.stack([np.convolve(nx[c], z_ext)[:MAX_STEPS + 1] for c in range(nc)])
        rzw *= 1.0 + 1e-9
        rzx *= 1.0 + 1e-9
        # every plant's deviation from it: pi_{k+1} = F_p pi_k + (F_p - F_c) xi^zc_k, pi_0 = 0
        pz = np.zeros((nc, MAX_STEPS + 1))
        for i in range(MAX_STEPS):
            pz[:, i + 1] = (q4 * pz[:, i] + dl.n_r4x * (dl.rho_phi * rzx[:, i]
                                                        + dl.rho_gb * rzw[:, i])) * (_SLACK + 1e-9)
        sw_sup, sx_sup = z_sup * dl.noise_sum
        p_sup = dl.n_r4x * (dl.rho_phi * sx_sup + dl.rho_gb * sw_sup) / (1.0 - q4) * _SLACK
        per = per + rzw + c4[:, None] * pz
        sup = sup + sw_sup + c4 * p_sup
        tail = tail + sw_sup[:, None] + c4[:, None] * np.maximum(pz, p_sup[:, None])
    if x0_box is not None:
        w_mat = feedforward_offset(params, np.eye(2)).T                    # w_inf(x) = W x
        t2 = dl.r4[:, :, 2:] @ w_mat                                        # R4 [0; W]
        b0 = (_delay._corner_max(dl.r4[:, :, :2], *x0_box)
              + _delay._corner_max(t2, *x0_box)) * _SLACK                  # (C,)
        with np.errstate(under='ignore'):
            qk = np.power(q4[:, None], np.arange(MAX_STEPS + 1)) * (1.0 + 1e-12)
        lyap = c4[:, None] * qk * b0[:, None]        # every plant, through the W4 norm
        # tighter: the centre's response F_c^k (T1 a + T2 b) by corner maxima, plus every
        # plant's deviation from it, pi_{k+1} = F_p pi_k + (F_p - F_c) xi^bc_k, pi_0 = 0
        t = np.zeros((nc, 4, 4))
        t[:, :2, :2] = np.eye(2)
        t[:, 2:, 2:] = w_mat
        cw = np.empty((nc, MAX_STEPS + 1))
        cx = np.empty((nc, MAX_STEPS + 1))
        for m in range(MAX_STEPS + 1):
            cw[:, m] = (_delay._corner_max(t[:, 2:, :2], *x0_box)
                        + _delay._corner_max(t[:, 2:, 2:], *x0_box))
            cx[:, m] = (_delay._corner_max(t[:, :2, :2], *x0_box)
                        + _delay._corner_max(t[:, :2, 2:], *x0_box))
            t = dl.f @ t
        cw *= _INV_SLACK
        cx *= _INV_SLACK
        # beyond the stored steps: ||C F_c^m v|| <= ||C R4^-1|| gc^m ||R4 v|| (gc < 1)
        gc = np.minimum(np.linalg.norm(dl.r4 @ dl.f @ np.linalg.inv(dl.r4), ord=2,
                                       axis=(-2, -1)) * _INV_SLACK, 1.0 - 1e-12)
        far_w = c4 * gc ** (MAX_STEPS + 1) / (1.0 - gc) * b0
        far_x = far_w / c4 * dl._nrm(dl._r4i[:, :2, :])
        sup_w = np.maximum(np.maximum.accumulate(cw[:, ::-1], axis=1)[:, ::-1], far_w[:, None])
        sup_x = np.maximum(np.maximum.accumulate(cx[:, ::-1], axis=1)[:, ::-1], far_x[:, None])
        pb = np.zeros((nc, MAX_STEPS + 1))
        for i in range(MAX_STEPS):
            pb[:, i + 1] = (q4 * pb[:, i] + dl.n_r4x * (dl.rho_phi * cx[:, i]
                                                        + dl.rho_gb * cw[:, i])) * (_SLACK + 1e-9)
        fix = (dl.n_r4x[:, None] * (dl.rho_phi[:, None] * sup_x + dl.rho_gb[:, None] * sup_w)
               / (1.0 - q4[:, None])) * _SLACK
        step_b = cw + c4[:, None] * pb
        tail_b = sup_w + c4[:, None] * np.maximum(pb, fix)
        per = per + np.minimum(step_b, lyap)         # both bound every plant's share
        tail = tail + np.minimum(tail_b, lyap)
    return per[:, :MAX_STEPS] * _SLACK, tail * _SLACK, sup * _SLACK


def _decide(params, k, ts, unc, envelope, x_refs, x0s, eps, starts=None, noise=None,
            x0_box=None):
    """``(admitted, hi, lo, steps, nominal)``: the splits in turn on the rows left, after the
    nominal delayed walk's filter (``nominal`` its :class:`~inv_certificate.delay.DelayWalk`,
    or None when the box does not hold the nominal plant). ``starts``: a plan's schedule
    (``x_refs`` (N, J, 2)), as :func:`robust_delayed_walk` takes it."""
    n = x_refs.shape[0]
    admitted = np.zeros(n, dtype=bool)
    hi = np.full(n, -np.inf)
    lo = np.full(n, np.inf)
    steps = np.zeros(n, dtype=np.int64)
    nominal = None
    todo = np.ones(n, dtype=bool)
    if unc.contains(params.r, params.l, params.omega, params):
        nominal = _delay.delayed_walk(params, k, ts, envelope, x_refs, x0s, eps=eps,
                                      starts=starts, noise=noise, x0_box=x0_box)
        todo = nominal.admitted.copy()
        # a row rejected there: its bounds are the nominal plant's (a plant of the box)
        hi[~todo], lo[~todo] = nominal.hi[~todo], nominal.lo[~todo]
        steps[~todo] = nominal.steps[~todo]
    problem = None
    for cells in SPLITS:
        rows = np.flatnonzero(todo & ~admitted)
        if rows.size == 0:
            break
        try:
            dl = robust_delay_loop(params, k, ts, unc, cells)
        except ValueError as exc:
            problem = str(exc)
            break
        if dl.problem is not None:
            problem = dl.problem
            continue
        adm, h, l_, st = robust_delayed_walk(dl, params, ts, envelope, x_refs[rows], x0s[rows],
                                             eps=eps, starts=starts, noise=noise,
                                             x0_box=x0_box)
        admitted[rows] = adm
        hi[rows], lo[rows], steps[rows] = h, l_, st
        problem = None
    return admitted, hi, lo, steps, nominal, problem


def robust_delayed_mask(params, k, ts, unc, envelope, x_refs, x0s, eps, noise=None,
                        x0_box=None):
    """Admitted for every plant of ``unc`` with one period of delay (bool (N,)); ``noise``,
    ``x0_box``: None or non-zero."""
    return _decide(params, k, ts, unc, envelope, x_refs, x0s, eps, noise=noise,
                   x0_box=x0_box)[0]


def robust_delayed_certificate(params, x_ref, x0, k, ts, unc, envelope, eps, common, t_start,
                               noise=None, x0_box=None):
    """One setpoint's certificate for every plant of ``unc`` with one period of delay;
    ``noise``, ``x0_box``: None or non-zero."""
    adm, hi, lo, steps, nominal, problem = _decide(params, k, ts, unc, envelope, x_ref[None, :],
                                                   x0[None, :], eps, noise=noise,
                                                   x0_box=x0_box)
    admitted = bool(adm[0])
    hi, lo = float(hi[0]), float(lo[0])
    m_lo, m_hi = lo - params.u_min, params.u_max - hi
    binding = Binding(None, None, math.nan, 'lower' if m_lo < m_hi else 'upper')
    words = (f'for every plant with {unc.describe(params)}, with one period of computation '
             f'delay and every V_G sequence within the envelope ({envelope.describe(params, ts)})')
    words += _delayed_model_words(noise, x0_box, ', ')
    exact = '' if noise is None and x0_box is None else ' (exact measurements, from x0 itself)'
    witness = None
    nominal_witness = None if admitted or nominal is None else _delay.delayed_witness(
        nominal, params, ts, plant=(params.r, params.l, params.omega))
    if admitted:
        reason = (f'admitted {words}: the inverter voltage stays within [{lo:.4f}, {hi:.4f}] V '
                  f'over the whole trajectory (limits [{params.u_min:.2f}, {params.u_max:.2f}] V)')
    elif nominal_witness is not None:
        witness = nominal_witness
        step = witness.step
        reason = (f'rejected: on the nominal plant of the box (R = {params.r:.4g} ohm, L = '
                  f'{params.l * 1e3:.4g} mH), with one period of computation delay and V_G held '
                  f'at {witness.vg:.2f} V from before the first command{exact}, the inverter '
                  f'voltage '
                  f'would {_limit_words(witness.limit, witness.u, params)} over step {step} '
                  f'({step * ts * 1e3:.1f} ms)')
    elif nominal is not None and not bool(nominal.admitted[0]):
        reason = (f'rejected (not proved): on the nominal plant of the box (R = {params.r:.4g} '
                  f'ohm, L = {params.l * 1e3:.4g} mH) alone, with one period of computation '
                  f'delay, the inverter voltage is only known to stay within [{lo:.4f}, '
                  f'{hi:.4f}] V (limits [{params.u_min:.2f}, {params.u_max:.2f}] V, margin >= '
                  f'{eps:g} V needed), so nothing is proved {words}; no witness is claimed')
    elif problem is not None:
        reason = f'rejected (not proved): {problem}; nothing is claimed {words}'
    else:
        reason = (f'rejected (not proved): {words} the inverter voltage is only known to stay '
                  f'within [{lo:.4f}, {hi:.4f}] V (limits [{params.u_min:.2f}, '
                  f'{params.u_max:.2f}] V, margin >= {eps:g} V needed); no witness is claimed')
    common = dict(common, steady_u_min=lo, steady_u_max=hi, envelope=envelope.as_tuple(),
                  uncertainty=unc.as_tuple(), delay=1)
    return _make_certificate(admitted=admitted, u_min_worst=lo, u_max_worst=hi,
                             margin_lower=m_lo, margin_upper=m_hi, binding=binding,
                             witness=witness, reason=reason, horizon_steps=int(steps[0]),
                             tail_bound=0.0, horizon_capped=False, grid_step=ts,
                             compute_time_s=time.perf_counter() - t_start, **common)


def robust_delayed_plan_walk(params, k, ts, unc, envelope, refs, starts, x0, eps, noise=None,
                             x0_box=None):
    """A plan's walk for every plant of ``unc`` with one period of delay: ``(admitted, hi, lo,
    steps, nominal, problem)`` of the one row (``refs`` (J, 2), ``starts`` (J,), from ``x0``;
    as :func:`_decide`, whose nominal filter is the nominal delayed plan's walk); ``noise``,
    ``x0_box``: None or non-zero."""
    refs = np.asarray(refs, dtype=float)
    return _decide(params, k, ts, unc, envelope, refs[None], np.asarray(x0, float)[None], eps,
                   starts=[int(v) for v in starts], noise=noise, x0_box=x0_box)
