"""The dispatcher's conversation with the inverters' admissions (ROS-free).

:class:`CommitCoordinator` drives what the dispatcher asks every inverter of a fleet:
the dry runs of a split, the two-phase commit (:class:`inv_fleet.commit.Transaction`
delivered, answered and timed out) and the recovery after a restart
(:func:`inv_fleet.commit.recovery_actions` from every inverter's STATUS). It never
touches ROS: it talks through a :class:`Transport` that turns a :class:`Call` into the
inverter's service request (``reserve_setpoint`` for PREPARE, COMMIT, ABORT and
STATUS, ``request_setpoint`` for RESTORE and DRY_RUN), signs it, sends it and hands the
answer back as an :class:`Answer` from any thread. The dispatcher node supplies the ROS
transport; the unit tests (``tests/unit/test_fleet_coordinator.py``) a fake one.

Every wait is bounded: a dry run by ``call_timeout``, a commit by the transaction's
phase timeouts (final by :attr:`Transaction.end_bound`, the loop gives up half a
second after it), each recovery round by ``call_timeout``.
"""

from __future__ import annotations

import queue
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Callable, Optional, Protocol

from inv_fleet import commit as tpc

__all__ = ['DRY_RUN', 'Call', 'Answer', 'Transport', 'ShareReport', 'CommitCoordinator',
           'RECOVERY_MODES']

#: A share certified by the inverter's admission without applying it (request_setpoint).
DRY_RUN = 'dry_run'
#: ``recovery`` settings: abort dead reservations; also restore half-applied
#: transactions; or do nothing.
RECOVERY_MODES = ('abort', 'restore', 'off')
#: Wait per poll of the commit loop for an answer before the clock is ticked (s).
POLL_S = 0.005
#: The commit loop stops this long after the transaction's end bound (s).
END_SLACK_S = 0.5


@dataclass(frozen=True)
class Call:
    """One request to one inverter; every field of the service request it becomes.

    ``op``: :data:`inv_fleet.commit.PREPARE`, ``COMMIT``, ``ABORT``, ``STATUS``
    (``reserve_setpoint``), ``RESTORE`` or :data:`DRY_RUN` (``request_setpoint``,
    ``dry_run`` set for DRY_RUN only). Fields a request leaves at its default are the
    message's defaults (0, '', False). ``p``, ``q``: W, var; ``switch_time``,
    ``deadline``: host clock, s; ``switch_step``: the lockstep barrier (0: map the time).
    """

    inverter: str
    op: str
    txn_id: str = ''
    p: float = 0.0
    q: float = 0.0
    mode: str = ''
    plan: bool = False
    switch_time: float = 0.0
    deadline: float = 0.0
    switch_step: int = 0


@dataclass(frozen=True)
class Answer:
    """An inverter's answer to a :class:`Call`, as the transport read it.

    ``ok``: reservation ops: the reply's ``ok``; RESTORE: scheduled and not refused;
    DRY_RUN: not refused. ``reason``: the refusal text (the reply's ``reason``;
    ``error`` for request_setpoint). ``admitted``, ``certificate_reason``: the
    certificate's verdict and reason (request_setpoint). ``certificate``: the
    admission's certificate in the transport's own form (passed through untouched).
    ``previous``: the setpoint in force before (P, Q), ``state`` and ``txn_id``: a
    reservation reply's. ``plan_status``, ``plan_duration_steps``, ``segments``: the
    admission's own plan of the share (segments in the transport's form).
    """

    ok: bool
    reason: str = ''
    admitted: bool = False
    certificate: object = None
    certificate_reason: str = ''
    previous: tuple = (0.0, 0.0)
    state: str = ''
    txn_id: str = ''
    plan_status: str = ''
    plan_duration_steps: int = 0
    segments: tuple = ()


class Transport(Protocol):
    """How calls reach the inverters (the node's ROS clients, or a test's fakes)."""

    def where(self, call: Call) -> str:
        """The name of the service ``call`` goes to (for the reports)."""

    def ready(self, call: Call) -> bool:
        """Whether the inverter's service for ``call`` is available now."""

    def wait_ready(self, call: Call, timeout: float) -> bool:
        """Wait up to ``timeout`` s for it to be available; whether it is."""

    def send(self, call: Call, done: Callable[[Optional[Answer]], None]) -> object:
        """Send ``call``; ``done(answer)`` once, from any thread, when it is answered
        (``None``: the call ended without an answer). Returns a handle for :meth:`cancel`."""

    def cancel(self, call: Call, handle: object) -> None:
        """Forget an unanswered call (its ``done`` may then never come)."""


@dataclass
class ShareReport:
    """What the inverter's admission said of its share (None: nothing new to report).

    ``certificate``, ``plan_status``, ``plan_duration_steps``, ``segments`` replace the
    dispatcher's own values when not None; ``error`` says why a share is not admitted
    ('' when it is).
    """

    answered: bool = False
    admitted: bool = False
    error: str = ''
    certificate: object = None
    plan_status: Optional[str] = None
    plan_duration_steps: Optional[int] = None
    segments: Optional[tuple] = None

    def take_plan(self, a: Answer) -> None:
        """The admission's own plan of the share from its answer."""
        self.plan_status = a.plan_status
        self.plan_duration_steps = int(a.plan_duration_steps)
        self.segments = tuple(a.segments)


@dataclass
class _DryRuns:
    """Dry runs on the way (from :meth:`CommitCoordinator.send_dry_runs`)."""

    calls: list
    reports: dict
    pending: dict                 # name -> (handle, Event, [Answer or None])
    deadline: float
    timeout: float
    t_send: float


@dataclass
class CommitCoordinator:
    """The dispatcher's side of every exchange with the fleet's admissions.

    Parameters
    ----------
    names : sequence of str
        The fleet's inverters, in the fleet file's order.
    transport : Transport
    logger : object with ``info`` and ``warning``
        Where the transactions' logs and the recovery's report go.
    stopping : callable () -> bool
        True once the node stops: an in-flight commit is abandoned then (as by a kill;
        reservations expire at their deadline, the next start recovers the rest).
    recovery_mode : str
        One of :data:`RECOVERY_MODES` (what :meth:`recover` does).
    wall, monotonic : callable () -> float
        The host clock (s since the epoch: switch times and deadlines) and the clock of
        the bounded waits.
    new_txn_id : callable () -> str
        A fresh transaction id.
    """

    names: tuple
    transport: Transport
    logger: object
    stopping: Callable[[], bool] = lambda: False
    recovery_mode: str = 'abort'
    wall: Callable[[], float] = time.time
    monotonic: Callable[[], float] = time.monotonic
    new_txn_id: Callable[[], str] = lambda: f'txn-{uuid.uuid4().hex[:12]}'
    #: finished Transactions, newest last (the last 20 kept)
    transactions: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.names = tuple(self.names)
        if self.recovery_mode not in RECOVERY_MODES:
            raise ValueError(f'recovery must be one of {", ".join(RECOVERY_MODES)}, got '
                             f'{self.recovery_mode!r}')
        #: the recovery's report: statuses (name -> dict or None), the unknown
        #: transactions, actions sent, their results, the half-applied transactions
        self.recovery = {'done': self.recovery_mode == 'off', 'statuses': {},
                         'unknown': [], 'actions': [], 'results': {}, 'half_applied': []}

    # ------------------------------------------------------------------ dry runs
    def send_dry_runs(self, shares: dict, *, plan: bool, timeout: float) -> _DryRuns:
        """Ask every inverter's admission to certify its share (name -> (P, Q)) without
        applying it, all at once; :meth:`collect_dry_runs` waits for the answers. An
        inverter whose service is not there within ``timeout`` s is reported so."""
        t_send = time.perf_counter()
        deadline = self.monotonic() + timeout
        reports = {n: ShareReport() for n in shares}
        pending, calls = {}, []
        for name, (p, q) in shares.items():
            call = Call(name, DRY_RUN, p=float(p), q=float(q), mode='sampled', plan=plan)
            calls.append(call)
            if not self.transport.ready(call) and not self.transport.wait_ready(
                    call, max(0.0, deadline - self.monotonic())):
                reports[name].error = (f'timeout: {self.transport.where(call)} '
                                       f'not available within {timeout:g} s')
                continue
            pending[name] = self._send_waitable(call)
        return _DryRuns(calls, reports, pending, deadline, timeout, t_send)

    def collect_dry_runs(self, runs: _DryRuns) -> dict:
        """Wait (bounded by the timeout from the send) for the dry runs' answers:
        name -> :class:`ShareReport`; the time taken is ``runs.t_send`` to now."""
        for call in runs.calls:
            rep = runs.reports[call.inverter]
            if call.inverter not in runs.pending:
                continue
            handle, ev, box = runs.pending[call.inverter]
            if not ev.wait(max(0.0, runs.deadline - self.monotonic())):
                self.transport.cancel(call, handle)
                rep.error = (f'timeout: no answer from {call.inverter}\'s admission within '
                             f'{runs.timeout:g} s')
                continue
            a = box[0]
            if a is None:
                rep.error = f'no answer from {call.inverter}\'s admission (the call ended)'
                continue
            rep.answered = True
            if not a.ok:
                rep.error = f'refused by its admission: {a.reason}'
                continue
            rep.certificate = a.certificate
            rep.admitted = bool(a.admitted)
            if a.plan_status:            # the admission's own plan, from its prediction
                rep.take_plan(a)
            if not a.admitted:
                rep.error = (f'rejected by its admission: {a.certificate_reason}'
                             + (f' ({a.reason})' if a.reason else ''))
        return runs.reports

    # ------------------------------------------------------------------ commit
    def commit(self, shares: dict, *, plan: bool, switch_step: int, lead: float,
               prepare_timeout: float, commit_timeout: float, restore_timeout: float,
               hold_before_commit: float = 0.0):
        """Two-phase commit of ``shares`` (name -> (P, Q)): (the finished Transaction,
        name -> :class:`ShareReport`).

        ``plan``: every reservation op carries ``plan`` (each admission plans a share that
        one step does not reach from its own prediction at the switch; the report then
        carries the admission's plan), and a compensating RESTORE asks with ``plan``.
        ``switch_step``: the lockstep barrier (0: each admission maps the switch time).
        Bounded: the transaction is final by ``prepare + commit + restore timeouts`` after
        its start (the loop also stops :data:`END_SLACK_S` after that bound). Raises
        ValueError for timeouts the transaction refuses.

        ``hold_before_commit`` (s, fault injection; 0 in operation): once every share is
        reserved, wait this long (logged as it starts) before the COMMITs go out, so a test
        can cut a link or kill the dispatcher between the phases. It is taken from the
        COMMIT phase's time (the reservations' deadline does not move), so it must be
        shorter than ``commit_timeout`` (ValueError).
        """
        if not 0.0 <= hold_before_commit < commit_timeout:
            raise ValueError(f'hold_before_commit must be in [0, commit_timeout = '
                             f'{commit_timeout:g}) s, got {hold_before_commit!r}')
        reports = {n: ShareReport() for n in shares}
        txn = tpc.Transaction(self.new_txn_id(), shares, dict(shares), now=self.wall(),
                              lead=lead, prepare_timeout=prepare_timeout,
                              commit_timeout=commit_timeout, restore_timeout=restore_timeout)
        replies: queue.Queue = queue.Queue()

        def send(actions):
            if hold_before_commit > 0 and any(a.op == tpc.COMMIT for a in actions):
                self.logger.info(f'{txn.txn_id}: every share reserved; holding '
                                 f'{hold_before_commit:g} s before COMMIT (fault injection)')
                end = self.monotonic() + hold_before_commit
                while self.monotonic() < end and not self.stopping():
                    time.sleep(min(POLL_S, max(0.0, end - self.monotonic())))
            for a in actions:
                if a.op == tpc.RESTORE:
                    call = Call(a.inverter, tpc.RESTORE, a.txn_id, a.p, a.q, mode='sampled',
                                plan=plan)
                else:
                    call = Call(a.inverter, a.op, a.txn_id, a.p, a.q, mode='sampled',
                                plan=plan, switch_time=a.switch_time, deadline=a.deadline,
                                switch_step=switch_step)
                if not self.transport.ready(call):
                    continue                   # silent: the phase timeout handles it
                self.transport.send(call, lambda ans, a=a: replies.put((a, ans)))

        send(txn.start())
        hard_end = txn.end_bound + END_SLACK_S
        while not txn.done and self.wall() < hard_end and not self.stopping():
            try:
                a, ans = replies.get(timeout=POLL_S)
            except queue.Empty:
                send(txn.on_tick(self.wall()))
                continue
            if ans is None:
                continue
            ok = bool(ans.ok)
            if a.op == tpc.RESTORE:
                why = ans.reason or ('' if ok else
                                     f'restore not certified: {ans.certificate_reason}')
            else:
                why = ans.reason
                rep = reports[a.inverter]
                if a.op == tpc.PREPARE:
                    rep.answered = True
                    if ok:
                        rep.certificate = ans.certificate
                        if plan:
                            rep.take_plan(ans)
                    elif plan and ans.plan_status:
                        rep.plan_status = ans.plan_status
                elif a.op == tpc.COMMIT and ok:
                    # re-certified at COMMIT; carries the id the controller applies
                    rep.certificate = ans.certificate
                    if plan:
                        rep.take_plan(ans)
            prev = ans.previous if a.op == tpc.PREPARE and ok else None
            send(txn.on_reply(a.inverter, a.op, ok, why, self.wall(), previous=prev))
            send(txn.on_tick(self.wall()))
        if self.stopping() and not txn.done:
            self.logger.warning(f'{txn.txn_id}: abandoned in phase {txn.phase} (the '
                                'node is stopping): reservations expire at their '
                                'deadline, the next start recovers the rest')
        for name, (state, why) in txn.states().items():
            rep = reports[name]
            rep.admitted = state == 'committed' and txn.phase == 'committed'
            if not rep.admitted:
                rep.error = f'{state}: {why}' if why else state
        for _t, text in txn.log:
            self.logger.info(f'{txn.txn_id}: {text}')
        self.transactions = (self.transactions + [txn])[-20:]
        return txn, reports

    # ------------------------------------------------------------------ recovery
    def recover(self, timeout: float) -> None:
        """One round of the recovery after a restart (docs/fleet.md section 5).

        STATUS to every inverter that has not answered one yet (bounded by ``timeout``
        s); once every inverter answered, the actions of
        :func:`inv_fleet.commit.recovery_actions` for the transactions this coordinator
        does not know: ABORT of their reservations (``recovery`` abort or restore) and,
        with ``recovery`` restore, the RESTORE of inverters where one committed but not
        everywhere (with abort these are only reported: a later admit at one inverter is
        indistinguishable from a transaction that died half-way), each bounded by
        ``timeout``. Reported in :attr:`recovery` (``done`` once the actions were sent)
        and the log. Call it again until ``recovery['done']``.
        """
        rec = self.recovery
        if rec['done']:
            return
        deadline = self.monotonic() + timeout
        asked = []
        for name in self.names:
            if rec['statuses'].get(name) is not None:
                continue
            call = Call(name, tpc.STATUS)
            if not self.transport.ready(call):
                continue
            asked.append((call, self._send_waitable(call)))
        for call, (handle, ev, box) in asked:
            if not ev.wait(max(0.0, deadline - self.monotonic())):
                self.transport.cancel(call, handle)
                continue
            a = box[0]
            if a is not None:
                rec['statuses'][call.inverter] = {'state': a.state, 'txn_id': a.txn_id,
                                                  'previous': tuple(a.previous)}
        if any(rec['statuses'].get(n) is None for n in self.names):
            return                         # again at the next attempt / request
        known = {t.txn_id for t in self.transactions}
        statuses = {n: (st if st['txn_id'] not in known else None)
                    for n, st in rec['statuses'].items()}
        acts = [a for a in tpc.recovery_actions(rec['statuses']) if a.txn_id not in known]
        rec['unknown'] = sorted({st['txn_id'] for st in statuses.values()
                                 if st is not None and st['state'] in ('reserved', 'committed')
                                 and st['txn_id']})
        rec['half_applied'] = sorted({a.txn_id for a in acts if a.op == tpc.RESTORE})
        if self.recovery_mode != 'restore':
            acts = [a for a in acts if a.op != tpc.RESTORE]
        rec['actions'] = acts
        deadline = self.monotonic() + timeout
        sent = []
        for a in acts:
            if a.op == tpc.RESTORE:
                call = Call(a.inverter, tpc.RESTORE, a.txn_id, a.p, a.q, mode='sampled')
            else:
                call = Call(a.inverter, tpc.ABORT, a.txn_id)
            sent.append((a, self._send_waitable(call)))
        for a, (_handle, ev, box) in sent:
            key = f'{a.inverter}:{a.op}:{a.txn_id}'
            if not ev.wait(max(0.0, deadline - self.monotonic())) or box[0] is None:
                rec['results'][key] = 'no answer'
                continue
            r = box[0]
            if a.op == tpc.RESTORE:
                rec['results'][key] = 'ok' if r.ok else \
                    f'refused: {r.reason or r.certificate_reason}'
            else:
                rec['results'][key] = 'ok' if r.ok else f'refused: {r.reason}'
        rec['done'] = True
        self._report_recovery()

    def _report_recovery(self) -> None:
        rec = self.recovery
        if rec['unknown']:
            self.logger.warning(
                f'recovery: transactions not known to this dispatcher: '
                f'{", ".join(rec["unknown"])}; sent: '
                + (', '.join(f'{k} -> {v}' for k, v in rec['results'].items()) or 'nothing')
                + (f'; half-applied (restore not enabled, every inverter is on a '
                   f'certified setpoint): {", ".join(rec["half_applied"])}'
                   if rec['half_applied'] and self.recovery_mode != 'restore' else ''))
        else:
            self.logger.info('recovery: no unknown transaction at any inverter')

    # ------------------------------------------------------------------ helpers
    def _send_waitable(self, call: Call):
        """Send ``call``: (handle, Event set on the answer, [the Answer or None])."""
        ev, box = threading.Event(), [None]

        def done(ans, ev=ev, box=box):
            box[0] = ans
            ev.set()
        return self.transport.send(call, done), ev, box
