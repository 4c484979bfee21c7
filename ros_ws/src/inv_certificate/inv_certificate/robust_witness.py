"""Witnesses of the robust walk (ROS-free): a concrete plant of the box that crosses a limit.

For a rejection by :func:`inv_certificate.robust_walk.robust_walk`, the corners of the box, its
centre and each cell's centre plant are simulated exactly (``inv_core.discretise`` of that
plant, the law with the nominal params, the worst V_G of each step from the one closed form);
the one that crosses a limit by the most names the plant, the step and the V_G. A sampled plant
only ever rejects: it is never called a proof.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inv_core import PlantParams, discretise, feedforward_offset

from inv_certificate._voltage import extremes
from inv_certificate.robust_walk import (WHY_CAP, WHY_CONTRACTION, WHY_STEADY, WHY_STEP,
                                         RobustLoop, robust_walk)

__all__ = ['RobustWitness', 'RobustDecision', 'find_witness', 'find_plan_witness',
           'witness_plants', 'robust_decision']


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


def _per_step(d, box, steps):
    """(steps + 1,) squared V_G bounds: the band where given, the box after it and for the
    steady state (the last row)."""
    out = np.full(steps + 1, box)
    if d is not None:
        m = min(steps, d.shape[0])
        out[:m] = d[:m]
    return out


def witness_plants(rl: RobustLoop) -> np.ndarray:
    """Candidate plants ``[R, L, omega]``: the box's corners, its centre, each cell's centre."""
    unc, p = rl.uncertainty, rl.params
    w = unc.omega_band(p)
    centre = [[0.5 * sum(unc.r), 0.5 * sum(unc.l), 0.5 * sum(w)]]
    cells = rl.cells.mean(axis=2)
    return np.concatenate([unc.corners(p), np.array(centre), cells])


def find_witness(rl: RobustLoop, x_ref, x0, *, plants=None, steps: int = 2000, d_lo=None,
                 d_hi=None):
    """The first candidate plant that crosses a limit from ``x0`` toward ``x_ref``, or None.

    Exact simulation of each plant (``inv_core.discretise`` of ``PlantParams`` with its R, L,
    omega; the law with the nominal params), every step ``< steps`` and the steady state,
    the worst V_G of each step from the closed form. A plant with the most negative margin
    is returned. ``d_lo``, ``d_hi``: a grid envelope's band (V^2) per step as for
    :func:`inv_certificate.robust_walk.robust_walk` (the V_G of a witness then lies in its
    step's band; the state does not depend on V_G, so any sequence in the envelope through
    that value at that step reproduces it).
    """
    return find_plan_witness(rl, [x_ref], [0], x0, plants=plants, steps=steps, d_lo=d_lo,
                             d_hi=d_hi)


def find_plan_witness(rl: RobustLoop, refs, starts, x0, *, plants=None, steps: int = 2000,
                      d_lo=None, d_hi=None):
    """:func:`find_witness` for a plan: ``refs[j]`` in force for the commands of steps
    ``starts[j] <= k < starts[j+1]`` (plan steps; the steady state is the last reference's)."""
    p, k = rl.params, rl.k
    refs = np.asarray(refs, dtype=float)
    starts = [int(s) for s in starts]
    steps = max(steps, starts[-1] + 1)
    if plants is None:
        plants = witness_plants(rl)
    seg = np.searchsorted(np.asarray(starts), np.arange(steps), side='right') - 1
    c_all = feedforward_offset(p, refs) + refs @ k.T                 # (J, 2)
    best = None
    for r_, l_, om in plants:
        pp = PlantParams(r=float(r_), l=float(l_), omega=float(om), vg_min=p.vg_min,
                         vg_max=p.vg_max, u_min=p.u_min, u_max=p.u_max)
        disc = discretise(pp, rl.ts)
        mcl = disc.phi - disc.gamma_b @ k
        xs = np.empty((steps, 2))
        xk = np.asarray(x0, dtype=float).copy()
        for j in range(steps):
            xs[j] = xk
            xk = mcl @ xk + disc.gamma_b @ c_all[seg[j]]
        x_inf = np.linalg.solve(np.eye(2) - mcl, disc.gamma_b @ c_all[-1])
        w = np.vstack([c_all[seg] - xs @ k.T, c_all[-1] - x_inf @ k.T])
        dlo = _per_step(d_lo, p.d_min, steps)
        dhi = _per_step(d_hi, p.d_max, steps)
        hi, at_hi, lo, ds = extremes(w[:, 0], w[:, 1], dlo, dhi)
        m_hi, m_lo = p.u_max - hi, lo - p.u_min
        j_hi, j_lo = int(np.argmin(m_hi)), int(np.argmin(m_lo))
        for j, margin, limit in ((j_hi, m_hi[j_hi], 'upper'), (j_lo, m_lo[j_lo], 'lower')):
            if margin < 0.0 and (best is None or margin < best[0]):
                if limit == 'lower':
                    vg = float(np.sqrt(ds[j]))
                else:
                    vg = float(np.sqrt(dhi[j] if at_hi[j] else dlo[j]))
                u = float(hi[j] if limit == 'upper' else lo[j])
                best = (margin, RobustWitness(r=float(r_), l=float(l_), omega=float(om),
                                              step=None if j == steps else j, vg=float(vg),
                                              u=u, limit=limit))
    return None if best is None else best[1]


@dataclass(frozen=True)
class RobustDecision:
    """One setpoint's robust decision: ``admitted``, ``reason`` (words for an operator), the
    :class:`RobustWitness` of a rejection when one was found (else None), ``u_max_bound`` /
    ``u_min_bound`` (V) the bounds of U proved (admitted) or reached before the rejection."""

    admitted: bool
    reason: str
    witness: RobustWitness | None
    u_max_bound: float
    u_min_bound: float


def robust_decision(rl: RobustLoop, x_ref, x0) -> RobustDecision:
    """:func:`robust_walk` for one setpoint, with a witness search when it is not proved."""
    x_ref = np.asarray(x_ref, dtype=float)
    res = robust_walk(rl, x_ref[None], x0)
    hi = float(max(res.hi[0], res.steady_hi[0]))
    lo = float(min(res.lo[0], res.steady_lo[0]))
    unc = rl.uncertainty
    box = (f'R in [{unc.r[0]:.4g}, {unc.r[1]:.4g}] ohm, L in [{unc.l[0] * 1e3:.4g}, '
           f'{unc.l[1] * 1e3:.4g}] mH')
    if res.admitted[0]:
        return RobustDecision(True, f'admitted for every plant with {box}: U stays in '
                              f'[{lo:.4f}, {hi:.4f}] V', None, hi, lo)
    if res.why[0] == WHY_CONTRACTION:
        return RobustDecision(False, f'not proved: {rl.problem}', None, hi, lo)
    wit = find_witness(rl, x_ref, x0)
    if wit is not None:
        when = 'in steady state' if wit.step is None else f'at step {wit.step}'
        side = 'above' if wit.limit == 'upper' else 'below'
        lim = rl.params.u_max if wit.limit == 'upper' else rl.params.u_min
        return RobustDecision(False, f'rejected: the plant R = {wit.r:.4g} ohm, L = '
                              f'{wit.l * 1e3:.4g} mH of the box gives U = {wit.u:.4f} V {side} '
                              f'{lim:g} V {when} with V_G = {wit.vg:.2f} V', wit, hi, lo)
    what = {WHY_STEP: f'at step {int(res.step[0])}', WHY_STEADY: 'in steady state',
            WHY_CAP: 'within the step cap'}.get(int(res.why[0]), '')
    return RobustDecision(False, f'not proved for every plant with {box} ({what}); no plant '
                          f'tried (corners, centre, cell centres) crosses a limit', None, hi, lo)
