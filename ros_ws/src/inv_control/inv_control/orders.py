"""The controller's value types (a leaf module): the order to re-verify, the verdicts, the
gain change, and the well-formedness rule of an order and of a plan's segments.

A plan's segments have one shape everywhere: ``((start_step, (p_ref, q_ref)), ...)``, start
steps relative to the order's ``start_step``, the first 0 (the shape of
:class:`inv_auth.signed.SetpointFields`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from inv_core import DELAYS, PlantParams, checks
from inv_certificate import PlantUncertainty

__all__ = ['MAX_PLAN_SEGMENTS', 'MAX_PLAN_SPAN', 'SetpointOrder', 'Ack', 'GainChange',
           'GainAck', 'malformed', 'malformed_segments']

#: Plans with more segments than this are refused as malformed (the planner's plans have
#: at most inv_certificate.plan.MAX_PLAN_STEPS + 1; each segment costs a hold certificate).
MAX_PLAN_SEGMENTS = 2_000
#: The last switch of a plan must come within this many steps of its start (the walk of
#: a re-verification is explicit up to the last switch).
MAX_PLAN_SPAN = 5_000


@dataclass(frozen=True)
class SetpointOrder:
    """An admitted setpoint as the controller receives it (``p_ref``, ``q_ref``: the
    certificate's x_ref, W and var; the Setpoint message carries it once)."""

    p_ref: float
    q_ref: float
    start_step: int
    run_id: int
    certificate_id: str
    admitted: bool            # what the certificate claims
    gain: tuple               # K the certificate was computed with (row-major, 4)
    ts: float
    params: PlantParams | None
    pairing_token: str = ''   # the admission node's token (must equal the controller's)
    segments: tuple = ()      # a certified plan ((start_step, (p, q)), ...), relative to
                              # start_step; () = the single reference (see plan_runner)
    uncertainty: tuple | None = None   # the plant box its certificate proves (None: nominal)
    delay: int = 0            # the computation delay (periods) its certificate proves
    window: int | None = None  # the device write window (periods) its certificate covers
                               # (None: the exact switch step; inv_certificate.window)


@dataclass(frozen=True)
class Ack:
    """The controller's verdict on an order."""

    order: SetpointOrder
    accepted: bool
    applied_step: int
    reason: str
    certificate: object | None     # the controller's re-verification (Certificate) or None
    phase: str = ''                # plans: started | completed | stopped ('' single setpoint)
    segment: int = 0               # plans: index of the segment the ack is about


@dataclass(frozen=True)
class GainChange:
    """A scheduled change of K: in force for the commands from ``switch_step`` on.

    ``gain`` row-major (4,), V^2/W; ``previous`` the gain it replaces.
    """

    change_id: str
    gain: tuple
    previous: tuple
    switch_step: int
    run_id: int | None


@dataclass(frozen=True)
class GainAck:
    """The controller's verdict on a gain change at its switch step.

    ``certificate`` is the certification of the setpoint in force from the
    measured state at ``applied_step`` under the new gain (None if none ran).
    """

    change: GainChange
    accepted: bool
    applied_step: int
    reason: str
    certificate: object | None


def _finite(v) -> bool:
    return checks.is_finite_real(v)


def malformed(order: SetpointOrder) -> str | None:
    """None if the order is well-formed (sizes, finite numbers), else why not.

    A setpoint may come from anyone on the topic: a malformed one must be refused
    with a reason, never raise inside the measurement callback.
    """
    if not (_finite(order.p_ref) and _finite(order.q_ref)):
        return (f'setpoint is not finite (two real numbers needed): '
                f'[{checks.show(order.p_ref)}, {checks.show(order.q_ref)}]')
    if not isinstance(order.gain, (tuple, list, np.ndarray)):
        return f'certificate gain must be 4 numbers (K 2x2 row-major), got {checks.show(order.gain)}'
    gain = tuple(order.gain)
    if len(gain) != 4:
        return (f'certificate gain has {len(gain)} entries, expected 4 (K 2x2 row-major)')
    if not all(_finite(v) for v in gain):
        return (f'certificate gain is not finite (4 real numbers needed): '
                f'{[checks.show(v, 30) for v in gain]}')
    if not (_finite(order.ts) and order.ts > 0):
        return (f'certificate period ts must be a positive number of seconds, got '
                f'{checks.show(order.ts)}')
    if isinstance(order.start_step, bool) or not isinstance(order.start_step, int) \
            or order.start_step < 0:
        return f'start_step must be an integer >= 0, got {checks.show(order.start_step)}'
    if isinstance(order.run_id, bool) or not isinstance(order.run_id, int) \
            or not -(1 << 63) <= order.run_id < (1 << 64):
        return f'run_id must be a 64-bit integer, got {checks.show(order.run_id)}'
    if not isinstance(order.certificate_id, str) or not isinstance(order.pairing_token, str):
        return 'certificate_id and pairing_token must be strings'
    if order.params is not None and not isinstance(order.params, PlantParams):
        return f'params must be a PlantParams or None, got {checks.show(order.params)}'
    if not isinstance(order.segments, tuple):
        return f'segments must be a tuple, got {checks.show(order.segments)}'
    if order.uncertainty is not None:
        try:
            if PlantUncertainty(*order.uncertainty).as_tuple() != order.uncertainty:
                raise ValueError('not in the form ((r_lo, r_hi), (l_lo, l_hi), omega band)')
        except (TypeError, ValueError) as exc:
            return f'certificate plant box is malformed: {checks.show(order.uncertainty)} ({exc})'
    if isinstance(order.delay, bool) or not isinstance(order.delay, int) \
            or order.delay not in DELAYS:
        return f'certificate delay must be one of {list(DELAYS)}, got {checks.show(order.delay)}'
    w = order.window
    if w is not None and (isinstance(w, bool) or not isinstance(w, int) or not 0 <= w < 1 << 32):
        return f'certificate write window must be None or periods in [0, 2^32), got {checks.show(w)}'
    return malformed_segments(order)


def malformed_segments(order: SetpointOrder) -> str | None:
    """None if ``order.segments`` is a well-formed plan for ``order``'s setpoint, else why."""
    segs = order.segments
    if not isinstance(segs, tuple) or not segs:
        return None
    if len(segs) > MAX_PLAN_SEGMENTS:
        return f'plan has {len(segs)} segments, more than {MAX_PLAN_SEGMENTS}'
    prev = -1
    for i, seg in enumerate(segs):
        try:
            s, (p, q) = seg
        except (TypeError, ValueError):
            return f'plan segment {i} is not (start_step, (P_ref, Q_ref))'
        if isinstance(s, bool) or not isinstance(s, int) or s <= prev:
            return (f'plan segment {i} starts at step {s!r}: start steps must be integers '
                    'increasing strictly from 0')
        if i == 0 and s != 0:
            return f'the first plan segment must start at step 0, got {s}'
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (p, q)):
            return f'plan segment {i} reference is not finite: [{p!r}, {q!r}]'
        prev = s
    if prev > MAX_PLAN_SPAN:
        return f'the last switch of the plan is at step {prev}, beyond {MAX_PLAN_SPAN}'
    last = segs[-1][1]
    if (float(last[0]), float(last[1])) != (float(order.p_ref), float(order.q_ref)):
        return (f'the last plan segment [{last[0]:g}, {last[1]:g}] is not the certificate\'s '
                f'setpoint [{order.p_ref:g}, {order.q_ref:g}]')
    return None
