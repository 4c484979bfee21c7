"""Identify the plant of a recorded run (read with the suite's own reader, inv_bag).

Every suite bag holds what the identification needs: ``measurement`` (P, Q, V_G per step)
and ``command`` (u_P, u_Q per step). The period ``ts`` and the nominal plant (``omega``, and
where the search starts) come from the run's certificates (decisions, setpoints, acks);
a bag without any takes them from the arguments (default: the shipped period and Table I).
"""

from __future__ import annotations

from dataclasses import dataclass

from inv_core import PlantParams
from inv_core.defaults import DEFAULT_TS

from inv_identify.estimate import (DEFAULT_CONFIDENCE, Identification, IdentificationError,
                                   identify_recording)

__all__ = ['BagIdentification', 'identify_bag', 'recorded_model']


@dataclass(frozen=True)
class BagIdentification:
    """``best``: the identification; ``tried``: ``{delay: Identification or reason}``;
    ``nominal``, ``ts``: the model it used and where they came from (``source``)."""

    best: Identification
    tried: dict
    nominal: PlantParams
    ts: float
    source: str


def recorded_model(run) -> tuple:
    """``(PlantParams, ts, where)`` of the first certificate of a loaded run, or None."""
    for kind, items in (('decision', run.decisions), ('setpoint', run.setpoints),
                        ('ack', run.acks)):
        for item in items:
            cert = item.get('certificate')
            if cert is not None and getattr(cert, 'params', None) is not None:
                return cert.params, float(cert.ts), f'the first {kind} certificate'
    return None


def identify_bag(path, *, namespace=None, delay=None, confidence=DEFAULT_CONFIDENCE,
                 ts=None, nominal: PlantParams | None = None,
                 fit_omega: bool = True) -> BagIdentification:
    """Load ``path`` (:func:`inv_bag.bagdata.load_run`) and identify its plant.

    ``ts`` / ``nominal`` given override the recorded model; ``delay`` None: chosen by the
    data; ``fit_omega``: omega fitted with R and L, else held at the nominal
    (:func:`inv_identify.estimate.identify_recording`).

    Raises
    ------
    IdentificationError
        Not enough data, or no excitation (says why).
    FileNotFoundError, ValueError
        From the reader (a truncated bag: ``inv_bag.integrity.TruncatedBagError``).
    """
    # on demand: inv_bag (mcap decoders), only for a bag; the core fits arrays
    from inv_bag.bagdata import load_run
    run = load_run(path, namespace)
    if run.meas['step'].shape[0] == 0 or run.cmd['step'].shape[0] == 0:
        raise IdentificationError(f'{path}: no measurements or no commands recorded '
                                  f'(measurements {run.meas["step"].shape[0]}, commands '
                                  f'{run.cmd["step"].shape[0]})')
    rec = recorded_model(run)
    source = 'arguments'
    if rec is not None and (ts is None or nominal is None):
        source = rec[2]
    model = nominal if nominal is not None else (rec[0] if rec else PlantParams())
    period = ts if ts is not None else (rec[1] if rec else DEFAULT_TS)
    if rec is None and (ts is None or nominal is None):
        source = 'the defaults (no certificate in the bag)'
    best, tried = identify_recording(run.meas, run.cmd, period, model.omega, delay=delay,
                                     confidence=confidence, nominal=model,
                                     fit_omega=fit_omega)
    return BagIdentification(best=best, tried=tried, nominal=model, ts=period, source=source)
