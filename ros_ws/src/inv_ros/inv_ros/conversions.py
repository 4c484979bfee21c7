"""Certificates <-> inv_interfaces messages (the only module that knows both).

One encoding of a certificate in messages: the typed fields of
``inv_interfaces/Certificate``, written by :func:`certificate_to_msg` and read
back by :func:`certificate_from_msg` (duck-typed on attribute names, so it reads
rclpy messages and the objects ``mcap_ros2.decoder`` returns from a bag alike).

The certificate id and its ``start_step`` are message-level: they belong to
the setpoint the certificate was sent with, not to the
:class:`inv_certificate.Certificate` dataclass. They live in ``msg.id`` and
``msg.start_step``; :func:`certificate_ref` reads both.

Encoding of the dataclass's optional values: ``Binding.step``/``Witness.step``
None <-> -1, ``time``/``grid_step`` None <-> NaN, ``witness`` None <->
``has_witness = False``, ``solver`` None <-> ``''``, ``solver_status`` /
``multipliers`` None <-> empty arrays; the model proved: ``uncertainty`` None <-> six NaN
(``((r_lo, r_hi), (l_lo, l_hi), omega band)``, omega None <-> its two entries NaN),
``delay`` as is, ``Witness.plant`` None <-> ``witness_plant`` three NaN. A message recorded
before these fields (no attribute) is the nominal model. A device's write window
(``Certificate.window``, ``(steps, x, reference, quantisation)``) None <-> ``has_window``
False (absent: recorded before it, the exact switch step).
"""

from __future__ import annotations

import math

from inv_core import PlantParams
from inv_certificate import PlantUncertainty
from inv_certificate.certificate import Binding, Certificate, LEGACY_EPS, Witness

__all__ = ['refusal_fields', 'certificate_to_msg', 'certificate_from_msg', 'certificate_ref',
           'params_to_msg', 'params_from_msg', 'uncertainty_from_msg', 'delay_from_msg',
           'window_from_msg']

_NAN = float('nan')


def params_to_msg(params: PlantParams, msg) -> None:
    """Fill a ``PlantParams`` message from :class:`inv_core.PlantParams`."""
    for name, value in params.as_dict().items():
        setattr(msg, name, float(value))


def params_from_msg(msg) -> PlantParams:
    """PlantParams from a PlantParams message (ValueError if invalid)."""
    return PlantParams(r=msg.r, l=msg.l, omega=msg.omega, vg_min=msg.vg_min,
                       vg_max=msg.vg_max, u_min=msg.u_min, u_max=msg.u_max)


def _f(v) -> float:
    return _NAN if v is None else float(v)


def _opt_f(v) -> float | None:
    v = float(v)
    return None if math.isnan(v) else v


def _opt_step(v) -> int | None:
    v = int(v)
    return None if v < 0 else v


def certificate_to_msg(cert, msg, *, cert_id: str, start_step: int = 0):
    """Fill an ``inv_interfaces/Certificate`` message from a Certificate; returns msg.

    Parameters
    ----------
    cert : inv_certificate.Certificate
    msg : inv_interfaces.msg.Certificate
        Filled in place.
    cert_id : str
        Id of the certificate (message-level, see the module docstring).
    start_step : int
        Simulator step at which the setpoint takes effect (message-level).
    """
    msg.id = str(cert_id)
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
    msg.steady_u_min = float(cert.steady_u_min)
    msg.steady_u_max = float(cert.steady_u_max)
    msg.horizon_capped = bool(cert.horizon_capped)
    msg.grid_step = _f(cert.grid_step)
    msg.solver = '' if cert.solver is None else str(cert.solver)
    msg.solver_status = [str(s) for s in (cert.solver_status or ())]
    msg.multipliers = [_f(v) for v in (cert.multipliers or ())]
    env = getattr(cert, 'envelope', None)
    msg.envelope = [float(v) for v in env] if env else [_NAN] * 4
    msg.noise = [float(v) for v in (getattr(cert, 'noise', None) or (0.0, 0.0, 0.0))]
    msg.x0_box = [float(v) for v in (getattr(cert, 'x0_box', None) or (0.0, 0.0))]
    msg.margin = float(cert.margin)
    unc = getattr(cert, 'uncertainty', None)
    if unc:
        (r_lo, r_hi), (l_lo, l_hi), om = unc
        msg.uncertainty = [float(r_lo), float(r_hi), float(l_lo), float(l_hi)] + \
            ([float(om[0]), float(om[1])] if om is not None else [_NAN, _NAN])
    else:
        msg.uncertainty = [_NAN] * 6
    msg.delay = int(getattr(cert, 'delay', 0) or 0)
    plant = getattr(w, 'plant', None) if w is not None else None
    msg.witness_plant = [float(v) for v in plant] if plant else [_NAN] * 3
    win = getattr(cert, 'window', None)
    msg.has_window = win is not None
    steps, wx, wref, wq = win if win is not None else (0, (_NAN, _NAN), (_NAN, _NAN), (0.0, 0.0))
    msg.window_steps = int(steps)
    msg.window_x = [float(v) for v in wx]
    msg.window_reference = [float(v) for v in wref]
    msg.window_quantisation = [float(v) for v in wq]
    return msg


def certificate_from_msg(msg):
    """The :class:`inv_certificate.Certificate` a Certificate message encodes.

    Works on any object with the message's attribute names (rclpy messages,
    ``mcap_ros2.decoder`` objects). The message-level ``id`` and ``start_step``
    are not part of the result: read them with :func:`certificate_ref`.

    Raises
    ------
    ValueError
        If a field does not hold a value of its type (e.g. invalid plant parameters).
    """

    g = [float(v) for v in msg.gain]
    if len(g) != 4:
        raise ValueError(f'certificate gain has {len(g)} entries, expected 4 (K 2x2 row-major)')
    binding = Binding(step=_opt_step(msg.binding_step), time=_opt_f(msg.binding_time),
                      vg=float(msg.binding_vg), limit=str(msg.binding_limit))
    witness = None
    if msg.has_witness:
        witness = Witness(step=_opt_step(msg.witness_step), time=_opt_f(msg.witness_time),
                          vg=float(msg.witness_vg), u=float(msg.witness_u),
                          limit=str(msg.witness_limit), plant=_witness_plant(msg))
    status = tuple(str(s) for s in msg.solver_status)
    mult = tuple(_opt_f(v) for v in msg.multipliers)
    return Certificate(
        admitted=bool(msg.admitted), mode=str(msg.mode),
        u_min_worst=float(msg.u_min_worst), u_max_worst=float(msg.u_max_worst),
        margin_lower=float(msg.margin_lower), margin_upper=float(msg.margin_upper),
        binding=binding, witness=witness, reason=str(msg.reason),
        horizon_steps=int(msg.horizon_steps), tail_bound=float(msg.tail_bound),
        gain=((g[0], g[1]), (g[2], g[3])), ts=float(msg.ts),
        x0=tuple(float(v) for v in msg.x0), x_ref=tuple(float(v) for v in msg.x_ref),
        compute_time_s=float(msg.compute_time_s), params=params_from_msg(msg.params),
        steady_u_min=float(msg.steady_u_min), steady_u_max=float(msg.steady_u_max),
        horizon_capped=bool(msg.horizon_capped), grid_step=_opt_f(msg.grid_step),
        solver=str(msg.solver) or None, solver_status=status or None,
        multipliers=mult or None, margin=_margin(msg), uncertainty=uncertainty_from_msg(msg),
        delay=delay_from_msg(msg), window=window_from_msg(msg), **_assumptions(msg))


def window_from_msg(msg) -> tuple | None:
    """``(steps, x, reference, quantisation)`` of a Certificate message's write window, None
    without one (``has_window`` false or absent: recorded before the field).

    Raises ValueError for a window whose state or reference is not finite.
    """
    if not bool(getattr(msg, 'has_window', False)):
        return None
    pairs = []
    for name in ('window_x', 'window_reference', 'window_quantisation'):
        v = tuple(float(x) for x in getattr(msg, name))
        if len(v) != 2 or not all(math.isfinite(x) for x in v):
            raise ValueError(f'certificate {name} {list(v)} must be 2 finite numbers')
        pairs.append(v)
    return (int(msg.window_steps), *pairs)


def uncertainty_from_msg(msg) -> tuple | None:
    """``((r_lo, r_hi), (l_lo, l_hi), omega band or None)`` of a Certificate message, None
    for the nominal plant (all NaN, all zero (a message never filled), or no field:
    recorded before it).

    Raises ValueError for a box that is neither all NaN nor finite, positive and ordered
    (:class:`inv_certificate.PlantUncertainty` checks it).
    """
    v = [float(x) for x in getattr(msg, 'uncertainty', ())]
    if not v or all(math.isnan(x) for x in v) or not any(v):
        return None
    if len(v) != 6:
        raise ValueError(f'certificate uncertainty has {len(v)} entries, expected 6 '
                         '[r_lo, r_hi, l_lo, l_hi, omega_lo, omega_hi]')
    om = None if math.isnan(v[4]) and math.isnan(v[5]) else (v[4], v[5])
    return PlantUncertainty(r=(v[0], v[1]), l=(v[2], v[3]), omega=om).as_tuple()


def delay_from_msg(msg) -> int:
    """The computation delay (periods) of a Certificate message (absent: 0); ValueError
    unless 0 or 1 (the delays a certificate proves)."""
    d = int(getattr(msg, 'delay', 0))
    if d not in (0, 1):
        raise ValueError(f'certificate delay must be 0 or 1 periods, got {d}')
    return d


def _witness_plant(msg) -> tuple | None:
    v = [float(x) for x in getattr(msg, 'witness_plant', ())]
    if not v or all(math.isnan(x) for x in v) or not any(v):
        return None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ValueError(f'certificate witness_plant {v} must be 3 finite numbers or all NaN')
    return tuple(v)


def _margin(msg) -> float:
    """The decision margin (V); absent or 0 (a message recorded before the field):
    :data:`inv_certificate.LEGACY_EPS`, the 1e-9 V those certificates were decided with."""
    m = float(getattr(msg, 'margin', 0.0))
    if m == 0.0:
        return LEGACY_EPS
    if not (math.isfinite(m) and m > 0.0):
        raise ValueError(f'certificate margin must be a positive number of volts, got {m!r}')
    return m


def _assumptions(msg) -> dict:
    """The grid envelope (all NaN: None), noise and x0 box (zeros: None) fields; absent
    (an older message): None."""
    out = {}
    for name, n in (('envelope', 4), ('noise', 3), ('x0_box', 2)):
        v = [float(x) for x in getattr(msg, name, ())]
        if v and len(v) != n:
            raise ValueError(f'certificate {name} has {len(v)} entries, expected {n}')
        if name == 'envelope':
            if v and all(math.isnan(x) for x in v):
                v = []
            elif v:
                if not all(math.isfinite(x) for x in v):
                    raise ValueError(f'certificate envelope {v} must be finite or all NaN')
                v[2] = int(v[2])
        elif v and not any(v):
            v = []
        out[name] = tuple(v) if v else None
    return out


def certificate_ref(msg) -> tuple:
    """``(id, start_step)`` of a Certificate message (the message-level fields)."""
    return str(msg.id), int(msg.start_step)


def refusal_fields(ack, msg, reason: str, auth_code: str = ''):
    """Fill the SetpointAck ``ack`` as the refusal of the Setpoint message ``msg``: its
    certificate id, run and reference where they read (a malformed message may have none),
    ``accepted`` false, the reason and the authorization code. Never raises; returns ``ack``."""
    try:
        ack.certificate_id = str(msg.certificate.id)
        ack.run_id = int(msg.run_id)
        ack.p_ref, ack.q_ref = (float(v) for v in tuple(msg.certificate.x_ref)[:2])
    except Exception:  # noqa: BLE001  a malformed message: the ack says why, not what
        pass
    ack.accepted = False
    ack.reason = reason
    ack.auth_code = auth_code
    return ack
