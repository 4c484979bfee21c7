"""Every signed message of the suite as a table, and the one layer that reads, encodes and signs it.

(Over 600 lines on purpose: one table per signed message and the one generic field reader,
byte layout, signer and verifier they all use: the signed-message layer in one place.)

A signed message is a frozen dataclass of its signed fields with a :class:`Layout`:
its domain tag, layout version and one :class:`Field` row per signed field (field
name, wire kind, message attribute), in byte order. From that table alone come

* :func:`signed_bytes`: the exact bytes a signature covers (``docs/security.md``;
  primitives in :mod:`inv_auth.wire`): tag NUL, ``u16`` version, ``str key_id``, then
  each field in table order, encoded by its kind;
* :func:`sign`: the signature, filling what the signer draws (a nonce and stamp, or a
  sequence and stamp);
* :func:`read_fields`: the fields from a message (by the table's attribute paths, any
  object with them: a ROS message, a decoded bag message) or from a record (by field
  name: a mapping or object of the audit);
* :func:`write_signature`: the signer's envelope written back into the message.

No message types are imported: messages are read and written by attribute only, so
this stays ROS-free. Wire kinds beyond :class:`~inv_auth.wire.Encoder`'s primitives:

============  ======================================================================
``nonce``     ``bytes`` of 16 to 64 bytes (checked before anything is encoded)
``gain``      ``f64[]`` of exactly 4 (K, row-major)
``params``    ``f64[]`` of the 7 plant parameters in :data:`PARAM_ORDER`
``segments``  ``u32`` n, then n x (``u64`` step relative to ``start_step``, ``f64`` P W,
              ``f64`` Q var); in the fields ``((step, (p_ref, q_ref)), ...)``, the shape
              of a plan everywhere in the suite
``box``       ``f64[]`` of 0, 4 or 6: the plant box a certificate proves ``[r_lo, r_hi,
              l_lo, l_hi]`` then ``omega_lo, omega_hi`` if it has an omega band (none:
              the nominal plant, a delayed loop's); in the
              fields ``((r_lo, r_hi), (l_lo, l_hi), omega band or None)``, the tuple of
              ``Certificate.uncertainty``
============  ======================================================================

A setpoint's layout depends on the model its certificate proves: the nominal plant with
no delay is signed with :data:`SETPOINT` (version 1, the bytes recorded before the model
fields: a version-1 signature means the nominal model), any other model with
:data:`SETPOINT_MODEL` (version 2: the same rows, then the box and the delay). The version
is in the bytes, so a signature over one is never valid for the other: a setpoint whose
model was changed in transit (box added, dropped or altered) does not verify. A setpoint
certified over a device's write window (``Certificate.has_window``: the switch at any of
``window_steps + 1`` control periods, :mod:`inv_certificate.window`) is signed with
:data:`SETPOINT_WINDOW` (version 3: :data:`SETPOINT_MODEL`'s rows, then ``window_steps``):
the driver refuses a certificate whose window is shorter than the one it measures, so the
window is signed; a window added, dropped or shortened in transit does not verify.

The tables (``REQUEST``, ``SETPOINT``, ``RESERVATION``, ``FLEET_REQUEST``) are the
byte layouts: changing a row changes the bytes, which ``tests/unit/
test_auth_recorded_bytes.py`` compares with signatures recorded before the tables.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable, Mapping
from dataclasses import MISSING, dataclass, fields as dc_fields, replace
from typing import ClassVar

from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.keys import key_id as _key_id
from inv_auth.wire import Encoder, EncodingError, as_bytes

__all__ = ['Field', 'Layout', 'NONCE_MIN', 'NONCE_MAX', 'PARAM_ORDER', 'SIGNED_OPS',
           'RequestFields', 'SetpointFields', 'ReservationFields', 'FleetRequestFields',
           'REQUEST', 'SETPOINT', 'SETPOINT_MODEL', 'SETPOINT_WINDOW', 'RESERVATION', 'FLEET_REQUEST', 'Signed',
           'normalise_namespace', 'param_values', 'signed_bytes', 'sign', 'read_fields',
           'write_signature', 'sign_message']

NONCE_MIN, NONCE_MAX = 16, 64          # bytes
#: Order of the plant parameters in the signed bytes (inv_core.PlantParams field names).
PARAM_ORDER = ('r', 'l', 'omega', 'vg_min', 'vg_max', 'u_min', 'u_max')
#: The reservation ops that change state and must be signed (PREPARE, COMMIT, ABORT).
SIGNED_OPS = (1, 2, 3)


@dataclass(frozen=True)
class Field:
    """One signed field: a row of a :class:`Layout`.

    Parameters
    ----------
    name : str
        The field's name in the fields dataclass (and in EncodingError messages).
    kind : str
        Wire kind: an :class:`~inv_auth.wire.Encoder` primitive (``str``, ``bool``,
        ``u8``, ``u32``, ``u64``, ``i64``, ``f64``, ``bytes``) or ``nonce``, ``gain``,
        ``params``, ``segments`` (module docstring).
    attr : str or callable
        Where the value is in the message: a dotted attribute path
        (``'certificate.id'``), or ``message -> value`` for a value the message holds in
        another form (a Setpoint's segments).
    role : str
        ``'signed'`` (read from the message); ``'envelope'`` (set by the signer and
        written back into the message: namespace, pairing token...); ``'fresh'`` (drawn
        by the signer when None: nonce, stamp, sequence; written back too).
    """

    name: str
    kind: str
    attr: str | Callable
    role: str = 'signed'


@dataclass(frozen=True)
class Layout:
    """The table of one signed message: domain tag, version and fields in byte order.

    ``what`` names the message in refusals; ``freshness`` is ``'nonce'`` (a nonce and
    stamp, checked against a window and a nonce store) or ``'sequence'`` (a per-key
    sequence and stamp); ``open_when`` names a boolean field for which an *unsigned*
    message may pass (dry runs), '' for none; ``trust`` says how a signer's key becomes
    trusted for this message (the ``unknown_key`` refusal names it).
    """

    what: str
    tag: bytes
    version: int
    fields: tuple
    freshness: str = 'nonce'
    open_when: str = ''
    trust: str = ''

    def names(self) -> tuple:
        return tuple(f.name for f in self.fields)


def normalise_namespace(ns: str) -> str:
    """``'/a/b'`` for ``'a/b'``, ``'/a/b/'``...; ``'/'`` for the root."""
    if not isinstance(ns, str):
        raise EncodingError(f'namespace must be a string, got {type(ns).__name__}')
    return '/' + ns.strip('/')


def param_values(params) -> tuple:
    """The 7 plant parameters in :data:`PARAM_ORDER` from a PlantParams-like object,
    a mapping or a sequence."""
    if isinstance(params, Mapping):
        return tuple(params[n] for n in PARAM_ORDER)
    if all(hasattr(params, n) for n in PARAM_ORDER):
        return tuple(getattr(params, n) for n in PARAM_ORDER)
    vals = tuple(params)
    if len(vals) != len(PARAM_ORDER):
        raise EncodingError(f'params must have {len(PARAM_ORDER)} values '
                            f'({", ".join(PARAM_ORDER)}), got {len(vals)}')
    return vals


def _setpoint_segments(msg) -> tuple:
    """A Setpoint message's segments ``((step, (p, q)), ...)``; none: ``((0, x_ref),)``."""
    segs = tuple((int(s.start_step), (float(s.p_ref), float(s.q_ref))) for s in msg.segments)
    if segs:
        return segs
    x = tuple(msg.certificate.x_ref)
    return ((0, (float(x[0]), float(x[1]))),)


def _setpoint_is_plan(msg) -> bool:
    return len(msg.segments) > 0


def _box_of(v):
    """``((r_lo, r_hi), (l_lo, l_hi), omega band or None)`` from 6 numbers (all NaN, all
    zero (a message never filled) or absent: None, the nominal plant) or from that tuple."""
    if v is None:
        return None
    v = tuple(v)
    if len(v) == 3:
        r, l, om = v
        return ((float(r[0]), float(r[1])), (float(l[0]), float(l[1])),
                None if om is None else (float(om[0]), float(om[1])))
    if not v:
        return None
    if len(v) != 6:
        raise EncodingError(f'uncertainty must have 6 entries [r_lo, r_hi, l_lo, l_hi, '
                            f'omega_lo, omega_hi], got {len(v)}')
    f = [float(x) for x in v]
    if all(x != x for x in f) or not any(f):        # all NaN, or a message's zeros
        return None
    om = None if f[4] != f[4] and f[5] != f[5] else (f[4], f[5])
    return ((f[0], f[1]), (f[2], f[3]), om)


def _setpoint_box(msg):
    return _box_of(getattr(msg.certificate, 'uncertainty', None))


def _setpoint_delay(msg) -> int:
    return int(getattr(msg.certificate, 'delay', 0))


def _setpoint_window(msg) -> int | None:
    """The write window (periods) a Setpoint's certificate covers; None: none (the exact
    switch step; absent: recorded before the field)."""
    c = msg.certificate
    return int(c.window_steps) if bool(getattr(c, 'has_window', False)) else None


# ------------------------------------------------------------------------- the tables
REQUEST = Layout('request', b'INV-SUITE/REQUEST-SETPOINT', 1, (
    Field('namespace', 'str', 'target_namespace', 'envelope'),
    Field('p_ref', 'f64', 'p_ref'),
    Field('q_ref', 'f64', 'q_ref'),
    Field('mode', 'str', 'mode'),
    Field('plan', 'bool', 'plan'),
    Field('dry_run', 'bool', 'dry_run'),
    Field('nonce', 'nonce', 'nonce', 'fresh'),
    Field('stamp_ns', 'i64', 'stamp_ns', 'fresh'),
), open_when='dry_run', trust='./run keys add-operator NAME PUB --dir KEYS_DIR')

SETPOINT = Layout('setpoint', b'INV-SUITE/SETPOINT', 1, (
    Field('namespace', 'str', 'target_namespace', 'envelope'),
    Field('pairing_token', 'str', 'pairing_token', 'envelope'),
    Field('sequence', 'u64', 'sequence', 'fresh'),
    Field('stamp_ns', 'i64', 'stamp_ns', 'fresh'),
    Field('certificate_id', 'str', 'certificate.id'),
    Field('admitted', 'bool', 'certificate.admitted'),
    Field('run_id', 'u32', 'run_id'),
    Field('start_step', 'u64', 'start_step'),
    Field('plan', 'bool', _setpoint_is_plan),
    Field('segments', 'segments', _setpoint_segments),
    Field('gain', 'gain', 'certificate.gain'),
    Field('ts', 'f64', 'certificate.ts'),
    Field('params', 'params', 'certificate.params'),
    Field('request_key_id', 'str', 'request_key_id', 'envelope'),
    Field('request_nonce', 'bytes', 'request_nonce', 'envelope'),
), freshness='sequence', trust='set admission_public_key_file, or KEYS_DIR/admission.pub')

#: A setpoint whose certificate proves another model than the nominal plant without delay:
#: :data:`SETPOINT`'s rows, then the plant box and the delay (module docstring).
SETPOINT_MODEL = Layout('setpoint', b'INV-SUITE/SETPOINT', 2, SETPOINT.fields + (
    Field('uncertainty', 'box', _setpoint_box),
    Field('delay', 'u8', _setpoint_delay),
), freshness='sequence', trust=SETPOINT.trust)

#: A setpoint certified over a device's write window: :data:`SETPOINT_MODEL`'s rows, then
#: the window (periods; module docstring).
SETPOINT_WINDOW = Layout('setpoint', b'INV-SUITE/SETPOINT', 3, SETPOINT_MODEL.fields + (
    Field('window', 'u32', _setpoint_window),
), freshness='sequence', trust=SETPOINT.trust)

RESERVATION = Layout('reservation', b'INV-SUITE/RESERVE-SETPOINT', 2, (
    Field('namespace', 'str', 'target_namespace', 'envelope'),
    Field('op', 'u8', 'op'),
    Field('txn_id', 'str', 'txn_id'),
    Field('p_ref', 'f64', 'p_ref'),
    Field('q_ref', 'f64', 'q_ref'),
    Field('mode', 'str', 'mode'),
    Field('plan', 'bool', 'plan'),
    Field('switch_time', 'f64', 'switch_time'),
    Field('deadline', 'f64', 'deadline'),
    Field('switch_step', 'u64', 'switch_step'),
    Field('nonce', 'nonce', 'nonce', 'fresh'),
    Field('stamp_ns', 'i64', 'stamp_ns', 'fresh'),
), trust='./run keys add-dispatcher NAME PUB --dir KEYS_DIR')

FLEET_REQUEST = Layout('fleet request', b'INV-SUITE/REQUEST-FLEET', 1, (
    Field('namespace', 'str', 'target_namespace', 'envelope'),
    Field('p_total', 'f64', 'p_total'),
    Field('q_total', 'f64', 'q_total'),
    Field('mode', 'str', 'mode'),
    Field('plan', 'bool', 'plan'),
    Field('dry_run', 'bool', 'dry_run'),
    Field('nonce', 'nonce', 'nonce', 'fresh'),
    Field('stamp_ns', 'i64', 'stamp_ns', 'fresh'),
), open_when='dry_run', trust='./run keys add-operator NAME PUB --dir KEYS_DIR')


# ------------------------------------------------------------ the fields, one per table
@dataclass(frozen=True)
class RequestFields:
    """The signed fields of a RequestSetpoint request (:data:`REQUEST`).

    p_ref, q_ref : target, W and var (NaN refused); mode : certificate mode ('' = node
    default); plan : ask for a transition plan; dry_run : certify only, do not apply;
    namespace : fully qualified namespace of the target suite (``'/inverter'``);
    nonce : 16-64 random bytes (:func:`sign` draws 16 when None); stamp_ns : signing
    time, ns since the Unix epoch (filled when None).
    """

    layout: ClassVar[Layout] = REQUEST
    p_ref: float
    q_ref: float
    mode: str = ''
    plan: bool = False
    dry_run: bool = False
    namespace: str = '/inverter'
    nonce: bytes | None = None
    stamp_ns: int | None = None


@dataclass(frozen=True)
class SetpointFields:
    """The signed fields of a Setpoint, single or a plan (:data:`SETPOINT`).

    Parameters
    ----------
    namespace : str
        Fully qualified namespace of the suite.
    pairing_token : str
        The controller-admission pairing token the launcher gave both.
    certificate_id : str
    admitted : bool
        What the certificate claims.
    run_id : int
        Simulator run (u32).
    start_step : int
        Absolute step of the first command under the setpoint (u64).
    segments : tuple of (int, (float, float))
        ``(start step relative to start_step, (P_ref W, Q_ref var))``; one segment
        ``(0, (P, Q))`` for a single setpoint.
    gain : tuple of 4 float
        K, row-major.
    ts : float
        Control period, s.
    params : tuple of 7 float
        Plant parameters in :data:`PARAM_ORDER` (see :func:`param_values`).
    plan : bool
        A plan (segments) rather than a single setpoint.
    request_key_id : str
        Key id of the signed request this setpoint answers ('' if none).
    request_nonce : bytes
        That request's nonce (b'' if none).
    sequence : int or None
        Per-key sequence (u64); :func:`sign` takes the next one when None.
    stamp_ns : int or None
        Signing time, ns since the Unix epoch; filled when None.
    uncertainty : tuple or None
        The plant box the certificate proves, ``((r_lo, r_hi), (l_lo, l_hi), omega band or
        None)`` (ohm, H, rad/s); None: the nominal ``params`` exactly.
    delay : int
        Periods of computation delay of the loop proved (u8; 0: none).
    window : int or None
        The device write window the certificate covers, control periods (u32); None: the
        exact switch step.

    ``layout`` is :data:`SETPOINT` for the nominal model (None, 0) without a window,
    :data:`SETPOINT_MODEL` for another model without a window, :data:`SETPOINT_WINDOW`
    with one; :data:`SETPOINT` at class level (the rows they share
    and the reading of a message, which reads the model fields too).
    """

    layout: ClassVar[Layout] = SETPOINT
    namespace: str
    pairing_token: str
    certificate_id: str
    admitted: bool
    run_id: int
    start_step: int
    segments: tuple
    gain: tuple
    ts: float
    params: tuple
    plan: bool = False
    request_key_id: str = ''
    request_nonce: bytes = b''
    sequence: int | None = None
    stamp_ns: int | None = None
    uncertainty: tuple | None = None
    delay: int = 0
    window: int | None = None

    @property
    def signed_layout(self) -> Layout:
        """The table these fields are signed with: :data:`SETPOINT_WINDOW` with a window,
        else :data:`SETPOINT` for the nominal model, :data:`SETPOINT_MODEL` otherwise."""
        if self.window is not None:
            return SETPOINT_WINDOW
        return SETPOINT if self.uncertainty is None and not self.delay else SETPOINT_MODEL

    @classmethod
    def single(cls, *, p_ref: float, q_ref: float, **kw) -> 'SetpointFields':
        """A single setpoint: one segment ``(0, (p_ref, q_ref))``; ``params`` may be a
        PlantParams."""
        if 'params' in kw:
            kw['params'] = param_values(kw['params'])
        return cls(segments=((0, (p_ref, q_ref)),), plan=False, **kw)


@dataclass(frozen=True)
class ReservationFields:
    """The signed fields of a ReserveSetpoint request (:data:`RESERVATION`).

    op : 1 PREPARE, 2 COMMIT, 3 ABORT (u8; STATUS stays unsigned); txn_id : dispatcher
    transaction id; p_ref, q_ref : the share, W and var; mode : certificate mode;
    plan : PREPARE may plan a share one step does not reach (a COMMIT repeats it);
    switch_time, deadline : host clock, s since the epoch; switch_step : lockstep
    barrier step (0: map ``switch_time``); namespace : the target inverter's suite;
    nonce, stamp_ns : as for requests.
    """

    layout: ClassVar[Layout] = RESERVATION
    op: int
    txn_id: str
    p_ref: float
    q_ref: float
    mode: str = ''
    plan: bool = False
    switch_time: float = 0.0
    deadline: float = 0.0
    switch_step: int = 0
    namespace: str = '/inverter'
    nonce: bytes | None = None
    stamp_ns: int | None = None


@dataclass(frozen=True)
class FleetRequestFields:
    """The signed fields of a RequestFleet request (:data:`FLEET_REQUEST`): totals W and
    var; namespace: the dispatcher's, ``'/fleet'``."""

    layout: ClassVar[Layout] = FLEET_REQUEST
    p_total: float
    q_total: float
    mode: str = ''
    plan: bool = False
    dry_run: bool = False
    namespace: str = '/fleet'
    nonce: bytes | None = None
    stamp_ns: int | None = None


def _layout_of(fields) -> Layout:
    """The table ``fields`` are signed and read with (a setpoint's depends on its model)."""
    return getattr(fields, 'signed_layout', None) or fields.layout


def _read_layout(fields_type) -> Layout:
    """Every row a ``fields_type`` is read with (a setpoint: the model rows too)."""
    return SETPOINT_WINDOW if fields_type is SetpointFields else fields_type.layout


for _cls in (RequestFields, SetpointFields, ReservationFields, FleetRequestFields):
    # the dataclass and its table name the same fields (a mismatch is a bug here, at import)
    if {f.name for f in dc_fields(_cls)} != set(_read_layout(_cls).names()):
        raise TypeError(f'{_cls.__name__} and its table {_cls.layout.what!r} disagree')
del _cls


@dataclass(frozen=True)
class Signed:
    """Signed fields (with what the signer draws filled in), the key id and the signature."""

    fields: object
    key_id: str
    signature: bytes


# ------------------------------------------------------------------------ the bytes
def _nonce_ok(name, value) -> bytes:
    nonce = as_bytes(value, name)
    if not NONCE_MIN <= len(nonce) <= NONCE_MAX:
        raise EncodingError(f'{name} must be {NONCE_MIN}-{NONCE_MAX} bytes, got {len(nonce)}')
    return nonce


def _encode_segments(e: Encoder, segments) -> None:
    try:
        segs = list(segments)
    except TypeError:
        raise EncodingError('segments must be a sequence of (step, (P, Q)), got '
                            f'{segments!r}') from None
    if not segs:
        raise EncodingError('a setpoint needs at least one segment')
    e.u32('len(segments)', len(segs))
    for i, seg in enumerate(segs):
        try:
            step, (p, q) = seg
        except (TypeError, ValueError):
            raise EncodingError(f'segments[{i}] must be (step, (P, Q)), got {seg!r}') from None
        e.u64(f'segments[{i}].step', step).f64(f'segments[{i}].p_ref', p) \
            .f64(f'segments[{i}].q_ref', q)


def _encode(e: Encoder, f: Field, value) -> None:
    kind = f.kind
    if kind == 'nonce':
        e.bytes(f.name, _nonce_ok(f.name, value))
    elif kind == 'segments':
        _encode_segments(e, value)
    elif kind == 'gain':
        gain = list(value) if not isinstance(value, (str, bytes)) else []
        if len(gain) != 4:
            raise EncodingError(f'gain must have 4 entries (K row-major), got {len(gain)}')
        e.f64s(f.name, gain)
    elif kind == 'params':
        e.f64s(f.name, list(param_values(value)))
    elif kind == 'box':
        box = _box_of(value)
        if box is None:                   # the nominal plant (with a delay): no entries
            e.f64s(f.name, [])
        else:
            (r_lo, r_hi), (l_lo, l_hi), om = box
            e.f64s(f.name, [r_lo, r_hi, l_lo, l_hi] + ([] if om is None else list(om)))
    else:
        getattr(e, kind)(f.name, value)


def signed_bytes(fields, key_id: str) -> bytes:
    """The exact bytes a signature over ``fields`` by ``key_id`` covers.

    Raises
    ------
    EncodingError
        If a field cannot be encoded, or what the signer draws is missing (not signed yet).
    """
    layout = _layout_of(fields)
    fresh = [f.name for f in layout.fields if f.role == 'fresh']
    if any(getattr(fields, n) is None for n in fresh):
        raise EncodingError(f'{layout.what} has no {" or no ".join(fresh)} (sign it first)')
    for f in layout.fields:                 # a bad nonce is named before any other field
        if f.kind == 'nonce':
            _nonce_ok(f.name, getattr(fields, f.name))
    e = Encoder(layout.tag, layout.version).str('key_id', key_id)
    for f in layout.fields:
        _encode(e, f, getattr(fields, f.name))
    return e.result()


def sign(key: ed25519.Ed25519PrivateKey, fields, *, counter=None,
         now_ns: int | None = None) -> Signed:
    """Sign ``fields`` with ``key``; what the signer draws is filled when None.

    The namespace is normalised (``'/inverter'``). Nonce messages get 16 random bytes
    and the stamp ``now_ns`` (default: the clock); sequence messages (setpoints) take
    the next number of ``counter`` (a :class:`~inv_auth.sequence.SequenceCounter`).

    Raises
    ------
    EncodingError
        If a field cannot be encoded (NaN, sizes, types).
    TypeError
        ``key`` is not an Ed25519 private key.
    ValueError
        A setpoint without a sequence and without a ``counter``.
    """
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise TypeError(f'signing needs an Ed25519 private key, got {type(key).__name__}')
    layout = fields.layout
    fill = {'namespace': normalise_namespace(fields.namespace)}
    if fields.stamp_ns is None:
        fill['stamp_ns'] = time.time_ns() if now_ns is None else int(now_ns)
    if layout.freshness == 'nonce':
        fill['nonce'] = secrets.token_bytes(NONCE_MIN) if fields.nonce is None \
            else as_bytes(fields.nonce, 'nonce')
    else:
        if fields.sequence is None:
            if counter is None:
                raise ValueError(f'signing a {layout.what} needs a sequence or a SequenceCounter')
            fill['sequence'] = counter.next()
        try:
            fill.update(params=param_values(fields.params),
                        segments=tuple((s, tuple(v)) for s, v in fields.segments),
                        gain=tuple(fields.gain), request_nonce=as_bytes(fields.request_nonce),
                        uncertainty=_box_of(fields.uncertainty), delay=int(fields.delay),
                        window=None if fields.window is None else int(fields.window))
        except (TypeError, KeyError, ValueError) as exc:
            raise EncodingError(f'{layout.what} fields cannot be encoded: {exc}') from None
    f = replace(fields, **fill)
    kid = _key_id(key)
    return Signed(f, kid, key.sign(signed_bytes(f, kid)))


# -------------------------------------------------------------- messages <-> fields
def _attr(obj, path: str):
    for part in path.split('.'):
        obj = getattr(obj, part)
    return obj


_READ = {'bool': bool, 'u8': int, 'u32': int, 'u64': int, 'i64': int, 'f64': float,
         'bytes': lambda v: as_bytes(v, 'bytes'), 'str': lambda v: v,
         'gain': lambda v: tuple(float(g) for g in v),
         'params': lambda v: tuple(float(x) for x in param_values(v)),
         'segments': lambda v: tuple((s, tuple(pq)) for s, pq in v),
         'box': _box_of}


def _read(f: Field, value):
    if value is None:
        return None
    if f.kind == 'nonce':
        return as_bytes(value, f.name)
    return _READ[f.kind](value)


def read_fields(fields_type, source, *, by: str = 'attr', **given):
    """The signed fields of ``source`` as a ``fields_type`` (e.g. :class:`SetpointFields`).

    Parameters
    ----------
    fields_type : type
        One of the fields dataclasses; its table says where each value is.
    source : object or mapping
        ``by='attr'``: a message (ROS, a decoded bag message, any object with the
        table's attribute paths); ``by='name'``: a record keyed by field name (a
        mapping or an object), missing names taking the dataclass default.
    **given
        Values that do not come from ``source`` (what the signer sets), by field name;
        None for a fresh field: the signer draws it.

    Each value is converted by its wire kind (``int``, ``float``, ``bool``, bytes of a
    byte array), so the fields compare and encode the same from any source.

    Raises
    ------
    EncodingError, TypeError, ValueError, AttributeError, IndexError, OverflowError
        On a malformed source (the verifiers' callers refuse it as ``malformed``).
    """
    if by not in ('attr', 'name'):
        raise ValueError(f"by must be 'attr' or 'name', got {by!r}")
    defaults = {f.name: f.default for f in dc_fields(fields_type)
                if f.default is not MISSING}
    kw = {}
    for f in _read_layout(fields_type).fields:
        if f.name in given:
            kw[f.name] = given[f.name]
            continue
        if by == 'attr':
            value = f.attr(source) if callable(f.attr) else _attr(source, f.attr)
        elif isinstance(source, Mapping):
            value = source[f.name] if f.name in source else defaults[f.name]
        else:
            value = getattr(source, f.name, defaults.get(f.name)) \
                if f.name in defaults else getattr(source, f.name)
        kw[f.name] = _read(f, value)
    return fields_type(**kw)


def write_signature(msg, signed: Signed):
    """Write a signature's envelope into ``msg`` in place and return it: every field the
    signer sets (namespace, nonce and stamp, or pairing token, sequence, stamp and the
    request it answers), ``key_id`` and ``signature``."""
    f = signed.fields
    for fld in _layout_of(f).fields:
        if fld.role == 'signed':
            continue
        value = getattr(f, fld.name)
        if fld.kind in ('nonce', 'bytes'):
            value = bytes(value)
        elif fld.kind in ('u64', 'i64'):
            value = int(value)
        setattr(msg, fld.attr, value)
    msg.key_id = signed.key_id
    msg.signature = bytes(signed.signature)
    return msg


def sign_message(msg, key, fields_type, namespace: str, *, counter=None, **given):
    """Sign ``msg`` in place with ``key`` for the suite ``namespace`` and return it.

    What every signer of a message calls (the operator CLI, the in-process suite, the
    load client, the dispatcher): the ``fields_type`` fields are read from ``msg`` but
    for the namespace and ``given`` ones, the fresh fields are drawn (unless given), and
    the envelope, ``key_id`` and ``signature`` are written back.

    Raises EncodingError if a field cannot be encoded (``msg`` is then unchanged).
    """
    for f in _read_layout(fields_type).fields:
        if f.role == 'fresh':
            given.setdefault(f.name, None)
    fields = read_fields(fields_type, msg, namespace=namespace, **given)
    return write_signature(msg, sign(key, fields, counter=counter))
