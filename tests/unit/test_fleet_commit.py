"""The dispatcher's two-phase commit, driven by fake inverters on a simulated clock.

A fake inverter keeps what an admission would: the setpoint in force (always a
certified one: the old setpoint, its reserved share once committed, or a
certified restore), a reservation that expires at its deadline by itself, and
a behaviour (answer, refuse or stay silent per operation)."""

from __future__ import annotations

import random

import pytest

from inv_fleet.commit import (ABORT, COMMIT, PREPARE, RESTORE, Action, Transaction,
                              recovery_actions)

LATENCY = 0.004     # s, one way
TICK = 0.005        # s


class FakeInverter:
    def __init__(self, name, previous, behaviour=None):
        self.name = name
        self.setpoint = tuple(previous)          # in force, certified
        self.previous = tuple(previous)
        self.reservation = None                  # (txn, share, deadline)
        self.txn_of_setpoint = None
        self.behaviour = behaviour or {}         # op -> 'ok' | 'refuse' | 'silent'
        self.history = [tuple(previous)]

    def expire(self, now):
        if self.reservation is not None and now > self.reservation[2]:
            self.reservation = None

    def handle(self, a: Action, now):
        """(ok, reason) or None for silence."""
        self.expire(now)
        how = self.behaviour.get(a.op, 'ok')
        if how == 'silent':
            return None
        if a.op == PREPARE:
            if how == 'refuse':
                return False, 'state moved off the prediction'
            self.reservation = (a.txn_id, (a.p, a.q), a.deadline)
            return True, ''
        if a.op == COMMIT:
            if how == 'refuse':
                return False, 'gain changed since the reservation'
            if self.reservation is None or self.reservation[0] != a.txn_id:
                return False, 'no reservation (expired)'
            self.previous = self.setpoint
            self.setpoint = self.reservation[1]
            self.txn_of_setpoint = a.txn_id
            self.reservation = None
            self.history.append(self.setpoint)
            return True, ''
        if a.op == ABORT:
            if self.reservation is not None and self.reservation[0] == a.txn_id:
                self.reservation = None
            return True, ''
        if a.op == RESTORE:
            if how == 'refuse':
                return False, 'the previous setpoint is not certified from the state now'
            self.setpoint = (a.p, a.q)
            self.txn_of_setpoint = None
            self.history.append(self.setpoint)
            return True, ''
        raise AssertionError(a.op)


def run(txn: Transaction, invs: dict, *, crash_after=None, horizon=2.0):
    """Deliver actions with latency, tick the clock; optionally drop the dispatcher."""
    now = txn.now
    queue = []                     # (time, kind, payload)
    for a in txn.start():
        queue.append((now + LATENCY, 'deliver', a))
    sent = 0
    while now < txn.now + horizon:
        now = round(now + TICK / 5, 9)
        for inv in invs.values():
            inv.expire(now)
        due = sorted([e for e in queue if e[0] <= now], key=lambda e: e[0])
        queue = [e for e in queue if e[0] > now]
        for _t, kind, payload in due:
            if kind == 'deliver':
                sent += 1
                if crash_after is not None and sent > crash_after:
                    continue                       # the dispatcher died: nothing more goes out
                ans = invs[payload.inverter].handle(payload, now)
                if ans is not None:
                    queue.append((now + LATENCY, 'reply', (payload, ans)))
            elif crash_after is None or sent <= crash_after:
                a, (ok, reason) = payload
                for b in txn.on_reply(a.inverter, a.op, ok, reason, now):
                    queue.append((now + LATENCY, 'deliver', b))
        if crash_after is None or sent <= crash_after:
            for b in txn.on_tick(now):
                queue.append((now + LATENCY, 'deliver', b))
        if txn.done and not queue:
            break
    return now


def _fleet(behaviours=None):
    behaviours = behaviours or {}
    names = ['inv1', 'inv2', 'inv3']
    prev = {n: (100.0 * i, 0.0) for i, n in enumerate(names)}
    shares = {n: (500.0 + 10 * i, -20.0) for i, n in enumerate(names)}
    invs = {n: FakeInverter(n, prev[n], behaviours.get(n)) for n in names}
    return names, prev, shares, invs


def _txn(shares, prev, now=1000.0):
    return Transaction('t1', shares, prev, now, lead=0.2, prepare_timeout=0.05,
                       commit_timeout=0.05, restore_timeout=0.1)


def test_all_answer_ok_commits_everywhere():
    names, prev, shares, invs = _fleet()
    t = _txn(shares, prev)
    end = run(t, invs)
    assert t.phase == 'committed'
    assert all(invs[n].setpoint == shares[n] for n in names)
    assert end <= t.end_bound + TICK


@pytest.mark.parametrize('how', ['refuse', 'silent'])
def test_refusal_or_silence_at_prepare_aborts_and_applies_nothing(how):
    names, prev, shares, invs = _fleet({'inv2': {PREPARE: how}})
    t = _txn(shares, prev)
    end = run(t, invs)
    assert t.phase == 'aborted'
    assert all(invs[n].setpoint == prev[n] for n in names)
    assert all(len(invs[n].history) == 1 for n in names)      # nothing applied, ever
    assert all(invs[n].reservation is None for n in names)   # released or expired
    assert t.states()['inv2'][0] == 'refused'
    assert end <= t.end_bound + TICK


@pytest.mark.parametrize('how', ['refuse', 'silent'])
def test_failure_at_commit_restores_every_other_inverter(how):
    names, prev, shares, invs = _fleet({'inv3': {COMMIT: how}})
    t = _txn(shares, prev)
    end = run(t, invs)
    assert t.phase == 'compensated', t.log
    for n in names:
        assert invs[n].setpoint == prev[n], n
    # the ones that applied the share went back; the failing one never applied it
    assert invs['inv1'].history == [prev['inv1'], shares['inv1'], prev['inv1']]
    assert shares['inv3'] not in invs['inv3'].history or how == 'silent'
    assert end <= t.end_bound + TICK


def test_restore_refused_is_partial_and_keeps_a_certified_share():
    names, prev, shares, invs = _fleet({'inv3': {COMMIT: 'refuse'},
                                        'inv1': {RESTORE: 'refuse'}})
    t = _txn(shares, prev)
    run(t, invs)
    assert t.phase == 'partial'
    assert invs['inv1'].setpoint == shares['inv1']           # its certified share
    assert invs['inv2'].setpoint == prev['inv2']
    assert t.states()['inv1'][0] == 'restore_refused'


def test_dispatcher_dies_after_prepare_reservations_expire_by_themselves():
    names, prev, shares, invs = _fleet()
    t = _txn(shares, prev)
    run(t, invs, crash_after=3)            # the three PREPAREs went out, nothing else
    assert all(invs[n].setpoint == prev[n] for n in names)
    assert all(invs[n].reservation is None for n in names)   # expired at the deadline
    # a restarted dispatcher finds nothing to clean up
    st = {n: {'state': 'idle', 'txn_id': '', 'previous': prev[n]} for n in names}
    assert recovery_actions(st) == []


def test_dispatcher_dies_mid_commit_recovery_restores_the_committed():
    names, prev, shares, invs = _fleet()
    t = _txn(shares, prev)
    run(t, invs, crash_after=4)            # 3 PREPAREs and one COMMIT delivered
    committed = [n for n in names if invs[n].txn_of_setpoint == 't1']
    assert len(committed) == 1
    st = {}
    for n in names:
        inv = invs[n]
        if inv.txn_of_setpoint == 't1':
            st[n] = {'state': 'committed', 'txn_id': 't1', 'previous': inv.previous}
        elif inv.reservation is not None:
            st[n] = {'state': 'reserved', 'txn_id': 't1', 'previous': inv.setpoint}
        else:
            st[n] = {'state': 'idle', 'txn_id': '', 'previous': inv.setpoint}
    acts = recovery_actions(st)
    assert [(a.inverter, a.op) for a in acts if a.op == RESTORE] == [(committed[0], RESTORE)]
    for a in acts:
        invs[a.inverter].handle(a, t.now + 1.0)
    assert all(invs[n].setpoint == prev[n] for n in names)


def test_recovery_leaves_a_complete_or_live_transaction_alone():
    st = {n: {'state': 'committed', 'txn_id': 'tx', 'previous': (0.0, 0.0)}
          for n in ('a', 'b')}
    assert recovery_actions(st) == []
    st['b'] = {'state': 'reserved', 'txn_id': 'tx', 'previous': (0.0, 0.0)}
    assert recovery_actions(st, txn_id_alive='tx') == []
    got = recovery_actions(st)
    assert {(a.inverter, a.op) for a in got} == {('a', RESTORE), ('b', ABORT)}
    st['b'] = None                          # did not answer: not known to be complete
    assert [(a.inverter, a.op) for a in recovery_actions(
        {'a': {'state': 'committed', 'txn_id': 'tx', 'previous': (1.0, 2.0)}, 'b': None})] \
        == [('a', RESTORE)]


def test_late_forged_and_unknown_replies_change_nothing():
    names, prev, shares, invs = _fleet()
    t = _txn(shares, prev)
    acts = t.start()
    assert {a.op for a in acts} == {PREPARE}
    assert t.on_reply('intruder', PREPARE, True, '', t.now) == []
    assert t.on_reply('inv1', COMMIT, True, '', t.now) == []       # wrong phase
    assert t.phase == 'preparing'
    for n in names:
        t.on_reply(n, PREPARE, True, '', t.now + 0.01)
    assert t.phase == 'committing'
    assert t.on_reply('inv1', PREPARE, False, 'late', t.now + 0.02) == []
    assert t.phase == 'committing'


def test_configuration_is_checked():
    with pytest.raises(ValueError, match='lead'):
        Transaction('t', {'a': (0, 0)}, {'a': (0, 0)}, 0.0, lead=0.05)
    with pytest.raises(ValueError, match='same'):
        Transaction('t', {'a': (0, 0)}, {'b': (0, 0)}, 0.0)
    with pytest.raises(ValueError, match='> 0'):
        Transaction('t', {'a': (0, 0)}, {'a': (0, 0)}, 0.0, commit_timeout=0.0)


BEHAVIOURS = [{}, {PREPARE: 'refuse'}, {PREPARE: 'silent'}, {COMMIT: 'refuse'},
              {COMMIT: 'silent'}, {RESTORE: 'refuse'}, {RESTORE: 'silent'},
              {COMMIT: 'refuse', RESTORE: 'refuse'}]


@pytest.mark.parametrize('seed', range(40))
def test_random_faults_end_in_bounded_time_on_certified_setpoints(seed):
    """Whatever the inverters do: final within the bound; every inverter on its old
    setpoint or its share (both certified); committed means every share applied;
    aborted means nothing applied."""
    rng = random.Random(seed)
    names = [f'inv{i}' for i in range(rng.randint(1, 5))]
    prev = {n: (rng.uniform(0, 1000), rng.uniform(-100, 100)) for n in names}
    shares = {n: (rng.uniform(0, 1000), rng.uniform(-100, 100)) for n in names}
    invs = {n: FakeInverter(n, prev[n], rng.choice(BEHAVIOURS)) for n in names}
    t = _txn(shares, prev)
    end = run(t, invs)
    assert t.done
    assert end <= t.end_bound + 2 * TICK + 2 * LATENCY
    for n in names:
        assert invs[n].setpoint in (prev[n], shares[n])
    if t.phase == 'committed':
        assert all(invs[n].setpoint == shares[n] for n in names)
    if t.phase == 'aborted':
        assert all(invs[n].history == [prev[n]] for n in names)
    if t.phase == 'compensated':
        assert all(invs[n].setpoint == prev[n] for n in names)
    if t.phase == 'partial':
        # some restore was not confirmed; whoever is off its old setpoint is among those
        stuck = [n for n in names if invs[n].setpoint != prev[n]]
        assert any(s == 'restore_refused' for s, _ in t.states().values())
        assert all(t.states()[n][0] == 'restore_refused' for n in stuck)
