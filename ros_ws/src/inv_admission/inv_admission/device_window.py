"""A SunSpec device's write window as the admission node knows it (a leaf value type).

The device's driver measures in how many control periods a write takes effect and publishes
it with the reference the device holds (topic ``write_window``, docs/device.md); the
admission core certifies over it (:meth:`inv_admission.admission.Admission.on_write_window`).
"""

from __future__ import annotations

from dataclasses import dataclass

from inv_core import checks

__all__ = ['DeviceWindow']


@dataclass(frozen=True)
class DeviceWindow:
    """What a device's driver measured: a write is in force within ``steps`` control periods
    of a poll (session ``run_id``); the reference the device holds [P W, Q var] (None: not
    known, 704 disabled); half widths (W, var) of the measurement error of P, Q."""

    run_id: int
    steps: int
    reference: tuple | None
    quantisation: tuple

    @classmethod
    def of(cls, run_id, steps, reference, quantisation) -> 'DeviceWindow':
        """A checked DeviceWindow; ValueError naming the bad value (never another error)."""
        try:
            run_id = checks.integer('run_id', run_id, lo=-(1 << 63), hi=(1 << 64) - 1)
            steps = checks.integer('write window', steps, lo=0, hi=(1 << 32) - 1)
            q = tuple(checks.real('quantisation', v, lo=0.0) for v in quantisation)
            ref = None if reference is None else tuple(checks.real('reference', v)
                                                        for v in reference)
        except TypeError as exc:
            raise ValueError(str(exc)) from None
        if len(q) != 2 or (ref is not None and len(ref) != 2):
            raise ValueError('reference and quantisation are pairs [P, Q]')
        return cls(int(run_id), int(steps), ref, q)
