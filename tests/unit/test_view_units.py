"""The view's ROS-free parts against independent references: the predicted U envelope (a
closed-loop simulation written here from the paper's matrices, swept over V_G), its text
plot, the decimation that keeps extremes, the region outline, the verdicts, and the
figures (one region panel per state, the verdict legend, no overlapping labels, units on
every axis, a zoom per switch/witness with the 0.05 V margin)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.linalg import expm

from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_certificate.trajectory import voltage_envelope

P = PlantParams()
K = np.reshape(DEFAULT_GAIN, (2, 2))


def _simulate(params, x0, segments, gain, ts, vg, n):
    """U_k for V_G held at ``vg`` (V) over every step: the paper's model built here."""
    r, l, w = params.r, params.l, params.omega
    a = np.array([[-r / l, -w], [w, -r / l]])
    b = 1.5 / l * np.eye(2)
    e = np.array([-1.5 / l, 0.0])
    blk = np.zeros((4, 4))
    blk[:2, :2], blk[:2, 2:] = a, np.eye(2)
    mm = expm(blk * ts)
    phi, gam = mm[:2, :2], mm[:2, 2:]
    d = vg * vg
    x = np.array(x0, float)
    out = []
    for k in range(n):
        ref = np.array([s[1] for s in segments if s[0] <= k][-1], float)
        u = -gain @ (x - ref) - np.linalg.solve(b, a @ ref) - np.linalg.solve(b, e * d)
        out.append(np.hypot(*u) / vg)
        x = phi @ x + gam @ (b @ u + e * d)
    return np.array(out)


@pytest.mark.parametrize('x0, segments', [
    ((0.0, 0.0), [(0, (500.0, 0.0))]),
    ((500.0, 0.0), [(0, (3300.0, -525.0))]),
    ((2404.5, -357.1), [(0, (1200.0, 300.0))]),
    ((0.0, 0.0), [(0, (500.0, 0.0)), (7, (2000.0, -300.0)), (19, (4000.0, -900.0))]),
])
def test_envelope_bounds_and_attains_the_simulated_u_over_vg(x0, segments):
    n = 60
    env = voltage_envelope(P, segments, x0, K, ts=DEFAULT_TS, steps=n)
    vgs = np.concatenate([[P.vg_min, P.vg_max], np.linspace(P.vg_min, P.vg_max, 121)])
    sims = np.array([_simulate(P, x0, segments, K, DEFAULT_TS, v, n) for v in vgs])
    assert np.all(sims.min(axis=0) >= env.u_lo - 1e-9)
    assert np.all(sims.max(axis=0) <= env.u_hi + 1e-9)
    # the largest U is at an end point of the V_G interval: attained exactly
    np.testing.assert_allclose(sims[:2].max(axis=0), env.u_hi, rtol=0, atol=1e-9)
    # the smallest is inside or at an end: the dense sweep comes within its resolution
    assert np.all(sims.min(axis=0) - env.u_lo < 2e-3)


def test_envelope_agrees_with_the_certificate():
    from inv_certificate import certify
    for x_ref in ((500.0, 0.0), (2404.5, -357.1), (3300.0, -525.0), (6400.0, -2000.0)):
        c = certify(P, x_ref, (0.0, 0.0), K, ts=DEFAULT_TS, mode='sampled')
        env = voltage_envelope(c.params, [(0, c.x_ref)], c.x0, c.gain, ts=c.ts)
        hi = max(env.u_hi.max(), env.steady_hi)
        lo = min(env.u_lo.min(), env.steady_lo)
        assert hi == pytest.approx(c.u_max_worst, abs=1e-6)
        assert lo == pytest.approx(c.u_min_worst, abs=1e-6)
        assert (env.margin >= 0) == c.admitted


@pytest.mark.parametrize('bad', [[], [(1, (0, 0))], [(0, (0, 0)), (0, (1, 1))],
                                 [(0, (math.nan, 0))], [(0, (1, 2, 3))]])
def test_envelope_refuses_bad_segments(bad):
    with pytest.raises(ValueError):
        voltage_envelope(P, bad, (0, 0), K, ts=DEFAULT_TS)


def test_envelope_refuses_an_unstable_gain():
    with pytest.raises(ValueError, match='stabilise'):
        voltage_envelope(P, [(0, (500, 0))], (0, 0), [[-0.08, -0.06], [0.02, -0.16]], ts=1e-3)


def test_text_plot_marks_crossings_and_limits():
    from inv_view.textplot import text_plot
    ok = text_plot(voltage_envelope(P, [(0, (500, 0))], (0, 0), K, ts=DEFAULT_TS), height=11)
    bad = text_plot(voltage_envelope(P, [(0, (3300, -525))], (500, 0), K, ts=DEFAULT_TS))
    for txt in (ok, bad):
        assert '115.50 V max' in txt and '104.50 V min' in txt
        assert sum(1 for line in txt.splitlines() if line.rstrip().endswith('|')
                   or ' V m' in line) == 11
    assert '!' not in ok and 'LIMIT CROSSED' not in ok and 'margin +0.420 V' in ok
    assert '!' in bad and 'LIMIT CROSSED' in bad


def test_certificate_plot_from_a_message_and_a_bad_one():
    from inv_certificate import certify
    from inv_view.textplot import certificate_plot
    c = certify(P, (500, 0), (0, 0), K, ts=DEFAULT_TS)
    msg = SimpleNamespace(params=SimpleNamespace(**P.as_dict()), x0=list(c.x0),
                          x_ref=list(c.x_ref), gain=list(np.ravel(K)), ts=c.ts)
    assert 'margin +0.420 V' in certificate_plot(msg)
    assert certificate_plot(msg) == certificate_plot(c)
    msg.gain = [-0.08, -0.06, 0.02, -0.16]
    assert certificate_plot(msg).startswith('(no envelope plot:')


def test_window_extremes_against_numpy_with_a_restart():
    from inv_view.derive import WindowExtremes
    rng = np.random.default_rng(3)
    u = rng.uniform(100, 120, 53)
    vg = rng.uniform(105, 115, 53)
    run = np.where(np.arange(53) < 31, 1, 2)
    w = WindowExtremes(10)
    got = []
    for k in range(53):
        got += w.add(k, int(run[k]), u[k], vg[k], bool(u[k] > 115.5), f'c{k}')
    # windows: [0,10) [10,20) [20,30) then 30 closed by the restart, [31,41) [41,51)
    spans = [(0, 10), (10, 20), (20, 30), (30, 31), (31, 41), (41, 51)]
    assert [(g.first_step, g.last_step + 1) for g in got] == spans
    for g, (a, b) in zip(got, spans):
        assert (g.u_lo, g.u_hi) == (u[a:b].min(), u[a:b].max())
        assert (g.vg_lo, g.vg_hi) == (vg[a:b].min(), vg[a:b].max())
        assert g.violations == int(np.sum(u[a:b] > 115.5)) and g.samples == b - a
        assert g.u == u[b - 1] and g.certificate_id == f'c{b - 1}' and g.run_id == run[a]
    with pytest.raises(ValueError):
        WindowExtremes(0)


def test_column_outline_against_a_loop():
    from inv_view.derive import column_outline, region_grid
    pts = region_grid(17, 11)
    mask = np.random.default_rng(1).random(len(pts)) < 0.4
    col, lo, hi = column_outline(pts, mask)
    assert list(col) == sorted(set(pts[:, 0]))
    for j, p in enumerate(col):
        qs = [q for (pp, q), m in zip(pts, mask) if m and pp == p]
        if qs:
            assert (lo[j], hi[j]) == (min(qs), max(qs))
        else:
            assert math.isnan(lo[j]) and math.isnan(hi[j])


@pytest.mark.parametrize('refused, admitted, applied, dry_run, expected', [
    (True, False, False, False, 'refused'), (True, True, True, True, 'refused'),
    (False, False, False, False, 'rejected'), (False, False, False, True, 'rejected'),
    (False, True, True, False, 'applied'), (False, True, False, True, 'dry-run'),
    (False, True, False, False, 'admitted')])
def test_verdict(refused, admitted, applied, dry_run, expected):
    from inv_view.derive import verdict
    assert verdict(refused=refused, admitted=admitted, applied=applied,
                   dry_run=dry_run) == expected


def test_plot_styles_cover_every_verdict():
    from inv_analysis.plots import VERDICT_STYLE
    from inv_view.derive import VERDICTS
    assert set(VERDICT_STYLE) == set(VERDICTS)


def _requests():
    from inv_analysis.plots import RegionRequest
    return [RegionRequest(1, 500, 0, (0.0, 0.0), 'applied'),
            RegionRequest(2, 900, 100, (500.0, 0.0), 'rejected'),
            RegionRequest(3, 3300, -525, (500.0, 0.0), 'rejected'),
            RegionRequest(4, 2404.5, -357.1, (500.2, -0.3), 'applied'),
            RegionRequest(5, math.nan, 0, None, 'refused'),
            RegionRequest(6, 3000, -611, (2404.0, -357.0), 'dry-run', 'steady'),
            RegionRequest(7, 500, 0, (2404.0, -357.0), 'rejected', 'paper'),
            RegionRequest(8, 520, 10, (2404.0, -357.0), 'admitted')]


def test_region_figure_one_panel_per_state_legend_and_no_overlap():
    from inv_analysis.plots import VERDICT_STYLE, region_figure, text_overlaps
    from inv_certificate import achievable_mask
    from inv_certificate.domain import paper_domain
    import matplotlib.pyplot as plt
    fig, panels = region_figure(P, K, DEFAULT_TS, _requests())
    try:
        assert [p[0] for p in panels] == [(0.0, 0.0), (500.0, 0.0), (2404.0, -357.0)]
        for x0, n_ok, n_all in panels:     # each panel's count is its own state's region
            assert n_ok == int(achievable_mask(P, paper_domain(), x0, K, ts=DEFAULT_TS).sum())
        axes = [a for a in fig.axes if a.get_visible()]
        assert len(axes) == 3
        assert 'requests 2, 3, 4' in axes[1].get_title()
        labels = [t.get_text() for t in fig.legends[0].get_texts()]
        for st in VERDICT_STYLE.values():
            assert st['label'] in labels
        assert '#5' in fig._suptitle.get_text()
        texts = [t.get_text() for t in axes[2].texts]
        assert '6 (steady)' in texts and '7 (paper)' in texts and '8' in texts
        assert text_overlaps(fig) == []
        for a in axes:
            for lab in (a.get_xlabel(), a.get_ylabel()):
                assert lab == '' or ('(' in lab and ')' in lab)
        assert axes[0].get_xlabel() == 'P_ref (W)' and axes[0].get_ylabel() == 'Q_ref (var)'
    finally:
        plt.close(fig)


def _run(n=400):
    rng = np.random.default_rng(0)
    steps = np.arange(n)
    vg = rng.uniform(106, 114, n)
    u = rng.uniform(107, 113, n)
    meas = {'step': steps, 'p': np.zeros(n), 'q': np.zeros(n)}
    truth = {'step': steps, 'u_mag': u, 'vg': vg, 'violation': np.zeros(n, bool)}
    cmd = {'step': steps, 'p_ref': np.full(n, 500.0), 'q_ref': np.zeros(n)}
    return SimpleNamespace(meas=meas, truth=truth, cmd=cmd)


def test_timeseries_zooms_units_and_margin():
    from inv_analysis.plots import SUGGESTION_MARGIN, text_overlaps, timeseries_figure, zoom_for
    from inv_certificate import certify
    import matplotlib.pyplot as plt
    adm = certify(P, (2404.5, -357.1), (500, 0), K, ts=DEFAULT_TS)
    rej = certify(P, (3300, -525), (500, 0), K, ts=DEFAULT_TS)
    assert adm.admitted and not rej.admitted and rej.witness.step is not None
    zooms = [zoom_for(4, 'switch', P, adm.x0, adm.x_ref, K, DEFAULT_TS, 100, adm.binding.limit),
             zoom_for(3, 'witness', P, rej.x0, rej.x_ref, K, DEFAULT_TS, 100,
                      rej.witness.limit, (rej.witness.time, rej.witness.u, rej.witness.limit))]
    fig = timeseries_figure(_run(), P, DEFAULT_TS, events=[(100, '3'), (100, '4')], zooms=zooms)
    try:
        axes = fig.axes
        assert len(axes) == 3 + 2
        for a in axes:
            assert '(' in a.get_ylabel() and ')' in a.get_ylabel(), a.get_ylabel()
        assert axes[2].get_xlabel() == 'time (s)'
        assert any('3,4' == t.get_text() for t in axes[0].texts)
        for a, z in zip(axes[3:], zooms):
            assert '(ms)' in a.get_xlabel()
            lines = [ln.get_ydata()[0] for ln in a.get_lines() if len(set(ln.get_ydata())) == 1]
            lim = P.u_max
            assert any(abs(y - lim) < 1e-12 for y in lines)
            assert any(abs(y - (lim - SUGGESTION_MARGIN)) < 1e-12 for y in lines)
            lo, hi = a.get_ylim()          # the margin is resolvable: >= 2 % of the axis
            assert SUGGESTION_MARGIN / (hi - lo) > 0.02
            assert lo < lim - SUGGESTION_MARGIN < lim < hi
            assert a.get_xlim()[1] <= 40.0 + 1e-9
        w = axes[4]
        wx = [ln for ln in w.get_lines() if ln.get_marker() == 'X']
        assert wx and wx[0].get_ydata()[0] == pytest.approx(rej.witness.u)
        lo, hi = w.get_ylim()
        assert lo < rej.witness.u < hi
        assert text_overlaps(fig) == []
    finally:
        plt.close(fig)


# ---------------------------------------------------------------- planned region (plan map)

GAIN_T = (0.08, 0.06, -0.02, 0.16)


def test_subgrid_mask_takes_every_nth_distinct_p_and_q():
    from inv_view.derive import region_grid, subgrid_mask
    pts = region_grid(21, 15)
    ps, qs = sorted(set(pts[:, 0])), sorted(set(pts[:, 1]))
    for stride in (1, 2, 3):
        want = [(p in ps[::stride]) and (q in qs[::stride]) for p, q in pts]
        assert subgrid_mask(pts, stride).tolist() == want
    with pytest.raises(ValueError):
        subgrid_mask(pts, 0)


def test_plan_map_is_the_one_step_region_plus_the_points_a_plan_reaches():
    """one step <= planned <= steady on the evaluated points; each steady-only point is
    planned exactly when plan_transition (called here, point by point) finds a verified
    plan within max_steps; and a planned point's schedule, simulated here over V_G, keeps
    U in the limits."""
    from inv_certificate import certify
    from inv_certificate.plan import plan_transition
    from inv_view.derive import plan_map, region_grid, subgrid_mask
    pts = region_grid(21, 15)
    x0 = (1234.5, -321.0)
    ev = subgrid_mask(pts, 2)
    pm = plan_map(P, pts, x0, GAIN_T, DEFAULT_TS, evaluate=ev, max_steps=10)
    one = np.array([certify(P, x, x0, GAIN_T, ts=DEFAULT_TS).admitted for x in pts])
    st = np.array([certify(P, x, x0, GAIN_T, ts=DEFAULT_TS, mode='steady').admitted
                   for x in pts])
    assert pm.evaluated.tolist() == ev.tolist()
    assert pm.one_step.tolist() == one.tolist() and pm.steady.tolist() == st.tolist()
    assert not np.any(pm.planned & ~ev)
    assert np.all(pm.planned[one & ev]) and not np.any(pm.planned & ~st)
    steady_only = np.flatnonzero(ev & st & ~one)
    assert pm.plans_run == len(steady_only)
    want = {}
    for i in steady_only:
        pl = plan_transition(P, pts[i], x0, GAIN_T, ts=DEFAULT_TS, max_steps=10, suggest=False)
        want[i] = pl.admitted and pl.duration_steps <= 10
    assert {i: bool(pm.planned[i]) for i in steady_only} == want
    # the map is not trivial: more than one step, less than steady
    n_one, n_pl, n_st = (int((m & ev).sum()) for m in (one, pm.planned, st))
    assert 0 < n_one < n_pl < n_st
    # a longer plan horizon can only add points
    pm2 = plan_map(P, pts, x0, GAIN_T, DEFAULT_TS, evaluate=ev, max_steps=1000)
    assert np.all(pm2.planned >= pm.planned) and pm2.planned.sum() > pm.planned.sum()
    # independent check of two planned points: their schedule simulated over V_G
    k = np.reshape(GAIN_T, (2, 2))
    vgs = np.linspace(P.vg_min, P.vg_max, 9)
    for i in [j for j in steady_only if pm.planned[j]][:2]:
        pl = plan_transition(P, pts[i], x0, GAIN_T, ts=DEFAULT_TS, max_steps=10, suggest=False)
        segs = [(s, tuple(r)) for s, r in pl.segments]
        u = np.array([_simulate(P, x0, segs, k, DEFAULT_TS, vg, 400) for vg in vgs])
        assert u.min() >= P.u_min and u.max() <= P.u_max, (pts[i], u.min(), u.max())


def test_plan_map_stops_and_refuses_bad_input():
    from inv_view.derive import plan_map, region_grid
    pts = region_grid(21, 15)
    assert plan_map(P, pts, (0.0, 0.0), GAIN_T, DEFAULT_TS, should_stop=lambda: True) is None
    with pytest.raises(ValueError, match='finite'):
        plan_map(P, pts, (math.nan, 0.0), GAIN_T, DEFAULT_TS)
    with pytest.raises(ValueError, match='one flag per point'):
        plan_map(P, pts, (0.0, 0.0), GAIN_T, DEFAULT_TS, evaluate=[True])
