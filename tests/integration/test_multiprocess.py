"""Nodes as separate processes over DDS (real time), and the operator CLI against them."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from inv_bringup.up import node_commands, start, stop

GAIN = (0.08, 0.06, -0.02, 0.16)


def _admit(*args, timeout=20.0):
    return subprocess.run([sys.executable, '-m', 'inv_bringup.admit', *args], capture_output=True,
                          text=True, timeout=timeout)


def test_cli_without_suite_is_an_error():
    r = _admit('--p', '500', '--q', '0', '--timeout', '1')
    assert r.returncode == 2
    assert 'no admission service' in r.stderr


def test_separate_processes_admit_reject_refuse(tmp_path):
    bag = tmp_path / 'up.mcap'
    procs = start(node_commands(gain=GAIN, ts=1e-3, mode='realtime', grid={'kind': 'sine'},
                                record=str(bag)), record_path=str(bag))
    try:
        # wait (bounded) until the admission node has measurements
        deadline = time.monotonic() + 30.0
        while True:
            r = _admit('--p', '500', '--q', '0', '--dry-run', '--timeout', '5')
            if r.returncode != 2 or time.monotonic() > deadline:
                break
            assert all(p.poll() is None for p in procs.values()), 'a node process died'
            time.sleep(0.5)
        assert r.returncode == 0, r.stdout + r.stderr
        assert 'ADMITTED' in r.stdout and 'worst-case U' in r.stdout
        r = _admit('--p', '500', '--q', '0')
        assert r.returncode == 0 and 'scheduled' in r.stdout, r.stdout + r.stderr
        r = _admit('--p', '900', '--q', '100')
        assert r.returncode == 1, r.stdout + r.stderr
        assert 'REJECTED' in r.stdout and 'witness' in r.stdout and 'suggestion' in r.stdout
        r = _admit('--p', 'nan', '--q', '0')
        assert r.returncode == 2 and 'finite' in r.stdout
        assert all(p.poll() is None for p in procs.values()), 'a node process died'
    finally:
        codes = stop(procs)
    assert codes == {'sim': 0, 'controller': 0, 'admission': 0, 'recorder': 0}
    # the recording has the whole run: every step from 0, a command for each, in real time
    import numpy as np
    from inv_bag.bagdata import load_run
    run = load_run(bag)
    steps = np.unique(run.meas['step'])
    missing = np.setdiff1d(np.arange(steps[-1] + 1), steps)
    assert steps[0] == 0 and missing.size == 0, (steps[0], steps[-1], missing[:20], missing.size)
    assert steps[-1] > 1000
    applied = np.unique(run.truth['step'])            # a truth per applied command
    assert np.array_equal(applied, np.arange(applied[-1] + 1)) and applied[-1] >= steps[-1] - 1
    assert np.isin(applied, run.cmd['step']).all()
    assert len(run.decisions) == 4 and len(run.setpoints) == 1
