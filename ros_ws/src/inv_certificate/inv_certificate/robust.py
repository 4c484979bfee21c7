"""The certificate for every plant of a box (ROS-free): ``certify`` / ``achievable_mask`` with
``uncertainty=`` (mode sampled, the V_G box or a grid envelope, no delay).

The proof is :func:`inv_certificate.robust_walk.robust_walk` (cells of the box, sensitivities
with a proved remainder, zonotopes of offsets judged by the one closed form over V_G, a tail
by a contraction proved on every cell; its module docstring states the method and what it
assumes). This module turns its outcome into a :class:`~inv_certificate.records.Certificate`:
the decision, the proved bounds of U, and for a rejection a witness, a concrete plant of the
box, a step and a V_G whose exact simulation crosses a limit, when the search finds one
(:func:`inv_certificate.robust_witness.find_witness`); else the reason says it is not proved.
"""

from __future__ import annotations

import math
import time

import numpy as np

from inv_certificate import _walk
from inv_certificate import robust_walk as _rw
from inv_certificate.envelope import band_arrays, band_sq
from inv_certificate.errors import CertificateError
from inv_certificate.robust_noise import noise_bounds
from inv_certificate.robust_witness import find_witness
from inv_certificate.records import Binding, Witness, _make_certificate

__all__ = ['robust_certificate', 'robust_mask', 'CELLS', 'REFINE', 'FINEST']

#: Cells per side (R, L, omega) of the box the proof splits; a finer split is tried once
#: when the contraction is not proved on the coarse one.
CELLS = (_rw.DEFAULT_CELLS, (8, 8, 2))
#: Finer splits tried, in order, for the setpoints the coarse split does not prove (and
#: the nominal walk admits, when the box holds the nominal plant: nothing else can be
#: proved), with the step cap of their walks. Adaptive: per setpoint only the cells of a
#: finer split that lie (exactly, as floats) in a cell the coarser split did not prove are
#: walked; a setpoint is admitted once every plant of the box is in a proved cell of some
#: level, the same in ``certify`` and the mask (each walk decides a row alone).
REFINE = (((8, 8, 1), 1024), ((16, 16, 1), 1024))
#: One more level for a single setpoint (``certify``, the mask; not a plan's segment): 32 x
#: 32 cells with a short step cap (128: the rows it proves settle within it; the cap keeps
#: its tables near 70 MB instead of 450 MB). At R +-30 %, L +-20 % it lifts S from 0.942 to
#: 0.976 of the grid bound (docs/certificate.md).
FINEST = ((32, 32, 1), 128)


def _loop(params, k, ts, unc, cells=None, max_steps=_rw.MAX_STEPS):
    """The robust loop data of the box; the finer split when the coarse one proves nothing."""
    rl = None
    for c in (CELLS if cells is None else (cells,)):
        try:
            rl = _rw.robust_loop(params, k, ts, unc, cells=c, max_steps=max_steps)
        except ValueError as exc:
            raise CertificateError(f'{exc}; a certificate for a gain that does not stabilise '
                                   f'every plant of the box is an error, not a decision') from None
        if rl.problem is None:
            break
    return rl


def _box_radius(x0_box):
    """The disc (W, var) holding the box of half widths ``x0_box`` around x0, or None."""
    return None if x0_box is None else math.hypot(*x0_box) * (1.0 + 1e-12)


def _walks(params, ld, k, ts, unc, x_refs, x0s, eps, envelope, x0_rad=None, horizon=None,
           skip_hopeless=False, noise_rad=None, from_box=False):
    """``(admitted, results)``: the coarse robust walk, then :data:`REFINE` (and, for single
    setpoints, :data:`FINEST`) on the rows it leaves; ``results`` the list of ``(rows, RobustWalk, RobustLoop)`` walked, in order.
    ``x0_rad`` (N,) and ``horizon``: as for :func:`inv_certificate.robust_walk.robust_walk`
    (a plan's segment from its switch set). ``noise_rad``: as for the robust walk;
    ``from_box``: ``x0_rad`` is the disc of a box around the measured x0 (not a plan's switch
    set), so the nominal walk from x0 (a point of the model) still rejects what it rejects.

    When the box holds the nominal plant, a row the nominal walk rejects is rejected
    (nothing that crosses, or lacks the margin, on the nominal plant can be proved for every
    plant; this also settles the 2e-9 V rounding window between the two walks the same way
    in ``certify`` and the mask); ``skip_hopeless`` (the mask) does not walk those rows at all.
    """
    d_lo, d_hi = band_sq(envelope, params, ts)
    rl = _loop(params, k, ts, unc)
    n = x_refs.shape[0]
    nominal_in = unc.contains(params.r, params.l, params.omega, params)
    plan_seg = (x0_rad is not None and not from_box) or horizon is not None
    hope = None
    if nominal_in and not plan_seg:
        vg_lo, vg_hi = band_arrays(envelope, params, ts)
        hope = _walk.walk(ld, x0s, x_refs[:, None, :], vg_lo=vg_lo, vg_hi=vg_hi,
                          eps=eps).admitted
    rows0 = np.flatnonzero(hope) if (skip_hopeless and hope is not None) else np.arange(n)
    adaptive = rl.problem is None
    res = _rw.robust_walk(rl, x_refs[rows0], x0s[rows0], eps=eps, d_lo=d_lo, d_hi=d_hi,
                          x0_rad=x0_rad, horizon=horizon, noise_rad=noise_rad,
                          cell_mask=(np.ones((rl.cells.shape[0], rows0.size), dtype=bool)
                                     if adaptive else None))
    admitted = np.zeros(n, dtype=bool)
    admitted[rows0] = res.admitted
    out = [(rows0, res, rl)]
    if hope is not None:
        admitted &= hope
    else:
        hope = np.zeros(n, dtype=bool)
        hope[rows0] = res.why != _rw.WHY_CONTRACTION
    levels = REFINE if plan_seg else REFINE + (FINEST,)
    if not adaptive:                  # the coarse split is not proved: whole finer splits
        for cells, steps in levels:
            rows = np.flatnonzero(~admitted & hope)
            if rows.size == 0 or (horizon is not None and horizon > steps):
                continue
            rl = _loop(params, k, ts, unc, cells, steps)
            if rl.problem is not None:
                continue
            res = _rw.robust_walk(rl, x_refs[rows], x0s[rows], eps=eps, d_lo=d_lo, d_hi=d_hi,
                                  x0_rad=None if x0_rad is None else x0_rad[rows],
                                  horizon=horizon, noise_rad=noise_rad)
            admitted[rows] = res.admitted
            out.append((rows, res, rl))
        return admitted, out, None
    # adaptive refinement: per row, only the sub-cells of the cells not proved yet are
    # walked; a row is admitted once every cell of the finest split walked is covered by a
    # proved cell (itself or the cell of a coarser split it lies in, exactly)
    ok, cov = res.cell_ok, [res.cell_hi, res.cell_lo, res.cell_steady_hi, res.cell_steady_lo]
    prev = rl.cells
    for cells, steps in levels:
        todo = np.flatnonzero(~admitted[rows0] & hope[rows0])
        if todo.size == 0:
            break
        if horizon is not None and horizon > steps:
            continue
        rl = _loop(params, k, ts, unc, cells, steps)
        if rl.problem is not None:
            continue
        par = _parents(rl.cells, prev)
        if par is None:
            break
        rows = rows0[todo]
        need = ~ok[par][:, todo]
        sub = _rw.robust_walk(rl, x_refs[rows], x0s[rows], eps=eps, d_lo=d_lo, d_hi=d_hi,
                              x0_rad=None if x0_rad is None else x0_rad[rows],
                              horizon=horizon, cell_mask=need, noise_rad=noise_rad)
        ok = ok[par]
        ok[:, todo] |= sub.cell_ok
        got = [sub.cell_hi, sub.cell_lo, sub.cell_steady_hi, sub.cell_steady_lo]
        cov = [c[par] for c in cov]
        for c, g in zip(cov, got):
            c[:, todo] = np.where(need, g, c[:, todo])
        prev = rl.cells
        admitted[rows] = sub.admitted
        out.append((rows, sub, rl))
    bounds = np.full((4, n), np.nan)
    bounds[0, rows0] = cov[0].max(axis=0)
    bounds[1, rows0] = cov[1].min(axis=0)
    bounds[2, rows0] = cov[2].max(axis=0)
    bounds[3, rows0] = cov[3].min(axis=0)
    return admitted, out, bounds


def _parents(fine, coarse):
    """Index of the cell of ``coarse`` (C0, 3, 2) each cell of ``fine`` (C1, 3, 2) lies in
    (bounds compared exactly, as floats), or None when one lies in none."""
    inside = np.all((coarse[None, :, :, 0] <= fine[:, None, :, 0])
                    & (fine[:, None, :, 1] <= coarse[None, :, :, 1]), axis=2)   # (C1, C0)
    if not np.all(inside.any(axis=1)):
        return None
    return np.argmax(inside, axis=1)


def robust_mask(params, ld, k, ts, unc, x_refs, x0s, eps, envelope=None, noise=None,
                x0_box=None) -> np.ndarray:
    """Admitted for every plant of ``unc`` (bool (N,)); inputs already checked (``noise``,
    ``x0_box``: None or non-zero)."""
    if x_refs.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    rad = _box_radius(x0_box)
    return _walks(params, ld, k, ts, unc, x_refs, x0s, eps, envelope, skip_hopeless=True,
                  x0_rad=None if rad is None else np.full(x_refs.shape[0], rad),
                  noise_rad=noise_bounds(params, ts, k, envelope, noise),
                  from_box=rad is not None)[0]


def robust_certificate(params, ld, x_ref, x0, k, ts, unc, eps, common, t_start, envelope=None,
                       x0_rad=None, noise=None, x0_box=None):
    """One setpoint's certificate for every plant of ``unc``; inputs already checked.

    ``x0_rad`` (W, var): from every state of the disc of that radius around ``x0`` (a
    plan's hold from its switch set; the caller records the box it stands for). ``noise``,
    ``x0_box`` (None or non-zero): sensor noise, a box around the measured x0 (its disc)."""
    d_lo, d_hi = band_sq(envelope, params, ts)
    from_box = x0_box is not None
    if from_box:
        x0_rad = _box_radius(x0_box)
    rad = None if x0_rad is None else np.array([float(x0_rad)])
    adm, walked, bounds = _walks(params, ld, k, ts, unc, x_ref[None, :], x0[None, :], eps,
                                 envelope, rad,
                                 noise_rad=noise_bounds(params, ts, k, envelope, noise),
                                 from_box=from_box)
    _, res, rl = walked[-1]           # the finest split walked for this row
    if adm[0] and bounds is not None:     # the cells that proved it, over the levels
        s_hi, s_lo = float(bounds[2, 0]), float(bounds[3, 0])
        hi = max(float(bounds[0, 0]), s_hi)
        lo = min(float(bounds[1, 0]), s_lo)
    else:
        s_hi, s_lo = float(res.steady_hi[0]), float(res.steady_lo[0])
        hi = max(float(res.hi[0]), s_hi)
        lo = min(float(res.lo[0]), s_lo)
    admitted = bool(adm[0])           # the walks' decision (the nominal walk's included)
    why = int(res.why[0])
    box = unc.describe(params)
    vg_words = (f'in [{params.vg_min:.2f}, {params.vg_max:.2f}] V' if d_lo is None else
                f'within the envelope ({envelope.describe(params, ts)})')
    if noise is not None:
        vg_words += f' with {noise.describe()}'
    if from_box:
        vg_words += (f', from any state within +-({x0_box[0]:g} W, {x0_box[1]:g} var) of x0 '
                     f'(the disc of radius {x0_rad:.4g} around it)')
    m_lo, m_hi = lo - params.u_min, params.u_max - hi
    # the robust walk bounds sets, not one plant's trajectory: no binding step or V_G
    binding = Binding(None, None, math.nan, 'lower' if m_lo < m_hi else 'upper')
    witness = None
    if admitted:
        reason = (f'admitted for every plant with {box} and every V_G {vg_words}: the '
                  f'inverter voltage stays '
                  f'within [{lo:.4f}, {hi:.4f}] V over the whole trajectory (limits '
                  f'[{params.u_min:.2f}, {params.u_max:.2f}] V)')
    elif why == _rw.WHY_CONTRACTION:
        reason = (f'rejected (not proved): {rl.problem}; the contraction of every plant with '
                  f'{box} could not be shown, so nothing is claimed about them')
    else:
        # candidates: the corners, the centre and the coarse split's cell centres (from x0
        # itself: a point of the set, so a crossing there is a crossing of the set)
        wit = find_witness(walked[0][2], x_ref, x0, d_lo=d_lo, d_hi=d_hi)
        if wit is not None:
            t = None if wit.step is None else wit.step * ts
            witness = Witness(wit.step, t, wit.vg, wit.u, wit.limit,
                              plant=(wit.r, wit.l, wit.omega))
            when = ('in steady state' if wit.step is None
                    else f'at step {wit.step} ({wit.step * ts * 1e3:.1f} ms)')
            side = (f'above the {params.u_max:.2f} V upper limit' if wit.limit == 'upper'
                    else f'below the {params.u_min:.2f} V lower limit')
            reason = (f'rejected: the plant R = {wit.r:.4g} ohm, L = {wit.l * 1e3:.4g} mH of the '
                      f'box ({box}) gives U = {wit.u:.4f} V, {side}, {when} with V_G held at '
                      f'{wit.vg:.2f} V')
            if noise is not None or from_box:
                reason += ' (exact measurements, from x0 itself)'
        else:
            what = {_rw.WHY_STEP: f'at step {int(res.step[0])}',
                    _rw.WHY_STEADY: 'in steady state',
                    _rw.WHY_CAP: f'within the {rl.b_k.shape[1] - 1}-step cap'}.get(why, '')
            reason = (f'rejected (not proved): the inverter voltage of every plant with {box} '
                      f'is only known to stay within [{lo:.4f}, {hi:.4f}] V ({what}; limits '
                      f'[{params.u_min:.2f}, {params.u_max:.2f}] V, margin >= {eps:g} V needed); '
                      f'no plant tried (corners, centre, cell centres) crosses a limit, so no '
                      f'witness is claimed')
    if x0_rad is not None and not from_box:
        reason += f' (from every initial state within {float(x0_rad):.4g} W, var of x0)'
    common = dict(common, steady_u_min=s_lo, steady_u_max=s_hi,
                  uncertainty=unc.as_tuple(), delay=0)
    return _make_certificate(admitted=admitted, u_min_worst=lo, u_max_worst=hi,
                             margin_lower=m_lo, margin_upper=m_hi, binding=binding,
                             witness=witness, reason=reason, horizon_steps=int(res.steps[0]),
                             tail_bound=0.0, horizon_capped=why == _rw.WHY_CAP,
                             grid_step=ts, compute_time_s=time.perf_counter() - t_start,
                             **common)
