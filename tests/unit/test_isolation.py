"""Where a command runs: domain reservations, the up state file, admit's final outcome."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from types import SimpleNamespace

import pytest

from inv_bringup import isolation as iso
from inv_bringup.admit import EXIT_ADMITTED, EXIT_ERROR, EXIT_REJECTED, format_outcome


def test_a_reserved_domain_is_exclusive_until_released():
    with iso.DomainReservation() as d:
        assert 1 <= d <= 100
        # the port scheme of domain_coordinator: another process probing it sees it taken
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        with pytest.raises(OSError):
            s.bind(('', iso.PORT_BASE + d))
        s.close()
        with pytest.raises(iso.DomainBusy, match=f'ROS domain {d} is reserved'):
            iso.DomainReservation(d).acquire()
        with iso.DomainReservation() as other:
            assert other != d
    with iso.DomainReservation(d) as again:          # released: free again
        assert again == d


def test_the_test_process_domain_is_held():
    """conftest reserved ROS_DOMAIN_ID for this process: nobody else may take it."""
    d = int(os.environ['ROS_DOMAIN_ID'])
    with pytest.raises(iso.DomainBusy):
        iso.DomainReservation(d).acquire()


@pytest.mark.parametrize('bad', [-1, 233, 1.5, True, '3'])
def test_bad_domain_ids_are_refused(bad):
    with pytest.raises(ValueError, match='not an integer in 0..232'):
        iso.DomainReservation(bad)


def test_isolate_env_sets_domain_and_localhost():
    env = {'ROS_STATIC_PEERS': 'x', 'ROS_LOCALHOST_ONLY': '1'}
    iso.isolate_env(42, env)
    assert env == {'ROS_DOMAIN_ID': '42', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}


def test_isolate_env_keeps_only_the_suites_own_static_peers():
    env = {'ROS_STATIC_PEERS': 'x', 'INV_STATIC_PEERS': '10.0.0.2;10.0.0.3'}
    iso.isolate_env(7, env)
    assert env['ROS_STATIC_PEERS'] == '10.0.0.2;10.0.0.3', env
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST', env


def test_state_file_round_trip_and_precedence(tmp_path, monkeypatch):
    monkeypatch.setenv('INV_STATE_DIR', str(tmp_path))
    monkeypatch.delenv('ROS_DOMAIN_ID', raising=False)
    path = iso.state_path('/inv2')
    assert path == tmp_path / 'inv2.json'
    assert iso.state_path('/a/b').name == 'a_b.json'
    # nothing there: default domain 0, said so
    d, ns, why = iso.resolve_join(None, '/inv2', None)
    assert (d, ns) == (0, '/inv2') and 'default' in why
    monkeypatch.setenv('ROS_DOMAIN_ID', '17')
    assert iso.resolve_join(None, '/inv2', None)[:2] == (17, '/inv2')
    # a live up: its state wins over ROS_DOMAIN_ID; --domain wins over both
    iso.write_state(path, {'domain': 55, 'namespace': '/inv2', 'pid': os.getpid()})
    d, ns, why = iso.resolve_join(None, '/inv2', None)
    assert (d, ns) == (55, '/inv2') and str(path) in why
    assert iso.resolve_join(9, '/inv2', None)[0] == 9
    # a dead up's state is ignored
    p = subprocess.Popen([sys.executable, '-c', 'pass'])
    p.wait()
    iso.write_state(path, {'domain': 55, 'namespace': '/inv2', 'pid': p.pid})
    assert iso.resolve_join(None, '/inv2', None)[0] == 17
    with pytest.raises(ValueError, match='no running ./run up'):
        iso.resolve_join(None, '/inv2', str(path))
    # only its owner removes it
    iso.write_state(path, {'domain': 55, 'namespace': '/inv2', 'pid': os.getpid()})
    iso.remove_state(path, os.getpid() + 1)
    assert path.exists()
    iso.remove_state(path, os.getpid())
    assert not path.exists()


@pytest.mark.parametrize('text', ['not json', '{"domain": "5", "namespace": "/a", "pid": 1}',
                                  '{"namespace": "/a"}', '[]'])
def test_a_broken_state_file_is_named(tmp_path, text):
    f = tmp_path / 'x.json'
    f.write_text(text)
    with pytest.raises(ValueError, match='is not a ./run up state file'):
        iso.read_state(f)


def _resp(**kw):
    cert = SimpleNamespace(id='c-7', start_step=120)
    base = dict(refused=False, error='', admitted=True, scheduled=True, certificate=cert)
    base.update(kw)
    return SimpleNamespace(**base)


def _ack(accepted, step=120, reason=''):
    return SimpleNamespace(accepted=accepted, applied_step=step, reason=reason,
                           certificate_id='c-7')


@pytest.mark.parametrize('resp, dry, ack, code, needle', [
    (_resp(), False, _ack(True), EXIT_ADMITTED, 'APPLIED by the controller at step 120'),
    (_resp(), False, _ack(False, reason='not from its pairing'), EXIT_REJECTED,
     'REFUSED by the controller: not from its pairing'),
    (_resp(), False, None, EXIT_ERROR, 'no ack from the controller within 2.5 s'),
    (_resp(scheduled=False), True, None, EXIT_ADMITTED, 'ADMITTED (dry run): not applied'),
    (_resp(scheduled=False, error='mode continuous is not a proof'), False, None,
     EXIT_REJECTED, 'NOT APPLIED (not sent to the controller): mode continuous'),
    (_resp(admitted=False, scheduled=False), False, None, EXIT_REJECTED, 'REJECTED'),
    (_resp(refused=True, admitted=False, scheduled=False, error='P_ref must be finite'), False,
     None, EXIT_ERROR, 'REFUSED by the admission node: P_ref must be finite'),
])
def test_admit_final_outcome_and_exit_status(resp, dry, ack, code, needle):
    line, got = format_outcome(resp, dry, ack, 2.5)
    assert got == code and needle in line, line


def test_admit_reads_the_state_file_and_prints_the_domain(tmp_path):
    """Against a state file of a live process (this one) with no suite behind it: admit
    looks on that domain, says so, and fails with exit 2 after its timeout."""
    with iso.DomainReservation() as d:
        state = tmp_path / 's.json'
        iso.write_state(state, {'domain': d, 'namespace': '/inverter', 'pid': os.getpid()})
        r = subprocess.run([sys.executable, '-m', 'inv_bringup.admit', '--p', '1', '--q', '0',
                            '--state', str(state), '--timeout', '0.5'],
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert f'ROS domain {d} (from {state}' in r.stdout
    assert f'on ROS domain {d}' in r.stderr and 'no admission service' in r.stderr
    assert json.loads(state.read_text())['domain'] == d


@pytest.mark.parametrize('args, needle', [
    (['--ack-timeout', '0'], '--ack-timeout must be in'),
    (['--timeout', 'nan'], '--timeout must be in'),
    (['--namespace', '/9bad'], 'is not a ROS namespace'),
])
def test_admit_bad_options_are_errors(args, needle):
    r = subprocess.run([sys.executable, '-m', 'inv_bringup.admit', '--p', '1', '--q', '0',
                        *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and needle in r.stderr, r.stderr
