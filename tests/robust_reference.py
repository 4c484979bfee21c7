"""Independent brute force over plants, for the robust certificate's tests and the bench.

Nothing of inv_certificate or inv_core is used: the model matrices are built here from
(R, L, omega), discretised with ``scipy.linalg.expm`` of the block matrix
``[[A, B, E], [0, 0, 0]] ts`` (no closed form), the law is written out (nominal feedforward
``w0 = -B0^-1 A0 x_ref``, the measured d fed forward as ``-B0^-1 E0 d``), the plant is
advanced with the full ``Phi x + Gamma (B u + E d)`` under a random V_G per step (the
cancellation of ``E d`` is not assumed), and at every step U is evaluated at a set of
candidate V_G: both bounds, ``sqrt(clamp(||w||, d_lo, d_hi))`` (the interior minimiser of the
convex ``U^2(d)``) and an even grid. The steady state is a linear solve with the same
matrices. A margin below 0 is a violation: this finds counterexamples, it proves nothing.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

__all__ = ['plant_grid', 'discretised', 'grid_margins', 'delayed_reference', 'delayed_margins',
           'envelope_sequences', 'noise_sequences', 'delayed_offsets', 'steady_offset',
           'plan_margins', 'box_corners', 'delayed_plan_margins', 'delayed_plan_offsets']


def plant_grid(r_lo, r_hi, l_lo, l_hi, n_r=9, n_l=9):
    """Plants ``[R, L]`` on an ``n_r x n_l`` grid of the box, corners included."""
    rr, ll = np.meshgrid(np.linspace(r_lo, r_hi, n_r), np.linspace(l_lo, l_hi, n_l),
                         indexing='ij')
    return np.column_stack([rr.ravel(), ll.ravel()])


def _continuous(r, l, omega):
    a = np.array([[-r / l, -omega], [omega, -r / l]])
    b = (1.5 / l) * np.eye(2)
    e = np.array([-1.5 / l, 0.0])
    return a, b, e


def discretised(r, l, omega, ts):
    """``(Phi, Gamma B, Gamma E)`` of the plant by one expm of a 5x5 block matrix."""
    a, b, e = _continuous(r, l, omega)
    blk = np.zeros((5, 5))
    blk[:2, :2] = a
    blk[:2, 2:4] = b
    blk[:2, 4] = e
    m = expm(blk * ts)
    return m[:2, :2], m[:2, 2:4], m[:2, 4]


def _law_parts(nominal, x_refs, k):
    """``(c, fd)``: the law is ``u = c - K x + fd d`` with ``c = K x_ref + w0``."""
    a0, b0, e0 = _continuous(nominal['r'], nominal['l'], nominal['omega'])
    b0i = np.linalg.inv(b0)
    w0 = -x_refs @ (b0i @ a0).T
    return x_refs @ k.T + w0, -(b0i @ e0)


def grid_margins(nominal, plants, k, ts, x_refs, x0, *, steps=400, n_vg=9, seed=0,
                 noise_seq=None):
    """Worst margin (V) of every setpoint over the plants, steps ``< steps`` and V_G.

    Parameters
    ----------
    nominal : dict
        ``r, l, omega, vg_min, vg_max, u_min, u_max`` of the controller's model.
    plants : ndarray, shape (P, 2) or (P, 3)
        True plants ``[R, L(, omega)]``.
    k : ndarray (2, 2); ts : float (s); x_refs : (N, 2); x0 : (2,) or (N, 2)
    noise_seq : ndarray (steps, 3), optional
        Measurement errors ``[n_P, n_Q, n_VG]`` of each step: the law computes with
        ``x_k + n`` and ``V_G + n_VG`` (judged at every candidate V_G with that error); None:
        exact measurements. The steady state is judged without noise.

    Returns
    -------
    margin : ndarray (N,)
        ``min(u_max - U, U - u_min)`` over everything (V); < 0 is a violation.
    where : ndarray (N, 3)
        ``[plant index, step (steps = the steady state), V_G]`` of that margin.
    """
    rng = np.random.default_rng(seed)
    k = np.asarray(k, dtype=float)
    x_refs = np.atleast_2d(np.asarray(x_refs, dtype=float))
    n = x_refs.shape[0]
    x0 = np.broadcast_to(np.asarray(x0, dtype=float), (n, 2))
    vmin, vmax = nominal['vg_min'], nominal['vg_max']
    c, fd = _law_parts(nominal, x_refs, k)
    vgs = np.linspace(vmin, vmax, n_vg)
    best = np.full(n, np.inf)
    where = np.zeros((n, 3))

    nz = np.zeros((steps, 3)) if noise_seq is None else np.asarray(noise_seq, dtype=float)

    def judge(x, pi, step):
        nk = nz[step] if step < steps else np.zeros(3)
        w = c - (x + nk[:2]) @ k.T                            # the offset (u at d = 0)
        ds = np.clip(np.hypot(w[:, 0], w[:, 1]), vmin ** 2, vmax ** 2)
        cand = np.concatenate([np.broadcast_to(vgs, (n, n_vg)), np.sqrt(ds)[:, None]], axis=1)
        u = w[:, None, :] + fd[None, None, :] * ((cand + nk[2]) ** 2)[:, :, None]
        uu = np.hypot(u[..., 0], u[..., 1]) / cand
        m = np.minimum(nominal['u_max'] - uu, uu - nominal['u_min'])
        j = np.argmin(m, axis=1)
        mj = m[np.arange(n), j]
        better = mj < best
        best[better] = mj[better]
        where[better] = np.column_stack([np.full(n, pi), np.full(n, step),
                                         cand[np.arange(n), j]])[better]

    for pi, plant in enumerate(np.atleast_2d(plants)):
        r, l = plant[0], plant[1]
        om = plant[2] if len(plant) > 2 else nominal['omega']
        phi, gb, ge = discretised(r, l, om, ts)
        x = x0.copy()
        for step in range(steps):
            judge(x, pi, step)
            vg = rng.uniform(vmin, vmax, n)
            u = c - (x + nz[step, :2]) @ k.T + fd[None, :] * ((vg + nz[step, 2]) ** 2)[:, None]
            x = x @ phi.T + u @ gb.T + (vg ** 2)[:, None] * ge[None, :]
        # steady state: x = Phi x + Gamma B (c - K x + fd d) + Gamma E d (d cancels)
        lhs = np.eye(2) - phi + gb @ k
        x_inf = np.linalg.solve(lhs, (c @ gb.T).T).T
        judge(x_inf, pi, steps)
    return best, where


def delayed_reference(r, l, omega, ts, k, x_ref, w0, x0, u_prev, vg_seq):
    """States and applied commands of the loop with one period of computation delay.

    Over period k the plant gets ``u_{k-1}`` (``u_prev`` over period 0); the command
    computed at step k is ``u_k = -K (x_k - x_ref) + w0 + [d_k, 0]``. Returns
    ``xs`` (M+1, 2) and ``applied`` (M, 2).
    """
    phi, gb, ge = discretised(r, l, omega, ts)
    x = np.asarray(x0, dtype=float)
    u_app = np.asarray(u_prev, dtype=float)
    xs, applied = [x], []
    for vg in vg_seq:
        d = vg * vg
        u_new = -k @ (x - x_ref) + w0 + np.array([d, 0.0])
        applied.append(u_app)
        x = phi @ x + gb @ u_app + ge * d
        u_app = u_new
        xs.append(x)
    return np.array(xs), np.array(applied)


def schedule_states(nominal, plant, k, ts, refs, starts, x0, steps):
    """States (steps + 1, 2) and offsets (steps, 2) of a plan on one true plant ``[R, L(, omega)]``.

    ``refs[j]`` is in force for the commands of steps ``starts[j] <= k < starts[j+1]``; the
    law is written out with the nominal model (as :func:`grid_margins`) and the plant is
    advanced with the full ``Phi x + Gamma (B u + E d)`` under a random V_G per step (the
    offsets ``u - [d, 0]`` do not depend on it).
    """
    rng = np.random.default_rng(1)
    k = np.asarray(k, dtype=float)
    refs = np.atleast_2d(np.asarray(refs, dtype=float))
    c, fd = _law_parts(nominal, refs, k)
    r, l = plant[0], plant[1]
    om = plant[2] if len(plant) > 2 else nominal['omega']
    phi, gb, ge = discretised(r, l, om, ts)
    x = np.asarray(x0, dtype=float).copy()
    xs, ws = [x.copy()], []
    for step in range(steps):
        j = int(np.searchsorted(starts, step, side='right')) - 1
        w = c[j] - k @ x
        ws.append(w)
        vg = rng.uniform(nominal['vg_min'], nominal['vg_max'])
        u = w + fd * vg * vg
        x = phi @ x + gb @ u + ge * vg * vg
        xs.append(x.copy())
    return np.array(xs), np.array(ws)


def offset_margin(nominal, ws, n_vg=9, d_lo=None, d_hi=None):
    """Worst margin (V) of offsets ``ws`` (M, 2) over candidate V_G of each step (both ends of
    the step's band, the interior minimiser of U, an even grid); ``d_lo``, ``d_hi`` (M,) the
    squared band per step (default: the box)."""
    m = ws.shape[0]
    lo = np.full(m, nominal['vg_min']) if d_lo is None else np.sqrt(d_lo[:m])
    hi = np.full(m, nominal['vg_max']) if d_hi is None else np.sqrt(d_hi[:m])
    grid = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, n_vg)[None]
    ds = np.clip(np.hypot(ws[:, 0], ws[:, 1]), lo * lo, hi * hi)
    cand = np.concatenate([grid, np.sqrt(ds)[:, None]], axis=1)
    u = np.hypot(ws[:, None, 0] + cand ** 2, np.broadcast_to(ws[:, None, 1], cand.shape)) / cand
    return float(np.min(np.minimum(nominal['u_max'] - u, u - nominal['u_min'])))


def envelope_sequences(nominal, env, ts, n, steps, seed):
    """(n, steps + 1) adversarial V_G sequences (V) within a grid envelope, index 0 the sample
    before step 0: V_k in the band of step k (``vg_measured +- (error + rate (j + k) ts)``,
    clipped to the bounds) and ``|V_k - V_{k-1}| <= rate ts``; ramps down and up at the full
    rate, bang-bang of random period, random steps; the first four start at the band's
    bottom, top, the measurement and the bottom. ``env``: ``(vg_measured, rate, j, error)``."""
    vg_m, rate, j, err = env
    rng = np.random.default_rng(seed)
    width = err + rate * ts * np.abs(np.arange(-1, steps) + j)
    lo = np.maximum(nominal['vg_min'], vg_m - width)
    hi = np.minimum(nominal['vg_max'], vg_m + width)
    rts = rate * ts
    out = np.empty((n, steps + 1))
    for s in range(n):
        v = rng.uniform(lo[0], hi[0]) if s > 3 else (lo[0], hi[0], vg_m, lo[0])[s]
        period = int(rng.integers(1, 8))
        out[s, 0] = v
        for i in range(1, steps + 1):
            kind = s % 4
            step = (-rts, rts, rts if (i // period) % 2 else -rts,
                    rng.uniform(-rts, rts))[kind]
            out[s, i] = v = min(max(v + step, lo[i], v - rts), hi[i], v + rts)
    return out


def noise_sequences(bounds, n, steps, seed):
    """(n, steps + 1, 3) measurement errors ``[n_P, n_Q, n_VG]`` within ``bounds = (p, q, vg)``,
    index 0 the measurement of the command in force before step 0: the first eight constant
    at the corners of the box, then bang-bang of random period between opposite corners, then
    random corners per step."""
    b = np.asarray(bounds, dtype=float)
    rng = np.random.default_rng(seed)
    corners = np.array([[sp, sq, sv] for sp in (-1, 1) for sq in (-1, 1) for sv in (-1, 1)])
    out = np.empty((n, steps + 1, 3))
    for s in range(n):
        if s < 8:
            out[s] = corners[s] * b
        elif s % 2 == 0:
            c = corners[rng.integers(8)]
            period = int(rng.integers(1, 6))
            sign = np.where((np.arange(steps + 1) // period) % 2 == 0, 1.0, -1.0)
            out[s] = sign[:, None] * c[None] * b
        else:
            out[s] = corners[rng.integers(8, size=steps + 1)] * b
    return out


def delayed_margins(nominal, plant, k, ts, x_refs, x0s, holds, vg_seqs, noise_seqs=None):
    """Worst margin (V) per setpoint of the loop with one period of computation delay.

    The law is written out with the nominal model and the *measured* values:
    ``u_k = K x_ref + w0(x_ref) - K (x_k + n_k) + fd (V_k + m_k)^2`` (``fd = -B0^-1 E0``),
    computed at step k and applied over step k + 1; over step 0 the command in force is the
    one holding the state ``holds[i]`` at rest, measured with the errors of index 0
    (``w0(h) - K n_{-1} + fd (V_{-1} + m_{-1})^2``). The true plant ``[R, L(, omega)]`` is
    advanced with the full ``Phi x + Gamma (B u + E d)`` (its own expm), from the true state
    ``x0s[i]``, the true ``d_k = V_k^2`` over step k; U over step k is ``||u_{k-1}|| / V_k``.

    Parameters: ``x_refs``, ``x0s``, ``holds`` (N, 2); ``vg_seqs`` (S, M + 1), index 0 the
    sample before step 0; ``noise_seqs`` (S, M + 1, 3) or None (exact measurements), paired
    with the V_G sequences. Returns (N,): the least ``min(u_max - U, U - u_min)`` over the
    sequences and the M steps (< 0: a violation).
    """
    k = np.asarray(k, dtype=float)
    x_refs = np.atleast_2d(np.asarray(x_refs, dtype=float))
    n = x_refs.shape[0]
    x0s = np.broadcast_to(np.asarray(x0s, dtype=float), (n, 2))
    holds = np.broadcast_to(np.asarray(holds, dtype=float), (n, 2))
    vg = np.asarray(vg_seqs, dtype=float)
    s_n, m1 = vg.shape
    nz = np.zeros((s_n, m1, 3)) if noise_seqs is None else np.asarray(noise_seqs, dtype=float)
    c, fd = _law_parts(nominal, x_refs, k)
    c_h, _ = _law_parts(nominal, holds, k)
    r, l = plant[0], plant[1]
    om = plant[2] if len(plant) > 2 else nominal['omega']
    phi, gb, ge = discretised(r, l, om, ts)
    # rows: (setpoint, sequence) pairs
    c = np.repeat(c, s_n, axis=0)
    c_h = np.repeat(c_h, s_n, axis=0)
    x = np.repeat(x0s, s_n, axis=0).copy()
    h = np.repeat(holds, s_n, axis=0)
    vg = np.tile(vg, (n, 1))
    nz = np.tile(nz, (n, 1, 1))

    def command(ci, state, i):
        meas = state + nz[:, i, :2]
        vm = vg[:, i] + nz[:, i, 2]
        return ci - meas @ k.T + fd[None, :] * (vm * vm)[:, None]

    u_app = command(c_h, h, 0)
    best = np.full(x.shape[0], np.inf)
    for i in range(1, m1):
        u_new = command(c, x, i)
        u = np.hypot(u_app[:, 0], u_app[:, 1]) / vg[:, i]
        best = np.minimum(best, np.minimum(nominal['u_max'] - u, u - nominal['u_min']))
        d = vg[:, i] * vg[:, i]
        x = x @ phi.T + u_app @ gb.T + d[:, None] * ge[None, :]
        u_app = u_new
    return best.reshape(n, s_n).min(axis=1)


def delayed_offsets(nominal, plant, k, ts, x_ref, x0, hold, vg_seq):
    """The offsets judged over each step of the delayed loop on one true plant (exact
    measurements): ``u_{k-1} - [d_k, 0]`` (V^2, (M, 2)), U over step k being its distance to
    ``-[d_k, 0]`` over ``V_k``; the law and the plant as :func:`delayed_margins`."""
    k = np.asarray(k, dtype=float)
    c, fd = _law_parts(nominal, np.atleast_2d(np.asarray(x_ref, dtype=float)), k)
    c_h, _ = _law_parts(nominal, np.atleast_2d(np.asarray(hold, dtype=float)), k)
    r, l = plant[0], plant[1]
    om = plant[2] if len(plant) > 2 else nominal['omega']
    phi, gb, ge = discretised(r, l, om, ts)
    x = np.asarray(x0, dtype=float).copy()
    vg = np.asarray(vg_seq, dtype=float)
    u_app = c_h[0] - k @ np.asarray(hold, dtype=float) + fd * vg[0] ** 2
    out = []
    for i in range(1, vg.size):
        d = vg[i] * vg[i]
        u_new = c[0] - k @ x + fd * d
        out.append(u_app - np.array([d, 0.0]))
        x = phi @ x + gb @ u_app + ge * d
        u_app = u_new
    return np.array(out)


def steady_offset(nominal, plant, k, ts, x_ref):
    """``c - K x_inf`` (V^2) of one true plant under the nominal law: its equilibrium (with or
    without delay: at rest the command in force is the one computed), by a linear solve with
    the plant's own matrices."""
    k = np.asarray(k, dtype=float)
    c, _ = _law_parts(nominal, np.atleast_2d(np.asarray(x_ref, dtype=float)), k)
    r, l = plant[0], plant[1]
    om = plant[2] if len(plant) > 2 else nominal['omega']
    phi, gb, _ = discretised(r, l, om, ts)
    x_inf = np.linalg.solve(np.eye(2) - phi + gb @ k, gb @ c[0])
    return c[0] - k @ x_inf


def box_corners(x0, half, centre=True):
    """The corners of the box of half widths ``half`` around ``x0`` (and ``x0`` itself)."""
    x0 = np.asarray(x0, dtype=float)
    out = [x0 + np.array([sp * half[0], sq * half[1]]) for sp in (-1, 1) for sq in (-1, 1)]
    return np.array(([x0] if centre else []) + out)


def plan_margins(nominal, plant, k, ts, refs, starts, x0s, steps, *, noise_seqs=None,
                 d_lo=None, d_hi=None, n_vg=9, seed=0):
    """Worst margin (V) of a plan on one true plant from each initial state, with sensor noise.

    ``refs[j]`` is in force for the commands of steps ``starts[j] <= k < starts[j+1]``; the law
    is written out with the nominal model and the *measured* values, ``u = c_j - K (x + n) +
    fd (V + m)^2`` (``c_j = K v_j + w0(v_j)``, ``fd = -B0^-1 E0``); the plant ``[R, L(, omega)]``
    is advanced with its own expm, ``Phi x + Gamma (B u + E V^2)``, under a seeded random V_G
    per step in the step's band (``d_lo``, ``d_hi``: squared band per step, the box after).
    At every step U is judged at candidate V_G (both ends of the band, an even grid, the
    interior minimiser of the noise-free offset), each with that step's measurement error.

    Rows: ``x0s`` (S, 2) true initial states paired with ``noise_seqs`` (S, steps, 3) errors
    ``[n_P, n_Q, n_VG]`` (None: exact). Returns the least margin over rows and steps.
    """
    rng = np.random.default_rng(seed)
    k = np.asarray(k, dtype=float)
    refs = np.atleast_2d(np.asarray(refs, dtype=float))
    x = np.array(np.atleast_2d(x0s), dtype=float)
    s_n = x.shape[0]
    nz = np.zeros((s_n, steps, 3)) if noise_seqs is None else np.asarray(noise_seqs, float)
    c, fd = _law_parts(nominal, refs, k)
    r, l = plant[0], plant[1]
    om = plant[2] if len(plant) > 2 else nominal['omega']
    phi, gb, ge = discretised(r, l, om, ts)
    vmin, vmax = nominal['vg_min'], nominal['vg_max']
    best = np.inf
    for step in range(steps):
        j = int(np.searchsorted(starts, step, side='right')) - 1
        lo = vmin if d_lo is None or step >= len(d_lo) else max(vmin, float(np.sqrt(d_lo[step])))
        hi = vmax if d_hi is None or step >= len(d_hi) else min(vmax, float(np.sqrt(d_hi[step])))
        meas = x + nz[:, step, :2]
        w = c[j] - meas @ k.T                                        # (S, 2)
        ds = np.clip(np.hypot(w[:, 0], w[:, 1]), lo * lo, hi * hi)
        cand = np.concatenate([np.broadcast_to(np.linspace(lo, hi, n_vg), (s_n, n_vg)),
                               np.sqrt(ds)[:, None]], axis=1)        # (S, C)
        vm = cand + nz[:, step, 2:3]
        u = w[:, None, :] + fd[None, None, :] * (vm * vm)[:, :, None]
        uu = np.hypot(u[..., 0], u[..., 1]) / cand
        best = min(best, float(np.min(np.minimum(nominal['u_max'] - uu,
                                                 uu - nominal['u_min']))))
        vg = rng.uniform(lo, hi, s_n)
        vm = vg + nz[:, step, 2]
        u = w + fd[None, :] * (vm * vm)[:, None]
        x = x @ phi.T + u @ gb.T + (vg * vg)[:, None] * ge[None, :]
    return best


def delayed_plan_margins(nominal, plant, k, ts, refs, starts, x0s, holds, vg_seqs,
                         noise_seqs=None):
    """Worst margin (V) of a plan in the loop with one period of computation delay.

    As :func:`delayed_margins` (the law on the measured values, computed at step k with the
    reference in force at k, ``refs[j]`` for ``starts[j] <= k < starts[j+1]``, applied over
    step k + 1; over step 0 the command holding ``holds[i]`` at rest, measured with the errors
    of index 0; the true plant ``[R, L(, omega)]`` from ``x0s[i]``), for one plan. Rows:
    every pair ``(x0s[i], holds[i])`` with every V_G sequence (S, M + 1) and its noise
    sequence (S, M + 1, 3) or None. Returns the least margin over rows and the M steps."""
    k = np.asarray(k, dtype=float)
    refs = np.atleast_2d(np.asarray(refs, dtype=float))
    c_all, fd = _law_parts(nominal, refs, k)
    x0s = np.atleast_2d(np.asarray(x0s, dtype=float))
    holds = np.atleast_2d(np.asarray(holds, dtype=float))
    vg = np.asarray(vg_seqs, dtype=float)
    s_n, m1 = vg.shape
    nz = np.zeros((s_n, m1, 3)) if noise_seqs is None else np.asarray(noise_seqs, dtype=float)
    n = x0s.shape[0]
    c_h, _ = _law_parts(nominal, holds, k)
    r, l = plant[0], plant[1]
    om = plant[2] if len(plant) > 2 else nominal['omega']
    phi, gb, ge = discretised(r, l, om, ts)
    c_h = np.repeat(c_h, s_n, axis=0)
    x = np.repeat(x0s, s_n, axis=0).copy()
    h = np.repeat(holds, s_n, axis=0)
    vg = np.tile(vg, (n, 1))
    nz = np.tile(nz, (n, 1, 1))

    def command(ci, state, i):
        meas = state + nz[:, i, :2]
        vm = vg[:, i] + nz[:, i, 2]
        return ci - meas @ k.T + fd[None, :] * (vm * vm)[:, None]

    u_app = command(c_h, h, 0)
    best = np.inf
    for i in range(1, m1):
        j = int(np.searchsorted(starts, i - 1, side='right')) - 1
        u_new = command(c_all[j][None, :], x, i)
        u = np.hypot(u_app[:, 0], u_app[:, 1]) / vg[:, i]
        best = min(best, float(np.min(np.minimum(nominal['u_max'] - u, u - nominal['u_min']))))
        d = vg[:, i] * vg[:, i]
        x = x @ phi.T + u_app @ gb.T + d[:, None] * ge[None, :]
        u_app = u_new
    return best


def delayed_plan_offsets(nominal, plant, k, ts, refs, starts, x0, hold, vg_seq):
    """The offsets judged over each step of a plan in the delayed loop on one true plant
    (exact measurements): ``u_{k-1} - [d_k, 0]`` (V^2, (M, 2)); the command computed at step
    k with the reference in force at k (``refs[j]`` for ``starts[j] <= k < starts[j+1]``), over
    step 0 the one holding ``hold``; the law and the plant as :func:`delayed_margins`."""
    k = np.asarray(k, dtype=float)
    c_all, fd = _law_parts(nominal, np.atleast_2d(np.asarray(refs, dtype=float)), k)
    c_h, _ = _law_parts(nominal, np.atleast_2d(np.asarray(hold, dtype=float)), k)
    r, l = plant[0], plant[1]
    om = plant[2] if len(plant) > 2 else nominal['omega']
    phi, gb, ge = discretised(r, l, om, ts)
    x = np.asarray(x0, dtype=float).copy()
    vg = np.asarray(vg_seq, dtype=float)
    u_app = c_h[0] - k @ np.asarray(hold, dtype=float) + fd * vg[0] ** 2
    out = []
    for i in range(1, vg.size):
        j = int(np.searchsorted(starts, i - 1, side='right')) - 1
        d = vg[i] * vg[i]
        u_new = c_all[j] - k @ x + fd * d
        out.append(u_app - np.array([d, 0.0]))
        x = phi @ x + gb @ u_app + ge * d
        u_app = u_new
    return np.array(out)
