"""The certificate's value types (ROS-free): the modes, :class:`Certificate`, :class:`Binding`
and :class:`Witness`.

A leaf module: the certificate, the plans and the envelope read these types, none of them is
imported here (``inv_certificate.certificate`` re-exports every public name).
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, fields

import numpy as np

from inv_core import PlantParams

from inv_certificate._loop import EPS

__all__ = ['MODES', 'LOOP_MODES', 'Binding', 'Witness', 'Certificate']

#: The certificate modes, in order of strength of the model.
MODES = ('steady', 'sampled', 'continuous', 'paper')
#: The modes whose decision proves the loop the nodes run (the ZOH loop with
#: V_G held per step). ``continuous`` proves the continuous-time loop only,
#: ``steady`` the steady state only, ``paper`` the paper's SDPs: nothing may
#: be applied on a decision of those (:func:`proves_running_loop`).
LOOP_MODES = ('sampled',)


@dataclass(frozen=True)
class Binding:
    """Where the worst-case voltage comes closest to a limit.

    ``step``/``time`` are None when the extreme is the steady state (reached
    only as k -> infinity). ``time`` in s, ``vg`` in V, ``limit`` is
    ``'lower'`` or ``'upper'``.
    """

    step: int | None
    time: float | None
    vg: float
    limit: str


@dataclass(frozen=True)
class Witness:
    """A counterexample: at ``step`` (``time`` s), with V_G held at ``vg`` (V),
    the command gives an inverter voltage ``u`` (V) beyond ``limit``.

    ``step``/``time`` are None for a steady-state witness (modes ``steady``,
    ``paper``). ``plant`` is ``(R ohm, L H, omega rad/s)`` of the true plant the
    counterexample runs on when it is not the nominal one (a certificate under
    ``uncertainty=``), else None.
    """

    step: int | None
    time: float | None
    vg: float
    u: float
    limit: str
    plant: tuple | None = None


@dataclass(frozen=True)
class Certificate:
    """Decision and evidence for one setpoint.

    Attributes
    ----------
    admitted : bool
    mode : str
        One of :data:`MODES`.
    u_min_worst, u_max_worst : float
        Extremes of U (V) over the whole trajectory (every step, or every t in
        mode continuous, where they are rigorous bounds) and every V_G in
        bounds. Modes steady and paper: the steady state.
    margin_lower, margin_upper : float
        ``u_min_worst - u_min`` and ``u_max - u_max_worst`` (V).
    binding : Binding
        The limit with the smaller margin, and where.
    witness : Witness or None
        None when admitted.
    reason : str
        One sentence for the operator.
    horizon_steps : int
        Steps (grid points in mode continuous) examined explicitly.
    tail_bound : float
        Bound (V) on ``|U - U_steady|`` over everything after the horizon.
    horizon_capped : bool
        The step cap ended the walk before the extremes were resolved.
    steady_u_min, steady_u_max : float
        Steady-state extremes of U (V).
    grid_step : float or None
        Step of the walk (s): ts (sampled) or ts/100 (continuous).
    solver, solver_status, multipliers
        Mode paper: the solver name, the statuses of (P1, P2) as cvxpy's
        status strings, and (lambda_1, lambda_2) (None if not solved).
    envelope : tuple or None
        The grid envelope assumed, ``(vg_measured V, rate V/s,
        steps_since_measurement, measurement_error V)``; None: the box
        (V_G anywhere in bounds at every step).
    noise : tuple or None
        The sensor-noise bounds assumed ``(p W, q var, vg V)`` per step;
        None: exact measurements.
    x0_box : tuple or None
        Half widths ``(W, var)`` of the box around ``x0`` the true initial
        state was assumed in; None: ``x0`` exact.
    margin : float
        The decision margin (V) the certificate was decided with: admitted
        only with margins ``>= margin`` to both limits (:data:`EPS` today;
        :data:`LEGACY_EPS` for one recorded before the field existed).
    uncertainty : tuple or None
        The plant box proved, :meth:`PlantUncertainty.as_tuple`
        ``((r_lo, r_hi) ohm, (l_lo, l_hi) H, (omega_lo, omega_hi) rad/s or None)``;
        None: the nominal plant ``params`` exactly.
    delay : int
        Periods of computation delay of the loop proved (0: the command of step k
        acts over step k).
    window : tuple or None
        A device's write window (:mod:`inv_certificate.window`): ``(steps, x, reference,
        quantisation)``, admitted for a switch at any of the ``steps + 1`` control periods
        after the measured state ``x`` (W, var; known within ``quantisation``) under
        ``reference``; ``x0 +- x0_box`` is the box of those states. None: the switch step is
        known exactly (the state at it is ``x0``).
    """

    admitted: bool
    mode: str
    u_min_worst: float
    u_max_worst: float
    margin_lower: float
    margin_upper: float
    binding: Binding
    witness: Witness | None
    reason: str
    horizon_steps: int
    tail_bound: float
    gain: tuple
    ts: float
    x0: tuple
    x_ref: tuple
    compute_time_s: float
    params: PlantParams
    steady_u_min: float
    steady_u_max: float
    horizon_capped: bool = False
    grid_step: float | None = None
    solver: str | None = None
    solver_status: tuple | None = None
    multipliers: tuple | None = None
    envelope: tuple | None = None
    noise: tuple | None = None
    x0_box: tuple | None = None
    margin: float = EPS
    uncertainty: tuple | None = None
    delay: int = 0
    window: tuple | None = None

    def to_dict(self) -> dict:
        """Plain JSON-serialisable dict (lists, floats, str, bool, None).

        The model fields (``uncertainty``, ``delay``, a witness's ``plant``) appear only
        when they are not the nominal model's, so a nominal certificate's dict is the one
        recorded before they existed.
        """
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if _nominal(f.name, v):
                continue
            out[f.name] = _plain(v)
        return out


def _nominal(name, v) -> bool:
    """True for a model field at the nominal model's value (left out of a dict)."""
    if name == 'delay':
        return v == 0
    return name in ('uncertainty', 'plant', 'window') and v is None


def _plain(v):
    if isinstance(v, PlantParams):
        return v.as_dict()
    if isinstance(v, (Binding, Witness)):
        return {f.name: _plain(getattr(v, f.name)) for f in fields(v)
                if not _nominal(f.name, getattr(v, f.name))}
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    return v


_CERT_DEFAULTS = {f.name: f.default for f in fields(Certificate) if f.default is not MISSING}
_CERT_FIELDS = frozenset(f.name for f in fields(Certificate))


def _make_certificate(**kw) -> Certificate:
    """Build a Certificate without the per-field ``object.__setattr__`` of the
    frozen ``__init__`` (the hot path of a 100 us budget); same object."""
    if kw.keys() - _CERT_FIELDS:
        raise TypeError(f'unknown Certificate fields {sorted(kw.keys() - _CERT_FIELDS)}')
    cert = object.__new__(Certificate)
    d = cert.__dict__
    d.update(_CERT_DEFAULTS)
    d.update(kw)
    return cert
