"""MPC achievability baseline, as the paper's Section IV compares against.

The paper: "Since the future V_G is unavailable, we consider u_min*vg_max and
u_max*vg_min as the lower and upper constraint bounds in the prediction stage
of MPC". In the u = [u_P, u_Q] coordinates (V^2) that is a fixed ring

    r_in = u_min * vg_max  <=  ||u||  <=  r_out = u_max * vg_min,

which implies ``u_min V_G <= ||u|| <= u_max V_G`` for every V_G in range, so an
input sequence inside the ring is safe whatever the grid voltage does.

Achievability test (what this module decides)
---------------------------------------------
A setpoint ``x_ref`` is MPC-achievable from ``x0`` at a grid voltage ``vg``
(held constant over the prediction, the measured value, as an MPC with a
measured disturbance predicts) iff

1. its steady input ``u_ss = -B^-1 (A x_ref + E d)`` lies in the ring (closed
   form, exact); and
2. the finite-horizon problem with terminal equality ``x_N = x_ref`` has a
   feasible input sequence inside the ring, for the exact ZOH model of
   period ``ts``.

With 1 and 2 the receding-horizon MPC is recursively feasible (append
``u_ss`` to the shifted solution) and converges for constant V_G; every
applied input lies in the ring, so the voltage limits hold for every V_G.

The non-convex inner bound
--------------------------
``||u|| >= r_in`` is the complement of a disc. Each step ``k`` replaces it by
the half-plane ``a_k . u_k >= r_in`` with a unit vector ``a_k``; since
``a_k . u <= ||u||`` the half-plane-and-disc cap is a convex *inner*
approximation of the ring, so every feasible answer is truly feasible
(sound); an infeasible answer may be conservative. Two direction schedules
are tried, each a second-order cone program (Clarabel):

* ``a_k = u_ss / ||u_ss||`` for every step (the cap around the target input);
* the angle of ``a_k`` rotates linearly from that of the start's steady input
  ``u_ss(x0)`` to that of ``u_ss(x_ref)`` over the first half of the horizon,
  then stays.

The ring's cap has half-width ``sqrt(r_out^2 - r_in^2)`` (about 2.4e3 V^2 for
Table I), which with ``Gamma B ~ 0.375 W/V^2`` per 1 ms step gives the MPC far
more authority than any static gain, so the horizon is short (default 20).

Robustness over V_G
-------------------
Condition 1 for *every* constant V_G in ``[vg_min, vg_max]`` has a closed form
(:func:`steady_ring_mask` with ``vg=None``). For Table I it is empty on the
paper's domain: the ring (width 242 V^2) is far narrower than the range of
``||u_ss||`` as d varies (1936 V^2). The paper's MPC region therefore must
have been computed at a nominal V_G; :func:`mpc_region` takes ``vg``.
"""

from __future__ import annotations

import sys
import time
import warnings
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from inv_core import PlantParams, discretise, feedforward_offset

__all__ = [
    'ring_bounds',
    'steady_input',
    'steady_ring_mask',
    'MpcResult',
    'MpcAchievability',
    'MpcRegion',
    'mpc_region',
    'simulate_mpc',
]

_U_SCALE = 1.0e4   # V^2 per unit of the scaled input
_X_SCALE = 1.0e3   # W (var) per unit of the scaled state


def ring_bounds(params: PlantParams) -> tuple[float, float]:
    """The paper's prediction-stage bounds on ``||u||`` (V^2).

    Returns
    -------
    r_in, r_out : float
        ``u_min * vg_max`` and ``u_max * vg_min``. If ``r_in >= r_out`` the ring
        is empty and no setpoint is MPC-achievable.
    """
    return params.u_min * params.vg_max, params.u_max * params.vg_min


def steady_input(params: PlantParams, x_ref, vg):
    """Steady input ``u_ss = -B^-1 A x_ref + [V_G^2, 0]`` (V^2), shape (..., 2)."""
    u = np.array(feedforward_offset(params, x_ref), dtype=float, copy=True)
    u[..., 0] = u[..., 0] + np.asarray(vg, dtype=float) ** 2
    return u


def steady_ring_mask(params: PlantParams, x_refs, vg: float | None = None) -> np.ndarray:
    """Whether the steady input of each setpoint lies in the ring.

    Parameters
    ----------
    x_refs : array_like, shape (N, 2)
        Setpoints [P, Q] (W, var).
    vg : float or None
        Constant grid voltage (V). ``None``: for every constant V_G in
        ``[vg_min, vg_max]`` (closed form: ``||w + [d, 0]||`` is convex in d, its
        maximum is at an end, its minimum at ``d = clamp(-w_1)``).

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    x_refs = np.atleast_2d(np.asarray(x_refs, dtype=float))
    r_in, r_out = ring_bounds(params)
    w = feedforward_offset(params, x_refs)

    def norm_at(d):
        return np.hypot(w[:, 0] + d, w[:, 1])

    if vg is not None:
        n = norm_at(float(vg) ** 2)
        return (n >= r_in) & (n <= r_out)
    d_lo, d_hi = params.d_min, params.d_max
    n_min = norm_at(np.clip(-w[:, 0], d_lo, d_hi))
    n_max = np.maximum(norm_at(d_lo), norm_at(d_hi))
    return (n_min >= r_in) & (n_max <= r_out)


@dataclass
class MpcResult:
    """Outcome of one MPC achievability test.

    ``u`` (N, 2) V^2 and ``x`` (N + 1, 2) W/var are the feasible plan when
    achievable, else None. ``solve_time_s`` is the wall time of the whole test
    (both schedules if needed), ``status`` the cvxpy status of the last solve.
    """

    achievable: bool
    reason: str
    status: str
    schedule: str | None
    solve_time_s: float
    u: np.ndarray | None = None
    x: np.ndarray | None = None


class MpcAchievability:
    """The parametrised terminal-equality MPC problem, compiled once.

    Parameters
    ----------
    params : PlantParams
    ts : float
        Sample period (s), exact ZOH.
    horizon : int
        Prediction steps N.
    solver : str
        cvxpy solver name (an SOCP solver; default Clarabel).
    """

    def __init__(self, params: PlantParams, *, ts: float = 1e-3, horizon: int = 20,
                 solver: str = 'CLARABEL') -> None:
        if int(horizon) < 2:
            raise ValueError(f'MPC horizon must be >= 2 steps, got {horizon!r}')
        self.params = params
        self.ts = float(ts)
        self.horizon = n = int(horizon)
        self.solver = solver
        self.disc = disc = discretise(params, ts)
        self.r_in, self.r_out = ring_bounds(params)
        # Scaled model: X = x / XS, U = u / US.
        phi = disc.phi
        gb = disc.gamma_b * (_U_SCALE / _X_SCALE)
        self._x0 = cp.Parameter(2, name='x0')
        self._xref = cp.Parameter(2, name='x_ref')
        self._ge = cp.Parameter(2, name='gamma_e_d')
        self._uss = cp.Parameter(2, name='u_ss')
        self._dirs = cp.Parameter((n, 2), name='directions')
        X = cp.Variable((n + 1, 2), name='x')
        U = cp.Variable((n, 2), name='u')
        ones = np.ones((n, 1))
        cons = [
            X[0] == self._x0,
            X[1:] == X[:-1] @ phi.T + U @ gb.T + ones @ cp.reshape(self._ge, (1, 2), order='C'),
            X[n] == self._xref,
            cp.norm(U, 2, axis=1) <= self.r_out / _U_SCALE,
            cp.sum(cp.multiply(self._dirs, U), axis=1) >= self.r_in / _U_SCALE,
        ]
        cost = (cp.sum_squares(X[1:] - ones @ cp.reshape(self._xref, (1, 2), order='C'))
                + 1e-2 * cp.sum_squares(U - ones @ cp.reshape(self._uss, (1, 2), order='C')))
        self._X, self._U = X, U
        self.problem = cp.Problem(cp.Minimize(cost), cons)
        if not self.problem.is_dcp(dpp=True):
            raise RuntimeError('MPC problem is not DPP; it would recompile per solve')

    def _schedules(self, x_ref, x0, vg):
        u_end = steady_input(self.params, x_ref, vg)
        u_start = steady_input(self.params, x0, vg)
        a_end = np.arctan2(u_end[1], u_end[0])
        a_start = np.arctan2(u_start[1], u_start[0])
        da = (a_end - a_start + np.pi) % (2 * np.pi) - np.pi
        n = self.horizon
        fixed = np.tile([np.cos(a_end), np.sin(a_end)], (n, 1))
        frac = np.minimum(np.arange(n) / max(n // 2, 1), 1.0)
        ang = a_start + frac * da
        rotating = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        return u_end, [('fixed', fixed), ('rotating', rotating)]

    def test(self, x_ref, x0, vg: float, *, steady_first: bool = True) -> MpcResult:
        """Decide MPC-achievability of ``x_ref`` from ``x0`` at constant ``vg`` (V).

        ``steady_first=False`` solves the SOCP even when the steady input is
        outside the ring (same decision, the full cost of an MPC test).
        """
        t0 = time.perf_counter()
        x_ref = np.asarray(x_ref, dtype=float).reshape(2)
        x0 = np.asarray(x0, dtype=float).reshape(2)
        vg = float(vg)
        if not self.params.vg_min <= vg <= self.params.vg_max:
            raise ValueError(f'vg={vg} V outside [{self.params.vg_min}, {self.params.vg_max}] V')
        if self.r_in >= self.r_out:
            return MpcResult(False, 'the prediction ring is empty (u_min*vg_max >= u_max*vg_min)',
                             'not_solved', None, time.perf_counter() - t0)
        u_ss, schedules = self._schedules(x_ref, x0, vg)
        n_ss = float(np.hypot(*u_ss))
        steady_ok = self.r_in <= n_ss <= self.r_out
        if steady_first and not steady_ok:
            side = 'below' if n_ss < self.r_in else 'above'
            return MpcResult(False, f'steady input |u_ss| = {n_ss:.1f} V^2 is {side} the ring '
                             f'[{self.r_in:.1f}, {self.r_out:.1f}] V^2', 'not_solved', None,
                             time.perf_counter() - t0)
        self._x0.value = x0 / _X_SCALE
        self._xref.value = x_ref / _X_SCALE
        self._ge.value = self.disc.gamma_e * vg ** 2 / _X_SCALE
        self._uss.value = u_ss / _U_SCALE
        status = 'not_solved'
        for name, dirs in schedules:
            self._dirs.value = dirs
            try:
                with warnings.catch_warnings():
                    # An inaccurate answer is reported through its status, not a warning.
                    warnings.simplefilter('ignore', UserWarning)
                    self.problem.solve(solver=self.solver, warm_start=True)
                status = self.problem.status
            except cp.error.SolverError as exc:
                status = f'solver_error: {exc}'
                continue
            if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
                u = self._U.value * _U_SCALE
                x = self._X.value * _X_SCALE
                # Soundness check on the returned plan (tolerance 1e-6 relative).
                nu = np.hypot(u[:, 0], u[:, 1])
                tol = 1e-6 * self.r_out
                if (steady_ok and np.all(nu >= self.r_in - tol)
                        and np.all(nu <= self.r_out + tol)):
                    return MpcResult(True, f'feasible plan in the ring ({name} half-planes)',
                                     status, name, time.perf_counter() - t0, u, x)
        return MpcResult(False, 'no input sequence in the convexified ring reaches x_ref within '
                         f'{self.horizon} steps (last status {status})', status, None,
                         time.perf_counter() - t0)


@dataclass
class MpcRegion:
    """MPC achievable region on a set of setpoints and its cost."""

    mask: np.ndarray
    vg: float
    horizon: int
    ts: float
    compute_time_s: float
    n_solved: int
    statuses: dict = field(default_factory=dict)


def mpc_region(params: PlantParams, x_refs, x0, *, vg: float | None = None, ts: float = 1e-3,
               horizon: int = 20, solver: str = 'CLARABEL', prefilter: bool = True,
               progress: bool = False) -> MpcRegion:
    """MPC achievable mask over setpoints, one SOCP per setpoint (that is the cost).

    Parameters
    ----------
    x_refs : array_like, shape (N, 2)
    x0 : array_like, shape (2,)
    vg : float, optional
        Constant grid voltage (V); default the midpoint of the range.
    prefilter : bool
        Skip the SOCP for setpoints whose steady input is outside the ring
        (closed form; the SOCP would return the same rejection). ``False``
        runs :meth:`MpcAchievability.test` on every setpoint, which is what an
        MPC without that analysis costs.

    Returns
    -------
    MpcRegion
        ``compute_time_s`` includes the problem compilation.
    """
    t0 = time.perf_counter()
    x_refs = np.atleast_2d(np.asarray(x_refs, dtype=float))
    if vg is None:
        vg = 0.5 * (params.vg_min + params.vg_max)
    mpc = MpcAchievability(params, ts=ts, horizon=horizon, solver=solver)
    pre = steady_ring_mask(params, x_refs, vg) if prefilter else np.ones(len(x_refs), bool)
    mask = np.zeros(len(x_refs), dtype=bool)
    statuses: dict = {}
    idx = np.flatnonzero(pre)
    for j, i in enumerate(idx):
        res = mpc.test(x_refs[i], x0, vg, steady_first=prefilter)
        mask[i] = res.achievable
        statuses[res.status] = statuses.get(res.status, 0) + 1
        if progress and (j % 50 == 0 or j == len(idx) - 1):
            print(f'\r  MPC {j + 1}/{len(idx)} SOCPs', end='', file=sys.stderr, flush=True)
    if progress and len(idx):
        print(file=sys.stderr)
    return MpcRegion(mask=mask, vg=float(vg), horizon=int(horizon), ts=float(ts),
                     compute_time_s=time.perf_counter() - t0, n_solved=len(idx),
                     statuses=statuses)


def simulate_mpc(params: PlantParams, x_ref, x0, vg_profile, *, ts: float = 1e-3,
                 horizon: int = 20, solver: str = 'CLARABEL'):
    """Receding-horizon MPC in closed loop with the exact ZOH plant.

    At each step the MPC measures x and V_G, predicts with that V_G held,
    applies the first input of its plan; when infeasible it stops.

    Parameters
    ----------
    vg_profile : array_like, shape (T,)
        Grid voltage (V) per step.

    Returns
    -------
    x : ndarray, shape (T' + 1, 2)
    u : ndarray, shape (T', 2)
    feasible : bool
        False if the MPC problem became infeasible at some step (T' < T).
    time_s : float
        Wall time of the whole run.
    """
    t0 = time.perf_counter()
    mpc = MpcAchievability(params, ts=ts, horizon=horizon, solver=solver)
    vg_profile = np.asarray(vg_profile, dtype=float)
    x = [np.asarray(x0, dtype=float).reshape(2)]
    us = []
    feasible = True
    for vg in vg_profile:
        res = mpc.test(x_ref, x[-1], vg)
        if not res.achievable:
            feasible = False
            break
        u = res.u[0]
        us.append(u)
        d = vg ** 2
        x.append(mpc.disc.phi @ x[-1] + mpc.disc.gamma_b @ u + mpc.disc.gamma_e * d)
    return (np.array(x), np.array(us).reshape(-1, 2), feasible, time.perf_counter() - t0)
