"""Nodes as separate processes over DDS (real time), and the operator CLI against them."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys

import pytest
from waiting import wait_until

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
        last = {}

        def answered() -> bool:
            last['r'] = _admit('--p', '500', '--q', '0', '--dry-run', '--timeout', '5')
            assert last['r'].returncode != 2 or all(p.poll() is None for p in procs.values()), \
                'a node process died'
            return last['r'].returncode != 2
        wait_until(answered, timeout=30.0, period=0.5)
        r = last['r']
        assert r.returncode == 0, r.stdout + r.stderr
        assert 'ADMITTED' in r.stdout and 'worst-case U' in r.stdout
        assert 'outcome: ADMITTED (dry run): not applied' in r.stdout
        r = _admit('--p', '500', '--q', '0', '--ack-timeout', '10')
        assert r.returncode == 0, r.stdout + r.stderr
        # the final word is the controller's ack: at the step the service scheduled, or (in
        # real time, when that step's measurement came late) at a later step, re-verified
        # from the state measured there (the controller's rule, docs/nodes.md): never earlier
        sched = re.search(r'scheduled for step (\d+)', r.stdout)
        done = re.search(r'outcome: APPLIED by the controller at step (\d+)', r.stdout)
        assert sched and done and int(done.group(1)) >= int(sched.group(1)), r.stdout
        r = _admit('--p', '900', '--q', '100')
        assert r.returncode == 1, r.stdout + r.stderr
        assert 'REJECTED' in r.stdout and 'witness' in r.stdout and 'SUGGESTION' in r.stdout
        assert 'outcome: REJECTED: not applied' in r.stdout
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


def _sigign(pid: int) -> int:
    for line in open(f'/proc/{pid}/status'):
        if line.startswith('SigIgn:'):
            return int(line.split()[1], 16)
    raise AssertionError('no SigIgn line')


def _comm(pid: int) -> str:
    try:
        with open(f'/proc/{pid}/comm') as f:
            return f.read().strip()
    except OSError:
        return ''


def _wait_for(pred, timeout, what):
    assert wait_until(pred, timeout=timeout, period=0.1), what


@pytest.mark.skipif(not os.path.exists('/proc/self/status'), reason='needs /proc')
def test_up_in_the_background_of_a_script_stops_on_sigint(tmp_path):
    """``./run up &`` from a non-interactive shell: SIGINT arrives ignored, yet stops it;
    up reserves its own domain, writes its state file, and admit joins it from there."""
    env = {k: v for k, v in os.environ.items() if k != 'ROS_DOMAIN_ID'}
    env['INV_STATE_DIR'] = str(tmp_path / 'state')
    log = tmp_path / 'up.log'
    script = (f'{sys.executable} -m inv_bringup.up_cli --grid constant > {log} 2>&1 & '
              f'echo $! > {tmp_path / "up.pid"}; sleep 1000 & echo $! > {tmp_path / "ref.pid"}; '
              'wait')
    sh = subprocess.Popen(['sh', '-c', script], env=env)
    try:
        _wait_for(lambda: (tmp_path / 'ref.pid').exists() and
                  (tmp_path / 'ref.pid').read_text().strip(), 10, 'shell did not start')
        ref = int((tmp_path / 'ref.pid').read_text())
        # the premise: a background job of this shell has SIGINT ignored (the shell ignores it
        # in the child between fork and exec: read it once the child runs sleep)
        _wait_for(lambda: _comm(ref) == 'sleep', 10, 'the background sleep did not start')
        assert _sigign(ref) & (1 << (signal.SIGINT - 1)), \
            f'SigIgn of the background job is {_sigign(ref):#x}: SIGINT is not ignored'
        os.kill(ref, signal.SIGTERM)
        up_pid = int((tmp_path / 'up.pid').read_text())
        state = tmp_path / 'state' / 'inverter.json'
        _wait_for(lambda: state.exists() or sh.poll() is not None, 60,
                  'up wrote no state file')
        out = log.read_text()
        import json
        st = json.loads(state.read_text())
        assert st['pid'] == up_pid and st['namespace'] == '/inverter'
        assert st['domain'] != int(os.environ['ROS_DOMAIN_ID'])     # not the test's
        assert f'suite up on ROS domain {st["domain"]}' in out, out
        assert set(st['pids']) == {'sim', 'controller', 'admission'}
        # admit finds the suite through the state file (its own environment has no domain)
        r = subprocess.run([sys.executable, '-m', 'inv_bringup.admit', '--p', '500', '--q', '0',
                            '--dry-run', '--timeout', '10'], env=env, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        assert f'ROS domain {st["domain"]} (from {state}' in r.stdout
        os.kill(up_pid, signal.SIGINT)
        sh.wait(30)
        out = log.read_text()
        assert "suite stopped: {'sim': 0, 'controller': 0, 'admission': 0}" in out, out
        assert out.index('stopping the suite') < out.index('suite stopped')
        assert not state.exists()
        assert all(not os.path.exists(f'/proc/{p}') or
                   open(f'/proc/{p}/stat').read().split()[2] == 'Z'
                   for p in st['pids'].values())
    finally:
        for f in ('up.pid', 'ref.pid'):
            try:
                os.kill(int((tmp_path / f).read_text()), signal.SIGTERM)
            except (OSError, ValueError):
                pass
        try:
            sh.wait(30)
        except subprocess.TimeoutExpired:
            sh.kill()


def test_up_holds_its_domain_and_refuses_a_reserved_one():
    """The domain this test process reserved (conftest) is taken: up must not share it."""
    d = os.environ['ROS_DOMAIN_ID']
    r = subprocess.run([sys.executable, '-m', 'inv_bringup.up_cli', '--domain', d],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f'ROS domain {d} is reserved by another process' in r.stderr
    env = dict(os.environ)          # ROS_DOMAIN_ID set: the same domain, the same refusal
    r = subprocess.run([sys.executable, '-m', 'inv_bringup.up_cli'], env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f'ROS domain {d} is reserved' in r.stderr
