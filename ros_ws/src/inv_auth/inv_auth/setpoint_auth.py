"""Signed setpoints: the admission signs what it publishes, the controller checks it.

The admission node signs every setpoint (a plan is a setpoint with several
segments) over :func:`setpoint_bytes` (layout in ``docs/security.md``)::

    "INV-SUITE/SETPOINT" NUL, u16 version = 1,
    str key_id, str namespace, str pairing_token, u64 sequence, i64 stamp_ns,
    str certificate_id, u8 admitted, u32 run_id, u64 start_step, u8 plan,
    u32 n_segments, n x (u64 segment start step, relative; f64 p_ref; f64 q_ref),
    f64[] gain (4, row-major), f64 ts, f64[] params (7: r, l, omega, vg_min, vg_max,
    u_min, u_max), str request_key_id, bytes request_nonce

``request_key_id``/``request_nonce`` name the signed operator request the
setpoint answers, so the audit can tie every applied setpoint to a request.

Sequence numbers only grow per key (:class:`SequenceCounter`): ``max(last + 1,
time.time_ns())``, with a high-water mark reserved ahead in a file, so they
keep growing across an admission restart even if the clock steps back.

:class:`SetpointVerifier` (the controller) accepts a setpoint only if it is
signed by the configured admission key, for this namespace and pairing token,
stamped no more than ``max_lateness_s`` ago (nor in the future beyond the clock
skew), not before the verifier started (``not_before_ns``: a recorded setpoint
republished after a controller restart), not later than ``max_late_steps``
after its start step (when the step is given), and with a sequence strictly
greater than the last one it accepted. Persisting that last sequence across a
controller restart is optional (``state_path``); without it, ``not_before_ns``
and the lateness bound refuse every setpoint signed before the restart.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, fields as dc_fields, replace
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric import ed25519

from inv_auth.keys import key_id as _key_id
from inv_auth.request_auth import (EXPIRED, FUTURE, MALFORMED, REPLAYED, UNKNOWN_KEY, UNSIGNED,
                                   WRONG_NAMESPACE, WRONG_PAIRING, Refusal, _blank,
                                   check_signature, normalise_namespace)
from inv_auth.wire import Encoder, EncodingError, as_bytes

__all__ = ['SETPOINT_TAG', 'SETPOINT_VERSION', 'PARAM_ORDER', 'SetpointFields', 'setpoint_bytes',
           'SignedSetpoint', 'SequenceCounter', 'sign_setpoint', 'SetpointVerifier',
           'param_values']

SETPOINT_TAG = b'INV-SUITE/SETPOINT'
SETPOINT_VERSION = 1
#: Order of the plant parameters in the signed bytes (inv_core.PlantParams field names).
PARAM_ORDER = ('r', 'l', 'omega', 'vg_min', 'vg_max', 'u_min', 'u_max')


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


@dataclass(frozen=True)
class SetpointFields:
    """The signed fields of a Setpoint (or a plan).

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
    segments : tuple of (int, float, float)
        ``(start step relative to start_step, P_ref W, Q_ref var)``; one segment
        ``(0, P, Q)`` for a single setpoint.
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
        Per-key sequence (u64); :func:`sign_setpoint` takes the next one when None.
    stamp_ns : int or None
        Signing time, ns since the Unix epoch; filled when None.
    """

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

    @classmethod
    def single(cls, *, p_ref: float, q_ref: float, **kw) -> 'SetpointFields':
        """A single setpoint: one segment ``(0, p_ref, q_ref)``; ``params`` may be a PlantParams."""
        if 'params' in kw:
            kw['params'] = param_values(kw['params'])
        return cls(segments=((0, p_ref, q_ref),), plan=False, **kw)

    @classmethod
    def from_mapping(cls, d: Mapping) -> 'SetpointFields':
        """From a dict with these field names (``p_ref``/``q_ref`` instead of ``segments``
        for a single setpoint); unknown keys are ignored."""
        names = {f.name for f in dc_fields(cls)}
        kw = {k: v for k, v in d.items() if k in names}
        if 'segments' not in kw and 'p_ref' in d and 'q_ref' in d:
            kw['segments'] = ((0, d['p_ref'], d['q_ref']),)
        if 'params' in kw:
            kw['params'] = param_values(kw['params'])
        return cls(**kw)


def setpoint_bytes(f: SetpointFields, key_id: str) -> bytes:
    """The exact bytes a setpoint signature covers (raises EncodingError if unencodable)."""
    if f.sequence is None or f.stamp_ns is None:
        raise EncodingError('setpoint has no sequence or no stamp_ns (sign it with sign_setpoint)')
    e = (Encoder(SETPOINT_TAG, SETPOINT_VERSION)
         .str('key_id', key_id)
         .str('namespace', f.namespace)
         .str('pairing_token', f.pairing_token)
         .u64('sequence', f.sequence)
         .i64('stamp_ns', f.stamp_ns)
         .str('certificate_id', f.certificate_id)
         .bool('admitted', f.admitted)
         .u32('run_id', f.run_id)
         .u64('start_step', f.start_step)
         .bool('plan', f.plan))
    try:
        segs = list(f.segments)
    except TypeError:
        raise EncodingError(f'segments must be a sequence of (step, P, Q), got {f.segments!r}') \
            from None
    if not segs:
        raise EncodingError('a setpoint needs at least one segment')
    e.u32('len(segments)', len(segs))
    for i, seg in enumerate(segs):
        try:
            step, p, q = seg
        except (TypeError, ValueError):
            raise EncodingError(f'segments[{i}] must be (step, P, Q), got {seg!r}') from None
        e.u64(f'segments[{i}].step', step).f64(f'segments[{i}].p_ref', p) \
            .f64(f'segments[{i}].q_ref', q)
    gain = list(f.gain) if not isinstance(f.gain, (str, bytes)) else []
    if len(gain) != 4:
        raise EncodingError(f'gain must have 4 entries (K row-major), got {len(gain)}')
    params = list(param_values(f.params))
    return (e.f64s('gain', gain).f64('ts', f.ts).f64s('params', params)
            .str('request_key_id', f.request_key_id)
            .bytes('request_nonce', f.request_nonce)
            .result())


@dataclass(frozen=True)
class SignedSetpoint:
    """A setpoint's fields with the admission's key id and the 64-byte signature."""

    fields: SetpointFields
    key_id: str
    signature: bytes


class SequenceCounter:
    """Sequence numbers that only grow: ``max(last + 1, time.time_ns())``, thread-safe.

    Parameters
    ----------
    path : str or Path or None
        File holding a reserved high-water mark: the counter writes (and
        ``fsync``\\ s) ``next + reserve_ns`` whenever it passes the mark, and starts
        above the stored mark after a restart, so it grows even if the clock
        stepped back. None: time-based only.
    reserve_ns : int
        How far ahead the mark is reserved (default 60 s of clock): one file write
        per minute of signing.
    """

    def __init__(self, path=None, *, reserve_ns: int = 60_000_000_000, clock=time.time_ns) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        self._last = 0
        self._mark = 0
        self._reserve = int(reserve_ns)
        self.path = Path(path).expanduser() if path is not None else None
        if self.path is not None:
            try:
                text = self.path.read_text().strip()
            except FileNotFoundError:
                text = ''
            except OSError as exc:
                raise ValueError(f'sequence file {self.path} cannot be read: {exc.strerror}') \
                    from None
            if text:
                try:
                    self._last = self._mark = int(text)
                except ValueError:
                    raise ValueError(f'sequence file {self.path} does not hold an integer '
                                     f'({text[:40]!r})') from None

    def next(self) -> int:
        """The next sequence number (> every earlier one, also across restarts with ``path``)."""
        with self._lock:
            seq = max(self._last + 1, int(self._clock()))
            if self.path is not None and seq >= self._mark:
                self._mark = seq + self._reserve
                tmp = self.path.with_name(self.path.name + '.tmp')
                with open(tmp, 'w') as fh:
                    fh.write(f'{self._mark}\n')
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, self.path)
            self._last = seq
            return seq


def sign_setpoint(key: ed25519.Ed25519PrivateKey, fields: SetpointFields, *,
                  counter: SequenceCounter | None = None, now_ns: int | None = None
                  ) -> SignedSetpoint:
    """Sign ``fields`` with the admission's ``key``.

    A missing sequence is taken from ``counter`` (required then), a missing
    stamp from ``now_ns`` or the clock; the namespace is normalised.

    Raises
    ------
    EncodingError
        If a field cannot be encoded (NaN, sizes, types).
    """
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise TypeError(f'sign_setpoint needs an Ed25519 private key, got {type(key).__name__}')
    seq = fields.sequence
    if seq is None:
        if counter is None:
            raise ValueError('sign_setpoint needs a sequence or a SequenceCounter')
        seq = counter.next()
    stamp = fields.stamp_ns
    if stamp is None:
        stamp = time.time_ns() if now_ns is None else int(now_ns)
    try:
        f = replace(fields, namespace=normalise_namespace(fields.namespace), sequence=seq,
                    stamp_ns=stamp, params=param_values(fields.params),
                    segments=tuple(tuple(s) for s in fields.segments),
                    gain=tuple(fields.gain), request_nonce=as_bytes(fields.request_nonce))
    except (TypeError, KeyError) as exc:
        raise EncodingError(f'setpoint fields cannot be encoded: {exc}') from None
    kid = _key_id(key)
    return SignedSetpoint(f, kid, key.sign(setpoint_bytes(f, kid)))


class SetpointVerifier:
    """The controller's check of a setpoint's origin, freshness and order.

    Parameters
    ----------
    admission_public_key : Ed25519PublicKey
        The one admission key this controller accepts setpoints from.
    max_lateness_s : float
        A setpoint stamped more than this before ``now`` is refused (``expired``), s.
    max_future_s : float
        Allowed clock skew for a setpoint stamped after ``now``, s.
    namespace, pairing_token : str or None
        When given, the signed values must match (``wrong_namespace``/``wrong_pairing``).
    not_before_ns : int or None
        Refuse setpoints stamped before this (``replayed``): pass the controller's
        start time so that a setpoint recorded before a restart cannot be replayed.
    max_late_steps : int or None
        When :meth:`verify` is given the current ``step``, refuse a setpoint more
        than this many steps after its start step (``expired``).
    state_path : str or Path or None
        File persisting the last accepted sequence (written with ``os.replace``
        on every acceptance; ``fsync`` when ``fsync=True``).
    """

    def __init__(self, admission_public_key, max_lateness_s: float = 1.0, *,
                 max_future_s: float = 2.0, namespace: str | None = None,
                 pairing_token: str | None = None, not_before_ns: int | None = None,
                 max_late_steps: int | None = None, state_path=None, fsync: bool = False) -> None:
        if isinstance(admission_public_key, ed25519.Ed25519PrivateKey):
            admission_public_key = admission_public_key.public_key()
        if not isinstance(admission_public_key, ed25519.Ed25519PublicKey):
            raise TypeError('admission_public_key must be an Ed25519 public key, got '
                            f'{type(admission_public_key).__name__}')
        for name, v in (('max_lateness_s', max_lateness_s), ('max_future_s', max_future_s)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0 or (name == 'max_lateness_s' and v == 0):
                raise ValueError(f'{name} must be a finite number of seconds, got {v!r}')
        if max_late_steps is not None and (isinstance(max_late_steps, bool)
                                           or not isinstance(max_late_steps, int)
                                           or max_late_steps < 0):
            raise ValueError(f'max_late_steps must be an integer >= 0, got {max_late_steps!r}')
        self.public_key = admission_public_key
        self.key_id = _key_id(admission_public_key)
        self.lateness_ns = int(max_lateness_s * 1e9)
        self.future_ns = int(max_future_s * 1e9)
        self.namespace = None if namespace is None else normalise_namespace(namespace)
        self.pairing_token = pairing_token
        self.not_before_ns = None if not_before_ns is None else int(not_before_ns)
        self.max_late_steps = max_late_steps
        self._lock = threading.Lock()
        self._fsync = bool(fsync)
        self.state_path = Path(state_path).expanduser() if state_path is not None else None
        self.last_sequence = 0
        if self.state_path is not None:
            try:
                text = self.state_path.read_text().strip()
            except FileNotFoundError:
                text = ''
            except OSError as exc:
                raise ValueError(f'setpoint state file {self.state_path} cannot be read: '
                                 f'{exc.strerror}') from None
            if text:
                try:
                    self.last_sequence = int(text)
                except ValueError:
                    raise ValueError(f'setpoint state file {self.state_path} does not hold an '
                                     f'integer ({text[:40]!r})') from None

    def verify(self, fields: SetpointFields, key_id, signature, now_ns: int, *,
               step: int | None = None, consume: bool = True) -> Refusal | None:
        """None if the setpoint may be applied (after re-verification), else the Refusal.

        With ``consume`` (default) an accepted setpoint's sequence becomes the
        floor: the same setpoint again, or any older one, is then ``replayed``
        (a sequence is used once, whether or not re-verification then applies it).
        Never raises for any field values.
        """
        try:
            with self._lock:
                return self._verify(fields, key_id, signature, int(now_ns), step, consume)
        except EncodingError as exc:
            return Refusal(MALFORMED, str(exc))
        except (TypeError, ValueError, OverflowError) as exc:
            return Refusal(MALFORMED, f'setpoint cannot be checked: {exc}')

    def _verify(self, f, key_id, signature, now_ns, step, consume):
        if not isinstance(f, SetpointFields):
            raise TypeError(f'expected SetpointFields, got {type(f).__name__}')
        if _blank(signature):
            return Refusal(UNSIGNED, 'the setpoint is not signed (only setpoints signed by the '
                           'paired admission node are applied)')
        if _blank(key_id) or not isinstance(key_id, str):
            return Refusal(UNSIGNED, 'the setpoint carries a signature but no key id')
        if key_id != self.key_id:
            return Refusal(UNKNOWN_KEY, f'setpoint is signed by key {key_id[:64]!r}, this '
                           f'controller accepts only the admission key {self.key_id}')
        why = check_signature(self.public_key, 'the admission', key_id, signature,
                              setpoint_bytes(f, key_id), 'setpoint')
        if why is not None:
            return why
        if self.namespace is not None and normalise_namespace(f.namespace) != self.namespace:
            return Refusal(WRONG_NAMESPACE, f'setpoint was signed for suite {f.namespace!r}, this '
                           f'is {self.namespace!r}')
        if self.pairing_token is not None and f.pairing_token != self.pairing_token:
            return Refusal(WRONG_PAIRING, 'setpoint was signed for another controller pairing')
        if self.not_before_ns is not None and f.stamp_ns < self.not_before_ns:
            return Refusal(REPLAYED, 'setpoint was signed before this controller started '
                           f'({(self.not_before_ns - f.stamp_ns) * 1e-9:.3f} s earlier): a recorded '
                           'setpoint republished?')
        age = now_ns - f.stamp_ns
        if age > self.lateness_ns:
            return Refusal(EXPIRED, f'setpoint was signed {age * 1e-9:.3f} s ago, later than the '
                           f'maximum lateness {self.lateness_ns * 1e-9:g} s')
        if -age > self.future_ns:
            return Refusal(FUTURE, f'setpoint is stamped {-age * 1e-9:.3f} s in the future (allowed '
                           f'clock skew {self.future_ns * 1e-9:g} s)')
        if step is not None and self.max_late_steps is not None \
                and int(step) > f.start_step + self.max_late_steps:
            return Refusal(EXPIRED, f'setpoint for step {f.start_step} arrived at step {int(step)}, '
                           f'more than {self.max_late_steps} steps late')
        if f.sequence <= self.last_sequence:
            return Refusal(REPLAYED, f'sequence {f.sequence} is not newer than the last accepted '
                           f'{self.last_sequence} (a replayed or reordered setpoint)')
        if consume:
            self.last_sequence = f.sequence
            self._persist()
        return None

    def _persist(self) -> None:
        if self.state_path is None:
            return
        tmp = self.state_path.with_name(self.state_path.name + '.tmp')
        with open(tmp, 'w') as fh:
            fh.write(f'{self.last_sequence}\n')
            if self._fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, self.state_path)
