"""A fleet across hosts: three network namespaces, DDS over UDP between them, and faults.

Host 0 runs the dispatcher and the recorder (and the operator's ``./run admit --fleet``),
hosts 1 and 2 one inverter each (its nodes composed in one process, as ``./run up --fleet``
does), every process in its host's network namespace with UDPv4 only and unicast discovery
to the other hosts (:mod:`inv_bringup.netns`, :mod:`inv_bringup.hosts`). In ``./run test``: a
commit, host 2's link cut between PREPARE and COMMIT, and a commit after it. With every fault
(``./run bench hosts``, about two minutes), on the one running fleet, in order: a commit; host 2's link cut (a commit cannot complete: refused or
compensated, never reported committed) and restored (the next commit applies); host 1's
inverter killed and restarted (the next commit applies once it is back); loss on host 2's
link (a token bucket that drops what exceeds its rate: this kernel has no netem); the
dispatcher killed while a commit is under way and restarted (its recovery aborts what it
does not know). Then the one bag: no limit violation in any inverter's truth, and no
transaction reported committed that is not applied at every inverter.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from inv_bringup import netns

WHY = netns.available()
# alone: it makes and cuts links and a bridge in the root namespace, which the other tests'
# DDS participants on this host see: ./run test runs it after the parallel part, by itself
pytestmark = [pytest.mark.skipif(WHY is not None, reason=f'no network namespaces: {WHY}'),
              pytest.mark.alone]

from inv_bringup.fleet_up import fleet_commands  # noqa: E402
from inv_bringup.hosts import (admit_argv, admit_on, parse_answer, place,  # noqa: E402
                               start_on_hosts, stop_on_hosts)
from inv_core.waiting import wait_until  # noqa: E402
from inv_fleet import load_fleet  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FLEET4 = ROOT / 'ros_ws/src/inv_bringup/scenarios/fleet4.yaml'


def _fleet_file(tmp_path) -> Path:
    data = yaml.safe_load(FLEET4.read_text())
    data['fleet']['inverters'] = data['fleet']['inverters'][:2]
    data['fleet']['ts'] = 0.005      # 200 Hz: a shared 2-core machine; function, not speed
    f = tmp_path / 'fleet2_hosts.yaml'
    f.write_text(yaml.safe_dump(data))
    return f


def _dispatcher_log(tmp_path) -> str:
    f = tmp_path / 'dispatcher.log'
    return f.read_text(errors='replace') if f.exists() else ''


def _admit_in_background(tb, domain, p, q, keys):
    return subprocess.Popen(tb.argv(0, admit_argv(domain, p, q, timeout=30.0, extra=keys)),
                            env=netns.host_env(domain, [tb.address(1), tb.address(2)]),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _switched(tmp_path, answer) -> bool:
    """True once the host clock is past the switch time of the transaction ``answer`` names
    (the dispatcher logs it: 'txn-...: prepare at N inverters, switch at T')."""
    m = re.search(r'transaction (txn-[0-9a-f]+)', answer.verdict)
    assert m, f'no transaction in {answer.verdict!r}'
    t = re.search(re.escape(m.group(1)) + r': prepare at \d+ inverters, switch at ([0-9.]+)',
                  _dispatcher_log(tmp_path))
    assert t, f'{m.group(1)}: no switch time in the dispatcher log'
    return time.time() > float(t.group(1)) + 0.5


def _read_bag(bag, names):
    """Per inverter: truth rows (step, violation, certificate id) and the first command
    under every certificate id ((step, p_ref, q_ref, stamp ns)), read with rosbags."""
    from rosbags.highlevel import AnyReader
    truth = {n: [] for n in names}
    first = {n: {} for n in names}
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections
                 if c.topic.strip('/').split('/')[-1] in ('truth', 'command')
                 and c.topic.strip('/').split('/')[0] in names]
        for conn, _t, raw in reader.messages(connections=conns):
            name, rel = conn.topic.strip('/').split('/')
            m = reader.deserialize(raw, conn.msgtype)
            if rel == 'truth':
                truth[name].append((m.step, m.violation, m.certificate_id))
            elif m.certificate_id not in first[name]:
                st = m.header.stamp
                first[name][m.certificate_id] = (m.step, m.p_ref, m.q_ref,
                                                 st.sec * 1_000_000_000 + st.nanosec)
    return truth, first


@pytest.mark.parametrize('every_fault', [
    False,        # in ./run test: a commit, a link cut between PREPARE and COMMIT, a commit
    pytest.param(True, marks=pytest.mark.bench)])   # ./run bench hosts: every fault
def test_fleet_across_three_namespaces_commits_and_survives_faults(tmp_path, every_fault):
    ros_domain = int(os.environ['ROS_DOMAIN_ID'])
    ffile = _fleet_file(tmp_path)
    fleet = load_fleet(ffile)
    bag = tmp_path / 'hosts.mcap'
    # recovery 'abort' (the default): a restarted dispatcher aborts what it does not know;
    # every commit holds 1 s between PREPARE and COMMIT (fault injection, taken from the
    # 2.5 s commit timeout), the switch 4 s after the start (commit_lead)
    cmds = fleet_commands(fleet, ffile, record=str(bag), processes='inverter',
                          dispatcher_params=[('max_measurement_age', 5.0),
                                             ('hold_before_commit', 1.0),
                                             ('prepare_timeout', 1.5), ('commit_timeout', 2.5),
                                             ('commit_lead', 4.0)])
    assert place(cmds, 3) == {'inv1': 1, 'inv2': 2, 'dispatcher': 0, 'recorder': 0}
    keys = ['--keys', os.environ['INV_KEYS_DIR']]
    answers = []                        # every commit attempt's answer, in order
    in_force = {}                       # the total of the last commit reported committed

    def commit(p, q, **kw):
        a = admit_on(tb, 0, ros_domain, p, q, extra=keys, **kw)
        answers.append(a)
        if a.committed:
            in_force['total'] = (p, q)
        return a

    def certified_again(what):
        last = {}

        def ok():
            last['a'] = a = admit_on(tb, 0, ros_domain, 1000.0, -100.0, dry_run=True,
                                     timeout=10.0)
            assert 'usage:' not in a.stderr, f'{what}: admit failed: {a.stderr}'
            return a.status == 0
        assert wait_until(ok, timeout=240.0, period=1.0), \
            f'{what}: the fleet did not certify a dry run again within 240 s: {last}'

    with netns.Testbed(n=3) as tb:
        t0 = time.monotonic()
        procs = start_on_hosts(tb, cmds, ros_domain, record_path=bag, log_dir=tmp_path)
        try:
            certified_again('start')
            print(f'discovery to the first certified dry run: {time.monotonic() - t0:.2f} s')
            # 1. a commit across hosts
            a = commit(1600.0, -100.0)
            assert a.committed and set(a.shares) == {'inv1', 'inv2'}, a
            assert wait_until(lambda: _switched(tmp_path, a), timeout=60.0, period=0.1)

            if every_fault:
                # 2. host 2's link cut: nothing committed; restored: the next commit applies
                tb.cut(2)
                a = commit(1200.0, -50.0, timeout=20.0)
                assert not a.committed, f'committed with host 2 cut off: {a}'
                tb.restore(2)
                certified_again('link restored')
                a = commit(1400.0, -80.0)
                assert a.committed, f'after the link came back: {a}'
                # past its switch before the next fault (an inverter killed between COMMIT and
                # its switch step misses a committed share: docs/fleet.md section 7)
                assert wait_until(lambda: _switched(tmp_path, a), timeout=60.0, period=0.1)

            # 2b. host 2's link cut between PREPARE and COMMIT (during the hold), restored
            # after the transaction ended: compensated or aborted, never reported committed
            n_held = _dispatcher_log(tmp_path).count('holding')
            client = _admit_in_background(tb, ros_domain, 1250.0, -60.0, keys)
            assert wait_until(lambda: _dispatcher_log(tmp_path).count('holding') > n_held,
                              timeout=120.0, period=0.002), 'the dispatcher never held'
            tb.cut(2)
            out, err = client.communicate(timeout=120)
            a = parse_answer(client.returncode, out, err)
            answers.append(a)
            tb.restore(2)
            print('link cut between PREPARE and COMMIT:', a.verdict)
            assert not a.committed, f'committed with host 2 cut off before COMMIT: {a}'
            certified_again('link restored after the commit phase')

            if not every_fault:      # the fleet works after the fault
                a = commit(1400.0, -80.0)
                assert a.committed, f'after the link came back: {a}'
                assert wait_until(lambda: _switched(tmp_path, a), timeout=60.0, period=0.1)
            if every_fault:
                # 3. host 1's inverter killed and restarted (same command, same host)
                procs['inv1'].kill()
                procs['inv1'].wait(30)
                a = commit(1000.0, -60.0, timeout=20.0)
                assert not a.committed, f'committed with inv1 dead: {a}'
                procs['inv1'] = tb.popen(1, cmds['inv1'], env=netns.host_env(
                    ros_domain, [tb.address(0), tb.address(2)]),
                    stdout=open(tmp_path / 'inv1_restarted.log', 'wb'), stderr=subprocess.STDOUT,
                    start_new_session=True)
                certified_again('inv1 restarted')
                a = commit(900.0, -40.0)
                assert a.committed, f'after inv1 came back: {a}'
                assert wait_until(lambda: _switched(tmp_path, a), timeout=60.0, period=0.1)

                # 4. loss on host 2's link: a token bucket far below DDS's rate drops the excess
                subprocess.run(['tc', 'qdisc', 'add', 'dev', tb.veth(2), 'root', 'tbf', 'rate',
                                '64kbit', 'burst', '4kb', 'limit', '8kb'], check=True)
                try:
                    a = commit(1300.0, -70.0, timeout=20.0)
                    stats = subprocess.run(['tc', '-s', 'qdisc', 'show', 'dev', tb.veth(2)],
                                           capture_output=True, text=True).stdout
                    print('under loss:', a.verdict, '|', ' '.join(stats.split()))
                    assert 'dropped 0,' not in stats, f'the token bucket dropped nothing: {stats}'
                finally:
                    subprocess.run(['tc', 'qdisc', 'del', 'dev', tb.veth(2), 'root'], check=False)
                if a.committed:
                    assert wait_until(lambda: _switched(tmp_path, a), timeout=60.0, period=0.1)
                certified_again('loss removed')

                # 5. the dispatcher killed while a commit is under way, then restarted
                n_held = _dispatcher_log(tmp_path).count('holding')
                client = _admit_in_background(tb, ros_domain, 1100.0, -30.0, keys)
                assert wait_until(lambda: _dispatcher_log(tmp_path).count('holding') > n_held,
                                  timeout=120.0, period=0.002), 'the dispatcher never held'
                procs['dispatcher'].send_signal(signal.SIGKILL)
                procs['dispatcher'].wait(30)
                out, err = client.communicate(timeout=120)
                killed = parse_answer(client.returncode, out, err)
                answers.append(killed)
                assert not killed.committed, f'reported committed by a killed dispatcher: {killed}'
                (tmp_path / 'dispatcher.log').rename(tmp_path / 'dispatcher_killed.log')
                procs['dispatcher'] = tb.popen(0, cmds['dispatcher'], env=netns.host_env(
                    ros_domain, [tb.address(1), tb.address(2)]),
                    stdout=open(tmp_path / 'dispatcher.log', 'wb'), stderr=subprocess.STDOUT,
                    start_new_session=True)
                assert wait_until(lambda: 'recovery:' in _dispatcher_log(tmp_path),
                                  timeout=120.0, period=0.2), \
                    f'the restarted dispatcher did not recover: {_dispatcher_log(tmp_path)[-2000:]}'
                certified_again('dispatcher restarted')
                # whatever the recovery found (the killed transaction's reservations still open:
                # ABORTed; or already expired), nothing of the killed transaction was applied:
                # the fleet is on the total of the last commit reported committed
                a = admit_on(tb, 0, ros_domain, 1000.0, -100.0, dry_run=True)
                assert a.current is not None and all(
                    abs(c - t) < 5.0 for c, t in zip(a.current, in_force['total'])), \
                    f'after the killed commit the fleet is at {a.current}, not {in_force}'
                a = commit(1500.0, -90.0)
                assert a.committed, f'after the dispatcher restarted: {a}'
                assert wait_until(lambda: _switched(tmp_path, a), timeout=60.0, period=0.1)
            assert all(p.poll() is None for p in procs.values()), \
                {k: p.poll() for k, p in procs.items()}
        finally:
            codes = stop_on_hosts(procs)
    bad = {k: c for k, c in codes.items() if c not in (0, -2, 130)}
    assert not bad, f'processes that ended badly (exit status): {bad}'

    truth, first = _read_bag(bag, fleet.names)
    for name, rows in truth.items():
        assert rows, f'{name}: no truth recorded'
        bad_rows = [r for r in rows if r[1]]
        assert not bad_rows, f'{name}: {len(bad_rows)} steps over a limit, first {bad_rows[:3]}'
    for a in answers:
        if a.committed:       # reported committed: applied at every inverter, at its step
            for name, (cid, step) in a.shares.items():
                assert cid in first[name], f'{name}: committed {cid} never commanded ({a.verdict})'
                assert first[name][cid][0] == step, (name, cid, first[name][cid], step)
            stamps = [first[name][cid][3] for name, (cid, _s) in a.shares.items()]
            print(f'{a.verdict[:60]}...: skew of the first commands across hosts '
                  f'{(max(stamps) - min(stamps)) / 1e6:.2f} ms')
    recovery = [ln for ln in _dispatcher_log(tmp_path).splitlines() if 'recovery' in ln]
    print('recovery:', recovery)
    assert recovery, 'the restarted dispatcher logged no recovery'
