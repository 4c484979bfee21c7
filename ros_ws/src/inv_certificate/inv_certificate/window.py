"""Certified without knowing the exact switch step: a device's write window (ROS-free).

A SunSpec device applies a write at a control period the writer does not choose: somewhere
in a **window** of ``W`` periods after the state it measured (docs/device.md: from the device
step of the poll to the step of the read-back, a write being in force from the next control
period). The reference in force until the switch is ``v`` (the one the device holds); the
measured state ``x`` is known to within the registers' quantisation ``q`` (half a register
step of W and Var). The true state at a switch ``j`` periods after the measurement is

    x_j = v + M^j (x + delta - v),   |delta| <= q (elementwise),   j in 0..W

(``M`` the closed loop of the nominal plant under the gain in force: the states of
:func:`inv_certificate.plan_proof.predict_states`, the suite's one prediction, not a copy).
:func:`window_box` encloses every such state in one box, the hull over ``j`` of
``predict_states(x)_j +- |M^j| q`` (``|M^j| q`` from the same predictions started at the
corners of the quantisation box under a zero reference: exact for a 2x2 matrix, then widened
by a relative ``BOX_SLACK`` for rounding). :func:`certify_window` certifies the new setpoint
from that box (``certify``'s ``x0_box=``: half widths around its centre), so the proof holds
for a switch at **every** step of the window from **every** state of the box. ``W = 0`` with
``q = 0`` is the plain certificate from ``x`` (the exact switch step).

What is assumed, and refused otherwise:

* the device's own loop is the one its device file describes, with exact measurements
  inside the device (per-step sensor noise with a window is refused);
* a computation delay of one period (``delay=1``, module section "Under a delay" below)
  only with the command in force at the measured step (``command=``, a
  :class:`CommandInForce`: the simulated device exposes it with its state in one read), a
  grid envelope with a finite rate, and the nominal plant; without the command: refused (the
  state at the switch does not determine the delayed loop); a delay with a plant box:
  refused with ``certify``'s reason (it does not combine them with a box around x0);
* the nominal plant, or a plant box (``uncertainty=``): then the box holds the states of
  every plant of it, the union over the robust walk's cells of their switch sets
  (:func:`inv_certificate.robust_plan.switch_sets`, each a disc holding that cell's states
  from a disc around ``x``) at every step of the window, and the certificate is the robust
  one from that box (``certify(..., uncertainty=, x0_box=)``);
* a grid envelope (finite rate) is widened by the window: its band is taken ``W`` steps
  later than measured (:func:`inv_certificate.envelope.shifted`), which holds for every
  switch in the window.

Under a delay
-------------
The command computed from the measurement of step i (the law of the device file with the
reference in force at i and the measured V_G of i) acts over step i + 1. At the measured step
``k`` the loop is the state ``x_k`` **and** the command in force ``u_{k-1} = w_{k-1} +
[d_{k-1}, 0]``, ``w_{k-1} = W r - K (x_c - r)`` (``w_inf(x) = W x``), computed from the state
``x_c`` of step k - 1 under the reference ``r`` then (:class:`CommandInForce`). With the
reference ``v`` in force from k until the switch, the augmented state ``X_i = [x_{k+i},
w_{k+i-1}]`` obeys ``X_{i+1} = F X_i + [0; (W + K) v] + H delta_i`` (``F = [[Phi, G], [-K,
0]]``, ``G = Gamma B``, ``H = [G e1; 0]``, ``delta_i = d_{k+i-1} - d_{k+i}``: the plant sees
``G (w_{i-1} + [delta_i, 0])``, :mod:`inv_certificate.delay`). So ``X_j = M_j p + sum_{i<j}
F^{j-1-i} H delta_i``, linear in the inputs ``p = [x_k, x_c, r, v]`` (``M_0 = A0``, ``M_{j+1}
= F M_j + Bv``). A switch at ``s = k + j`` (its command the first under the new reference)
starts the delayed certificate from the state ``x_s`` and the command in force ``w_{s-1} =
w_inf(y_s)``, the *held state* ``y_s = W^-1 w_{s-1}`` (W, var). The box holds, for every ``j
= 0..W``, both ``x_{k+j}`` and ``y_{k+j}``: with ``T = diag(I, W^-1)``, ``z_j = T X_j``, the
predictions ``T M_j p`` +- ``|T M_j| h`` (``h`` the half widths of ``p``: exact for a box of
inputs) +- ``sum_{i<j} |T F^{j-1-i} H| Delta_i`` (``Delta_i >= |delta_i|`` from the envelope's
bands of steps k + i - 1 and k + i, :func:`inv_certificate.delay` ``_changes``; every V_G
sequence within the envelope), the hull over ``j`` of both halves, widened by ``BOX_SLACK``.
That is exactly the delayed certificate's ``x0_box`` (:mod:`inv_certificate.delay`, "Noise and
a box around x0"): the true initial state and the state the command in force holds are any
two points of the box. The certificate is then ``certify(..., delay=1, x0_box=)`` with the
envelope taken ``W`` steps later (``W + 1`` for ``W = 1`` from a measurement at k: the sample
before the switch may be the one before the measurement, one step away). What is assumed
besides the delayed certificate's own assumptions: the device computes its command with the
law and the nominal plant of its device file from exact measurements inside, ``v`` holds from
k until the switch (the reference 704 holds, or, ``reference=None``, the command's own:
nothing changed it at k), and the exposed values are one consistent snapshot of step k (the
simulated device: one read of its vendor model under its step lock).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from inv_core import PlantParams, checks, discretise, feedforward_offset

from inv_certificate import delay as _delay
from inv_certificate import envelope as _envelope
from inv_certificate import robust_plan, robust_walk
from inv_certificate.certificate import certify
from inv_certificate.errors import CertificateError
from inv_certificate.inputs import X_MAX, _check_params, _check_ts, _guarded, _vector
from inv_certificate.plan_proof import predict_states
from inv_certificate.records import Certificate
from inv_certificate.uncertainty import PlantUncertainty

__all__ = ['WindowBox', 'CommandInForce', 'window_box', 'certify_window', 'model_refusal',
           'window_envelope',
           'MAX_WINDOW', 'MAX_DELAYED_WINDOW', 'BOX_SLACK']

#: Longest window (control periods) a certificate is grown over.
MAX_WINDOW = 100_000
#: Longest window under a delay (the box sums the V_G changes' responses step by step).
MAX_DELAYED_WINDOW = 4096
#: Relative widening of the box's half widths (and of its span, absolute term below) that
#: covers the rounding of the predictions (a few ulps per step; 1e-9 is far above it).
BOX_SLACK = 1e-9


@dataclass(frozen=True)
class WindowBox:
    """The box of the states a device can be in over a write window.

    steps : int
        ``W``: a switch at any of the ``W + 1`` periods ``j = 0..W`` after the measurement.
    x : (float, float)
        The measured state [P W, Q var].
    reference : (float, float)
        The reference in force until the switch [P W, Q var].
    quantisation : (float, float)
        Half widths (W, var) of the measurement error of ``x``.
    lo, hi : (float, float)
        The box's corners (W, var): every state ``x_j`` of the window lies in it (under a
        delay also every held state ``y_j`` of the command in force, module docstring).
    command : CommandInForce or None
        Under a delay: the command in force at the measured step (None: no delay).
    """

    steps: int
    x: tuple
    reference: tuple
    quantisation: tuple
    lo: tuple
    hi: tuple
    command: 'CommandInForce | None' = None

    @property
    def center(self) -> tuple:
        return (0.5 * (self.lo[0] + self.hi[0]), 0.5 * (self.lo[1] + self.hi[1]))

    @property
    def half_widths(self) -> tuple:
        """Half widths (W, var) around :attr:`center` (``certify``'s ``x0_box``), rounded up
        so that ``center +- half_widths`` still holds ``lo`` and ``hi``."""
        c = self.center
        return tuple(float(max(h - cc, cc - lo, 0.0) * (1.0 + 1e-12)) for lo, h, cc
                     in zip(self.lo, self.hi, c))

    def record(self) -> tuple:
        """``(steps, x, reference, quantisation)``: what :attr:`Certificate.window` holds
        (the box itself is the certificate's ``x0 +- x0_box``)."""
        return (int(self.steps), tuple(self.x), tuple(self.reference), tuple(self.quantisation))


@dataclass(frozen=True)
class CommandInForce:
    """Under one period of delay, the command in force at the measured step: computed one
    period before by the device's law from its measured state ``x`` [P W, Q var] under the
    reference ``reference`` [P W, Q var] in force then, both known within ``quantisation``
    (half widths W, var). Checked by :func:`window_box` (CertificateError)."""

    x: tuple
    reference: tuple
    quantisation: tuple = (0.0, 0.0)

    def describe(self) -> str:
        return (f'the command in force computed from [{self.x[0]:g}, {self.x[1]:g}] under the '
                f'reference [{self.reference[0]:g}, {self.reference[1]:g}] (within '
                f'+-({self.quantisation[0]:g} W, {self.quantisation[1]:g} var))')


def _pair(name, v, *, lo=-X_MAX):
    a = _vector(name, v)
    if np.any(a < lo):
        raise CertificateError(f'{name} must be >= {lo:g}, got {a.tolist()}')
    return (float(a[0]), float(a[1]))


@_guarded
def window_box(params: PlantParams, x, reference, gain, *, ts: float = 1e-3, steps: int,
               quantisation=(0.0, 0.0), uncertainty=None, delay: int = 0, command=None,
               envelope=None) -> WindowBox:
    """The box of every state the device can be in at a switch ``0..steps`` periods after
    the measured state ``x`` (module docstring).

    Parameters
    ----------
    params : PlantParams
        The nominal plant (the device file's).
    x : array_like, shape (2,)
        Measured state [P W, Q var].
    reference : array_like, shape (2,)
        The reference the device holds until the switch [P W, Q var].
    gain : array_like, (2, 2) or 4 numbers
        K of the device's loop, V^2/W.
    ts : float
        Control period, s.
    steps : int
        ``W``, periods, in ``[0, MAX_WINDOW]`` (an integral float is accepted).
    quantisation : (float, float)
        Half widths (W, var) of the measurement error of ``x``, finite, ``>= 0``.
    uncertainty : PlantUncertainty, optional
        The box of the device's true plant (the law computes with the nominal ``params``):
        the box then holds the states of every plant of it, the union over the robust
        walk's cells of their switch sets (:func:`inv_certificate.robust_plan.switch_sets`,
        a disc per cell holding that cell's states) at every step 1..W from the disc around
        ``x`` that holds the quantisation box, and ``x +- q`` itself (step 0).
    delay : int
        0, or 1: the box holds the states and the held states of the command in force at
        every step of the window (module docstring, "Under a delay"), ``W`` at most
        :data:`MAX_DELAYED_WINDOW`; needs ``command`` and ``envelope``, not ``uncertainty``.
    command : CommandInForce, optional
        Under a delay, the command in force at the measured step.
    envelope : GridEnvelope, optional
        Under a delay, what V_G does from the measured step on (its step 0 at ``x``'s step),
        with a finite rate.
    reference
        Under a delay may be None: the command's own reference (within its quantisation)
        holds until the switch.

    Raises
    ------
    CertificateError
        Any bad input (as :func:`~inv_certificate.plan_proof.predict_states`), a delay
        without the command in force or a finite-rate envelope, never any other exception.
    """
    _check_params(params)
    ts = _check_ts(ts)
    w = checks.integer('steps (the write window, periods)', steps, error=CertificateError,
                       lo=0, hi=MAX_WINDOW)
    xm = _pair('x', x)
    qz = _pair('quantisation', quantisation, lo=0.0)
    delay = checks.integer('delay (periods of computation delay)', delay,
                           error=CertificateError, lo=0, hi=1)
    if delay:
        if uncertainty is not None:
            raise CertificateError(DELAY_AND_BOX)
        ref = None if reference is None else _pair('reference', reference)
        return _delayed_window(params, xm, ref, gain, ts, w, qz, command, envelope)
    ref = _pair('reference', reference)
    if uncertainty is not None:
        return _plant_box_window(params, xm, ref, gain, ts, w, qz, uncertainty)
    seg = ((0, ref),)
    xs = predict_states(params, seg, xm, gain, ts=ts, steps=w)          # (W+1, 2)
    zero = ((0, (0.0, 0.0)),)
    # |M^j| q elementwise: the larger of |M^j c| over the corners c = (qp, +-qq)
    c1 = predict_states(params, zero, (qz[0], qz[1]), gain, ts=ts, steps=w)
    c2 = predict_states(params, zero, (qz[0], -qz[1]), gain, ts=ts, steps=w)
    err = np.maximum(np.abs(c1), np.abs(c2))
    lo = np.min(xs - err, axis=0)
    hi = np.max(xs + err, axis=0)
    # rounding of the predictions: widen by BOX_SLACK of the distances travelled
    scale = np.max(np.abs(xs - np.asarray(ref)), axis=0) + np.max(err, axis=0) \
        + np.abs(np.asarray(ref)) + 1.0
    pad = BOX_SLACK * scale
    lo, hi = lo - pad, hi + pad
    if qz == (0.0, 0.0) and w == 0:          # the exact switch step: the measured state
        lo = hi = np.asarray(xm)
    return WindowBox(w, xm, ref, qz, (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])))


def _no_command_reason() -> str:
    return ('under a delay the state at the switch does not determine the loop, the command '
            'in flight does too: a write window needs the command in force at the measured '
            'step (command=, read with the state in one snapshot; docs/device.md); refused')


def _delayed_window(params, xm, ref, gain, ts, w, qz, cmd, envelope) -> WindowBox:
    """:func:`window_box` under one period of delay (module docstring, "Under a delay")."""
    if cmd is None:
        raise CertificateError(_no_command_reason())
    if not isinstance(cmd, CommandInForce):
        raise CertificateError(f'command must be an inv_certificate.window.CommandInForce or '
                               f'None, got {type(cmd).__name__}')
    xc = _pair('command.x', cmd.x)
    rc = _pair('command.reference', cmd.reference)
    qc = _pair('command.quantisation', cmd.quantisation, lo=0.0)
    if envelope is None or not isinstance(envelope, _envelope.GridEnvelope) or envelope.is_box:
        raise CertificateError('a write window under a computation delay needs a grid '
                               'envelope with a finite rate (the V_G changes move the delayed '
                               'loop); refused')
    if w > MAX_DELAYED_WINDOW:
        raise CertificateError(f'a write window of {w} periods is beyond the '
                               f'{MAX_DELAYED_WINDOW} proved under a delay; refused')
    k = np.asarray(gain, dtype=float).reshape(2, 2)
    g = discretise(params, ts).gamma_b
    f = np.zeros((4, 4))
    f[:2, :2] = discretise(params, ts).phi
    f[:2, 2:] = g
    f[2:, :2] = -k
    wff = feedforward_offset(params, np.eye(2)).T            # w_inf(x) = wff @ x
    wk = wff + k
    same = ref is None                  # v is the command's own reference (one unknown)
    # inputs p = [x_k, x_c, r, v] (8) and their half widths
    p_bar = np.concatenate([xm, xc, rc, rc if same else ref])
    hw = np.concatenate([qz, qc, qc, (0.0, 0.0)])
    a0 = np.zeros((4, 8))
    a0[:2, 0:2] = np.eye(2)
    a0[2:, 2:4] = -k
    a0[2:, 4:6] = wk
    bv = np.zeros((4, 8))
    bv[2:, 6:8] = wk
    if same:
        a0[:, 4:6] += a0[:, 6:8]
        bv[:, 4:6] += bv[:, 6:8]
        a0[:, 6:8] = 0.0
        bv[:, 6:8] = 0.0
    t = np.zeros((4, 4))
    t[:2, :2] = np.eye(2)
    t[2:, 2:] = np.linalg.inv(wff)
    h = np.zeros(4)
    h[:2] = g[:, 0]
    z = np.empty((w + 1, 4))
    err = np.empty((w + 1, 4))
    resp = np.empty((max(w, 1), 4))
    m, v = a0, h
    for j in range(w + 1):
        tm = t @ m
        z[j] = tm @ p_bar
        err[j] = np.abs(tm) @ hw
        m = f @ m + bv
        if j < w:
            resp[j] = np.abs(t @ v)
            v = f @ v
    if w > 0:           # sum_{i<j} |T F^(j-1-i) H| Delta_i, j = 1..W
        lo_b, hi_b = _delay._bands(params, envelope, ts, w)       # steps -1 .. W-1 of k
        dd = _delay._changes(lo_b, hi_b, envelope.rate * ts)      # Delta_i, i = 0 .. W-1
        for c in range(4):
            err[1:, c] += np.convolve(resp[:w, c], dd)[:w] * (1.0 + 1e-9)
    both_lo = np.minimum(z[:, :2] - err[:, :2], z[:, 2:] - err[:, 2:])
    both_hi = np.maximum(z[:, :2] + err[:, :2], z[:, 2:] + err[:, 2:])
    lo, hi = np.min(both_lo, axis=0), np.max(both_hi, axis=0)
    scale = np.max(np.abs(z), axis=0)
    scale = np.maximum(scale[:2], scale[2:]) + np.max(err, axis=0).max() + 1.0
    pad = BOX_SLACK * scale
    lo, hi = lo - pad, hi + pad
    shown = rc if same else ref
    cmd = CommandInForce(xc, rc, qc)
    return WindowBox(w, xm, tuple(map(float, shown)), qz, (float(lo[0]), float(lo[1])),
                     (float(hi[0]), float(hi[1])), cmd)


def _plant_box_window(params, xm, ref, gain, ts, w, qz, unc) -> WindowBox:
    """:func:`window_box` under a plant box (its docstring): every step's per-cell discs."""
    if not isinstance(unc, PlantUncertainty):
        raise CertificateError(f'uncertainty must be an inv_certificate.PlantUncertainty or '
                               f'None, got {type(unc).__name__}')
    try:
        rl = robust_walk.robust_loop(params, gain, ts, unc)
    except ValueError as exc:
        raise CertificateError(f'the write window under the plant box: {exc}') from None
    if rl.problem is not None:
        raise CertificateError(f'the write window under the plant box: {rl.problem}')
    cap = rl.pw.shape[-1] - 1
    if w > cap:
        raise CertificateError(f'a write window of {w} periods is beyond the robust walk\'s '
                               f'{cap} steps under a plant box; refused')
    nc = rl.cells.shape[0]
    x0 = np.repeat(np.asarray(xm, dtype=float)[None, :], nc, axis=0)
    r0 = np.full(nc, math.hypot(*qz) * (1.0 + BOX_SLACK))       # the disc holding the q box
    lo = np.asarray(xm) - np.asarray(qz)
    hi = np.asarray(xm) + np.asarray(qz)
    if w > 0:           # every step 1..W at once (the same numbers as switch_sets per step)
        c, r = robust_plan.switch_sets_over(rl, ref, x0, r0, w)          # (C, W, 2), (C, W)
        lo = np.minimum(lo, np.min(c - r[..., None], axis=(0, 1)))
        hi = np.maximum(hi, np.max(c + r[..., None], axis=(0, 1)))
    pad = BOX_SLACK * (np.abs(hi) + np.abs(lo) + 1.0)
    lo, hi = lo - pad, hi + pad
    if qz == (0.0, 0.0) and w == 0:          # the exact switch step: the measured state
        lo = hi = np.asarray(xm)
    return WindowBox(w, xm, ref, qz, (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])))


def window_envelope(envelope, steps: int, delay: int = 0):
    """The envelope a window's certificate is proved under: ``envelope`` (its step 0 at the
    measurement) taken ``steps`` later, ``2`` for a one-step window under a delay from a
    measurement at the window's start (the sample before a switch at k may be k - 1, one step
    from the measurement; module docstring). None stays None."""
    if envelope is None:
        return None
    shift = int(steps)
    if delay and shift == 1 and envelope.steps_since_measurement == 0:
        shift = 2
    return _envelope.shifted(envelope, shift)


#: Why a write window under a delay and a plant box is refused (certify proves a delay with a
#: plant box from a box around x0, but the window's box is of the nominal delayed loop).
DELAY_AND_BOX = ('a write window under a computation delay with a plant box is not proved: '
                 'the window\'s box holds the states and held states of the nominal delayed '
                 'loop only, not those of every plant of the box; refused')


def model_refusal(params: PlantParams, gain, *, ts: float = 1e-3, uncertainty=None,
                  delay: int = 0, envelope=None) -> str | None:
    """None if a write window can be certified for this plant model, else why not: a
    computation delay needs what ``certify`` needs for a delay with a box around x0 (a
    finite-rate envelope: ``certify``'s own reason), no plant box (:data:`DELAY_AND_BOX`)
    and, at each window, the command in force (:class:`CommandInForce`, not judged here).
    Never raises."""
    if not delay:
        return None          # the nominal plant, or a plant box (the box's switch sets)
    if uncertainty is not None:
        return DELAY_AND_BOX
    try:
        certify(params, (0.0, 0.0), (0.0, 0.0), gain, ts=ts, envelope=envelope,
                uncertainty=uncertainty, delay=delay, x0_box=(1.0, 1.0))
    except CertificateError as exc:
        return f'a write window needs a box of states around x0: {exc}'
    except Exception as exc:  # noqa: BLE001 - documented: never raises
        return f'a write window cannot be certified for this model ({exc})'
    return None


@_guarded
def certify_window(params: PlantParams, x_ref, x, reference, gain, *, ts: float = 1e-3,
                   steps: int, quantisation=(0.0, 0.0), mode: str = 'sampled', envelope=None,
                   noise=None, margin=None, uncertainty=None, delay: int = 0,
                   command=None) -> Certificate:
    """Certify ``x_ref`` for a switch at any of the ``steps + 1`` periods after the measured
    state ``x``, the device holding ``reference`` until then (module docstring).

    Parameters
    ----------
    params, x, reference, gain, ts, steps, quantisation
        As :func:`window_box`.
    x_ref : array_like, shape (2,)
        The setpoint to certify (the quantised value the device will run), W, var.
    mode, envelope, margin
        As :func:`~inv_certificate.certificate.certify` (the envelope is taken ``steps``
        later than measured).
    noise : SensorNoise or None
        Per-step sensor noise of the device's own loop: refused unless None or zero.
    uncertainty, delay
        The plant model: the nominal plant or a plant box (its states over the window from
        the robust walk's switch sets, the certificate the robust one), or one period of
        delay on the nominal plant (with ``command``; module docstring, "Under a delay").
    command : CommandInForce or None
        Under a delay, the command in force at the measured step (without it a delay is
        refused: the state does not determine the delayed loop). ``reference`` may then be
        None: the command's own.

    Returns
    -------
    Certificate
        ``certify(params, x_ref, box.center, gain, x0_box=box.half_widths, ...)`` with
        :attr:`~inv_certificate.records.Certificate.window` set to the box's
        :meth:`WindowBox.record` and the window in its reason.

    Raises
    ------
    CertificateError
        Any bad input, a model it cannot prove (above), and what ``certify`` refuses;
        never any other exception.
    """
    if noise is not None and not getattr(noise, 'is_zero', False):
        raise CertificateError('a write window with per-step sensor noise in the device\'s '
                               'loop is not proved in this version (the device file '
                               'describes a loop with exact measurements inside); refused')
    if delay and (uncertainty is not None or not isinstance(envelope, _envelope.GridEnvelope)
                  or envelope.is_box):
        # certify's reason (a probe certificate: only where it refuses; otherwise the
        # certificate below says what certify says)
        raise CertificateError(model_refusal(params, gain, ts=ts, uncertainty=uncertainty,
                                             delay=delay, envelope=envelope)
                               or 'a write window under this delay model is not proved; '
                               'refused')
    box = window_box(params, x, reference, gain, ts=ts, steps=steps, quantisation=quantisation,
                     uncertainty=uncertainty, delay=delay, command=command, envelope=envelope)
    env = window_envelope(envelope, box.steps, delay)
    kw = {'delay': 1} if delay else {}
    cert = certify(params, x_ref, box.center, gain, ts=ts, mode=mode, envelope=env,
                   x0_box=box.half_widths, margin=margin, uncertainty=uncertainty, **kw)
    words = (f' (write window: a switch at any of the {box.steps + 1} control periods after '
             f'the measured state [{box.x[0]:g}, {box.x[1]:g}] under the reference '
             f'[{box.reference[0]:g}, {box.reference[1]:g}] in force, measured within '
             f'+-({box.quantisation[0]:g} W, {box.quantisation[1]:g} var)')
    if box.command is not None:
        words += (f'; one period of delay: {box.command.describe()}, the box holding the '
                  f'states and the states the command in force holds')
    return replace(cert, window=box.record(), reason=cert.reason + words + ')')
