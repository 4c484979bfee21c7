"""The demo's figures (matplotlib, Agg): the region per certifying state, the time series
with a zoom on every switch and witness.

Every request is drawn against the region computed from *its own* state (one panel per
distinct x0), with one marker style per verdict (``VERDICT_STYLE``: applied, admitted,
dry-run, rejected, refused) and a legend that always lists them; labels are placed so that
no two overlap. Every axis has a unit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from inv_certificate import achievable_mask
from inv_certificate.domain import paper_domain
from inv_certificate.plan import plan_transition
from inv_certificate.trajectory import voltage_envelope

__all__ = ['VERDICT_STYLE', 'RegionRequest', 'Zoom', 'plot_region', 'plot_timeseries',
           'region_figure', 'timeseries_figure',
           'zoom_for', 'text_overlaps', 'in_drawn_domain', 'SUGGESTION_MARGIN']

#: Margin (V) the admission node's suggestions keep to both limits (drawn in the zooms).
SUGGESTION_MARGIN = 0.05

#: Marker of each verdict (the words of ``inv_view.derive.VERDICTS``).
VERDICT_STYLE = {
    'applied': dict(marker='o', color='#15803d', mfc='#15803d', label='admitted and applied'),
    'admitted': dict(marker='o', color='#15803d', mfc='none', label='admitted, not applied'),
    'dry-run': dict(marker='D', color='#7c3aed', mfc='none', label='admitted (dry run)'),
    'rejected': dict(marker='X', color='#dc2626', mfc='#dc2626', label='rejected'),
    'refused': dict(marker='s', color='#6b7280', mfc='none', label='refused (not certified)'),
}


@dataclass(frozen=True)
class RegionRequest:
    """One request of the region figure: its number, setpoint (W, var), the state its
    certificate started from (None if refused) and its verdict (a key of VERDICT_STYLE)."""

    number: int
    p: float
    q: float
    x0: tuple | None
    verdict: str
    mode: str = 'sampled'
    plan: bool = False        # a plan request: its panel also shows the region with a plan


def _plt():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _state_key(x0):
    return (round(float(x0[0]), 0), round(float(x0[1]), 0))


def text_overlaps(fig) -> list:
    """Pairs of text artists of ``fig`` (per axes) whose drawn boxes overlap (for tests)."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    bad = []
    for ax in fig.axes:
        texts = [t for t in ax.texts if t.get_visible() and t.get_text().strip()]
        boxes = [t.get_window_extent(r) for t in texts]
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                if boxes[i].overlaps(boxes[j]):
                    bad.append((texts[i].get_text(), texts[j].get_text()))
    return bad


_OFFSETS = [(7, 7), (7, -13), (-16, 7), (-16, -13), (12, -3), (-22, -3), (0, 12), (0, -18),
            (18, 12), (-28, 12), (18, -20), (-28, -20)]


def _place_labels(ax, fig, items):
    """Annotate (x, y, text) so that no label box overlaps another label or a marker."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    placed = []
    pts = [ax.transData.transform((x, y)) for x, y, _ in items]
    for (x, y, text), _pt in zip(items, pts):
        chosen = None
        for dx, dy in _OFFSETS:
            a = ax.annotate(text, (x, y), textcoords='offset points', xytext=(dx, dy),
                            fontsize=8, fontweight='bold')
            box = a.get_window_extent(r).expanded(1.05, 1.1)
            hits_label = any(box.overlaps(b) for b in placed)
            hits_marker = any(box.contains(px, py) for px, py in pts)
            if not hits_label and not hits_marker:
                chosen = box
                break
            a.remove()
        if chosen is None:        # crowded: stack it to the right, still without overlap
            dy = 0
            while True:
                a = ax.annotate(text, (x, y), textcoords='offset points', xytext=(24, dy),
                                fontsize=8, fontweight='bold',
                                arrowprops=dict(arrowstyle='-', lw=0.5, color='0.4'))
                chosen = a.get_window_extent(r)
                if not any(chosen.overlaps(b) for b in placed) or dy > 200:
                    break
                a.remove()
                dy += 11
        placed.append(chosen)


def plot_region(path, params, gain, ts, requests, *, title=''):
    """One panel per distinct certifying state: the region admitted (mode sampled) and the
    steady-state-only region from that state, with the requests certified from it.

    Parameters
    ----------
    path : path-like
        PNG to write.
    params : inv_core.PlantParams
    gain : array_like (2, 2) or 4 numbers
        K, V^2/W.
    ts : float
        Control period, s.
    requests : sequence of RegionRequest
        Refused requests (no state, perhaps no finite setpoint) are listed under the panels.

    Returns
    -------
    list of (x0, admitted count, domain size), one per panel.
    """
    plt = _plt()
    fig, out = region_figure(params, gain, ts, requests, title=title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return out


#: The region "with a plan" is computed on every PLAN_STRIDE-th point (a plan costs ms).
PLAN_STRIDE = 6


def _planned_points(params, pts, x0, gain, ts):
    """The points of ``pts`` (every :data:`PLAN_STRIDE`-th) that ``plan_transition``
    reaches from ``x0`` at rest with a verified plan, shape (n, 2)."""
    got = [p for p in pts[::PLAN_STRIDE]
           if plan_transition(params, p, x0, gain, ts=ts, suggest=False).admitted]
    return np.array(got, dtype=float).reshape(-1, 2)


#: The domain the region figure computes (``paper_domain``'s defaults): P, Q ranges and the
#: smallest power factor.
_DOMAIN_P, _DOMAIN_Q, _DOMAIN_PF = (0.0, 8000.0), (-2500.0, 200.0), 0.95


def in_drawn_domain(p: float, q: float) -> bool:
    """Whether the setpoint (W, var) lies in the domain the region figure draws (the
    paper's: P in [0, 8000] W, Q in [-2500, 200] var, power factor >= 0.95)."""
    if not (math.isfinite(p) and math.isfinite(q)):
        return False
    s = math.hypot(p, q)
    return (_DOMAIN_P[0] <= p <= _DOMAIN_P[1] and _DOMAIN_Q[0] <= q <= _DOMAIN_Q[1]
            and s > 0 and p >= _DOMAIN_PF * s * (1 - 1e-12))


def _domain_outline():
    """Vertices (P, Q) of the drawn domain's boundary, closed."""
    k = math.tan(math.acos(_DOMAIN_PF))          # |Q| <= k P
    (p0, p1), (q0, q1) = _DOMAIN_P, _DOMAIN_Q
    pts = [(0.0, 0.0), (min(q1 / k, p1), min(q1, k * p1)), (p1, q1), (p1, q0),
           (min(-q0 / k, p1), max(q0, -k * p1)), (0.0, 0.0)]
    return np.array(pts)


def region_figure(params, gain, ts, requests, *, title=''):
    """The figure of :func:`plot_region` (not saved); (figure, panels).

    The region is computed on the paper's domain only (outlined); a request outside it is
    drawn where it is and named in its panel's title as outside the domain (no region is
    computed there: its verdict is its own certificate's)."""
    plt = _plt()
    pts = paper_domain()
    groups = {}
    for r in requests:
        if r.x0 is not None:
            groups.setdefault(_state_key(r.x0), []).append(r)
    refused = [r for r in requests if r.x0 is None]
    n = max(1, len(groups))
    ncol = min(3, n)
    nrow = math.ceil(n / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 3.9 * nrow + 1.1), squeeze=False,
                             sharex=True, sharey=True)
    out = []
    for ax, (key, reqs) in zip(axes.ravel(), groups.items()):
        x0 = reqs[0].x0
        ok = achievable_mask(params, pts, x0, gain, ts=ts, mode='sampled')
        steady = achievable_mask(params, pts, x0, gain, ts=ts, mode='steady')
        out.append((tuple(x0), int(ok.sum()), int(pts.shape[0])))
        ax.scatter(pts[steady & ~ok, 0], pts[steady & ~ok, 1], s=3, c='#f4c17a', lw=0)
        ax.scatter(pts[ok, 0], pts[ok, 1], s=3, c='#93b4e8', lw=0)
        planned = None
        if any(r.plan for r in reqs):
            planned = _planned_points(params, pts[steady & ~ok], x0, gain, ts)
            ax.scatter(planned[:, 0], planned[:, 1], s=7, c='#5fae6e', lw=0)
        ax.plot(*x0, marker='*', ms=13, color='k', ls='none', zorder=5)
        ax.plot(*_domain_outline().T, color='0.45', lw=0.8, ls='--', zorder=2)
        items = []
        for r in reqs:
            st = VERDICT_STYLE[r.verdict]
            ax.plot(r.p, r.q, marker=st['marker'], color=st['color'], mfc=st['mfc'], mew=2,
                    ms=9, ls='none', zorder=6)
            items.append((r.p, r.q, str(r.number) + ('' if r.mode == 'sampled' else f' ({r.mode})')))
        nums = ', '.join(str(r.number) for r in reqs)
        extra = '' if planned is None else \
            f'; + {len(planned)} with a plan (1/{PLAN_STRIDE} sampled)'
        outside = [str(r.number) for r in reqs if not in_drawn_domain(r.p, r.q)]
        beyond = '' if not outside else \
            f'\n{", ".join("#" + n for n in outside)}: outside the computed domain (dashed)'
        ax.set_title(f'from x0 = [{x0[0]:.0f} W, {x0[1]:.0f} var]: request{"s" if len(reqs) > 1 else ""} '
                     f'{nums}\n{ok.sum()} of {pts.shape[0]} domain points admitted{extra}{beyond}',
                     fontsize=9)
        ax.grid(alpha=0.3)
        ys = [r.q for r in requests if math.isfinite(r.q)] + [200.0, -2500.0]
        xs = [r.p for r in requests if math.isfinite(r.p)] + [0.0, 8000.0]
        ax.set_ylim(min(ys) - 150.0, max(ys) + 250.0)
        ax.set_xlim(min(xs) - 300.0, max(xs) + 300.0)
        _place_labels(ax, fig, items)
    for ax in axes.ravel()[len(groups):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel('P_ref (W)')
    for ax in axes[:, 0]:
        ax.set_ylabel('Q_ref (var)')
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    handles = [Patch(color='#93b4e8', label='admitted from x0 (mode sampled: whole transient)'),
               Patch(color='#f4c17a', label='steady state admissible only (transient from x0 is not)'),
               Patch(color='#5fae6e', label='reached with a certified plan from x0 (plan '
                     f'requests\' panels; every {PLAN_STRIDE}th point)'),
               Line2D([], [], marker='*', color='k', ls='none', ms=12,
                      label='x0: the state the certificates start from'),
               Line2D([], [], color='0.45', lw=0.8, ls='--',
                      label='domain computed: P 0-8000 W, Q -2500-200 var, PF >= 0.95')]

    for v, st in VERDICT_STYLE.items():
        handles.append(Line2D([], [], marker=st['marker'], color=st['color'], mfc=st['mfc'],
                              mew=2, ms=8, ls='none', label=st['label']))
    fig.legend(handles=handles, loc='lower center', ncol=4, fontsize=8, frameon=False)
    head = title or 'Achievable setpoints, each request against the region from its own state'
    if any(not in_drawn_domain(r.p, r.q) for r in requests if r.x0 is not None):
        head += ('\na request outside the dashed domain has no region computed around it: '
                 'its verdict is its own certificate\'s')
    if refused:
        head += '\nrefused (no certificate, not drawn): ' + ', '.join(
            f'#{r.number} [{r.p:g}, {r.q:g}]' for r in refused)
    fig.suptitle(head, fontsize=10)
    fig.tight_layout(rect=(0, 0.12 if nrow == 1 else 0.07, 1, 1))
    return fig, out


@dataclass(frozen=True)
class Zoom:
    """One zoom panel: around a switch (an applied setpoint) or a witness (a rejection).

    ``envelope`` is the predicted worst case (``inv_certificate.trajectory.Envelope``) from the
    certificate; ``start_step`` the simulator step of its first command; ``witness``
    ``(time s, U V, limit)`` or None; ``side`` the limit to zoom on ('upper'/'lower').
    Requests certified in another mode than sampled carry it in ``RegionRequest.mode`` and
    their label says so (the panel's region is mode sampled).
    """

    number: int
    kind: str
    start_step: int
    envelope: object
    side: str
    witness: tuple | None = None
    segments: int = 1         # a plan: its number of segments (the envelope is the plan's)


def zoom_for(number, kind, params, x0, x_ref, gain, ts, start_step, side, witness=None,
             *, steps=None, segments=None) -> Zoom:
    """A :class:`Zoom` with the envelope predicted from the certificate's x0, x_ref, K, ts.

    ``segments``: a plan's ``((start_step, (P_ref, Q_ref)), ...)`` relative to its start
    (the last at ``x_ref``): the envelope is then the plan's, every segment in turn, which
    is what its certificate proved (not the one-step transition to ``x_ref``).
    """
    segs = [(0, (x_ref[0], x_ref[1]))] if not segments else \
        [(int(s), (float(v[0]), float(v[1]))) for s, v in segments]
    env = voltage_envelope(params, segs, x0, gain, ts=ts, steps=steps)
    return Zoom(int(number), kind, int(start_step), env, side, witness, len(segs))


def _dedupe_steps(m):
    _, idx = np.unique(m['step'][::-1], return_index=True)
    return len(m['step']) - 1 - idx


def plot_timeseries(path, run, params, ts, events=(), zooms=()):
    """P, Q, U and V_G over the run with the limits; below, one zoom per switch/witness.

    Parameters
    ----------
    run : inv_bag.bagdata run (``meas``, ``truth``, ``cmd`` column dicts)
    events : sequence of (step, label)
        Request steps, drawn as labelled lines.
    zooms : sequence of Zoom
        Each gets a panel in ms around its first command: the predicted worst-case U over
        every V_G (band), the U applied in the run, the limit and the 0.05 V suggestion
        margin, the witness.
    """
    plt = _plt()
    fig = timeseries_figure(run, params, ts, events, zooms)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def timeseries_figure(run, params, ts, events=(), zooms=()):
    """The figure of :func:`plot_timeseries` (not saved)."""
    plt = _plt()
    m, t = run.meas, run.truth
    idx = _dedupe_steps(m)
    nz = len(zooms)
    zcols = min(4, nz) if nz else 1
    zrows = math.ceil(nz / zcols) if nz else 0
    fig = plt.figure(figsize=(11, 7.5 + 2.9 * zrows))
    gs = fig.add_gridspec(3 + zrows, zcols, height_ratios=[1, 1, 0.7] + [1.15] * zrows)
    a1 = fig.add_subplot(gs[0, :])
    a2 = fig.add_subplot(gs[1, :], sharex=a1)
    a3 = fig.add_subplot(gs[2, :], sharex=a1)
    tm = m['step'][idx] * ts
    a1.plot(tm, m['p'][idx], label='P (W)', lw=0.9)
    a1.plot(tm, m['q'][idx], label='Q (var)', lw=0.9)
    c = run.cmd
    if len(c.get('step', ())):
        a1.plot(c['step'] * ts, c['p_ref'], 'k--', lw=0.8, label='P_ref (W)')
        a1.plot(c['step'] * ts, c['q_ref'], 'k:', lw=0.8, label='Q_ref (var)')
    a1.set_ylabel('P (W), Q (var)')
    tt = t['step'] * ts
    a2.plot(tt, t['u_mag'], lw=0.6, label='U applied')
    a2.axhline(params.u_max, color='r', ls='--', lw=1, label='limits u_min, u_max')
    a2.axhline(params.u_min, color='r', ls='--', lw=1)
    bad = t['violation']
    if bad.any():
        a2.plot(tt[bad], t['u_mag'][bad], 'rx', ms=4, label='violation')
    a2.set_ylabel('U (V)')
    a3.plot(tt, t['vg'], lw=0.8, color='tab:purple', label='V_G')
    a3.axhline(params.vg_max, color='gray', ls=':', lw=1, label='bounds vg_min, vg_max')
    a3.axhline(params.vg_min, color='gray', ls=':', lw=1)
    a3.set_ylabel('V_G (V)')
    a3.set_xlabel('time (s)')
    for ax in (a1, a2, a3):
        ax.legend(fontsize=7, loc='upper left', bbox_to_anchor=(1.005, 1.0), borderaxespad=0)
        ax.grid(alpha=0.25)
    by_step = {}
    for step, label in events:
        by_step.setdefault(int(step), []).append(str(label))
    for step, labels in sorted(by_step.items()):
        for ax in (a1, a2, a3):
            ax.axvline(step * ts, color='gray', lw=0.6, alpha=0.6)
        a1.annotate(','.join(labels), (step * ts, 1.0), xycoords=('data', 'axes fraction'),
                    xytext=(0, 2), textcoords='offset points', ha='center', va='bottom',
                    fontsize=7)
    a1.set_title('requests (numbered as in the table) at the grey lines', fontsize=8, pad=12)
    handles = {}
    for i, z in enumerate(zooms):
        ax = fig.add_subplot(gs[3 + i // zcols, i % zcols])
        _zoom_panel(ax, z, run, params, ts)
        for h, lab in zip(*ax.get_legend_handles_labels()):
            key = lab.split(' = ')[0].split(' ')[0] if lab.startswith(('witness', 'u_m')) else lab
            handles.setdefault(key, (h, lab.split(' = ')[0] if lab.startswith('u_m') else
                                     ('witness (counterexample)' if lab.startswith('witness')
                                      else lab)))
    bottom = 0.0
    if zooms:
        fig.legend([h for h, _ in handles.values()], [lab for _, lab in handles.values()],
                   loc='lower center', ncol=len(handles), fontsize=7, frameon=False)
        bottom = 0.035 * 7.5 / (7.5 + 2.9 * zrows)
    fig.tight_layout(rect=(0, bottom, 1, 1))
    return fig


def _zoom_panel(ax, z, run, params, ts):
    env = z.envelope
    t_ms = env.t * 1e3
    upper = z.side == 'upper'
    lim = params.u_max if upper else params.u_min
    sgn = -1.0 if upper else 1.0
    n_show = len(t_ms)
    if z.witness is not None:
        n_show = max(n_show, int(round(z.witness[0] / ts)) + 1)
    t_end = min(max(15.0, t_ms[min(n_show, len(t_ms)) - 1] if n_show else 15.0), 40.0)
    ax.fill_between(t_ms, env.u_lo, env.u_hi, step='post', color='#93b4e8', alpha=0.6,
                    label='predicted U, every V_G')
    ext = env.u_hi if upper else env.u_lo
    ax.step(t_ms, ext, where='post', color='#1d4ed8', lw=1, label='predicted worst case')
    ax.axhline(lim, color='r', lw=1.2, label=f'{"u_max" if upper else "u_min"} = {lim:g} V')
    ax.axhline(lim + sgn * SUGGESTION_MARGIN, color='r', ls=':', lw=1,
               label=f'{SUGGESTION_MARGIN:g} V suggestion margin')
    tr = run.truth
    sel = (tr['step'] >= z.start_step - 3) & (tr['step'] <= z.start_step + t_end / (ts * 1e3))
    applied = None
    if z.kind == 'switch' and sel.any():
        applied = tr['u_mag'][sel]
        ax.plot((tr['step'][sel] - z.start_step) * ts * 1e3, applied, 'k.-', lw=0.7,
                ms=3, label='U applied in the run')
    if z.witness is not None:
        wt, wu, _ = z.witness
        ax.plot(wt * 1e3, wu, marker='X', color='#dc2626', ms=9, ls='none',
                label=f'witness {wu:.2f} V')
    # zoom on the limit: the extreme of the band and the witness must be visible
    near = [lim, lim + sgn * SUGGESTION_MARGIN, float(ext.max() if upper else ext.min())]
    if z.witness is not None:
        near.append(z.witness[1])
    span_lo, span_hi = min(near), max(near)
    pad = max(0.15, 0.15 * (span_hi - span_lo))
    if upper:
        ax.set_ylim(min(span_lo, lim - 0.6) - pad, span_hi + pad)
    else:
        ax.set_ylim(span_lo - pad, max(span_hi, lim + 0.6) + pad)
    ax.set_xlim(-3.0 * ts * 1e3, t_end)
    note = ''
    if applied is not None:
        y0, y1 = ax.get_ylim()
        if applied.max() < y0 or applied.min() > y1:      # V_G was far from its worst
            note = (f'\nU applied {applied.min():.1f}-{applied.max():.1f} V '
                    f'({"below" if applied.max() < y0 else "above"} this view)')
    what = 'switch' if z.kind == 'switch' else 'witness'
    if z.segments > 1:
        what = f'plan of {z.segments} segments'
    ax.set_title(f'#{z.number} {what}, {z.side} limit\nworst-case margin {env.margin:+.3f} V'
                 f'{note}', fontsize=8)
    ax.set_xlabel('time from its first command (ms)', fontsize=8)
    ax.set_ylabel('U (V)', fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.25)
