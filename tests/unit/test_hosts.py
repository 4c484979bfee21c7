"""The multi-host pieces that need no namespace: placement, the admit answer, names, env."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from inv_bringup import netns
from inv_bringup.hosts import parse_answer, place

ANSWER = """ROS domain 64 (from --domain)
fleet request: P_total = 1600 W, Q_total = -100 var
COMMITTED at every inverter: achievable: every share certified; transaction txn-6ff9b1a5d22f: committed
  current total [0.0, 0.0]; shares total [1600.0, -100.0] (alpha 1.0000 of the segment)
  inverter      P share    Q share      x0 P      x0 Q   margin  its admission
  inv1            837.0      -50.0       0.0       0.0   +0.264  committed (9b1f501f-000002, step 948, U in [105.817, 115.236] V)
  inv2            763.0      -50.0       0.0       0.0   +0.263  committed (94b3fc74-000002, step 991, U in [105.905, 115.237] V)
"""


def test_place_keeps_an_inverters_processes_together_and_the_dispatcher_on_host_0():
    keys = ['inv1/sim', 'inv1/controller', 'inv2/sim', 'inv3', 'dispatcher', 'recorder']
    assert place(keys, 3) == {'inv1/sim': 1, 'inv1/controller': 1, 'inv2/sim': 2, 'inv3': 1,
                              'dispatcher': 0, 'recorder': 0}
    with pytest.raises(ValueError, match='at least 2 hosts'):
        place(keys, 1)


def test_parse_answer_reads_the_verdict_and_every_share():
    a = parse_answer(0, ANSWER, '')
    assert a.committed and a.verdict.startswith('COMMITTED at every inverter')
    assert a.shares == {'inv1': ('9b1f501f-000002', 948), 'inv2': ('94b3fc74-000002', 991)}
    assert a.current == (0.0, 0.0)
    not_applied = parse_answer(1, ANSWER.replace('COMMITTED at every inverter', 'NOT APPLIED'), '')
    assert not not_applied.committed and not_applied.verdict.startswith('NOT APPLIED')
    assert not parse_answer(0, 'ROS domain 3\n', '').committed   # no verdict: not committed


def test_host_env_is_udp_only_with_unicast_peers():
    env = netns.host_env(12, ['10.231.0.2', '10.231.0.3'], {'ROS_LOCALHOST_ONLY': '1'})
    assert env['FASTDDS_BUILTIN_TRANSPORTS'] == 'UDPv4'
    assert env['ROS_STATIC_PEERS'] == env['INV_STATIC_PEERS'] == '10.231.0.2;10.231.0.3'
    assert env['ROS_DOMAIN_ID'] == '12' and 'ROS_LOCALHOST_ONLY' not in env


def test_testbed_names_fit_linux_interface_names():
    tb = netns.Testbed(n=200, owner=4194304)        # the largest pid and host count
    assert len(tb.bridge) <= 15 and len(tb.veth(199)) <= 15 and len(tb._veth(199)[1]) <= 15
    assert tb.address(199) == '10.231.0.200'
    for bad in (0, 201, 2.0):
        with pytest.raises(ValueError, match='1..200 hosts'):
            netns.Testbed(n=bad)


@pytest.mark.skipif(netns.available() is not None, reason=f'{netns.available()}')
def test_a_killed_runs_testbed_is_removed_by_the_next():
    # a process makes a testbed and is killed before it can remove it
    code = ('import os, signal; from inv_bringup import netns; '
            'netns.Testbed(n=2).up(); print(os.getpid(), flush=True); '
            'os.kill(os.getpid(), signal.SIGKILL)')
    r = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                       env=os.environ, timeout=60)
    pid = int(r.stdout.split()[0])
    listed = subprocess.run(['ip', 'netns', 'list'], capture_output=True, text=True).stdout
    assert f'iv{pid}h0' in listed, listed
    gone = netns.remove_stale()
    assert {f'iv{pid}h0', f'iv{pid}h1', f'iv{pid}b0'} <= set(gone), gone
    listed = subprocess.run(['ip', 'netns', 'list'], capture_output=True, text=True).stdout
    links = subprocess.run(['ip', '-o', 'link'], capture_output=True, text=True).stdout
    assert f'iv{pid}' not in listed and f'iv{pid}' not in links
