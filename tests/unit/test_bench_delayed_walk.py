"""The delayed walk of ``./run bench robust`` (``bench_robust.delayed_margins``) against the
one-setpoint reference ``robust_reference.delayed_reference`` (written independently)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / 'tests'))
sys.path.insert(0, str(ROOT / 'bench'))

import bench_robust as br  # noqa: E402
from robust_reference import delayed_reference  # noqa: E402

from inv_core import PlantParams  # noqa: E402
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS  # noqa: E402

P = PlantParams()
K = np.array(DEFAULT_GAIN).reshape(2, 2)
POINTS = np.array([[500.0, 0.0], [3000.0, -611.0], [6800.0, -2200.0], [1200.0, 300.0]])
PLANTS = [(P.r, P.l), (0.7 * P.r, 0.9 * P.l)]
STEPS = 120


def _reference(plant, x_ref):
    """Worst margin of one setpoint over the bench's sequences, U at each sequence's own V_G."""
    a0 = np.array([[-P.r / P.l, -P.omega], [P.omega, -P.r / P.l]])
    w0 = -np.linalg.inv((1.5 / P.l) * np.eye(2)) @ a0 @ x_ref
    seqs, _, _ = br.envelope_sequences(br.DELAY_ENVELOPE, DEFAULT_TS, STEPS, P.vg_min, P.vg_max)
    worst = np.inf
    for seq in seqs:
        _, applied = delayed_reference(plant[0], plant[1], P.omega, DEFAULT_TS, K, x_ref, w0,
                                       np.zeros(2), [seq[0] ** 2, 0.0], seq)
        u = np.hypot(applied[:, 0], applied[:, 1]) / seq
        worst = min(worst, float(np.min(np.minimum(P.u_max - u, u - P.u_min))))
    return worst


@pytest.mark.parametrize('plant', PLANTS)
def test_the_delayed_walk_is_the_reference_on_its_own_sequences(plant):
    got = br.delayed_margins(P.as_dict(), plant, K, DEFAULT_TS, POINTS, np.zeros(2),
                             br.DELAY_ENVELOPE, steps=STEPS, turns=False, steady=False)
    want = np.array([_reference(plant, x) for x in POINTS])
    assert np.allclose(got, want, rtol=0, atol=1e-9), f'walk {got} vs reference {want} (V)'


def test_turning_v_g_only_lowers_the_margin():
    kw = dict(steps=STEPS, steady=False)
    own = br.delayed_margins(P.as_dict(), PLANTS[0], K, DEFAULT_TS, POINTS, np.zeros(2),
                             br.DELAY_ENVELOPE, turns=False, **kw)
    turned = br.delayed_margins(P.as_dict(), PLANTS[0], K, DEFAULT_TS, POINTS, np.zeros(2),
                                br.DELAY_ENVELOPE, turns=True, **kw)
    assert np.all(turned <= own + 1e-12), (turned, own)
    assert np.any(turned < own - 1e-3), f'no turn found a lower margin: {turned} vs {own}'
