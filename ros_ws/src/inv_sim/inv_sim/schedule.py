"""The real-time schedule of the simulator (ROS-free): when a step is due, and what kind.

Step k+1 is due at ``T0 + (k+1) ts`` on a monotonic clock, whatever the moments at
which the node's timer callbacks happen to run. :meth:`RealtimeSchedule.decide` is
asked at every tick of the node's ts timer and whenever a command arrives; it says
whether to take the step now, and how it counts:

``ON_TIME``
    the command for the current step is here, at a tick;
``WAITED``
    it was not when the step fell due, the controller had not yet had a full
    period since the measurement went out, and the step is taken as that command
    arrives. A simulator delayed by the machine (a late tick, a descheduled process)
    catches up with its schedule this way: the steps behind it are taken as fast as
    the controller answers, each with its own command, so no period is lost;
``LATE``
    (timing ``hold`` only) the controller had a full period since the measurement and
    its command is not here: the step is taken with the latest command held (zero-order
    hold of a stale command), which is not the loop the certificates model.

The timing policy says what a step whose command is missing does. ``wait`` (the
default): it waits for that command, however long; real time is the pace kept when
the controller answers in time, and the schedule falls behind otherwise (its lag is
reported). ``hold``: after a full period it is taken ``LATE``, for studying late
controllers.

A step is due from half a period before its time (a tick that comes a little early
is not a lost period). After a step the simulator more than ``max_lag`` behind its
schedule drops the backlog (a long stall, or a machine that cannot keep up) and
:meth:`RealtimeSchedule.stepped` returns how many periods it dropped: *missed
periods*.
"""

from __future__ import annotations

__all__ = ['NOT_DUE', 'WAIT', 'ON_TIME', 'WAITED', 'LATE', 'TIMINGS', 'RealtimeSchedule']

NOT_DUE = 'not due'      # the next step's time has not come
WAIT = 'wait'            # due, but the controller's period is not over: wait for its command
ON_TIME = 'on_time'
WAITED = 'waited'
LATE = 'late'

#: timing policies: a step waits for its own command, or holds the latest one when late
TIMINGS = ('wait', 'hold')


class RealtimeSchedule:
    """Step times ``t0 + k ts`` (ns) and the counts of the module docstring.

    Parameters
    ----------
    ts_ns : int
        Control period, ns (> 0).
    max_lag_ns : int
        Further behind the schedule than this after a step, the backlog is dropped.
    timing : ``'wait'`` | ``'hold'``
        The timing policy (module docstring).
    """

    def __init__(self, ts_ns: int, max_lag_ns: int, timing: str = 'wait') -> None:
        if int(ts_ns) <= 0:
            raise ValueError(f'ts_ns must be > 0, got {ts_ns!r}')
        if timing not in TIMINGS:
            raise ValueError(f'timing must be one of {", ".join(TIMINGS)}, got {timing!r}')
        self.timing = timing
        self.ts_ns = int(ts_ns)
        self.max_lag_ns = max(0, int(max_lag_ns))
        self.next_ns: int | None = None
        self.counts = {ON_TIME: 0, WAITED: 0, LATE: 0, 'missed_periods': 0}
        self.max_lag_seen_ns = 0     # largest lag at a step since reset_max_lag()

    @property
    def running(self) -> bool:
        return self.next_ns is not None

    def start(self, now_ns: int) -> None:
        """The first step is due now (the run starts or restarts)."""
        self.next_ns = int(now_ns)

    def hold(self, now_ns: int) -> None:
        """Nothing was applied (no command in the run yet): the next step is one period on."""
        self.next_ns = int(now_ns) + self.ts_ns

    def due(self, now_ns: int) -> bool:
        """The next step's time has come (from half a period before it)."""
        return self.next_ns is not None and now_ns >= self.next_ns - self.ts_ns // 2

    def decide(self, now_ns: int, *, own_command: bool, measured_ns: int,
               from_command: bool) -> str:
        """What to do at ``now_ns``: NOT_DUE, WAIT, or take the step as ON_TIME, WAITED or
        LATE (counted).

        Parameters
        ----------
        own_command : bool
            The latest command is the one for the current step.
        measured_ns : int
            When the current step's measurement went out.
        from_command : bool
            Asked because a command arrived (not at a tick).
        """
        if not self.due(now_ns):
            return NOT_DUE
        if own_command:
            kind = WAITED if from_command else ON_TIME
        elif self.timing == 'wait' or now_ns - measured_ns < self.ts_ns:
            return WAIT
        else:
            kind = LATE
        self.counts[kind] += 1
        self.max_lag_seen_ns = max(self.max_lag_seen_ns, now_ns - self.next_ns)
        return kind

    def stepped(self, now_ns: int) -> int:
        """A step was taken at ``now_ns``: the next one is a period later; the periods
        dropped when that leaves the schedule more than ``max_lag`` behind."""
        self.next_ns += self.ts_ns
        behind = now_ns - self.next_ns
        if behind <= self.max_lag_ns:
            return 0
        dropped = behind // self.ts_ns + 1
        self.next_ns += dropped * self.ts_ns
        self.counts['missed_periods'] += int(dropped)
        return int(dropped)

    def lag_ns(self, now_ns: int) -> int:
        """How far the next step is behind its time at ``now_ns`` (ns, 0 when not due)."""
        return 0 if self.next_ns is None else max(0, int(now_ns) - self.next_ns)

    def reset_max_lag(self) -> int:
        """The largest lag since the last call (ns), and start a new interval."""
        lag, self.max_lag_seen_ns = self.max_lag_seen_ns, 0
        return lag
