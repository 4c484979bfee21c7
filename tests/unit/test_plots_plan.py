"""The demo's figures show what was proved: a plan's zoom draws the plan's envelope (its
certificate's U range), not the one-step transition to its target; the region figure names
requests outside the domain it computes."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip('matplotlib')

from inv_analysis.plots import (RegionRequest, in_drawn_domain, region_figure,  # noqa: E402
                                zoom_for)
from inv_certificate.plan import plan_transition  # noqa: E402
from inv_core import PlantParams  # noqa: E402
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS  # noqa: E402

P = PlantParams()
K = np.reshape(DEFAULT_GAIN, (2, 2))
X0 = (2404.0, -357.0)          # the demo's state at request 10
TARGET = (8000.0, -3000.0)     # steady-admissible, reached with a plan only


@pytest.fixture(scope='module')
def plan():
    pl = plan_transition(P, TARGET, X0, K, ts=DEFAULT_TS, suggest=False)
    assert pl.status == 'planned' and len(pl.segments) > 1, (pl.status, pl.reason)
    return pl


def test_the_plan_zoom_draws_the_plan_envelope_its_certificate_proved(plan):
    c = plan.certificate
    z = zoom_for(10, 'switch', P, X0, TARGET, K, DEFAULT_TS, 3000, 'upper',
                 segments=plan.segments)
    assert z.segments == len(plan.segments)
    # the drawn worst case is the certified one (the figure showed 116.6 V, margin -1.108 V)
    assert float(z.envelope.u_hi.max()) == pytest.approx(float(c.u_max_worst), abs=1e-6), \
        f'drawn max {z.envelope.u_hi.max():.6f} V, certificate {c.u_max_worst:.6f} V'
    assert float(z.envelope.u_lo.min()) == pytest.approx(float(c.u_min_worst), abs=1e-6)
    assert z.envelope.margin >= 0.0 and z.envelope.u_hi.max() <= P.u_max, z.envelope.margin
    # without the plan the same request draws the one-step transient, above u_max
    one = zoom_for(10, 'switch', P, X0, TARGET, K, DEFAULT_TS, 3000, 'upper')
    assert one.envelope.u_hi.max() > P.u_max and one.envelope.margin < 0


@pytest.mark.parametrize('p, q, inside', [
    (500.0, 0.0, True), (7000.0, -2200.0, True), (8000.0, -3000.0, False),
    (1200.0, 300.0, False), (0.0, 0.0, False), (float('nan'), 0.0, False)])
def test_in_drawn_domain_is_the_paper_domain(p, q, inside):
    from inv_certificate.domain import paper_domain
    assert in_drawn_domain(p, q) is inside
    if inside:     # agrees with the computed grid's hull
        pts = paper_domain()
        assert pts[:, 0].min() <= p <= pts[:, 0].max() and pts[:, 1].min() <= q <= pts[:, 1].max()


def test_region_panel_names_requests_outside_its_domain():
    import matplotlib.pyplot as plt
    reqs = [RegionRequest(9, *TARGET, X0, 'rejected'),
            RegionRequest(6, 3000.0, -611.0, X0, 'dry-run', mode='steady')]
    fig, _ = region_figure(P, K, DEFAULT_TS, reqs)
    try:
        title = fig.axes[0].get_title()
        assert '#9: outside the computed domain' in title and '#6' not in title.split('\n')[-1], title
    finally:
        plt.close(fig)
