"""The simulated device's SunSpec registers: what a read returns, what a write may change.

Layout (base 40000): "SunS", model 1 (common), 701 (DER AC measurement), 702 (DER capacity),
704 (DER AC controls), 64900 (the suite's vendor model: step counter, applied writes), end
model. Points the device does not have hold SunSpec's "not implemented" value.

Reads: 701 and 64900 are encoded from the loop's latest step when read; the rest is the
register image. 64900's snapshot points (``SnW``, ``SnVar``, ``SnV``: the state and V_G of
step ``Step``; ``CmdW``, ``CmdVar``, ``CmdWRef``, ``CmdVarRef``: the measured state and the
reference the command in force over that step was computed from) are written with ``Step``
under the step lock, so one read of the model is one consistent snapshot.

Writes (function codes 6 and 16) are accepted only inside model 704 and only
for the setpoint points (``WSetEna``, ``WSetMod``, ``WSet``, ``VarSetEna``, ``VarSetMod``,
``VarSet``): any other register in the written span must keep its value (a span rewriting what
it read is fine), so reversion timers and ramps stay disabled / not implemented. A setpoint is
refused (exception 3, illegal data value) when an enable is not 0 / 1, a mode is not WATTS /
VARS, or the value is beyond the 702 rating; a write outside 704 or cutting a point is refused
with exception 2 (illegal data address). An accepted write is one reference change, handed to
the loop at once, in force from the next control period.
"""

from __future__ import annotations

import math

from inv_sunspec.codec import ModelValues, encode_raw, quantise, scaled
from inv_sunspec.der import DISABLED, ENABLED, SETPOINT_POINTS, VARS, WATTS, amplitude_to_rms
from inv_sunspec.models import (MARKER, VENDOR_MODEL_ID, DeviceLayout, SunSpecError,
                                device_layout)

from inv_device.config import DeviceConfig
from inv_device.loop import StepState

__all__ = ['RegisterBank', 'MODELS', 'ILLEGAL_ADDRESS', 'ILLEGAL_VALUE']

MODELS = (1, 701, 702, 704, VENDOR_MODEL_ID)
ILLEGAL_ADDRESS, ILLEGAL_VALUE = 2, 3


def _put(regs: list, mv_base: int, model, name: str, raw) -> None:
    p = model.point(name)
    regs[mv_base + p.offset:mv_base + p.offset + p.size] = encode_raw(p, raw)


class RegisterBank:
    """The register image of the device (addresses from ``layout.base``)."""

    def __init__(self, cfg: DeviceConfig, base: int = 40000) -> None:
        self.cfg = cfg
        self.layout: DeviceLayout = device_layout(MODELS, base)
        self.base = base
        self.regs = [0] * self.layout.size
        self.regs[0:2] = list(MARKER)
        for m in self.layout.models:
            off = self.layout.addresses[m.model_id] - base
            for p in m.points.values():
                if p.type == 'pad':
                    continue
                self.regs[off + p.offset:off + p.offset + p.size] = encode_raw(p, None) \
                    if p.name not in ('ID', 'L') else encode_raw(p, m.model_id if p.name == 'ID'
                                                                 else m.length)
        end = self.layout.end_address - base
        self.regs[end:end + 2] = [0xFFFF, 0]
        self._static()
        #: Writes the loop took: count; the step the last one was first in force.
        self.write_seq = 0
        self.applied_step = 0

    # --- helpers ----------------------------------------------------------------------------
    def _off(self, model_id: int) -> int:
        return self.layout.addresses[model_id] - self.base

    def set_point(self, model_id: int, name: str, raw) -> None:
        _put(self.regs, self._off(model_id), self.layout.model(model_id), name, raw)

    def model_values(self, model_id: int) -> ModelValues:
        off = self._off(model_id)
        m = self.layout.model(model_id)
        return ModelValues(m, self.regs[off:off + m.size])

    def _static(self) -> None:
        c, sc = self.cfg, self.cfg.scale
        for name, text in (('Mn', 'inv-suite'), ('Md', 'simulated inverter'), ('Opt', 'paper loop'),
                           ('Vr', '0.1.0'), ('SN', 'SIM-0001')):
            self.set_point(1, name, text)
        self.set_point(1, 'DA', c.unit_id)
        for name in ('W_SF', 'Var_SF', 'VA_SF', 'PF_SF', 'A_SF', 'V_SF', 'Hz_SF'):
            self.set_point(701, name, sc[name])
        self.set_point(701, 'ACType', 2)        # THREE_PHASE: P = 1.5 v i is the three-phase total
        self.set_point(701, 'St', 1)
        self.set_point(701, 'InvSt', 3)
        self.set_point(701, 'ConnSt', 1)
        m702 = self.layout.model(702)
        for name in ('W_SF', 'Var_SF', 'VA_SF', 'V_SF'):
            self.set_point(702, name, 0)
        v_nom = amplitude_to_rms(0.5 * (c.device.plant.vg_min + c.device.plant.vg_max))
        for name, v in (('WMaxRtg', c.w_max), ('WMax', c.w_max), ('VAMaxRtg', c.w_max),
                        ('VAMax', c.w_max), ('VarMaxInjRtg', c.var_max),
                        ('VarMaxAbsRtg', c.var_max), ('VarMaxInj', c.var_max),
                        ('VarMaxAbs', c.var_max), ('VNomRtg', v_nom), ('VNom', v_nom)):
            self.set_point(702, name, quantise(m702.point(name), v, 0))
        self.set_point(704, 'WSet_SF', sc['WSet_SF'])
        self.set_point(704, 'VarSet_SF', sc['VarSet_SF'])
        for name in ('WSetEnaRvrt', 'VarSetEnaRvrt'):
            self.set_point(704, name, DISABLED)
        self.set_point(704, 'WSetEna', DISABLED)
        self.set_point(704, 'WSetMod', WATTS)
        self.set_point(704, 'VarSetEna', DISABLED)
        self.set_point(704, 'VarSetMod', VARS)
        m704 = self.layout.model(704)
        self.set_point(704, 'WSet', quantise(m704.point('WSet'), c.setpoint0[0], sc['WSet_SF']))
        self.set_point(704, 'VarSet', quantise(m704.point('VarSet'), c.setpoint0[1],
                                               sc['VarSet_SF']))
        self.set_point(VENDOR_MODEL_ID, 'TsUs', int(round(c.device.ts * 1e6)))
        self.set_point(VENDOR_MODEL_ID, 'Delay', c.device.delay)
        self.set_point(VENDOR_MODEL_ID, 'Sn_SF', sc['Sn_SF'])
        self.set_point(VENDOR_MODEL_ID, 'SnV_SF', sc['SnV_SF'])

    def _clip(self, model, name: str, value: float) -> int:
        """The raw value of a measurement, saturated to what the point can hold."""
        p = model.point(name)
        sf = self.cfg.scale[p.sf]
        lo, hi = -32767, 32767
        if p.type == 'uint16':
            lo, hi = 0, 65534
        elif p.type == 'uint32':
            lo, hi = 0, 2 ** 32 - 2
        elif p.type == 'int32':
            lo, hi = -(2 ** 31 - 1), 2 ** 31 - 1
        raw = value / 10.0 ** sf
        return int(min(max(round(raw), lo), hi)) if math.isfinite(raw) else lo

    def refresh(self, s: StepState, violations: int) -> None:
        """Encode 701 and 64900 from the loop's state ``s``."""
        m = self.layout.model(701)
        va = math.hypot(s.p, s.q)
        v_rms = amplitude_to_rms(s.vg)
        pf = s.p / va if va > 0 else 1.0
        for name, v in (('W', s.p), ('Var', s.q), ('VA', va), ('PF', pf), ('LNV', v_rms),
                        ('LLV', v_rms * math.sqrt(3.0)), ('A', va / (3.0 * v_rms)),
                        ('Hz', self.cfg.device.plant.omega / (2 * math.pi))):
            self.set_point(701, name, self._clip(m, name, v))
        self.set_point(VENDOR_MODEL_ID, 'Step', s.step)
        vm = self.layout.model(VENDOR_MODEL_ID)
        for name, v in (('SnW', s.p), ('SnVar', s.q), ('SnV', v_rms), ('CmdW', s.cmd_p),
                        ('CmdVar', s.cmd_q), ('CmdWRef', s.cmd_p_ref),
                        ('CmdVarRef', s.cmd_q_ref)):
            self.set_point(VENDOR_MODEL_ID, name, self._clip(vm, name, v))
        self.set_point(VENDOR_MODEL_ID, 'WrSeq', self.write_seq % 65536)
        self.set_point(VENDOR_MODEL_ID, 'ApplStep', self.applied_step)
        self.set_point(VENDOR_MODEL_ID, 'Viol', min(violations, 2 ** 32 - 2))

    def read(self, address: int, count: int) -> list | int:
        """Registers, or the Modbus exception code for an address outside the map."""
        off = address - self.base
        if off < 0 or count < 1 or off + count > len(self.regs):
            return ILLEGAL_ADDRESS
        return self.regs[off:off + count]

    def write(self, address: int, values) -> tuple[int, tuple | None]:
        """Check a write; ``(0, (p_ref, q_ref))`` accepted, or ``(code, None)`` refused.

        The image is updated only for an accepted write (the caller may keep it unchanged to
        play a device that ignores writes).
        """
        m = self.layout.model(704)
        off704 = self._off(704)
        lo = address - self.base - off704
        hi = lo + len(values)
        if lo < 2 or hi > m.size or not values:
            return ILLEGAL_ADDRESS, None
        new = list(self.regs[off704:off704 + m.size])
        new[lo:hi] = [int(v) & 0xFFFF for v in values]
        for p in m.points.values():
            if p.offset + p.size <= lo or p.offset >= hi:
                continue
            if p.offset < lo or p.offset + p.size > hi:
                return ILLEGAL_ADDRESS, None
            if p.name not in SETPOINT_POINTS and new[p.offset:p.offset + p.size] != \
                    self.regs[off704 + p.offset:off704 + p.offset + p.size]:
                return ILLEGAL_VALUE, None
        mv = ModelValues(m, new)
        try:
            ref = self._reference(mv)
        except SunSpecError:
            return ILLEGAL_VALUE, None
        self.regs[off704:off704 + m.size] = new
        return 0, ref

    def _reference(self, mv: ModelValues) -> tuple:
        c = self.cfg
        out = []
        for ena, mod, val, unit_mod, limit, default in (
                ('WSetEna', 'WSetMod', 'WSet', WATTS, c.w_max, c.setpoint0[0]),
                ('VarSetEna', 'VarSetMod', 'VarSet', VARS, c.var_max, c.setpoint0[1])):
            e = mv.raw(ena)
            if e not in (ENABLED, DISABLED):
                raise SunSpecError(f'{ena} = {e}')
            if mv.raw(mod) != unit_mod:
                raise SunSpecError(f'{mod} = {mv.raw(mod)}')
            raw = mv.raw(val)
            if raw is None:
                raise SunSpecError(f'{val} not implemented')
            v = scaled(raw, c.scale[f'{val}_SF'])
            if abs(v) > limit:
                raise SunSpecError(f'{val} = {v} beyond {limit}')
            out.append(v if e == ENABLED else default)
        return out[0], out[1]
