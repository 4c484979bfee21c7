"""The re-verification of a certified, signed setpoint: the last check before the plant.

Any node that writes setpoints to a plant calls it the same way (the controller node and
its core; a SunSpec device driver node). Two stages:

1. **On receipt** (:func:`check_setpoint`, :func:`admissible`): the signature, namespace,
   pairing token, freshness and sequence of the signed fields (by the node's
   :class:`~inv_auth.node_auth.ControllerAuth`, configured by :data:`AUTH_SPECS`), then the
   order built from the **verified** fields (:func:`order_from_fields`, never from the
   message again) must be well formed, paired and of the running simulator run.
2. **At the switch** (:func:`reverify`): the certificate must claim admission for the
   model in force (:class:`~inv_control.loop_model.LoopModel`: gain, period, plant
   parameters), and the re-certification of its setpoint from the *measured* state,
   under the declared envelope/noise assumptions, must admit (a plan: the whole plan
   re-proved, :func:`verify_plan`, unless a proof computed ahead of time covers the
   measured state). What the Setpoint signs of its certificate is the admitted flag, K,
   ts, the plant and the model it proves (the plant box and the computation delay;
   :class:`inv_auth.signed.SetpointFields`): those are compared with the model in force,
   and a certificate of another model (a nominal one on a loop declared uncertain or
   delayed, another box, another delay) is refused: nothing is applied on the strength of
   a model that is not the loop that runs. The re-verification itself is under the model
   in force (its box and delay); the margin and the grid envelope are the
   re-verification's own (the model's assumptions), not the certificate's.

:class:`Reverifier` is the small API for a node that applies a setpoint as soon as it is
checked (a device driver): ``Reverifier(model, pairing_token=...).check(order, state)``
returns a :class:`Verdict` ``(ok, reason, ...)``; :meth:`Reverifier.check_message` runs
stage 1 on a Setpoint message first. The controller runs stage 1 on receipt and stage 2 at
the order's start step (docs/nodes.md, switching rule). The reasons are the controller's
acks'.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from inv_core import ParamSpec, PlantParams, checks
from inv_core.model_params import describe_model
from inv_certificate import CertificateError, certify, plan_certificate
from inv_certificate.window import certify_window
from inv_auth.keys import KeyPaths
from inv_auth.node_auth import ControllerAuth
from inv_auth.signed import PARAM_ORDER, SetpointFields, read_fields
from inv_auth.verifiers import MALFORMED, Refusal

from inv_control.anchors import fast_words
from inv_control.loop_model import LoopModel
from inv_control.orders import SetpointOrder, malformed

__all__ = ['AUTH_SPECS', 'Verdict', 'MeasuredState', 'Reverifier', 'make_auth', 'check_setpoint',
           'order_from_fields', 'admissible', 'certificate_mismatch', 'reverify', 'verify_plan',
           'reverify_window', 'token_words']

AUTH_SPECS = (
    ParamSpec('keys_dir', '', 'key directory (a path, never key material; "" = $INV_KEYS_DIR, '
              'else ~/.config/inv-suite/keys)', read_only=True),
    ParamSpec('admission_public_key_file', '', 'the one admission public key whose signed '
              'setpoints are applied ("" = $INV_ADMISSION_PUB, else KEYS_DIR/admission.pub)',
              read_only=True),
    ParamSpec('setpoint_max_lateness', 1.0, 'a setpoint signed longer ago than this is refused '
              '(expired)', 's', 1e-3, 3600.0, read_only=True),
    ParamSpec('setpoint_state_file', '', 'file keeping the last accepted sequence across a '
              'restart ("" = none: setpoints signed before the start are refused anyway)',
              read_only=True),
)


@dataclass(frozen=True)
class Verdict:
    """Apply or refuse, with the reason (a controller ack's words).

    ok : bool
        True: the setpoint may be applied from the state it was checked at.
    reason : str
        Why not (one line), or a note when applied late or a plan started ('' else).
    order : SetpointOrder or None
        The order checked (None if the signature stage refused the fields).
    certificate : Certificate, PlanCertificate or None
        The re-verification from the measured state (None if none ran).
    phase : str
        ``'started'`` for a plan's start, ``''`` for a single setpoint.
    code : str
        An :mod:`inv_auth.verifiers` refusal code when the signature stage refused.
    path : str
        ``'fast'`` (a proof ahead of time covered the measured state), ``'exact'`` (a plan
        re-proved from it) or ``''`` (a single setpoint, or refused before any proof).
    """

    ok: bool
    reason: str
    order: SetpointOrder | None = None
    certificate: object | None = None
    phase: str = ''
    code: str = ''
    path: str = ''


@dataclass(frozen=True)
class MeasuredState:
    """What a loop measured at one step, as a re-verification starts from it.

    step : int
        The step of the measurement (the first command that can use a setpoint checked
        now), in ``[0, 2^62]``.
    p, q : float
        Measured P (W) and Q (var), finite.
    vg : float
        Measured V_G (V), finite; nan: not known (the re-verification assumes the box).
    run_id : int or None
        The running simulator run (None: take the order's; a device has no runs).

    Raises
    ------
    ValueError
        For any field that is not of the kind above (:mod:`inv_core.checks`: ``10**400``,
        complex, ``'nan'``, None where a number is needed, bool, Decimal are refused).
    """

    step: int
    p: float
    q: float
    vg: float = math.nan
    run_id: int | None = None

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, 'step', checks.integer('step', self.step, lo=0, hi=1 << 62))
        put(self, 'p', checks.real('P', self.p, unit='W'))
        put(self, 'q', checks.real('Q', self.q, unit='var'))
        vg = self.vg
        put(self, 'vg', math.nan if isinstance(vg, float) and math.isnan(vg) else
            checks.real('V_G', vg, unit='V'))
        if self.run_id is not None:
            put(self, 'run_id', checks.integer('run_id', self.run_id, lo=-(1 << 63),
                                               hi=(1 << 64) - 1))

    @property
    def x(self) -> tuple:
        """``(p, q)``: the state a certificate starts from (W, var)."""
        return (self.p, self.q)


def make_auth(v: dict, *, namespace: str, pairing_token: str) -> ControllerAuth:
    """A node's ControllerAuth from its declared :data:`AUTH_SPECS` values ``v`` (raises
    KeyFileError with one line when the admission public key is missing)."""
    paths = KeyPaths.resolve(v['keys_dir'] or None,
                             admission_pub=v['admission_public_key_file'] or None)
    return ControllerAuth(paths, namespace=namespace, pairing_token=pairing_token,
                          max_lateness_s=float(v['setpoint_max_lateness']),
                          state_path=v['setpoint_state_file'] or None)


def check_setpoint(auth: ControllerAuth, msg, now_ns: int | None = None) -> tuple:
    """``(fields, None)`` if the Setpoint ``msg`` is authentic, fresh and new, else
    ``(None, Refusal)``.

    The fields are read from the message by the table of :mod:`inv_auth.signed` (the one
    converter; segments: ``msg.segments``, or one ``(0, x_ref)``). Never raises.
    """
    try:
        f = read_fields(SetpointFields, msg)
        key_id, signature = str(msg.key_id), bytes(msg.signature)
    except (TypeError, ValueError, IndexError, OverflowError, AttributeError) as exc:
        return None, Refusal(MALFORMED, f'setpoint cannot be checked: {exc}')
    refusal = auth.check_setpoint(f, key_id, signature,
                                  time.time_ns() if now_ns is None else now_ns)
    return (None, refusal) if refusal is not None else (f, None)


def order_from_fields(f: SetpointFields) -> SetpointOrder:
    """The order to re-verify, from verified fields: the reference in force at the end (the
    last segment's, which the certificate admits), a plan's segments, start step, run,
    certificate id, gain, ts, plant parameters and pairing token exactly as signed."""
    _step, (p, q) = f.segments[-1]
    vals = dict(zip(PARAM_ORDER, f.params))
    try:
        params = PlantParams(**vals) if all(math.isfinite(x) for x in f.params) else None
    except (TypeError, ValueError):
        params = None
    return SetpointOrder(p_ref=float(p), q_ref=float(q), start_step=int(f.start_step),
                         run_id=int(f.run_id), certificate_id=str(f.certificate_id),
                         admitted=bool(f.admitted), gain=tuple(f.gain), ts=float(f.ts),
                         params=params, pairing_token=str(f.pairing_token),
                         segments=f.segments if f.plan else (),
                         uncertainty=f.uncertainty, delay=int(f.delay),
                         window=None if f.window is None else int(f.window))


def token_words(t: str) -> str:
    """A pairing token as a refusal names it (its first 8 characters)."""
    return repr(t[:8] + '...' if len(t) > 8 else t)


def admissible(order: SetpointOrder, *, pairing_token: str, run_id: int | None) -> str | None:
    """None if ``order`` may wait for its switch, else why it can never apply: malformed
    (:func:`~inv_control.orders.malformed`), not from the paired admission node, or for
    another simulator run than ``run_id`` (None: no run known yet)."""
    why = malformed(order)
    if why:
        return why
    if order.pairing_token != pairing_token:
        return (f'not from the paired admission node: pairing token '
                f'{token_words(order.pairing_token)} is not this controller\'s '
                f'{token_words(pairing_token)}')
    if run_id is not None and order.run_id != run_id:
        return (f'certificate is for simulator run {order.run_id}, the running one is '
                f'{run_id}')
    return None


def verify_plan(model: LoopModel, segments, x, fallback_steps: int = 0,
                vg: float = math.nan, held=None) -> tuple:
    """``(verified, PlanCertificate or None, reason)`` of ``segments`` from state ``x``.

    The exact path: ``plan_certificate`` from the measured state, under the model's
    declared assumptions (:meth:`LoopModel.assumptions`, built from the loop's own V_G
    measurement ``vg``, V; nan: none known, the box; ``held``: with a delay, the state the
    command in force holds, :meth:`LoopModel.held_state`).
    """
    try:
        kw = model.assumptions(vg, x, held) if math.isfinite(vg) else \
            {k: v for k, v in model.assumptions(110.0, x, held).items() if k != 'envelope'}
        cert = plan_certificate(model.params, segments, x, model.gain, model.ts,
                                fallback_steps=fallback_steps, **kw, **model.model_kw())
    except CertificateError as exc:
        return False, None, f'the plan cannot be verified: {exc}'
    if cert.verified:
        return True, cert, cert.reason
    if not cert.admitted:
        return False, cert, cert.reason
    bad = [i for i, h in enumerate(cert.holds) if i >= fallback_steps and not
           (h.admitted and min(h.margin_lower, h.margin_upper) >= h.margin)]
    return False, cert, (f'the hold of segment(s) {bad[:5]} is not certified from its '
                         'switch state (the plan could not be stopped safely there)')


def certificate_mismatch(model: LoopModel, order: SetpointOrder, *, step: int,
                         run_id: int | None) -> str | None:
    """None if ``order``'s certificate claims admission for the loop in force, else why not:
    no certificate id, not admitted, another simulator run than ``run_id``, or a gain,
    period, plant, plant box or delay other than ``model``'s (what the Setpoint signs of
    its certificate)."""
    if not order.certificate_id:
        return 'setpoint has no certificate id (only the admission node may set it)'
    if not order.admitted:
        return 'its certificate does not admit the setpoint'
    if order.run_id != run_id:
        return f'certificate is for simulator run {order.run_id}, not {run_id}'
    if not np.allclose(np.asarray(order.gain, float).reshape(2, 2), model.gain,
                       rtol=1e-12, atol=1e-12):
        return (f'certificate was computed for gain {list(order.gain)}, the gain in '
                f'force at step {step} is {model.gain.ravel().tolist()}')
    if not math.isclose(order.ts, model.ts, rel_tol=1e-12):
        return f'certificate period {order.ts} s differs from the controller\'s {model.ts} s'
    if order.params != model.params:
        return 'certificate was computed for other plant parameters'
    got = (order.uncertainty, order.delay)         # well formed (orders.malformed)
    if got != (model.uncertainty, model.delay):
        return (f'certificate proves another plant model ({describe_model(*got)}) than the '
                f'loop in force ({model.model_words()}): not applied on it')
    return None


def reverify(model: LoopModel, order: SetpointOrder, *, step: int, x, vg: float = math.nan,
             run_id: int | None, ahead=None, held=None) -> Verdict:
    """The re-verification of a well-formed ``order`` applied at ``step`` from the measured
    state ``x`` (P W, Q var) and V_G ``vg`` (V; nan: not known, the box), under ``model``.

    Refused unless :func:`certificate_mismatch` finds nothing; then a single setpoint is
    certified (``model.mode``) from ``x`` under the model's assumptions, and a plan is
    re-proved whole (:func:`verify_plan`) unless ``ahead(order, step, x)`` (asked only
    then; None: no proofs ahead of time) returns a proof computed ahead of time that
    covers ``x`` at ``step`` (:meth:`inv_control.plan_runner.PlanRunner.find_anchor`).
    ``held``: with one period of delay, the state the command in force holds
    (:meth:`LoopModel.held_state`; None: the loop at rest at ``x``). Never raises for a
    well-formed order (:func:`~inv_control.orders.malformed`).
    """
    why = certificate_mismatch(model, order, step=step, run_id=run_id)
    if why:
        return Verdict(False, why, order)
    late = '' if step == order.start_step else \
        f' (late: planned for step {order.start_step}, re-verified from step {step})'
    if order.segments:
        head = (f'plan started: {len(order.segments)} segments, last switch '
                f'{order.segments[-1][0]} steps later')
        proved = ahead(order, step, x) if ahead is not None else None
        if proved is not None:
            return Verdict(True, f'{head}; {fast_words(proved)}', order, proved.cert,
                           'started', path='fast')
        ok, cert, why = verify_plan(model, order.segments, x, 0, vg, held)
        if not ok:
            return Verdict(False, 'plan refused: it does not verify from the controller\'s '
                           f'state at step {step}: {why}', order, cert, 'started', path='exact')
        return Verdict(True, head + late, order, cert, 'started', path='exact')
    try:
        cert = certify(model.params, (order.p_ref, order.q_ref), x, model.gain,
                       ts=model.ts, mode=model.mode, **model.assumptions(vg, x, held),
                       **model.model_kw())
    except CertificateError as exc:
        return Verdict(False, f're-verification failed: {exc}', order)
    if not cert.admitted:
        return Verdict(False, 'does not hold from the controller\'s state at step '
                       f'{step}: {cert.reason}', order, cert)
    return Verdict(True, late.strip(), order, cert)


def reverify_window(model: LoopModel, order: SetpointOrder, *, step: int, x, reference,
                    window: int, quantisation=(0.0, 0.0), vg: float = math.nan,
                    run_id: int | None, command=None) -> Verdict:
    """The re-verification of a single setpoint written to a device that applies it at
    some control period within ``window`` periods after the measured state ``x`` (P W, Q
    var, known within ``quantisation``), holding ``reference`` until then.

    Refused unless :func:`certificate_mismatch` finds nothing, the order is a single
    setpoint (a plan needs exact switch steps), its certificate covers a write window
    (``order.window``, signed) of at least ``window`` periods (the device's, measured), and
    :func:`inv_certificate.window.certify_window` admits ``order``'s setpoint over the
    certificate's window (``order.window`` periods, at least the measured) under the model
    in force (its assumptions from ``vg``; a model the
    window box does not prove is refused with that reason). Under a delay ``command``
    (:class:`inv_certificate.window.CommandInForce`) is the command in force at the measured
    state, read with it (without it a delay is refused), and ``reference`` may be None (the
    command's own). Never raises for a well-formed order.
    """
    why = certificate_mismatch(model, order, step=step, run_id=run_id)
    if why:
        return Verdict(False, why, order)
    if order.segments:
        return Verdict(False, 'plans need an exact switch step; a device applies a write '
                       'within a window, not at a step', order)
    if order.window is None:
        return Verdict(False, 'its certificate assumes the exact switch step; a device '
                       f'applies a write within a window of {window} control periods', order)
    if order.window < window:
        return Verdict(False, f'its certificate covers a write window of {order.window} '
                       f'control periods, the device\'s is {window} (measured): not applied '
                       'on a shorter window', order)
    kw = {k: v for k, v in model.assumptions(vg).items() if k == 'envelope'}
    try:
        cert = certify_window(model.params, (order.p_ref, order.q_ref), x, reference,
                              model.gain, ts=model.ts, steps=order.window,
                              quantisation=quantisation, command=command,
                              mode=model.mode, **kw, **model.model_kw())
    except CertificateError as exc:
        return Verdict(False, f're-verification failed: {exc}', order)
    if not cert.admitted:
        return Verdict(False, f'does not hold over the write window from the state at step '
                       f'{step}: {cert.reason}', order, cert)
    return Verdict(True, '', order, cert)


class Reverifier:
    """The last check before the plant, for a node that applies a setpoint when checked.

    Usage (a SunSpec driver node)::

        model = LoopModel.build(params, gain, ts, grid_rate=rate,
                                grid_measurement_error=err, noise=(n_p, n_q, n_vg))
        rv = Reverifier(model, pairing_token=token, auth=make_auth(values, ...))
        v = rv.check_message(msg, MeasuredState(step, p, q, vg))   # a Setpoint message
        # or, with an order already built from verified fields:
        v = rv.check(order, MeasuredState(step, p, q, vg))
        if v.ok:
            write(v.order.p_ref, v.order.q_ref)    # v.certificate: the proof from the state
        else:
            refuse(v.reason, v.code)

    Parameters
    ----------
    model : LoopModel
        The model in force (assign ``model`` when it changes, e.g. a new gain).
    pairing_token : str
        The token the launcher gave this node and the admission node.
    auth : ControllerAuth or None
        The verifier of the admission key, namespace and pairing token, with its state (the
        last accepted sequence; :func:`make_auth` from :data:`AUTH_SPECS` values); needed
        by :meth:`check_message` only.

    Raises
    ------
    TypeError
        If ``model`` is not a :class:`LoopModel`, ``pairing_token`` not a str or ``auth``
        neither None nor a ControllerAuth (an object with its ``check_setpoint``).
    """

    def __init__(self, model: LoopModel, *, pairing_token: str = '',
                 auth: ControllerAuth | None = None) -> None:
        self.model = checks.instance('model', model, LoopModel)
        self.pairing_token = checks.instance('pairing_token', pairing_token, str)
        if auth is not None and not callable(getattr(auth, 'check_setpoint', None)):
            raise TypeError(f'auth must be a ControllerAuth (or have its check_setpoint), got '
                            f'{type(auth).__name__}')
        self.auth = auth

    def check(self, order: SetpointOrder, state: MeasuredState, *, ahead=None) -> Verdict:
        """May ``order`` be applied now, from the measured ``state``?

        Refused (``ok`` False, the reason) if it is malformed, not from the paired
        admission node, of another run than ``state.run_id`` (None: not compared), not due
        (``state.step < order.start_step``), or if :func:`reverify` refuses it under
        ``self.model``. ``ahead``: as :func:`reverify`'s. Every :class:`SetpointOrder`,
        however malformed, gets a Verdict.

        Raises
        ------
        TypeError
            Only if ``order`` is not a :class:`SetpointOrder` or ``state`` not a
            :class:`MeasuredState`.
        """
        checks.instance('order', order, SetpointOrder)
        checks.instance('state', state, MeasuredState)
        why = admissible(order, pairing_token=self.pairing_token, run_id=state.run_id)
        if why:
            return Verdict(False, why, order)
        if state.step < order.start_step:
            return Verdict(False, f'not due: its start step is {order.start_step}, the '
                           f'measured state is of step {state.step}', order)
        return reverify(self.model, order, step=state.step, x=state.x, vg=state.vg,
                        run_id=order.run_id if state.run_id is None else state.run_id,
                        ahead=ahead)

    def check_message(self, msg, state: MeasuredState, *, now_ns: int | None = None) -> Verdict:
        """:meth:`check` of the order a Setpoint message ``msg`` carries, once its signature,
        namespace, pairing, freshness and sequence verify (:func:`check_setpoint`; the
        order from the verified fields, :func:`order_from_fields`). A refusal of that stage
        reads ``'not authorized: ...'`` and carries its ``code``. ``now_ns``: wall time of
        the freshness check (default: now).

        Raises
        ------
        ValueError
            If this Reverifier has no ``auth``.
        TypeError
            If ``state`` is not a :class:`MeasuredState`.
        """
        if self.auth is None:
            raise ValueError('check_message needs the Reverifier\'s auth (make_auth from '
                             'AUTH_SPECS values)')
        checks.instance('state', state, MeasuredState)
        fields, refusal = check_setpoint(self.auth, msg, now_ns)
        if refusal is not None:
            return Verdict(False, f'not authorized: {refusal}', code=refusal.code)
        return self.check(order_from_fields(fields), state)
