"""Certificates <-> inv_interfaces messages (the only module that knows both)."""

from __future__ import annotations

import json

from inv_core import PlantParams

__all__ = ['certificate_to_msg', 'params_to_msg', 'params_from_msg']

_NAN = float('nan')


def params_to_msg(params: PlantParams, msg) -> None:
    for name, value in params.as_dict().items():
        setattr(msg, name, float(value))


def params_from_msg(msg) -> PlantParams:
    """PlantParams from a PlantParams message (ValueError if invalid)."""
    return PlantParams(r=msg.r, l=msg.l, omega=msg.omega, vg_min=msg.vg_min,
                       vg_max=msg.vg_max, u_min=msg.u_min, u_max=msg.u_max)


def _f(v) -> float:
    return _NAN if v is None else float(v)


def certificate_to_msg(cert, msg, *, cert_id: str, start_step: int = 0):
    """Fill an ``inv_interfaces/Certificate`` message from a Certificate; returns msg."""
    msg.id = cert_id
    msg.admitted = bool(cert.admitted)
    msg.mode = cert.mode
    msg.x_ref = [float(v) for v in cert.x_ref]
    msg.x0 = [float(v) for v in cert.x0]
    msg.start_step = int(start_step)
    msg.gain = [float(v) for v in (list(cert.gain[0]) + list(cert.gain[1])
                                   if len(cert.gain) == 2 else cert.gain)]
    msg.ts = float(cert.ts)
    params_to_msg(cert.params, msg.params)
    msg.u_min_worst = float(cert.u_min_worst)
    msg.u_max_worst = float(cert.u_max_worst)
    msg.margin_lower = float(cert.margin_lower)
    msg.margin_upper = float(cert.margin_upper)
    b = cert.binding
    msg.binding_step = -1 if b.step is None else int(b.step)
    msg.binding_time = _f(b.time)
    msg.binding_vg = float(b.vg)
    msg.binding_limit = b.limit
    w = cert.witness
    msg.has_witness = w is not None
    if w is not None:
        msg.witness_step = -1 if w.step is None else int(w.step)
        msg.witness_time = _f(w.time)
        msg.witness_vg = float(w.vg)
        msg.witness_u = float(w.u)
        msg.witness_limit = w.limit
    else:
        msg.witness_step, msg.witness_time, msg.witness_vg, msg.witness_u = -1, _NAN, _NAN, _NAN
        msg.witness_limit = ''
    msg.reason = cert.reason
    msg.horizon_steps = int(cert.horizon_steps)
    msg.tail_bound = float(cert.tail_bound)
    msg.compute_time_s = float(cert.compute_time_s)
    msg.solver_status = [str(s) for s in (cert.solver_status or ())]
    msg.multipliers = [_f(v) for v in (cert.multipliers or ())]
    d = cert.to_dict()
    d['id'] = cert_id
    d['start_step'] = int(start_step)
    msg.json = json.dumps(d, allow_nan=True, sort_keys=True)
    return msg
