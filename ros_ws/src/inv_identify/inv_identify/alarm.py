"""The plant alarm (ROS-free): is the running plant still the one the proofs assumed?

Two checks over a running window of measurements and commands, for a node to publish on
``/diagnostics`` and to refuse new requests on:

* **Identified box against the declared box.** Every ``every`` new samples the last
  ``window`` are identified (:func:`inv_identify.estimate.identify_recording`, the loop's
  delay). The identified interval of R or L *disjoint* from the declared one means that,
  at the identification's confidence, the true plant is not in the box the certificates
  were proved for: level ERROR, refuse. An estimate outside the box whose interval still
  meets it (a plant near a corner, or little data) is a WARN: the data does not contradict
  the box at that confidence. A window without excitation identifies nothing: the last
  identification stands (before any: OK, said so).
* **Measured trajectory against the certified set.** :class:`StateTube`: the states the
  certificate in force proved the plant can be in at each step (a disc per step and one for
  every later step). A measured state farther from it than the sensor error bound means the
  plant is not doing what was proved: ERROR, refuse.

A node feeds :meth:`PlantAlarm.observe` from its measurement and command callbacks, sets
the tube when a certificate takes effect, and publishes :meth:`PlantAlarm.status`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from inv_core import PlantParams
from inv_core.checks import MAX_STEPS, integer, pairs, real

from inv_identify.estimate import DEFAULT_CONFIDENCE, Identification, IdentificationError
from inv_identify.estimate import identify_recording

__all__ = ['StateTube', 'AlarmStatus', 'PlantAlarm', 'OK', 'WARN', 'ERROR']

#: Largest step (and run id) a tube takes: the steps and run ids of the suite's messages.
_STEP_MAX = (1 << 64) - 1

#: diagnostic_msgs/DiagnosticStatus levels.
OK, WARN, ERROR = 0, 1, 2


@dataclass(frozen=True)
class StateTube:
    """Discs the certified state lies in, one or more per step (a robust certificate: one
    per cell of its plant box, the state in at least one): ``|x_k - centers[k - start_step,
    c]| <= radii[k - start_step, c]`` for some ``c``, for ``start_step <= k < start_step +
    len(centers)``, and ``|x_k - tail_center[c]| <= tail_radius[c]`` for some ``c`` after
    (W, var; radii in the Euclidean norm). ``end_step``: the tube says nothing from that step
    on (another certificate takes over there); ``run_id``: the run it is of (None: any)."""

    start_step: int
    centers: np.ndarray
    radii: np.ndarray
    tail_center: np.ndarray
    tail_radius: np.ndarray
    end_step: int | None = None
    run_id: int | None = None

    def __post_init__(self):
        object.__setattr__(self, 'start_step', integer('start_step', self.start_step,
                                                        hi=_STEP_MAX))
        for name in ('end_step', 'run_id'):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, integer(name, v, hi=_STEP_MAX))
        c = np.asarray(self.centers, dtype=float)
        c = c.reshape(c.shape[0], -1, 2)                            # (M, C, 2)
        r = np.asarray(self.radii, dtype=float).reshape(c.shape[0], -1)
        tc = np.asarray(self.tail_center, dtype=float).reshape(-1, 2)
        tr = np.asarray(self.tail_radius, dtype=float).reshape(-1)
        if r.shape != c.shape[:2] or tc.shape[0] != tr.shape[0] or tc.shape[0] < 1:
            raise ValueError(f'a tube needs one radius per disc: centers {c.shape}, radii '
                             f'{r.shape}, tail centres {tc.shape}, tail radii {tr.shape}')
        for name, v in (('centers', c), ('radii', r), ('tail_center', tc),
                        ('tail_radius', tr)):
            if not np.all(np.isfinite(v)):
                raise ValueError(f'the tube\'s {name} must be finite')
        object.__setattr__(self, 'centers', c)
        object.__setattr__(self, 'radii', r)
        object.__setattr__(self, 'tail_center', tc)
        object.__setattr__(self, 'tail_radius', tr)

    @classmethod
    def from_states(cls, start_step: int, states, radius, tail_radius=None, *,
                    end_step: int | None = None, run_id: int | None = None) -> 'StateTube':
        """A tube of ``radius`` (scalar or per step) around predicted ``states`` (M, 2); the
        tail is the last state with ``tail_radius`` (default the last radius)."""
        states = np.asarray(states, dtype=float).reshape(-1, 2)
        radii = np.broadcast_to(np.asarray(radius, dtype=float), (states.shape[0],)).copy()
        tail = float(radii[-1] if tail_radius is None else tail_radius)
        return cls(start_step, states, radii, states[-1].copy(), np.array([tail]),
                   end_step=end_step, run_id=run_id)

    def excess(self, step: int, p: float, q: float, run_id: int | None = None) -> float:
        """Distance (W, var) by which the state ``(p, q)`` of ``step`` lies outside the tube
        (<= 0 inside); NaN before the tube starts, from its ``end_step`` on and for another
        run."""
        i = int(step) - self.start_step
        if i < 0 or (self.end_step is not None and step >= self.end_step) or (
                self.run_id is not None and run_id is not None and run_id != self.run_id):
            return math.nan
        if i < self.centers.shape[0]:
            c, r = self.centers[i], self.radii[i]
        else:
            c, r = self.tail_center, self.tail_radius
        return float(np.min(np.hypot(p - c[:, 0], q - c[:, 1]) - r))


@dataclass(frozen=True)
class AlarmStatus:
    """``level`` (OK, WARN, ERROR), ``message`` (one line), ``refuse`` (refuse new requests),
    ``values`` (key -> str, for a DiagnosticStatus), ``identification`` (the last, or None)."""

    level: int
    message: str
    refuse: bool
    values: dict = field(default_factory=dict)
    identification: Identification | None = None


def _interval_relation(ident, declared):
    """('inside' | 'estimate outside' | 'outside', text) of the identified box against
    ``declared``: 'outside' when an identified interval is disjoint from the declared one,
    'estimate outside' when the intervals meet but an estimate lies outside the box."""
    rel, parts = 'inside', []
    for name, est, got, box, unit, scale in (
            ('R', ident.r, ident.r_interval, declared.r, 'ohm', 1.0),
            ('L', ident.l, ident.l_interval, declared.l, 'mH', 1e3)):
        if got[1] < box[0] or got[0] > box[1]:
            rel = 'outside'
        elif not box[0] <= est <= box[1] and rel != 'outside':
            rel = 'estimate outside'
        parts.append(f'{name} [{got[0] * scale:.4g}, {got[1] * scale:.4g}] {unit} vs declared '
                     f'[{box[0] * scale:.4g}, {box[1] * scale:.4g}]')
    return rel, '; '.join(parts)


class PlantAlarm:
    """Running identification and trajectory watch of one inverter (module docstring).

    Raises ``ValueError`` (the constructor) for any bad argument, naming it; ``observe``,
    ``observe_command`` and ``status`` raise nothing for numbers (a non-finite sample is
    left out of the identification).

    Parameters
    ----------
    nominal : PlantParams
        The controller's plant (omega of the model, the search's start).
    ts : float
        Sample period (s).
    declared : PlantUncertainty or None
        The box the certificates assume (None: the exact nominal plant, a box of one point).
    delay : {0, 1}
        The loop's computation delay.
    window, every : int
        Samples identified, and new samples between identifications.
    confidence : float
        Of the identified box.
    noise : (float, float)
        Bounds of the sensor error on P (W) and Q (var): the trajectory check's tolerance.
    """

    def __init__(self, nominal: PlantParams, ts: float, declared=None, *, delay: int = 0,
                 window: int = 2000, every: int = 500, confidence: float = DEFAULT_CONFIDENCE,
                 noise=(0.0, 0.0)) -> None:
        # on demand: the certificate package (scipy, cvxpy), only to compare with a declared box
        from inv_certificate.uncertainty import PlantUncertainty
        if not isinstance(nominal, PlantParams):
            raise ValueError(f'nominal must be a PlantParams, got {type(nominal).__name__}')
        if declared is None:
            declared = PlantUncertainty(r=(nominal.r, nominal.r), l=(nominal.l, nominal.l))
        if not isinstance(declared, PlantUncertainty):
            raise ValueError(f'declared must be a PlantUncertainty or None, got '
                             f'{type(declared).__name__}')
        ts = real('ts', ts, unit='s', lo=0.0, lo_open=True)
        confidence = real('confidence', confidence, lo=0.0, lo_open=True, hi=1.0)
        if confidence >= 1.0:
            raise ValueError(f'confidence must be below 1, got {confidence!r}')
        noise = pairs('noise', noise)
        if noise.shape != (2,) or not np.all(np.isfinite(noise)) or np.any(noise < 0):
            raise ValueError(f'noise must be two finite bounds >= 0 (W, var), got {noise!r}')
        if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or int(
                delay) not in (0, 1):
            raise ValueError(f'delay must be 0 or 1 (periods), got {delay!r}')
        for name, v, lo in (('window', window, 40), ('every', every, 1)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not (
                    lo <= v <= MAX_STEPS):
                raise ValueError(f'{name} must be an integer in [{lo}, {MAX_STEPS}], got {v!r}')
        self.nominal, self.ts, self.declared = nominal, ts, declared
        self.delay, self.window, self.every = int(delay), int(window), int(every)
        self.confidence = confidence
        self.tolerance = float(math.hypot(*noise))
        self._meas = deque(maxlen=self.window + 2)
        self._cmd = deque(maxlen=self.window + 2)
        self._new = 0
        self._ident: Identification | None = None
        self._ident_note = 'no identification yet'
        self._tube: StateTube | None = None
        self._tube_note = ''
        self._worst_excess = -math.inf
        self._left_at = None

    def set_tube(self, tube: StateTube | None, note: str = '') -> None:
        """The certified set of the certificate now in force (None: none; ``note`` says why,
        on the status). A state that left an earlier tube is not forgotten: as for the
        identified box, a plant found outside what was proved does not come back in."""
        self._tube = tube
        self._tube_note = note
        self._worst_excess = -math.inf

    def observe_command(self, *, step: int, run_id: int, u_p: float, u_q: float) -> None:
        """The command computed from the measurement of ``step``."""
        self._cmd.append((step, run_id, u_p, u_q))

    def observe(self, *, step: int, run_id: int, p: float, q: float, vg: float,
                u_p: float | None = None, u_q: float | None = None) -> None:
        """A measurement of ``step`` and, when known, the command computed from it (or give
        the command to :meth:`observe_command` when it arrives)."""
        self._meas.append((step, run_id, p, q, vg))
        if u_p is not None and u_q is not None:
            self._cmd.append((step, run_id, u_p, u_q))
        self._new += 1
        if self._tube is not None:
            ex = self._tube.excess(step, p, q, run_id) - self.tolerance
            if ex > self._worst_excess:
                self._worst_excess = ex
            if ex > 0.0 and self._left_at is None:
                self._left_at = (int(step), float(ex))
        if self._new >= self.every and len(self._meas) >= min(self.window, 40):
            self._identify()

    def _identify(self) -> None:
        self._new = 0
        m = np.array(self._meas, dtype=float).reshape(-1, 5)
        c = np.array(self._cmd, dtype=float).reshape(-1, 4)
        meas = {'step': m[:, 0].astype(np.int64), 'run_id': m[:, 1].astype(np.int64),
                'p': m[:, 2], 'q': m[:, 3], 'vg': m[:, 4]}
        cmd = {'step': c[:, 0].astype(np.int64), 'run_id': c[:, 1].astype(np.int64),
               'u_p': c[:, 2], 'u_q': c[:, 3]}
        try:
            self._ident, _ = identify_recording(meas, cmd, self.ts, self.nominal.omega,
                                                delay=self.delay, confidence=self.confidence,
                                                nominal=self.nominal)
            self._ident_note = ''
        except IdentificationError as exc:
            # a quiet window shows nothing new: the last identification stands (a plant found
            # outside the box does not come back in by resting at a setpoint)
            self._ident_note = f'nothing identified in the last {len(m)} samples: {exc}'

    def status(self) -> AlarmStatus:
        """The alarm now: the worst of the two checks."""
        values = {'declared_r': f'{self.declared.r[0]:.6g}..{self.declared.r[1]:.6g} ohm',
                  'declared_l': f'{self.declared.l[0]:.6g}..{self.declared.l[1]:.6g} H'}
        level, msgs, refuse = OK, [], False
        ident = self._ident
        if ident is not None:
            rel, text = _interval_relation(ident, self.declared)
            ri, li, res = ident.r_interval, ident.l_interval, ident.residual_rms
            values.update({'identified_r': f'{ri[0]:.6g}..{ri[1]:.6g} ohm',
                           'identified_l': f'{li[0]:.6g}..{li[1]:.6g} H',
                           'confidence': f'{ident.confidence:g}',
                           'residual': f'{res[0]:.4g} W, {res[1]:.4g} var'})
            if rel == 'outside':
                level, refuse = ERROR, True
                msgs.append(f'identified plant outside the declared box at '
                            f'{ident.confidence * 100:g} % confidence ({text}): the '
                            f'certificates do not cover it; new requests refused')
            elif rel == 'estimate outside':
                level = WARN
                msgs.append(f'identified estimate outside the declared box, its interval '
                            f'still meets it ({text})')
            else:
                msgs.append(f'identified plant consistent with the declared box ({text})')
            if self._ident_note:
                msgs.append(f'(since: {self._ident_note})')
        else:
            msgs.append(self._ident_note)
        if self._left_at is not None:
            step, ex = self._left_at
            level, refuse = ERROR, True
            msgs.append(f'measured state left the certified set at step {step} by {ex:.4g} '
                        f'(W, var beyond the sensor error): new requests refused')
        if self._tube is not None:
            values['trajectory_excess'] = f'{self._worst_excess:.4g}'
            values['trajectory_check'] = (f'from step {self._tube.start_step}'
                                          + (f' to {self._tube.end_step}'
                                             if self._tube.end_step is not None else ''))
        else:
            values['trajectory_check'] = self._tube_note or 'no certified set in force'
        return AlarmStatus(level=level, message='; '.join(msgs), refuse=refuse, values=values,
                           identification=ident)
