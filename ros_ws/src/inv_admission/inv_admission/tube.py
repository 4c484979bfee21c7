"""The certified set the plant alarm watches the running loop against (ROS-free).

Under a plant box the admission proves every certificate for every plant of the box; so the
states the running plant can be in, from an exact measurement with the reference the
controller acknowledged, are known: the robust walk's per-cell discs at every step and its
tail (:func:`inv_certificate.robust_tube.robust_tube`). A measured state outside them means
the plant is not one the proofs cover (or the loop is not the modelled one): the alarm
(:class:`inv_identify.alarm.PlantAlarm`) says so and the node refuses new requests.

When: the node builds a tube at the first measurement at or after the step an
acknowledgement names (a setpoint or a plan phase applied, a setpoint refused, a gain
change), from that measurement, the reference the schedule has in force there and the gain
in force. The tube ends at the next switch the schedule holds (a pending setpoint, a plan's
next segment: that one's acknowledgement builds the next tube); with none pending it holds
for every later step (its tail).

Not built (the status says why): without a plant box (the alarm runs only with one), with a
computation delay or declared sensor noise (the tube from an exact measurement without delay
is what the robust walk gives; the measured state then does not determine the future), on a
device (writes land within a window).
"""

from __future__ import annotations

from inv_certificate.robust_tube import robust_tube
from inv_identify.alarm import StateTube

__all__ = ['TUBE_STEPS', 'certified_tube']

#: Steps of per-step discs before the tail (at most the robust walk's cap).
TUBE_STEPS = 500


def certified_tube(core, steps: int = TUBE_STEPS):
    """``(StateTube or None, note)`` from ``core``'s latest measurement (an
    :class:`inv_admission.admission.Admission`); ``note`` says why there is none. Never
    raises: a tube that cannot be built is None with the reason."""
    unc = core.model_kw.get('uncertainty')
    lt = core.latest
    if unc is None:
        return None, 'no plant box declared'
    if core.model_kw.get('delay'):
        return None, 'not checked under a computation delay'
    if not core.noise.is_zero:
        return None, 'not checked with declared sensor noise'
    if core.cfg.write_window:
        return None, 'not checked on a device (writes land within a window)'
    if lt is None:
        return None, 'no measurement yet'
    k = lt.step
    later = [s for s, _, _ in core.schedule.entries if s > k]
    end = min(later) if later else None
    n = steps if end is None else min(steps, end - k - 1)
    if n < 1:
        return None, f'the next switch (step {end}) is too close'
    try:
        t = robust_tube(core.cfg.params, core.gain, core.cfg.ts, unc, lt.x, core.ref_at(k),
                        n)
    except ValueError as exc:
        return None, f'no certified set: {exc}'
    return StateTube(start_step=k + 1, centers=t.centres, radii=t.radii,
                     tail_center=t.tail_centres, tail_radius=t.tail_radii, end_step=end,
                     run_id=lt.run_id), ''
