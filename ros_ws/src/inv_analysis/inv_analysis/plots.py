"""The demo's two figures (matplotlib, Agg)."""

from __future__ import annotations

import numpy as np

__all__ = ['plot_region', 'plot_timeseries']


def _plt():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def plot_region(path, params, gain, ts, x0, requests, *, title=''):
    """Achievable setpoints (mode sampled) from state ``x0`` on the paper domain, requests marked.

    ``requests``: [(p, q, admitted, label)].
    """
    from inv_certificate.certificate import achievable_mask
    from inv_certificate.domain import paper_domain
    plt = _plt()
    pts = paper_domain()
    ok = achievable_mask(params, pts, x0, gain, ts=ts, mode='sampled')
    steady = achievable_mask(params, pts, x0, gain, ts=ts, mode='steady')
    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    ax.scatter(pts[steady & ~ok, 0], pts[steady & ~ok, 1], s=4, c='#f4c17a',
               label='steady state admissible only')
    ax.scatter(pts[ok, 0], pts[ok, 1], s=4, c='#3a7bd5', label='admitted (sampled, from x0)')
    for p, q, admitted, label in requests:
        if not (np.isfinite(p) and np.isfinite(q)):
            continue
        ax.plot(p, q, marker='o' if admitted else 'x', ms=9, mew=2,
                color='green' if admitted else 'red', ls='none')
        ax.annotate(label, (p, q), textcoords='offset points', xytext=(6, 6), fontsize=8)
    ax.plot(*x0, marker='*', ms=12, color='k', ls='none', label=f'x0 = [{x0[0]:.0f}, {x0[1]:.0f}]')
    ax.set_xlabel('P_ref (W)')
    ax.set_ylabel('Q_ref (var)')
    ax.set_title(title or 'Achievable setpoints from the current state', fontsize=10)
    leg = ax.legend(loc='lower left', fontsize=8)
    for h in leg.legend_handles:
        if hasattr(h, 'set_sizes'):
            h.set_sizes([30])
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return int(ok.sum()), int(pts.shape[0])


def plot_timeseries(path, run, params, ts, events=()):
    """P, Q and U over time with the U limits; ``events``: [(step, label)]."""
    plt = _plt()
    m, t = run.meas, run.truth
    # measurements may repeat (lockstep resends): keep the last of each step
    _, idx = np.unique(m['step'][::-1], return_index=True)
    idx = len(m['step']) - 1 - idx
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    tm = m['step'][idx] * ts
    a1.plot(tm, m['p'][idx], label='P (W)')
    a1.plot(tm, m['q'][idx], label='Q (var)')
    c = run.cmd
    if len(c.get('step', ())):
        a1.plot(c['step'] * ts, c['p_ref'], 'k--', lw=0.8, label='P_ref')
        a1.plot(c['step'] * ts, c['q_ref'], 'k:', lw=0.8, label='Q_ref')
    a1.set_ylabel('power')
    a1.legend(fontsize=8, loc='upper right')
    tt = t['step'] * ts
    a2.plot(tt, t['u_mag'], lw=0.8, label='U = |u| / V_G')
    a2.axhline(params.u_max, color='r', ls='--', lw=1, label='u_max')
    a2.axhline(params.u_min, color='r', ls='--', lw=1, label='u_min')
    bad = t['violation']
    if bad.any():
        a2.plot(tt[bad], t['u_mag'][bad], 'rx', ms=4, label='violation')
    a2.set_ylabel('U (V)')
    a2.legend(fontsize=8, loc='upper right')
    a3.plot(tt, t['vg'], lw=0.8, color='tab:purple')
    a3.axhline(params.vg_max, color='gray', ls=':', lw=1)
    a3.axhline(params.vg_min, color='gray', ls=':', lw=1)
    a3.set_ylabel('V_G (V)')
    a3.set_xlabel('time (s)')
    for step, label in events:
        for ax in (a1, a2, a3):
            ax.axvline(step * ts, color='gray', lw=0.6, alpha=0.6)
        a1.annotate(label, (step * ts, a1.get_ylim()[1]), fontsize=7, rotation=90, va='top')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
