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
* **Snapshot** (vendor model 64900, the simulated device: :func:`read_snapshot`). One read
  of the model is one control step: ``Step``, the state ``SnW``, ``SnVar`` and ``SnV``
  (LNV, RMS) of that step, and where the command in force over it came from: the measured
  ``CmdW``, ``CmdVar`` and the reference ``CmdWRef``, ``CmdVarRef`` the law computed it with
  (one period before under a computation delay). What a delayed write window starts from.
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

__all__ = ['Reading', 'read_measurement', 'Snapshot', 'read_snapshot', 'SNAPSHOT_POINTS',
           'rms_to_amplitude', 'amplitude_to_rms',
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


#: The points of one snapshot in vendor model 64900 (scale factors ``Sn_SF``, ``SnV_SF``).
SNAPSHOT_POINTS = ('Step', 'SnW', 'SnVar', 'SnV', 'CmdW', 'CmdVar', 'CmdWRef', 'CmdVarRef')


@dataclass(frozen=True)
class Snapshot:
    """One control step of a device's loop, read at once: the step, the state [P W, Q var],
    V_G (amplitude, V), the measured state and the reference the command in force over the
    step was computed from, and the half register steps of the powers (W, var: the
    quantisation of the five power pairs) and of V_G (V, amplitude)."""

    step: int
    x: tuple
    vg: float
    command_x: tuple
    command_reference: tuple
    quantisation: tuple
    vg_quantisation: float


def read_snapshot(m64900: ModelValues) -> Snapshot:
    """The snapshot of vendor model 64900 (SunSpecError naming a point that is absent or not
    implemented, or a voltage that is not positive)."""
    if m64900.model.model_id != 64900:
        raise SunSpecError(f'a snapshot is read from vendor model 64900, not model '
                           f'{m64900.model.model_id}')
    vals = {name: m64900.required(name) for name in SNAPSHOT_POINTS}
    sf, sfv = m64900.sf('SnW'), m64900.sf('SnV')
    v_rms = vals['SnV']
    if not v_rms > 0.0:
        raise SunSpecError(f'model 64900 SnV = {v_rms:g} V is not positive')
    half = 0.5 * 10.0 ** sf
    return Snapshot(step=int(m64900.raw('Step')), x=(vals['SnW'], vals['SnVar']),
                    vg=rms_to_amplitude(v_rms), command_x=(vals['CmdW'], vals['CmdVar']),
                    command_reference=(vals['CmdWRef'], vals['CmdVarRef']),
                    quantisation=(half, half),
                    vg_quantisation=rms_to_amplitude(0.5 * 10.0 ** sfv))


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
