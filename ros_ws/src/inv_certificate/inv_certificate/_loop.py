"""The data of one closed loop the walk follows (ROS-free): matrices, Lyapunov tail, powers.

:func:`loop_data` builds a :class:`LoopData` once per (params, gain, kind, ts) (cached,
LRU of :data:`CACHE_SIZE`); :mod:`inv_certificate._walk` walks trajectories with it. The
constants of the walk's decision rule and block schedule (:data:`EPS`, :func:`chunk_schedule`,
...) live here so that the walk and its numerical error bound
(:mod:`inv_certificate._walk_error`) read one copy.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
from scipy.linalg import expm, solve_continuous_lyapunov, solve_discrete_lyapunov

from inv_core import PlantParams, checks, discretise, feedforward_offset, state_matrices

__all__ = ['LoopData', 'loop_data', 'chunk_schedule',
           'FINE_STEPS', 'BLOCK', 'EPS', 'LEGACY_EPS', 'TAIL_TOL',
           'MAX_STEPS', 'CONTINUOUS_SUBSTEPS', 'WHY_ADMITTED', 'WHY_STEP', 'WHY_STEADY',
           'WHY_CAP']


#: The decision margin (V): admitted only with margin >= EPS to both limits. At least
#: the walk's numerical error bound (docs/certificate.md, "Numerical error").
EPS = 1e-6
#: The margin of certificates recorded before the margin was a certificate field (V).
LEGACY_EPS = 1e-9
#: Extremes are resolved once the tail bound is below this (V).
TAIL_TOL = 1e-9
#: Cap on the number of steps (grid points) a walk may take (the cap on every count a
#: public entry point accepts, :data:`inv_core.checks.MAX_STEPS`).
MAX_STEPS = checks.MAX_STEPS
#: Continuous kind: grid step h = ts / CONTINUOUS_SUBSTEPS.
CONTINUOUS_SUBSTEPS = 100
WHY_ADMITTED, WHY_STEP, WHY_STEADY, WHY_CAP = 0, 1, 2, 3
_MAX_CHUNK = 4096
_CHUNK_ELEMS = 1 << 13      # per array pass: 64 KB temporaries stay in cache (and off mmap)
#: Loops kept (LRU): at least one per inverter of a fleet of 100 (a dispatch certifies every
#: inverter's share; with fewer the fleet thrashes the cache and every certify rebuilds its
#: loop, measured in ``./run bench fleet --core-only``); about 0.27 MB each (stored powers).
CACHE_SIZE = 128
_CACHE_SIZE = CACHE_SIZE


#: Steps below this are walked in blocks of :data:`BLOCK` (decisions settle there).
FINE_STEPS = 80
#: Block length (steps) below :data:`FINE_STEPS`.
BLOCK = 16


def chunk_schedule(offset: int) -> int:
    """Block length at step ``offset`` (before cutting at the next switch).

    The decision rule is applied at the end of every block, and a block's
    values are computed from the error at its start: the schedule fixes every
    number (a caller may evaluate several blocks in one array pass, as
    :func:`walk_one` does below :data:`FINE_STEPS`, and gets the same bits).
    """
    if offset < FINE_STEPS:
        return BLOCK
    return 512 if offset < 8192 else _MAX_CHUNK


class LoopData:
    """Cached quantities of one closed loop (params, gain, kind, step).

    ``stable`` is False when the loop is unstable (``spectral_radius``,
    ``max_real``) or when the numerical Lyapunov matrix is not a certificate
    (``lyapunov_problem`` says which test failed).
    """

    def __init__(self, params: PlantParams, gain: np.ndarray, kind: str, ts: float):
        self.params = params
        self.kind = kind
        self.ts = ts
        self.k = gain
        self.lyapunov_problem = None
        A, B, _ = state_matrices(params)
        acl_c = A - B @ gain
        self.acl_c = acl_c
        if kind == 'sampled':
            disc = discretise(params, ts)
            self.h = ts
            self.step = disc.phi - disc.gamma_b @ gain
            eig = np.linalg.eigvals(self.step)
            self.spectral_radius = float(np.max(np.abs(eig)))
            with np.errstate(divide='ignore'):
                self.max_real = float(np.max(np.log(np.abs(eig)) / ts))
            self.stable = bool(self.spectral_radius < 1.0)
        else:
            self.h = ts / CONTINUOUS_SUBSTEPS
            eig = np.linalg.eigvals(acl_c)
            self.max_real = float(np.max(eig.real))
            self.stable = bool(self.max_real < 0.0)
            self.step = expm(acl_c * self.h)
            self.spectral_radius = float(np.max(np.abs(np.linalg.eigvals(self.step))))
        self.d_min, self.d_max = params.d_min, params.d_max
        self.vg_min, self.vg_max = params.vg_min, params.vg_max
        self.u_min, self.u_max = params.u_min, params.u_max
        # w_inf = x_ref @ ff (inv_core's feedforward_offset is linear in x_ref)
        self.ff = feedforward_offset(params, np.eye(2))
        self.ff_floats = tuple(self.ff.ravel().tolist())
        self.unstable = not self.stable
        if not self.stable:
            return
        eye = np.eye(2)
        if kind == 'sampled':
            p = solve_discrete_lyapunov(self.step.T, eye)
            decay = self.step.T @ p @ self.step - p
        else:
            p = solve_continuous_lyapunov(acl_c.T, -eye)
            decay = acl_c.T @ p + p @ acl_c
        p = 0.5 * (p + p.T)
        # the numerical P must really be a Lyapunov matrix for the bound to hold
        if not np.all(np.isfinite(p)):
            self.lyapunov_problem = 'the numerical Lyapunov matrix P is not finite'
        elif not np.all(np.linalg.eigvalsh(p) > 0.0):
            self.lyapunov_problem = (f'the numerical Lyapunov matrix P is not positive definite '
                                     f'(eigenvalues {np.linalg.eigvalsh(p).tolist()})')
        elif not np.all(np.linalg.eigvalsh(0.5 * (decay + decay.T)) < 0.0):
            self.lyapunov_problem = ('the numerical Lyapunov matrix P does not make e^T P e '
                                     'decrease (its decrease matrix is not negative definite)')
        if self.lyapunov_problem is not None:
            self.stable = False
            return
        self.p = p
        self.r = np.linalg.cholesky(p).T          # P = R^T R
        self.r_floats = tuple(self.r.ravel().tolist())
        self.g_tail = float(np.linalg.norm(gain @ np.linalg.inv(self.r), 2)) / self.vg_min
        self.cond_p = float(np.linalg.cond(p))
        # stacked powers step^m, m = 0.._MAX_CHUNK, computed once (fixed rounding)
        pw = np.empty((_MAX_CHUNK + 1, 2, 2))
        pw[0] = eye
        n = 1
        while n < _MAX_CHUNK + 1:
            m = min(n, _MAX_CHUNK + 1 - n)
            pw[n:n + m] = np.linalg.matrix_power(self.step, n) @ pw[:m]
            n += m
        kp = gain @ pw
        self.pw = tuple(np.ascontiguousarray(pw[:, i, j]) for i in range(2) for j in range(2))
        self.kp = tuple(np.ascontiguousarray(kp[:, i, j]) for i in range(2) for j in range(2))
        if kind == 'continuous':
            mu = float(np.max(np.linalg.eigvalsh(0.5 * (acl_c + acl_c.T))))
            self.c2 = float(np.linalg.norm(gain @ acl_c @ acl_c, 2)) * np.exp(max(mu, 0.0) * self.h)
            kap = gain @ acl_c @ pw
            self.kap = tuple(np.ascontiguousarray(kap[:, i, j]) for i in range(2) for j in range(2))


_CACHE: OrderedDict = OrderedDict()


def loop_data(params: PlantParams, gain, kind: str, ts: float) -> LoopData:
    """Cached :class:`LoopData` for (params, gain, kind, ts), LRU of :data:`CACHE_SIZE`.

    ``gain`` is a (2, 2) array or its flat row-major float tuple (V^2/W).
    """
    if isinstance(gain, tuple) and len(gain) == 4:     # the fast path: a flat float tuple
        key = (params, gain, kind, ts)
    else:
        key = (params, tuple(np.asarray(gain, dtype=float).ravel().tolist()), kind, ts)
    ld = _CACHE.get(key)
    if ld is not None:
        _CACHE.move_to_end(key)
        return ld
    k = np.array(key[1], dtype=float).reshape(2, 2)
    ld = LoopData(params, k, kind, float(ts))
    _CACHE[key] = ld
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return ld
