"""The dispatcher's side of the two-phase commit of a fleet split (ROS-free).

One :class:`Transaction` drives every inverter of a split through

``PREPARE``
    a reservation: the inverter's admission certifies its share for the
    switch time (host clock, mapped to its own step) from its predicted state
    and holds it until ``deadline``; after that it aborts by itself (this also
    covers a dispatcher that died mid-transaction);
``COMMIT``
    apply the reserved share at the switch step (refused if the reservation
    expired, the state moved off the prediction, the gain changed, ...);
``ABORT``
    release a reservation (idempotent; refused if already committed);
``RESTORE``
    compensation: an ordinary, certified ``request_setpoint`` of the
    inverter's previous setpoint from its current state.

The machine is pure: it never waits or talks. :meth:`Transaction.start`,
:meth:`Transaction.on_reply` and :meth:`Transaction.on_tick` return the
:class:`Action` s to send; the caller (the dispatcher node, or a test's fake
inverters) delivers them and feeds replies and the clock back. Every phase has
a timeout, so a transaction ends within ``prepare_timeout + commit_timeout +
restore_timeout`` of its start, whatever the inverters do.

Guarantee (not atomicity): every inverter is on a certified setpoint at every
time (its old one, its certified share, or a certified restore); a refusal at
any point ends with every inverter that applied its share asked to return to
its previous setpoint, each return certified by that inverter's admission. An
inverter whose restore is refused keeps its certified share and is reported.
See docs/fleet.md for the failure table.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ['PREPARE', 'COMMIT', 'ABORT', 'RESTORE', 'STATUS', 'Action', 'Transaction',
           'recovery_actions', 'PHASES']

PREPARE, COMMIT, ABORT, RESTORE, STATUS = 'prepare', 'commit', 'abort', 'restore', 'status'

#: Phases of a transaction; the last four are final.
PHASES = ('new', 'preparing', 'committing', 'restoring',
          'committed', 'aborted', 'compensated', 'partial')
_FINAL = ('committed', 'aborted', 'compensated', 'partial')


@dataclass(frozen=True)
class Action:
    """One message to one inverter.

    ``p``, ``q``: the share (PREPARE/COMMIT) or the previous setpoint (RESTORE),
    W, var. ``switch_time``, ``deadline``: host clock, s.
    """

    inverter: str
    op: str
    txn_id: str
    p: float = 0.0
    q: float = 0.0
    switch_time: float = 0.0
    deadline: float = 0.0


@dataclass
class _Inv:
    share: tuple
    previous: tuple
    state: str = 'new'        # preparing reserved refused committing committed
    reason: str = ''          # commit_failed aborting aborted restoring restored
    # restore_refused unknown
    silent: bool = False      # its PREPARE timed out unanswered (it may still arrive)


@dataclass
class Transaction:
    """Two-phase commit of ``shares`` (name -> (P, Q)) with compensation.

    Parameters
    ----------
    txn_id : str
    shares, previous : dict name -> (P, Q)
        The new shares and the setpoints in force before (W, var).
    now : float
        Host clock at the start (s).
    lead : float
        Switch time = now + lead (s); must leave room for both phases.
    prepare_timeout, commit_timeout, restore_timeout : float
        Bounds of each phase (s). The reservation deadline is
        ``now + prepare_timeout + commit_timeout`` and must not be after the
        switch time.
    """

    txn_id: str
    shares: dict
    previous: dict
    now: float
    lead: float = 0.2
    prepare_timeout: float = 0.05
    commit_timeout: float = 0.05
    restore_timeout: float = 0.1
    phase: str = 'new'
    log: list = field(default_factory=list)

    def __post_init__(self) -> None:
        if set(self.shares) != set(self.previous) or not self.shares:
            raise ValueError('shares and previous must name the same, non-empty set of '
                             'inverters')
        for name, v in (('lead', self.lead), ('prepare_timeout', self.prepare_timeout),
                        ('commit_timeout', self.commit_timeout),
                        ('restore_timeout', self.restore_timeout)):
            if not v > 0:
                raise ValueError(f'{name} must be > 0 s, got {v!r}')
        self.switch_time = self.now + self.lead
        self.deadline = self.now + self.prepare_timeout + self.commit_timeout
        if self.deadline > self.switch_time:
            raise ValueError(f'lead {self.lead} s must cover prepare_timeout + commit_timeout '
                             f'= {self.prepare_timeout + self.commit_timeout} s')
        self.inv = {n: _Inv(tuple(self.shares[n]), tuple(self.previous[n]))
                    for n in self.shares}
        self._phase_end = self.now

    # ------------------------------------------------------------------ helpers
    @property
    def done(self) -> bool:
        return self.phase in _FINAL

    @property
    def end_bound(self) -> float:
        """Host time (s) by which the transaction is final, whatever happens."""
        return self.now + self.prepare_timeout + self.commit_timeout + self.restore_timeout

    def states(self) -> dict:
        """name -> (state, reason)."""
        return {n: (v.state, v.reason) for n, v in self.inv.items()}

    def _act(self, name, op) -> Action:
        v = self.inv[name]
        p, q = v.previous if op == RESTORE else v.share
        return Action(name, op, self.txn_id, float(p), float(q), self.switch_time,
                      self.deadline)

    def _note(self, t, text) -> None:
        self.log.append((t, text))

    # ------------------------------------------------------------------ events
    def start(self) -> list:
        """Send PREPARE to every inverter."""
        if self.phase != 'new':
            raise RuntimeError(f'transaction {self.txn_id} already started')
        self.phase = 'preparing'
        self._phase_end = self.now + self.prepare_timeout
        for v in self.inv.values():
            v.state = 'preparing'
        self._note(self.now, f'prepare at {len(self.inv)} inverters, switch at '
                             f'{self.switch_time:.3f}, deadline {self.deadline:.3f}')
        return [self._act(n, PREPARE) for n in self.inv]

    def on_reply(self, name: str, op: str, ok: bool, reason: str, now: float,
                 previous=None) -> list:
        """An inverter answered ``op``; the actions that follow.

        ``previous`` (P, Q), with a PREPARE that succeeded: the setpoint the
        inverter reports in force at its switch step (what a RESTORE returns it to).

        Replies to another phase's message, from an unknown inverter, or after
        the end are logged and ignored (late or forged replies change nothing).
        """
        v = self.inv.get(name)
        if v is None or self.done:
            self._note(now, f'ignored {op} reply from {name!r} (unknown or finished)')
            return []
        expect = {'preparing': (PREPARE, 'preparing'), 'committing': (COMMIT, 'committing'),
                  'restoring': (RESTORE, 'restoring')}.get(self.phase)
        if op == ABORT and v.state == 'aborting':
            v.state = 'aborted' if ok else 'unknown'
            v.reason = reason
            return self._advance(now)
        if expect is None or op != expect[0] or v.state != expect[1]:
            self._note(now, f'ignored a late {op} reply from {name} (in {v.state})')
            return []
        if op == PREPARE:
            v.state, v.reason = ('reserved', '') if ok else ('refused', reason)
            if ok and previous is not None:
                v.previous = (float(previous[0]), float(previous[1]))
        elif op == COMMIT:
            v.state, v.reason = ('committed', '') if ok else ('commit_failed', reason)
        else:
            v.state, v.reason = ('restored', '') if ok else ('restore_refused', reason)
        self._note(now, f'{name}: {op} {"ok" if ok else "refused: " + reason}')
        return self._advance(now)

    def on_tick(self, now: float) -> list:
        """Clock: time out whoever has not answered the current phase."""
        if self.done or now < self._phase_end:
            return []
        pending = {'preparing': 'preparing', 'committing': 'committing',
                   'restoring': 'restoring'}.get(self.phase)
        for n, v in self.inv.items():
            if v.state == pending:
                v.silent = pending == 'preparing'
                v.state = {'preparing': 'refused', 'committing': 'unknown',
                           'restoring': 'restore_refused'}[pending]
                v.reason = (f'no answer to '
                            f'{ {"preparing": "PREPARE", "committing": "COMMIT"}.get(self.phase, "RESTORE")} '
                            'within the timeout')
                self._note(now, f'{n}: {v.reason}')
            elif v.state == 'aborting':
                v.state, v.reason = 'aborted', 'no answer to abort: the reservation expires ' \
                                               'at its deadline'
        return self._advance(now)

    def _advance(self, now) -> list:
        states = [v.state for v in self.inv.values()]
        if self.phase == 'preparing':
            if 'refused' in states:
                # abort as soon as one refuses: no need to wait for the others
                return self._abort(now)
            if all(s == 'reserved' for s in states):
                self.phase = 'committing'
                self._phase_end = now + self.commit_timeout
                for v in self.inv.values():
                    v.state = 'committing'
                self._note(now, 'every share reserved: commit')
                return [self._act(n, COMMIT) for n in self.inv]
            return []
        if self.phase == 'committing':
            if all(s == 'committed' for s in states):
                self.phase = 'committed'
                self._note(now, 'committed at every inverter')
                return []
            if 'commit_failed' not in states and 'committing' in states:
                return []            # wait (bounded by the tick)
            for v in self.inv.values():
                if v.state == 'committing':       # may or may not have applied it
                    v.state, v.reason = 'unknown', 'commit unanswered when another failed'
            return self._compensate(now)
        if self.phase == 'restoring':
            if any(s in ('restoring', 'aborting') for s in states):
                return []
            bad = [n for n, v in self.inv.items() if v.state == 'restore_refused']
            self.phase = 'partial' if bad else 'compensated'
            self._note(now, 'compensated: every inverter back on its previous setpoint'
                       if not bad else f'partial: {", ".join(bad)} kept a certified share')
            return []
        return []

    def _abort(self, now) -> list:
        acts = []
        for n, v in self.inv.items():
            if v.state in ('reserved', 'preparing'):
                v.state = 'aborting'
                acts.append(self._act(n, ABORT))
            elif v.silent:
                # a PREPARE that timed out may still arrive (a link that comes back delivers
                # it late) and reserve until its deadline: release it too (ABORT is
                # idempotent, and it follows the PREPARE on the same ordered channel)
                acts.append(self._act(n, ABORT))
        self.phase = 'aborted'
        refused = [f'{n} ({v.reason})' for n, v in self.inv.items() if v.state == 'refused']
        self._note(now, f'aborted before any commit: refused by {", ".join(refused)}')
        return acts

    def _compensate(self, now) -> list:
        """A commit failed or timed out: every other inverter back to its previous setpoint."""
        self.phase = 'restoring'
        self._phase_end = now + self.restore_timeout
        acts = []
        for n, v in self.inv.items():
            if v.state in ('committed', 'unknown'):
                # unknown: the commit may have arrived; a certified restore covers both
                v.state = 'restoring'
                acts.append(self._act(n, RESTORE))
            elif v.state == 'commit_failed':
                acts.append(self._act(n, ABORT))       # release its reservation if any
        failed = [f'{n} ({v.reason})' for n, v in self.inv.items() if v.state == 'commit_failed']
        self._note(now, f'commit failed at {", ".join(failed) or "an inverter"}: restore '
                        f'{sum(a.op == RESTORE for a in acts)} inverter(s)')
        if not any(a.op == RESTORE for a in acts):
            self.phase = 'compensated'
        return acts


def recovery_actions(statuses: dict, txn_id_alive=None) -> list:
    """After a dispatcher restart: what to send, from every inverter's STATUS.

    Parameters
    ----------
    statuses : dict name -> dict
        Each inverter's answer to STATUS: ``{'state': 'idle' | 'reserved' |
        'committed', 'txn_id': str, 'previous': (P, Q)}``; ``committed`` means
        its setpoint in force came from transaction ``txn_id``. None for an
        inverter that did not answer.
    txn_id_alive : str, optional
        A transaction this dispatcher still runs (left alone).

    Returns
    -------
    list of Action
        ABORT for every reservation of a dead transaction; for a dead
        transaction committed at some inverters but not at all of them, RESTORE
        of those to their previous setpoints (the split never completed).
    """
    by_txn: dict = {}
    for name, st in statuses.items():
        if st is None or st.get('state') == 'idle':
            continue
        by_txn.setdefault(st['txn_id'], []).append((name, st))
    acts = []
    for txn, members in sorted(by_txn.items()):
        if txn == txn_id_alive:
            continue
        states = {st['state'] for _, st in members}
        complete = states == {'committed'} and len(members) == len(statuses) and all(
            s is not None for s in statuses.values())
        for name, st in members:
            if st['state'] == 'reserved':
                acts.append(Action(name, ABORT, txn))
            elif st['state'] == 'committed' and not complete:
                p, q = st['previous']
                acts.append(Action(name, RESTORE, txn, float(p), float(q)))
    return acts
