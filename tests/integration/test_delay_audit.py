"""A run with one period of computation delay audits clean, and a delay the recording does
not show is caught (issue 22, item 4: the bag says which model was proved; the audit
re-checks what really happened).

In-process suite, lockstep, every node with ``control.delay = 1`` under a grid envelope and
a V_G random walk that honours it; recorded, then ``./run replay --audit`` on the bag. With
the delay the command computed at step k acts over step k + 1: the audit must take the
simulator's recorded delay (its ``/diagnostics``) as the loop on time, not as late commands.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

rclpy = pytest.importorskip('rclpy')

from inv_bag.audit import audit  # noqa: E402
from inv_bag.bagdata import load_run  # noqa: E402
from inv_bringup.suite import Suite, SuiteConfig  # noqa: E402

ENV = {'rate': 100.0, 'measurement_error': 0.05}
GRID = {'kind': 'random_walk', 'vg': 110.0, 'sigma': 0.05, 'seed': 4}


def test_a_delayed_run_audits_clean_and_its_delay_is_read_from_the_recording(ros_context,
                                                                            tmp_path):
    bag = tmp_path / 'delay.mcap'
    cfg = SuiteConfig(model={'control.delay': 1}, envelope=ENV, grid=GRID, record=str(bag))
    with Suite(cfg, context=ros_context) as s:
        s.run_to(50)
        r = s.request(1000.0, -100.0)
        assert r.admitted and r.scheduled and r.certificate.delay == 1, \
            r.error or r.certificate.reason
        s.run_to(600)
    a = subprocess.run([sys.executable, '-m', 'inv_bag.replay', str(bag), '--audit'],
                       capture_output=True, text=True, timeout=300)
    assert a.returncode == 0 and 'audit: PASSED' in a.stdout, a.stdout[-3000:] + a.stderr[-2000:]
    assert '0 late' in a.stdout, a.stdout[-3000:]
    # the same data read as an undelayed loop: every step whose command changed is "late"
    run = load_run(str(bag))
    run.diagnostics = [d for d in run.diagnostics if 'delay' not in d['values']]
    rep = audit(run)
    assert rep.late_steps > 100, f'without the recorded delay only {rep.late_steps} late steps'
