"""The dispatcher's commit coordinator (inv_fleet.coordinator), over a fake transport.

The fake inverters answer on a thread of their own (as the node's client executor does),
keep a reservation and the setpoint in force, and refuse, stay silent or are not there on
demand; every Call they receive is kept, so the tests check the exact fields each request
would carry on the wire."""

from __future__ import annotations

import queue
import threading

import pytest

from inv_fleet import commit as tpc
from inv_fleet.coordinator import DRY_RUN, Answer, Call, CommitCoordinator

NAMES = ('inv1', 'inv2', 'inv3')
SHARES = {'inv1': (500.0, -20.0), 'inv2': (510.0, -20.0), 'inv3': (520.0, -20.0)}
TIMEOUTS = dict(lead=0.6, prepare_timeout=0.2, commit_timeout=0.2, restore_timeout=0.2)


class FakeInverter:
    def __init__(self, name, behaviour=None):
        self.name = name
        self.setpoint = (0.0, 0.0)
        self.reservation = None              # (txn_id, share)
        self.txn_of_setpoint = ''
        self.behaviour = dict(behaviour or {})   # op -> 'ok' | 'refuse' | 'silent' | 'reject'
        self.status = None                   # STATUS answer override (state, txn_id, previous)

    def answer(self, call: Call):
        how = self.behaviour.get(call.op, 'ok')
        if how == 'silent':
            return 'silent'
        if how == 'late' and call.op == tpc.PREPARE:      # reserves, its answer is lost
            self.reservation = (call.txn_id, (call.p, call.q))
            return 'silent'
        cert = f'cert-{self.name}-{call.op}'
        if call.op == DRY_RUN:
            if how == 'refuse':
                return Answer(False, reason='mode unknown')
            return Answer(True, admitted=how != 'reject', certificate=cert,
                          certificate_reason='' if how != 'reject' else 'U above the limit',
                          plan_status='planned' if call.plan else '',
                          plan_duration_steps=7 if call.plan else 0,
                          segments=('seg',) if call.plan else ())
        if call.op == tpc.STATUS:
            state, txn, prev = self.status or ('idle', '', self.setpoint)
            return Answer(True, state=state, txn_id=txn, previous=prev)
        if call.op == tpc.PREPARE:
            if how == 'refuse':
                return Answer(False, reason='state moved off the prediction',
                              plan_status='not_found' if call.plan else '')
            self.reservation = (call.txn_id, (call.p, call.q))
            return Answer(True, certificate=cert, previous=self.setpoint,
                          plan_status='planned' if call.plan else '',
                          plan_duration_steps=5 if call.plan else 0,
                          segments=('prepared-seg',) if call.plan else ())
        if call.op == tpc.COMMIT:
            if how == 'refuse' or self.reservation is None:
                return Answer(False, reason='gain changed since the reservation')
            self.txn_of_setpoint, self.setpoint = self.reservation[0], self.reservation[1]
            self.reservation = None
            return Answer(True, certificate=cert, plan_status='planned' if call.plan else '',
                          plan_duration_steps=6 if call.plan else 0,
                          segments=('committed-seg',) if call.plan else ())
        if call.op == tpc.ABORT:
            self.reservation = None
            return Answer(True)
        if call.op == tpc.RESTORE:
            if how == 'refuse':
                return Answer(False, certificate_reason='U above the limit')
            self.setpoint, self.txn_of_setpoint = (call.p, call.q), ''
            return Answer(True)
        raise AssertionError(f'unexpected op {call.op!r}')


class FakeTransport:
    """Answers every call on one worker thread (FIFO), like an executor's callbacks."""

    def __init__(self, invs, absent=()):
        self.invs = invs
        self.absent = set(absent)            # inverters whose services are not there
        self.calls = []
        self.cancelled = []
        self._q = queue.Queue()
        self._worker = threading.Thread(target=self._serve, daemon=True)
        self._worker.start()

    def _serve(self):
        while True:
            item = self._q.get()
            if item is None:
                return
            if isinstance(item, threading.Event):
                item.set()
                continue
            call, done = item
            ans = self.invs[call.inverter].answer(call)
            if ans != 'silent':
                done(ans)

    def settle(self):
        """Wait until every call sent so far was answered (or ignored)."""
        ev = threading.Event()
        self._q.put(ev)
        assert ev.wait(5.0), 'the fake inverters did not get through their calls'

    def close(self):
        self._q.put(None)
        self._worker.join(5.0)

    def where(self, call):
        return f'/{call.inverter}/{"request" if call.op in (DRY_RUN, tpc.RESTORE) else "reserve"}'

    def ready(self, call):
        return call.inverter not in self.absent

    def wait_ready(self, call, timeout):
        return self.ready(call)

    def send(self, call, done):
        self.calls.append(call)
        self._q.put((call, done))
        return len(self.calls)

    def cancel(self, call, handle):
        self.cancelled.append((call.inverter, call.op, handle))

    def ops(self, name):
        return [c.op for c in self.calls if c.inverter == name]


class Log:
    def __init__(self):
        self.infos, self.warnings = [], []

    def info(self, text):
        self.infos.append(text)

    def warning(self, text):
        self.warnings.append(text)


@pytest.fixture
def fleet():
    made = []

    def make(behaviours=None, absent=(), **kw):
        invs = {n: FakeInverter(n, (behaviours or {}).get(n)) for n in NAMES}
        tr = FakeTransport(invs, absent)
        made.append(tr)
        log = Log()
        ids = iter(f'txn-{i}' for i in range(100))
        co = CommitCoordinator(NAMES, tr, log, new_txn_id=lambda: next(ids), **kw)
        return co, tr, invs, log
    yield make
    for tr in made:
        tr.close()


def test_every_share_committed_at_one_switch_step(fleet):
    co, tr, invs, log = fleet()
    txn, reports = co.commit(SHARES, plan=False, switch_step=1234, **TIMEOUTS)
    assert txn.phase == 'committed', txn.log
    for n in NAMES:
        assert invs[n].setpoint == SHARES[n], n
        assert tr.ops(n) == [tpc.PREPARE, tpc.COMMIT], (n, tr.ops(n))
        assert reports[n].admitted and reports[n].answered and reports[n].error == '', n
        # the COMMIT's certificate (re-certified, the id the controller applies) wins
        assert reports[n].certificate == f'cert-{n}-{tpc.COMMIT}', reports[n]
        assert reports[n].plan_status is None, 'no plan asked: the dispatcher\'s status stays'
    for c in tr.calls:       # every field of the reservation requests
        assert (c.txn_id, c.mode, c.plan, c.switch_step) == ('txn-0', 'sampled', False, 1234), c
        assert (c.switch_time, c.deadline) == (txn.switch_time, txn.deadline), c
        assert (c.p, c.q) == SHARES[c.inverter], c
    assert co.transactions == [txn]
    assert any('committed at every inverter' in t for t in log.infos), log.infos


def test_refusal_at_prepare_aborts_and_commits_nowhere(fleet):
    co, tr, invs, _log = fleet({'inv2': {tpc.PREPARE: 'refuse'}})
    txn, reports = co.commit(SHARES, plan=False, switch_step=0, **TIMEOUTS)
    assert txn.phase == 'aborted', txn.log
    assert not any(c.op == tpc.COMMIT for c in tr.calls), [c.op for c in tr.calls]
    tr.settle()                     # the ABORTs went out as the transaction ended
    assert all(inv.reservation is None and inv.setpoint == (0.0, 0.0) for inv in invs.values())
    assert reports['inv2'].error == 'refused: state moved off the prediction', reports['inv2']
    assert not any(r.admitted for r in reports.values())


def test_refusal_at_commit_restores_the_others_with_plan_and_mode(fleet):
    co, tr, invs, _log = fleet({'inv3': {tpc.COMMIT: 'refuse'}})
    txn, reports = co.commit(SHARES, plan=True, switch_step=0, **TIMEOUTS)
    assert txn.phase == 'compensated', txn.log
    restores = [c for c in tr.calls if c.op == tpc.RESTORE]
    assert {c.inverter for c in restores} <= {'inv1', 'inv2'} and restores, tr.calls
    tr.settle()
    for c in restores:
        assert (c.p, c.q, c.mode, c.plan) == (0.0, 0.0, 'sampled', True), c
        assert invs[c.inverter].setpoint == (0.0, 0.0), c.inverter
    assert 'commit_failed' in reports['inv3'].error, reports['inv3']
    # the planned share's report: the admission's plan at PREPARE, replaced at COMMIT
    assert reports['inv3'].segments == ('prepared-seg',), reports['inv3']


def test_refused_restore_names_the_certificate_reason(fleet):
    co, _tr, _invs, _log = fleet({'inv1': {tpc.COMMIT: 'refuse'},
                                  'inv2': {tpc.RESTORE: 'refuse'}})
    txn, reports = co.commit(SHARES, plan=False, switch_step=0, **TIMEOUTS)
    assert txn.phase == 'partial', txn.log
    assert reports['inv2'].error == \
        'restore_refused: restore not certified: U above the limit', reports['inv2']


@pytest.mark.parametrize('how', ['silent', 'absent'])
def test_a_silent_or_absent_inverter_times_out_and_nothing_commits(fleet, how):
    co, tr, _invs, _log = fleet({'inv1': {tpc.PREPARE: 'silent'}} if how == 'silent' else None,
                                absent=('inv1',) if how == 'absent' else ())
    txn, reports = co.commit(SHARES, plan=False, switch_step=0, **TIMEOUTS)
    assert txn.phase == 'aborted', txn.log
    assert 'no answer to PREPARE within the timeout' in reports['inv1'].error, reports['inv1']
    assert ('inv1' in {c.inverter for c in tr.calls}) == (how == 'silent'), tr.calls
    assert not any(c.op == tpc.COMMIT for c in tr.calls)


def test_a_prepare_that_timed_out_is_aborted_too(fleet):
    # a link that comes back delivers the PREPARE late: it must not hold a reservation
    co, tr, invs, _log = fleet({'inv1': {tpc.PREPARE: 'late'}})
    txn, _reports = co.commit(SHARES, plan=False, switch_step=0, **TIMEOUTS)
    assert txn.phase == 'aborted', txn.log
    tr.settle()
    assert tr.ops('inv1') == [tpc.PREPARE, tpc.ABORT], tr.ops('inv1')
    assert invs['inv1'].reservation is None, 'the late PREPARE still holds a reservation'
    assert all(invs[n].reservation is None for n in NAMES)


def test_a_planned_refusal_at_prepare_reports_the_planners_verdict(fleet):
    co, _tr, _invs, _log = fleet({'inv2': {tpc.PREPARE: 'refuse'}})
    _txn, reports = co.commit(SHARES, plan=True, switch_step=0, **TIMEOUTS)
    assert reports['inv2'].plan_status == 'not_found', reports['inv2']
    assert reports['inv2'].segments is None, reports['inv2']


def test_stopping_abandons_the_transaction_and_says_so(fleet):
    stop = threading.Event()
    co, _tr, _invs, log = fleet({n: {tpc.PREPARE: 'silent'} for n in NAMES},
                                stopping=stop.is_set)
    stop.set()
    txn, reports = co.commit(SHARES, plan=False, switch_step=0, lead=60.0,
                             prepare_timeout=20.0, commit_timeout=20.0, restore_timeout=20.0)
    assert not txn.done, txn.phase
    assert any('abandoned in phase preparing' in w for w in log.warnings), log.warnings
    assert all(r.error == 'preparing' for r in reports.values()), reports


def test_bad_timeouts_are_refused_before_anything_is_sent(fleet):
    co, tr, _invs, _log = fleet()
    with pytest.raises(ValueError, match='lead'):
        co.commit(SHARES, plan=False, switch_step=0, lead=0.1, prepare_timeout=0.2,
                  commit_timeout=0.2, restore_timeout=0.2)
    assert tr.calls == []


@pytest.mark.parametrize('behaviour, admitted, error', [
    ('ok', True, ''),
    ('reject', False, 'rejected by its admission: U above the limit'),
    ('refuse', False, 'refused by its admission: mode unknown'),
    ('silent', False, "timeout: no answer from inv2's admission within 0.2 s"),
])
def test_dry_runs(fleet, behaviour, admitted, error):
    co, tr, _invs, _log = fleet({'inv2': {DRY_RUN: behaviour}})
    runs = co.send_dry_runs(SHARES, plan=True, timeout=0.2)
    reports = co.collect_dry_runs(runs)
    assert (reports['inv2'].admitted, reports['inv2'].error) == (admitted, error), reports
    assert reports['inv1'].admitted and reports['inv1'].certificate == f'cert-inv1-{DRY_RUN}'
    assert reports['inv1'].segments == ('seg',) and reports['inv1'].plan_duration_steps == 7
    for c in tr.calls:
        assert (c.op, c.mode, c.plan, c.txn_id) == (DRY_RUN, 'sampled', True, ''), c
        assert (c.p, c.q) == SHARES[c.inverter], c
    assert (('inv2', DRY_RUN) in {(i, o) for i, o, _h in tr.cancelled}) == \
        (behaviour == 'silent'), tr.cancelled


def test_a_dry_run_to_a_missing_service_names_it(fleet):
    co, tr, _invs, _log = fleet(absent=('inv3',))
    reports = co.collect_dry_runs(co.send_dry_runs(SHARES, plan=False, timeout=0.1))
    assert reports['inv3'].error == 'timeout: /inv3/request not available within 0.1 s'
    assert not reports['inv3'].answered and 'inv3' not in {c.inverter for c in tr.calls}


def test_recovery_aborts_the_reservations_of_a_dead_transaction(fleet):
    co, tr, invs, log = fleet()
    for n in NAMES:
        invs[n].status = ('reserved', 'txn-dead', (1.0, 2.0))
    co.recover(timeout=1.0)
    rec = co.recovery
    assert rec['done'] and rec['unknown'] == ['txn-dead'], rec
    aborts = [c for c in tr.calls if c.op == tpc.ABORT]
    # an ABORT of recovery carries the transaction id only (every other field its default)
    assert aborts == [Call(n, tpc.ABORT, 'txn-dead') for n in NAMES], aborts
    assert all(rec['results'][f'{n}:abort:txn-dead'] == 'ok' for n in NAMES), rec['results']
    assert [c for c in tr.calls if c.op == tpc.STATUS] == [Call(n, tpc.STATUS) for n in NAMES]
    assert any('not known to this dispatcher: txn-dead' in w for w in log.warnings), log.warnings


@pytest.mark.parametrize('mode', ['abort', 'restore'])
def test_recovery_of_a_half_applied_transaction(fleet, mode):
    co, tr, invs, log = fleet(recovery_mode=mode)
    invs['inv1'].status = ('committed', 'txn-dead', (3.0, 4.0))
    co.recover(timeout=1.0)
    rec = co.recovery
    assert rec['half_applied'] == ['txn-dead'], rec
    restores = [c for c in tr.calls if c.op == tpc.RESTORE]
    if mode == 'restore':
        assert restores == [Call('inv1', tpc.RESTORE, 'txn-dead', 3.0, 4.0, mode='sampled')]
        assert rec['results'] == {'inv1:restore:txn-dead': 'ok'}, rec['results']
        assert invs['inv1'].setpoint == (3.0, 4.0)
    else:
        assert restores == [] and rec['results'] == {}, (restores, rec)
        assert any('half-applied (restore not enabled' in w for w in log.warnings), log.warnings


def test_recovery_waits_for_every_inverter_and_leaves_known_transactions(fleet):
    co, tr, invs, log = fleet(absent=('inv2',))
    known, _r = co.commit(SHARES, plan=False, switch_step=0, **TIMEOUTS)
    assert known.phase == 'aborted', known.log       # inv2 was not there
    for n in NAMES:
        invs[n].status = ('reserved', known.txn_id, (0.0, 0.0))
    co.recover(timeout=1.0)
    assert not co.recovery['done'], 'inv2 has not answered STATUS yet'
    tr.absent.clear()
    co.recover(timeout=1.0)
    assert co.recovery['done'] and co.recovery['unknown'] == [], co.recovery
    assert co.recovery['actions'] == [], 'the transaction this coordinator ran is left alone'
    assert [c.inverter for c in tr.calls if c.op == tpc.STATUS] == ['inv1', 'inv3', 'inv2']
    assert 'recovery: no unknown transaction at any inverter' in log.infos


def test_recovery_off_does_nothing_and_a_bad_mode_is_refused(fleet):
    co, tr, _invs, _log = fleet(recovery_mode='off')
    co.recover(timeout=1.0)
    assert co.recovery['done'] and tr.calls == []
    with pytest.raises(ValueError, match='recovery must be one of'):
        CommitCoordinator(NAMES, tr, Log(), recovery_mode='sometimes')


def test_hold_before_commit_waits_between_the_phases_and_says_so_first(fleet):
    co, tr, invs, log = fleet()
    seen_at_hold = {}

    class Spy(Log):
        def info(self, text):
            if 'holding' in text:        # the line comes before the wait, not after it
                tr.settle()
                seen_at_hold['ops'] = [c.op for c in tr.calls]
            super().info(text)
    co.logger = Spy()
    t0 = co.monotonic()
    txn, _reports = co.commit(SHARES, plan=False, switch_step=0, hold_before_commit=0.1,
                              **TIMEOUTS)
    assert txn.phase == 'committed', txn.log
    assert seen_at_hold['ops'] == [tpc.PREPARE] * 3, seen_at_hold
    assert co.monotonic() - t0 >= 0.1
    assert any('holding 0.1 s before COMMIT' in t for t in co.logger.infos), co.logger.infos
    for bad in (-0.1, 0.2, float('nan')):       # 0.2 = commit_timeout: nothing left for COMMIT
        with pytest.raises(ValueError, match='hold_before_commit'):
            co.commit(SHARES, plan=False, switch_step=0, hold_before_commit=bad, **TIMEOUTS)
