"""./run admit against a stand-in admission service (one rclpy node in the test): with
--json stdout is one JSON object and nothing else; a one-step rejection whose steady state is
admissible points to --plan; admit --fleet with no fleet gives up quickly, saying so."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from inv_bringup.names import suite_names
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN

TARGET = (8000.0, -3000.0)      # steady-admissible, rejected as one step from the origin


def _certified_response(p, q):
    from inv_certificate.certificate import certify
    from inv_interfaces.srv import RequestSetpoint
    from inv_ros.conversions import certificate_to_msg
    cert = certify(PlantParams(), (p, q), (0.0, 0.0), np.reshape(DEFAULT_GAIN, (2, 2)),
                   mode="sampled")
    r = RequestSetpoint.Response()
    r.admitted = bool(cert.admitted)
    certificate_to_msg(cert, r.certificate, cert_id='test-000001', start_step=20)
    return r


@pytest.fixture
def stand_in_admission(ros_context):
    """A RequestSetpoint service at the suite's name answering with the real certificate
    of the request from the origin (never scheduling anything)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from inv_interfaces.srv import RequestSetpoint
    node = rclpy.create_node('stand_in_admission', context=ros_context)

    def on_request(req, _resp):
        if not (np.isfinite(req.p_ref) and np.isfinite(req.q_ref)):   # as the node refuses
            r = RequestSetpoint.Response()
            r.refused, r.error = True, f'P_ref must be a finite number, got {req.p_ref}'
            return r
        return _certified_response(req.p_ref, req.q_ref)
    node.create_service(RequestSetpoint, suite_names('/inverter')['request_setpoint'],
                        on_request)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.05)
    th = threading.Thread(target=spin, daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(timeout=5)
        ex.shutdown()
        node.destroy_node()


def _admit(*args, timeout=60.0):
    return subprocess.run([sys.executable, '-m', 'inv_bringup.admit', '--domain',
                           os.environ['ROS_DOMAIN_ID'], *args], capture_output=True, text=True,
                          timeout=timeout)


def test_json_is_the_only_thing_on_stdout(stand_in_admission):
    r = _admit('--p', '500', '--q', '0', '--dry-run', '--json', '--timeout', '20')
    assert r.returncode == 0, f'exit {r.returncode}: {r.stdout[-500:]} {r.stderr[-500:]}'
    try:
        got = json.loads(r.stdout)
    except ValueError as exc:
        raise AssertionError(f'stdout is not one JSON document ({exc}): {r.stdout[:600]!r}')
    assert got['admitted'] is True and got['exit_status'] == 0, got
    assert got['certificate']['id'] == 'test-000001', got['certificate']
    assert got['outcome'] == 'outcome: ADMITTED (dry run): not applied', got['outcome']
    # the human lines are still there, on stderr
    assert 'ADMITTED' in r.stderr and 'ROS domain' in r.stderr, r.stderr[-600:]


def test_json_of_a_refused_request_is_strict_json(stand_in_admission):
    r = _admit('--p', 'nan', '--q', '0', '--dry-run', '--json', '--timeout', '20')
    try:       # strict: NaN and infinity are not JSON (jq refuses them)
        got = json.loads(r.stdout, parse_constant=lambda c: (_ for _ in ()).throw(
            ValueError(f'non-JSON constant {c}')))
    except ValueError as exc:
        raise AssertionError(f'stdout is not strict JSON ({exc}): {r.stdout[:600]!r}')
    assert got['request']['p_ref'] is None and got['exit_status'] == r.returncode == 2, got
    assert got['refused'] is True and 'finite' in got['error'], got


def test_json_of_an_error_is_json_too(tmp_path):
    r = _admit('--p', '500', '--q', '0', '--json', '--timeout', '1', '--service',
               '/nobody/request_setpoint')
    got = json.loads(r.stdout)
    assert r.returncode == 2 and got['exit_status'] == 2, (r.returncode, got)
    assert 'no admission service' in got['error'] and 'no admission service' in r.stderr, got


def test_a_rejection_a_plan_may_reach_points_to_plan(stand_in_admission):
    r = _admit('--p', str(TARGET[0]), '--q', str(TARGET[1]), '--dry-run', '--timeout', '20')
    assert r.returncode == 1, f'exit {r.returncode}: {r.stdout[-500:]} {r.stderr[-500:]}'
    assert 'REJECTED' in r.stdout and '--plan' in r.stdout, \
        f'the rejection of a steady-admissible target does not mention --plan:\n{r.stdout}'
    # a target whose steady state is itself outside the limits: no plan hint
    r = _admit('--p', '900', '--q', '100', '--dry-run', '--timeout', '20')
    assert r.returncode == 1 and '--plan' not in r.stdout, r.stdout


def test_fleet_admit_without_a_fleet_says_so_quickly(tmp_path):
    env = dict(os.environ, INV_STATE_DIR=str(tmp_path))      # no ./run up --fleet state
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, '-m', 'inv_bringup.admit', '--fleet', '--p', '100',
                        '--q', '0', '--dry-run'], capture_output=True, text=True, timeout=60,
                       env=env)
    took = time.monotonic() - t0
    assert r.returncode == 2, f'exit {r.returncode}: {r.stdout} {r.stderr}'
    assert 'no fleet' in r.stderr and './run up --fleet' in r.stderr, r.stderr
    assert 'waiting up to' in r.stderr, f'it does not say what it waits for: {r.stderr}'
    assert took < 20.0, f'took {took:.1f} s to give up (the default timeout is 30 s)'
