"""One period of computation delay (``delay=1``): the walk of the delayed loop (ROS-free).

Model
-----
The command ``u_k = w_k + [d_k, 0]``, ``w_k = w_inf(x_ref) - K (x_k - x_ref)``, computed from
the measurement of step k, acts over step k + 1; over step 0 the command in force before acts,
the one holding the previous reference, taken as ``x0`` itself (``w_{-1} = w_inf(x0)``, the
loop at rest at ``x0``). V_G is held over each step (``d_k`` over step k) and obeys the grid
envelope: ``V_k`` in the band of step k and ``|V_k - V_{k-1}| <= rate ts`` (the envelope's
Lipschitz bound between two samples). With ``B^-1 E = -e1`` the plant sees
``x_{k+1} = Phi x_k + G (w_{k-1} + [delta_k, 0])``, ``delta_k = d_{k-1} - d_k``, ``G = Gamma B``,
and the inverter voltage over step k is ``U_k = ||w_{k-1} + [delta_k, 0] + [d_k, 0]|| / V_k``.

With ``e_k = x_k - x_ref`` and ``om_k = w_{k-1} - w_inf(x_ref)`` the augmented state
``xi = [e, om]`` obeys ``xi_{k+1} = F xi_k + H delta_k``, ``F = [[Phi, G], [-K, 0]]``,
``H = [G e1; 0]``, ``xi_0 = [x0 - x_ref, w_inf(x0) - w_inf(x_ref)]``. Split
``xi_k = xi0_k + xid_k``: ``xi0_k = F^k xi_0`` (computed, elementwise per row, so a row's
numbers do not depend on the batch) and the response to the V_G changes,
``om^d_k = sum_{i<k} C F^{k-1-i} H delta_i`` (``C = [0 I]``), bounded per component:
``|om^d_k,P| <= rho_P,k = sum_{i<k} |(C F^{k-1-i} H)_P| Delta_i`` and the same for Q,
where ``|delta_k| <= Delta_k = min(rate ts (hi_{k-1} + hi_k), max(hi)^2 - min(lo)^2)``
over the bands of steps k - 1 and k. So the offset judged at
step k, ``w_{k-1} + [delta_k, 0]``, lies in the box of centre ``w_inf + om0_k`` and half widths
``(Delta_k + rho_P,k, rho_Q,k)``, and ``d_k`` in the band of step k. For each ``d`` U is
convex in the offset, so its largest value over the box is at a corner: the one closed form
:func:`inv_certificate._voltage.extremes` at the four corners bounds U from above (exact for
the box); the lower bound is the closed form's on the disc that holds the box. (The response
lies mostly along Q: for the shipped gain the sums of the components are 0.25 and 0.87 of
the 0.91 of the norms, while U moves mostly with the P component of the offset; one disc of
radius ``Delta_k + sum ||C F^m H|| Delta`` holds the box and was the bound before: the box
admits 1,334 setpoints of the paper domain from the origin instead of 1,222.) Treating
``delta_k`` apart from ``d_k`` (the box holds any value of the bound) only enlarges the set:
sound.

Tail: ``P`` the discrete Lyapunov matrix of ``F`` (``F^T P F - P = -I``, checked positive
definite and decreasing), ``P = R^T R``. For every ``j >= n``,
``||om0_j|| <= ||C R^-1|| ||R xi0_n||`` and ``rho_P,j + Delta_j <= Delta_sup (1 + S_P)``,
``rho_Q,j <= Delta_sup S_Q`` with ``Delta_sup = min(2 vg_max rate ts, d_max - d_min)`` and
``S_P >= sum_m |(C F^m H)_P|`` (the first :data:`_TERMS` terms summed, the rest bounded by
``||C R^-1|| ||R H|| g^m / (1 - g)``, ``g = ||R F R^-1|| < 1``, which bounds each component
too), the same for Q. The box of those half widths around ``w_inf``, plus the disc of the
first term, judged on the whole box of V_G, bounds every later step (and the steady state).
A row is admitted once every walked step has margin ``>= eps`` and the tail set at the end
of a block has too; a step below the margin rejects it; the step cap (:data:`MAX_STEPS`)
leaves it rejected, conservatively. Norms are rounded up by ``1 + 1e-9``; the rounding of
the walk itself is of the order of the nominal walk's (1e-9 V, docs/certificate.md) and is
covered by ``eps`` (not separately proved for this walk).

Which V_G sequences: every sequence held per step, within the bands of the envelope and the
box, changing by at most ``rate ts`` between two samples (including the one before step 0).

Noise and a box around x0
-------------------------
Sensor noise (:class:`~inv_certificate.envelope.SensorNoise`): the command computed at step k
uses the measured ``x_k + n_k`` and ``V_k + m_k``, so it is the exact command plus
``z_k = -K n_k + [delta^m_k, 0]``, ``|delta^m_k| = |(V_k + m_k)^2 - V_k^2| <= 2 hi_k vg + vg^2``
(``hi_k`` the top of step k's band). ``z_k`` enters the command in force over step k + 1, so
``xi_{k+1} = F xi_k + H delta_k + N z_k``, ``N = [0; I]``; the command in force before step 0
was measured too (``z_{-1}``). The command judged at step k moves by
``sum_{m=0..k} C F^m N z_{k-1-m}``, of norm ``<= sum_m (max_c ||C F^m N K c|| + ||C F^m N e1||
|delta^m_{k-1-m}|)`` (``c`` the corners of ``[-p, p] x [-q, q]``: the norm is convex in the
noise, so its maximum over the box is at a corner): summed exactly for the first
:data:`_TERMS` terms, the rest bounded through the Lyapunov norm
(``||C F^m v|| <= ||C R^-1|| g^m ||R v||``), and the sum over every ``m`` bounds every later
step (the tail and the steady disc).

A box around x0 (``x0_box`` = half widths ``(p0, q0)``): the true initial state is
``x0 + a`` and the command in force before step 0 the one holding ``x0 + b``
(``w_{-1} = w_inf(x0 + b)``), for any ``a``, ``b`` in the box, not necessarily equal (the loop
at rest at a state of the box, or holding a reference there while the state is elsewhere in
it). ``xi_0`` moves by ``T1 a + T2 b``, ``T1 = [I; 0]``, ``T2 = [0; W]`` (``w_inf(x) = W x``),
and the command judged at step k by ``C F^k (T1 a + T2 b)``, bounded by the corner maxima of
``C F^k T1`` and ``C F^k T2`` (triangle inequality); every step ``>= j`` by
``||C R^-1|| (max_c ||R F^j T1 c|| + max_c ||R F^j T2 c||)`` (the Lyapunov norm does not
increase), which the tail after a block ending at j adds.

Both are added to the disc's radius (upper bound exact for the disc, lower sound: a disc
ignores the direction of the deviation, so it is conservative where the deviation is mostly
across the command); neither depends on the reference, so plans' re-expression is unchanged.
Zero noise and a zero box are None: the walk without them, bit-identical. A witness is still
V_G held constant with exact measurements from ``x0`` itself: a point of the model.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from inv_core import discretise, feedforward_offset

from inv_certificate._voltage import extremes
from inv_certificate._wording import _delayed_model_words, _limit_words
from inv_certificate.errors import CertificateError
from inv_certificate.records import Binding, Witness, _make_certificate

__all__ = ['DelayWalk', 'delayed_walk', 'delayed_certificate', 'delayed_witness', 'MAX_STEPS']

#: Steps the delayed walk may take before it gives up (conservatively).
MAX_STEPS = 4096
#: Terms of the impulse response summed exactly for the tail's ``S``.
_TERMS = 4096
_UP = 1.0 + 1e-9


@dataclass
class DelayWalk:
    """Per-row outcome (arrays (N,)): ``admitted``, ``why`` (0 admitted, 1 step, 2 steady,
    3 cap), ``hi``/``lo`` bounds of U (V) over the walked steps and the tail, ``step`` the
    first failing step (-1: none), ``steps`` walked, ``s_hi``/``s_lo`` the steady disc's bounds
    (V), ``witness_vg`` a V_G (V) held constant from before step 0 under which the loop itself
    crosses a limit at ``step`` (nan: none found)."""

    admitted: np.ndarray
    why: np.ndarray
    hi: np.ndarray
    lo: np.ndarray
    step: np.ndarray
    steps: np.ndarray
    s_hi: np.ndarray
    s_lo: np.ndarray
    witness_vg: np.ndarray
    witness_u: np.ndarray


class _Loop:
    """The delayed loop of (params, K, ts): F, the impulse response norms, the tail."""

    def __init__(self, params, k, ts):
        disc = discretise(params, ts)
        g = disc.gamma_b
        f = np.zeros((4, 4))
        f[:2, :2] = disc.phi
        f[:2, 2:] = g
        f[2:, :2] = -k
        self.f = f
        rad = float(np.max(np.abs(np.linalg.eigvals(f))))
        if not rad < 1.0:
            raise CertificateError(f'gain K={k.tolist()} does not stabilise the loop with one '
                                   f'period of delay (ts = {ts:g} s): spectral radius of '
                                   f'[[phi, gamma B], [-K, 0]] is {rad:.6g} (must be < 1)')
        p = solve_discrete_lyapunov(f.T, np.eye(4))
        p = 0.5 * (p + p.T)
        dec = f.T @ p @ f - p
        if not (np.all(np.isfinite(p)) and np.all(np.linalg.eigvalsh(p) > 0.0)
                and np.all(np.linalg.eigvalsh(0.5 * (dec + dec.T)) < 0.0)):
            raise CertificateError(f'gain K={k.tolist()}: the Lyapunov matrix of the delayed '
                                   f'loop cannot be built numerically; refused')
        r = np.linalg.cholesky(p).T
        rinv = np.linalg.inv(r)
        self.r = r
        self.c_rinv = float(np.linalg.norm(rinv[2:, :], 2)) * _UP
        gq = float(np.linalg.norm(r @ f @ rinv, 2)) * _UP
        self.gq = gq
        if not gq < 1.0:
            raise CertificateError(f'gain K={k.tolist()}: the delayed loop does not contract in '
                                   f'its Lyapunov norm numerically (g = {gq:.6g}); refused')
        h = np.zeros(4)
        h[:2] = g[:, 0]
        resp = np.empty(_TERMS)
        comp = np.empty((_TERMS, 2))
        v = h.copy()
        for m in range(_TERMS):
            resp[m] = float(np.hypot(v[2], v[3]))
            comp[m] = np.abs(v[2:])
            v = f @ v
        self.resp = resp * _UP                          # ||C F^m H||, m < _TERMS
        self.resp_pq = comp * _UP                       # |(C F^m H)_P|, |(C F^m H)_Q|
        tail = self.c_rinv * float(np.linalg.norm(r @ h)) * gq ** _TERMS / (1.0 - gq)
        self.s_sum = (float(np.sum(self.resp)) + tail) * _UP
        # per component (a component is at most the norm, so the same tail bounds each)
        self.s_pq = (np.sum(self.resp_pq, axis=0) + tail) * _UP


def _corner_max(mats, p, q):
    """``max_{c in {(p, q), (p, -q)}} ||mats @ c||`` for stacked (L, m, 2) matrices (the
    maximum of a convex function of ``c`` over the box ``|c_P| <= p``, ``|c_Q| <= q`` is at a
    corner, and ``-c`` gives the same norm)."""
    a = np.sqrt(np.sum((mats[..., 0] * p + mats[..., 1] * q) ** 2, axis=-1))
    b = np.sqrt(np.sum((mats[..., 0] * p - mats[..., 1] * q) ** 2, axis=-1))
    return np.maximum(a, b)


def _noise_and_box(loop, params, k, noise, x0_box, hi_b, n):
    """The offset radius (V^2) the sensor noise and the box around x0 add (module docstring,
    "Noise and a box around x0"): ``(per_step (n,), sup, box_tail (n + 1,))``; ``sup`` bounds
    the noise's share at every step (the tail and the steady disc), ``box_tail[j]`` the box's
    share at every step ``>= j``. Zeros where the argument is None."""
    f, r, c_rinv = loop.f, loop.r, loop.c_rinv
    per_step = np.zeros(n)
    sup = 0.0
    box_tail = np.zeros(n + 1)
    nmat = np.zeros((4, 2))
    nmat[2:, :] = np.eye(2)                  # z enters the command in force (om) directly
    if noise is not None:
        resp = np.empty((_TERMS, 2, 2))      # C F^m N, m < _TERMS
        v = nmat.copy()
        for m in range(_TERMS):
            resp[m] = v[2:]
            v = f @ v
        gx = _corner_max(resp @ k, noise.p, noise.q) * _UP             # ||C F^m N K n||
        gv = np.hypot(resp[:, 0, 0], resp[:, 1, 0]) * _UP              # ||C F^m N e1||
        g_tail = c_rinv * loop.gq ** _TERMS / (1.0 - loop.gq)
        tx = g_tail * float(_corner_max((r @ nmat @ k)[None], noise.p, noise.q)[0])
        tv = g_tail * float(np.linalg.norm(r @ nmat[:, 0]))
        # |delta^m_i| <= 2 vg_hi_i n_VG + n_VG^2 (measured (V + m)^2 against V^2), steps -1..
        dm = (2.0 * noise.vg) * hi_b + noise.vg * noise.vg
        dm_sup = (2.0 * noise.vg) * params.vg_max + noise.vg * noise.vg
        m = min(n, _TERMS)
        # the command in force over step k holds z_{-1} .. z_{k-1}: sum_{m<=k} C F^m N z_{k-1-m}
        per_step[:m] = np.cumsum(gx[:m]) + np.convolve(gv[:m], dm[:m])[:m]
        sup = ((float(np.sum(gx)) + tx) + dm_sup * (float(np.sum(gv)) + tv)) * _UP
        per_step = np.minimum(per_step, sup)                           # both are bounds
        per_step[m:] = sup
        per_step *= _UP
    if x0_box is not None:
        # x0' - x0 = a, the command in force w_inf(x0'') with x0'' - x0 = b, a and b in the box:
        # xi_0 moves by T1 a + T2 b, T1 = [I; 0], T2 = [0; W] (w_inf(x) = W x)
        t = np.zeros((4, 4))
        t[:2, :2] = np.eye(2)
        t[2:, 2:] = feedforward_offset(params, np.eye(2)).T
        p0, q0 = x0_box
        pw = np.empty((n + 1, 4, 4))                 # F^j T, j <= n
        pw[0] = t
        for j in range(n):
            pw[j + 1] = f @ pw[j]
        rv = r @ pw
        box_tail[:] = c_rinv * (_corner_max(rv[..., :2], p0, q0)
                                + _corner_max(rv[..., 2:], p0, q0))
        bx = (_corner_max(pw[:n, 2:, :2], p0, q0) + _corner_max(pw[:n, 2:, 2:], p0, q0))
        per_step = per_step + np.minimum(bx, box_tail[:n]) * _UP
        box_tail *= _UP
    return per_step, sup, box_tail


def _box_extremes(w1, w2, d_lo, d_hi, half_p, half_q, rad):
    """``(hi, lo)``: bounds of U (V) over the offsets ``w + [t_P, t_Q] + z``, ``|t_P| <=
    half_p``, ``|t_Q| <= half_q``, ``||z|| <= rad``, and ``d`` in ``[d_lo, d_hi]`` (arrays
    broadcast). Upper: for each ``d``, U is convex in the offset, so its maximum over the box
    (plus the disc) is at a corner: the closed form with ``rad`` at the four corners. Lower:
    the closed form's sound lower bound on the disc ``rad + ||(half_p, half_q)||`` that holds
    the set."""
    hi = None
    for sp, sq in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)):
        h = extremes(w1 + sp * half_p, w2 + sq * half_q, d_lo, d_hi, rad)[0]
        hi = h if hi is None else np.maximum(hi, h)
    lo = extremes(w1, w2, d_lo, d_hi, (rad + np.hypot(half_p, half_q)) * _UP)[2]
    return hi, lo


def _bands(params, envelope, ts, n):
    """``(lo, hi)`` (V) of V_G at steps ``-1 .. n-1`` (index 0 is step -1)."""
    j = envelope.steps_since_measurement
    steps = np.abs(np.arange(-1, n) + j).astype(float)
    width = envelope.measurement_error + envelope.rate * steps * ts
    lo = np.maximum(params.vg_min, envelope.vg_measured - width)
    hi = np.minimum(params.vg_max, envelope.vg_measured + width)
    return lo, hi


def _changes(lo_b, hi_b, rts):
    """``Delta_k >= |d_{k-1} - d_k|`` (V^2), k = 0 .. n-1, from the bands of steps -1 .. n-1."""
    dd = np.minimum(rts * (hi_b[:-1] + hi_b[1:]),
                    np.maximum(hi_b[:-1], hi_b[1:]) ** 2 - np.minimum(lo_b[:-1], lo_b[1:]) ** 2)
    return np.maximum(dd, 0.0) * _UP


def delayed_walk(params, k, ts, envelope, x_refs, x0s, *, eps, starts=None, noise=None,
                 x0_box=None) -> DelayWalk:
    """Decide rows ``(x_refs[i], x0s[i])`` of the delayed loop (module docstring).

    ``starts`` (J,) with ``x_refs`` (N, J, 2): a plan's schedule (``x_refs[:, j]`` in force
    for the commands computed at steps ``starts[j] <= k < starts[j+1]``, each acting one step
    later); ``starts[0] = 0``. At a switch the state and the command in force are continuous,
    so the augmented state is re-expressed around the reference in force:
    ``e`` jumps by ``v_j - v_{j+1}`` and ``om`` by ``w_inf(v_j) - w_inf(v_{j+1})``; the response
    to the V_G changes does not depend on the reference (the loop is linear), so its bound
    ``rho_k`` and the tail's ``Delta_sup (1 + S)`` are unchanged. The tail is judged only
    after the last switch. None: one reference per row (the walk without it).

    ``noise`` (a :class:`~inv_certificate.envelope.SensorNoise`) and ``x0_box`` (half widths
    W, var): the offsets the measurement errors put into each command and the box the true
    initial state (and the state the command in force holds) lies in, each a disc added to
    every step's and the tail's radius (module docstring); None: the walk without them
    (bit-identical). Their responses do not depend on the reference either.
    """
    sched = None
    if starts is not None:
        sched = np.asarray(x_refs, dtype=float)
        starts = [int(v) for v in starts]
        x_refs = sched[:, 0]
        if len(starts) == 1:
            sched = None
    loop = _Loop(params, k, ts)
    n_rows = x_refs.shape[0]
    n = MAX_STEPS
    lo_b, hi_b = _bands(params, envelope, ts, n)
    rts = envelope.rate * ts
    dd = _changes(lo_b, hi_b, rts)                        # Delta_k, k = 0 .. n-1
    # the V_G changes' response per component: |om^d_k,P| <= rho_P,k, |om^d_k,Q| <= rho_Q,k
    rho_p = np.zeros(n)
    rho_q = np.zeros(n)
    rho_p[1:] = np.convolve(loop.resp_pq[:n, 0], dd)[:n - 1] * _UP
    rho_q[1:] = np.convolve(loop.resp_pq[:n, 1], dd)[:n - 1] * _UP
    half_p = (dd + rho_p) * _UP                 # delta_k is along P: the box's half widths
    half_q = rho_q
    extra = noise is not None or x0_box is not None
    if extra:
        rz, rz_sup, box_tail = _noise_and_box(loop, params, k, noise, x0_box, hi_b, n)
        rz = rz * _UP
    else:
        rz = np.zeros(n)
    d_lo, d_hi = lo_b[1:] ** 2, hi_b[1:] ** 2
    d_sup = float(_changes(np.array([params.vg_min, params.vg_min]),
                           np.array([params.vg_max, params.vg_max]), rts)[0])
    sup_p = d_sup * (1.0 + loop.s_pq[0]) * _UP
    sup_q = d_sup * loop.s_pq[1] * _UP
    rz_s = rz_sup * _UP if extra else 0.0
    w_inf = feedforward_offset(params, x_refs)
    w_x0 = feedforward_offset(params, x0s)
    last = 0
    if sched is not None:
        last = starts[-1]
        w_sched = [feedforward_offset(params, sched[:, j]) for j in range(len(starts))]
        jumps = {st: j for j, st in enumerate(starts) if j > 0}
        w_inf = w_inf.copy()
        x_refs = x_refs.copy()
    xi = np.column_stack([x0s - x_refs, w_x0 - w_inf])
    w_last = w_inf if sched is None else w_sched[-1]
    s_hi, s_lo = _box_extremes(w_last[:, 0], w_last[:, 1], params.d_min, params.d_max, sup_p,
                               sup_q, rz_s)
    out = DelayWalk(admitted=np.zeros(n_rows, dtype=bool), why=np.full(n_rows, 3, dtype=np.int8),
                    hi=s_hi.copy(), lo=s_lo.copy(), step=np.full(n_rows, -1),
                    steps=np.zeros(n_rows, dtype=np.int64), s_hi=s_hi, s_lo=s_lo,
                    witness_vg=np.full(n_rows, math.nan), witness_u=np.full(n_rows, math.nan))
    steady_bad = ~((params.u_max - s_hi >= eps) & (s_lo - params.u_min >= eps))
    out.why[steady_bad] = 2
    live = ~steady_bad
    # the narrowest band every step's band contains: V_G held there from step -1 is allowed
    wj = int(np.argmin(hi_b - lo_b))
    c_lo, c_hi = lo_b[wj] ** 2, hi_b[wj] ** 2
    f = loop.f
    r = loop.r
    k0 = 0
    while k0 < n and live.any():
        blk = 16 if k0 < 80 else 64 if k0 < 512 else 256
        blk = min(blk, n - k0)
        rows = np.flatnonzero(live)
        x = xi[rows]
        w1 = np.empty((blk, rows.size))
        w2 = np.empty((blk, rows.size))
        for s in range(blk):
            j = None if sched is None else jumps.get(k0 + s)
            if j is not None:
                # a switch: the same x and command, re-expressed around the reference v_j
                dv = sched[rows, j - 1] - sched[rows, j]
                dw = w_sched[j - 1][rows] - w_sched[j][rows]
                x = x + np.column_stack([dv, dw])
                w_inf[rows] = w_sched[j][rows]
                x_refs[rows] = sched[rows, j]
            w1[s] = w_inf[rows, 0] + x[:, 2]
            w2[s] = w_inf[rows, 1] + x[:, 3]
            # xi <- F xi, elementwise per row (a row's value never depends on the batch)
            x = np.column_stack([f[i, 0] * x[:, 0] + f[i, 1] * x[:, 1] + f[i, 2] * x[:, 2]
                                 + f[i, 3] * x[:, 3] for i in range(4)])
        sl = slice(k0, k0 + blk)
        hi, lo = _box_extremes(w1, w2, d_lo[sl, None], d_hi[sl, None], half_p[sl, None],
                               half_q[sl, None], rz[sl, None])
        out.hi[rows] = np.maximum(out.hi[rows], hi.max(axis=0))
        out.lo[rows] = np.minimum(out.lo[rows], lo.min(axis=0))
        ok = (params.u_max - hi >= eps) & (lo - params.u_min >= eps)
        fail = ~ok.all(axis=0)
        if fail.any():
            fr = rows[fail]
            first = np.argmax(~ok[:, fail], axis=0)
            out.step[fr] = k0 + first
            out.why[fr] = 1
            live[fr] = False
            # a counterexample: V_G held constant (no change, delta = 0) in the common band
            c_hi_u, at_hi, c_lo_u, ds = extremes(w1[:, fail], w2[:, fail], c_lo, c_hi)
            for col, row in enumerate(fr):
                ex_hi = c_hi_u[:, col] - params.u_max
                ex_lo = params.u_min - c_lo_u[:, col]
                s_h, s_l = int(np.argmax(ex_hi)), int(np.argmax(ex_lo))
                if max(ex_hi[s_h], ex_lo[s_l]) > eps:
                    if ex_hi[s_h] >= ex_lo[s_l]:
                        vg = math.sqrt(c_hi if at_hi[s_h, col] else c_lo)
                        out.step[row], out.witness_u[row] = k0 + s_h, c_hi_u[s_h, col]
                    else:
                        vg = math.sqrt(float(ds[s_l, col]))
                        out.step[row], out.witness_u[row] = k0 + s_l, c_lo_u[s_l, col]
                    out.witness_vg[row] = vg
        k0 += blk
        out.steps[rows] = k0
        keep = ~fail
        rows, x = rows[keep], x[keep]
        xi[rows] = x
        # the tail after k0 steps: every later offset in the disc around w_inf
        rx = [r[i, 0] * x[:, 0] + r[i, 1] * x[:, 1] + r[i, 2] * x[:, 2] + r[i, 3] * x[:, 3]
              for i in range(4)]
        nrx = np.sqrt(rx[0] * rx[0] + rx[1] * rx[1] + rx[2] * rx[2] + rx[3] * rx[3]) * _UP
        t_rad = (loop.c_rinv * nrx + rz_s) * _UP
        if extra:
            t_rad = (t_rad + box_tail[k0]) * _UP
        t_hi, t_lo = _box_extremes(w_inf[rows, 0], w_inf[rows, 1], params.d_min,
                                   params.d_max, sup_p, sup_q, t_rad)
        closed = (params.u_max - t_hi >= eps) & (t_lo - params.u_min >= eps)
        if k0 <= last:                 # a switch still ahead: the tail does not decide
            closed[:] = False
        cr = rows[closed]
        out.admitted[cr] = True
        out.why[cr] = 0
        out.hi[cr] = np.maximum(out.hi[cr], t_hi[closed])
        out.lo[cr] = np.minimum(out.lo[cr], t_lo[closed])
        live[cr] = False
    return out


def delayed_witness(res, params, ts, plant=None):
    """The witness of row 0 of a :class:`DelayWalk`: V_G held from before the first command
    crosses a limit at ``res.step`` (``plant``: the true plant it was found on), or None."""
    if math.isnan(float(res.witness_vg[0])):
        return None
    step, vg, u = int(res.step[0]), float(res.witness_vg[0]), float(res.witness_u[0])
    return Witness(step, step * ts, vg, u, 'upper' if u > params.u_max else 'lower', plant=plant)


def delayed_certificate(params, x_ref, x0, k, ts, envelope, eps, common, t_start, noise=None,
                        x0_box=None):
    """One setpoint's certificate of the delayed loop; inputs already checked (``noise``,
    ``x0_box``: None or non-zero, as :func:`delayed_walk` takes them)."""
    res = delayed_walk(params, k, ts, envelope, x_ref[None, :], x0[None, :], eps=eps,
                       noise=noise, x0_box=x0_box)
    hi, lo = float(res.hi[0]), float(res.lo[0])
    admitted, why = bool(res.admitted[0]), int(res.why[0])
    m_lo, m_hi = lo - params.u_min, params.u_max - hi
    binding = Binding(None, None, math.nan, 'lower' if m_lo < m_hi else 'upper')
    words = (f'with one period of computation delay, for every V_G sequence within the '
             f'envelope ({envelope.describe(params, ts)})')
    words += _delayed_model_words(noise, x0_box, ' and ')
    exact = '' if noise is None and x0_box is None else ' (exact measurements, from x0 itself)'
    witness = None if admitted else delayed_witness(res, params, ts)
    if admitted:
        reason = (f'admitted: {words} the inverter voltage stays within [{lo:.4f}, {hi:.4f}] V '
                  f'over the whole trajectory (limits [{params.u_min:.2f}, {params.u_max:.2f}] V)')
    elif witness is not None:
        step = witness.step
        reason = (f'rejected: with one period of computation delay and V_G held at '
                  f'{witness.vg:.2f} V from before the first command{exact}, the inverter voltage '
                  f'would {_limit_words(witness.limit, witness.u, params)} over step {step} '
                  f'({step * ts * 1e3:.1f} ms)')
    else:
        what = {1: f'at step {int(res.step[0])}', 2: 'in steady state (the V_G changes the '
                'envelope allows keep moving the delayed loop)',
                3: f'within the {MAX_STEPS}-step cap'}.get(why, '')
        reason = (f'rejected (conservatively): {words} the inverter voltage is only known to stay '
                  f'within [{lo:.4f}, {hi:.4f}] V ({what}; limits [{params.u_min:.2f}, '
                  f'{params.u_max:.2f}] V, margin >= {eps:g} V needed); no V_G held constant '
                  f'crosses a limit, so no witness is claimed')
    common = dict(common, steady_u_min=float(res.s_lo[0]), steady_u_max=float(res.s_hi[0]),
                  envelope=envelope.as_tuple(), delay=1)
    return _make_certificate(admitted=admitted, u_min_worst=lo, u_max_worst=hi,
                             margin_lower=m_lo, margin_upper=m_hi, binding=binding,
                             witness=witness, reason=reason, horizon_steps=int(res.steps[0]),
                             tail_bound=0.0, horizon_capped=why == 3, grid_step=ts,
                             compute_time_s=time.perf_counter() - t_start, **common)
