"""Suggestions: a target whose steady state itself is inadmissible gets the nearest
steady-admissible point (checked against an independent steady-state map on a grid);
a transient-only rejection keeps the furthest admitted point toward the target."""

from __future__ import annotations

import numpy as np
import pytest

from inv_core import PlantParams, state_matrices
from inv_core.defaults import DEFAULT_GAIN
from inv_admission.admission import Admission, AdmissionConfig
from inv_certificate.certificate import certify

P = PlantParams()
K = np.array(DEFAULT_GAIN, dtype=float).reshape(2, 2)
MARGIN = 0.05
VG = np.linspace(P.vg_min, P.vg_max, 181)


def _steady_ok(pts, margin=MARGIN):
    """Independent steady-state test: w = -B^-1 A x_ref, U(V_G) = |w + [V_G^2, 0]| / V_G on
    a dense V_G grid (the feedforward cancels d), within the limits tightened by margin."""
    A, B, _E = state_matrices(P)
    w = -np.linalg.solve(B, A @ np.asarray(pts, float).T).T          # (N, 2)
    U = np.hypot(w[:, :1] + VG[None, :] ** 2, w[:, 1:2]) / VG[None, :]
    return (U.min(axis=1) >= P.u_min + margin - 1e-6) & (U.max(axis=1) <= P.u_max - margin + 1e-6)


def _admission():
    a = Admission(AdmissionConfig(params=P, gain=tuple(K.ravel()), suggestion_margin=MARGIN),
                  'test')
    a.on_measurement(0, 1, 0.0, 0.0, 110.0, now_s=0.0)
    return a


@pytest.mark.parametrize('target', [(3000.0, 5000.0), (900.0, 100.0), (-2500.0, 800.0)])
def test_steady_inadmissible_target_gets_the_nearest_steady_admissible_point(target):
    assert not _steady_ok([target], margin=0.0)[0]
    out = _admission().request(*target, dry_run=True)
    assert not out.admitted and 'steady state' in out.error and 'itself is inadmissible' in out.error
    s = np.array(out.suggestion)
    assert _steady_ok([s])[0]
    d = float(np.hypot(*(s - target)))
    # no point of an independent grid around the target is steady-admissible and clearly nearer
    h = 5.0 if d < 500 else 20.0
    g = np.arange(-d, d + h, h)
    pts = np.array(target) + np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    pts = pts[np.hypot(*(pts - target).T) < d - 2 * h]
    assert not _steady_ok(pts, margin=MARGIN + 1e-3).any()
    # asking for the suggestion is not a chain: it is steady-admissible itself
    again = _admission().request(*s, dry_run=True)
    assert 'itself is inadmissible' not in again.error


def test_transient_only_rejection_keeps_the_segment_suggestion():
    a = _admission()
    target = (3350.0, -650.0)
    assert _steady_ok([target], margin=0.0)[0]
    a.on_measurement(1, 1, -2000.0, 1500.0, 110.0, now_s=0.0)    # a state it fails from
    out = a.request(*target, dry_run=True)
    assert not out.admitted, f'{target} is admitted from the predicted state: the case tests nothing'
    assert 'itself is inadmissible' not in out.error
    s = np.array(out.suggestion)
    # on the segment from the setpoint in force (the origin) toward the target
    cross = s[0] * target[1] - s[1] * target[0]
    assert abs(cross) <= 1e-6 * np.hypot(*target) * np.hypot(*s) + 1e-6
    assert certify(P, s, a.predict(out.start_step), K).admitted


@pytest.mark.parametrize('mode', ['continuous', 'steady', 'paper'])
def test_only_a_proof_of_the_loop_that_runs_is_scheduled(mode):
    """Issue 9 item 3: [1150, -75] is admitted by mode continuous but the sampled loop
    (independent simulation, worst V_G per step) crosses 115.5 V: never scheduled."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from test_gain_change import _worst_excursion
    target = (1150.0, -75.0)
    a = _admission()
    out = a.request(*target, mode=mode)
    if mode == 'continuous':
        assert out.admitted and _worst_excursion((0.0, 0.0), target, K) > 1e-3
    assert not out.scheduled and a.schedule.entries == []
    if out.admitted:
        assert 'not a proof for the loop that runs' in out.error and 'not scheduled' in out.error
    sampled = _admission().request(*target)
    assert not sampled.admitted and not sampled.scheduled
