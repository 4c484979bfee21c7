"""A SunSpec device's write window as the admission node knows it (a leaf value type).

The device's driver measures in how many control periods a write takes effect and publishes
it with the reference the device holds (topic ``write_window``, docs/device.md); the
admission core certifies over it (:meth:`inv_admission.admission.Admission.on_write_window`).
Under a computation delay the driver adds the command in force at the poll's step (its
device's snapshot): ``command``, to pass to :func:`inv_certificate.window.certify_window`
with the measurement of session step ``step`` (the snapshot's state).
"""

from __future__ import annotations

from dataclasses import dataclass

from inv_core import checks
from inv_certificate.window import CommandInForce

__all__ = ['DeviceWindow']


@dataclass(frozen=True)
class DeviceWindow:
    """What a device's driver measured: a write is in force within ``steps`` control periods
    of a poll (session ``run_id``); the reference the device holds [P W, Q var] (None: not
    known, 704 disabled); half widths (W, var) of the measurement error of P, Q; under a
    delay the command in force at session step ``step`` (its state and reference known within
    the quantisation; None: no delay)."""

    run_id: int
    steps: int
    reference: tuple | None
    quantisation: tuple
    command: CommandInForce | None = None
    step: int | None = None

    @classmethod
    def of(cls, run_id, steps, reference, quantisation, command=None,
           step=None) -> 'DeviceWindow':
        """A checked DeviceWindow (``command``: ``(x, reference)`` pairs [P W, Q var] or None,
        ``step`` the session step it is of); ValueError naming the bad value (never another
        error)."""
        try:
            held = None
            if command is not None:
                cx, cr = (tuple(checks.real('command', v) for v in pair) for pair in command)
                if len(cx) != 2 or len(cr) != 2:
                    raise ValueError('command: two pairs [P, Q]')
                step = checks.integer('command step', step, lo=0, hi=(1 << 64) - 1)
                held = (cx, cr)
            run_id = checks.integer('run_id', run_id, lo=-(1 << 63), hi=(1 << 64) - 1)
            steps = checks.integer('write window', steps, lo=0, hi=(1 << 32) - 1)
            q = tuple(checks.real('quantisation', v, lo=0.0) for v in quantisation)
            ref = None if reference is None else tuple(checks.real('reference', v)
                                                        for v in reference)
        except TypeError as exc:
            raise ValueError(str(exc)) from None
        if len(q) != 2 or (ref is not None and len(ref) != 2):
            raise ValueError('reference and quantisation are pairs [P, Q]')
        cmd = None if held is None else CommandInForce(held[0], held[1], q)
        return cls(int(run_id), int(steps), ref, q, cmd, None if cmd is None else int(step))
