"""What the suite reads from model 701 and writes to model 704, in the paper's quantities.

Conventions (docs/device.md):

* **Voltage.** 701 ``LNV`` is the line-to-neutral RMS voltage (``LLV`` line-to-line RMS); the
  paper's ``V_G`` is the phase voltage *amplitude* (``P = 1.5 v i``, amplitude-invariant
  Clarke/Park): ``V_G = sqrt(2) LNV = sqrt(2/3) LLV``.
* **Power signs.** ``W`` > 0: active power injected into the grid (the paper's P > 0);
  ``Var`` > 0: reactive power injected (over-excited, the paper's Q > 0). 704 ``WSet`` and
  ``VarSet`` use the same signs.
* **Setpoints.** ``WSetEna = 1`` with ``WSetMod = WATTS`` makes ``WSet * 10^WSet_SF`` the
  active-power reference; ``VarSetEna = 1`` with ``VarSetMod = VARS`` makes
  ``VarSet * 10^VarSet_SF`` the reactive one. The values are integers: the setpoint the
  device runs is the **quantised** value (:func:`setpoint_raw` returns it: certify that one).
* **Autonomy.** Reversion timers (``*Rvrt*``) and ramps (``WRmp``, ``VarRmp``) would move
  the setpoint behind the certificate's back: :func:`autonomy_refusals` names every one that
  is enabled.

Every function raises :class:`~inv_sunspec.models.SunSpecError` (one line naming the point)
for a model that lacks what is needed; never any other exception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from inv_sunspec.codec import ModelValues, quantise, scaled
from inv_sunspec.models import SunSpecError

__all__ = ['Reading', 'read_measurement', 'rms_to_amplitude', 'amplitude_to_rms',
           'setpoint_raw', 'read_setpoint', 'autonomy_refusals', 'SETPOINT_POINTS',
           'WATTS', 'VARS', 'ENABLED', 'DISABLED']

WATTS = 1      # WSetMod
VARS = 4       # VarSetMod
ENABLED, DISABLED = 1, 0

#: The 704 points one setpoint write sets (one FC16 request spans WSetEna ... VarSet).
SETPOINT_POINTS = ('WSetEna', 'WSetMod', 'WSet', 'VarSetEna', 'VarSetMod', 'VarSet')


def rms_to_amplitude(v_rms: float) -> float:
    """Phase RMS (``LNV``) -> the paper's amplitude ``V_G``."""
    return math.sqrt(2.0) * float(v_rms)


def amplitude_to_rms(v_amp: float) -> float:
    return float(v_amp) / math.sqrt(2.0)


@dataclass(frozen=True)
class Reading:
    """One poll of model 701: P (W), Q (var), V_G (amplitude, V), the RMS it came from, Hz."""

    p: float
    q: float
    vg: float
    v_rms: float
    hz: float | None


def read_measurement(m701: ModelValues) -> Reading:
    """P, Q and V_G from model 701 (SunSpecError naming a missing or unscalable point)."""
    p = m701.required('W')
    q = m701.required('Var')
    lnv = m701.value('LNV')
    if lnv is not None:
        v_rms = lnv
    else:
        llv = m701.value('LLV')
        if llv is None:
            raise SunSpecError('model 701 implements neither LNV nor LLV: no grid voltage')
        v_rms = llv / math.sqrt(3.0)
    if not v_rms > 0.0:
        raise SunSpecError(f'model 701 voltage {v_rms:g} V is not positive')
    return Reading(p=p, q=q, vg=rms_to_amplitude(v_rms), v_rms=v_rms, hz=m701.value('Hz'))


def setpoint_raw(m704: ModelValues, p: float, q: float) -> tuple[dict, float, float]:
    """The raw points of one setpoint write and the values the device will run.

    Returns ``(raw, p_written, q_written)``: ``raw`` maps :data:`SETPOINT_POINTS` to integers
    (enables on, modes WATTS / VARS, WSet / VarSet quantised with their scale factors);
    ``p_written``, ``q_written`` = raw * 10^sf. SunSpecError if a point or its scale factor is
    not implemented, or the value does not fit.
    """
    for name in SETPOINT_POINTS:
        m704.model.point(name)
    w_sf, var_sf = m704.sf('WSet'), m704.sf('VarSet')
    if w_sf is None or var_sf is None:
        raise SunSpecError('model 704 WSet / VarSet have no scale factor')
    w_raw = quantise(m704.model.point('WSet'), p, w_sf)
    var_raw = quantise(m704.model.point('VarSet'), q, var_sf)
    raw = {'WSetEna': ENABLED, 'WSetMod': WATTS, 'WSet': w_raw,
           'VarSetEna': ENABLED, 'VarSetMod': VARS, 'VarSet': var_raw}
    return raw, scaled(w_raw, w_sf), scaled(var_raw, var_sf)


def read_setpoint(m704: ModelValues) -> tuple[float | None, float | None]:
    """The (P, Q) references model 704 holds: a value when enabled in WATTS / VARS, None when
    disabled; SunSpecError when enabled in another mode (the suite does not write those)."""
    out = []
    for ena, mod, val, unit_mod, unit in (('WSetEna', 'WSetMod', 'WSet', WATTS, 'WATTS'),
                                          ('VarSetEna', 'VarSetMod', 'VarSet', VARS, 'VARS')):
        e = m704.raw(ena)
        if e is None or e == DISABLED:
            out.append(None)
            continue
        if e != ENABLED:
            raise SunSpecError(f'model 704 {ena} = {e} is neither DISABLED nor ENABLED')
        mode = m704.raw(mod)
        if mode != unit_mod:
            raise SunSpecError(f'model 704 {mod} = {mode}: the suite runs {unit} only')
        out.append(m704.required(val))
    return out[0], out[1]


def autonomy_refusals(m704: ModelValues) -> list:
    """Reasons the device could move its setpoint by itself: an enabled reversion or a ramp."""
    reasons = []
    for name in ('WSetEnaRvrt', 'VarSetEnaRvrt', 'PFWInjEnaRvrt', 'PFWAbsEnaRvrt',
                 'WMaxLimPctEnaRvrt'):
        v = m704.raw(name) if name in m704.model.points else None
        if v not in (None, DISABLED):
            reasons.append(f'model 704 {name} = {v}: a reversion timer is enabled')
    for name in ('WRmp', 'VarRmp'):
        v = m704.raw(name) if name in m704.model.points else None
        if v not in (None, 0):
            reasons.append(f'model 704 {name} = {v}: a ramp would move the setpoint gradually')
    return reasons
