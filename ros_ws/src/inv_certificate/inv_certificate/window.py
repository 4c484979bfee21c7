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
* no computation delay: under a delay the state at the switch does not determine the loop
  (the command in flight matters, and SunSpec does not expose it): refused, with
  ``certify``'s reason when it refuses a delay with a box around x0, else this module's;
* the nominal plant, or a plant box (``uncertainty=``): then the box holds the states of
  every plant of it, the union over the robust walk's cells of their switch sets
  (:func:`inv_certificate.robust_plan.switch_sets`, each a disc holding that cell's states
  from a disc around ``x``) at every step of the window, and the certificate is the robust
  one from that box (``certify(..., uncertainty=, x0_box=)``);
* a grid envelope (finite rate) is widened by the window: its band is taken ``W`` steps
  later than measured (:func:`inv_certificate.envelope.shifted`), which holds for every
  switch in the window.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from inv_core import PlantParams, checks

from inv_certificate import envelope as _envelope
from inv_certificate import robust_plan, robust_walk
from inv_certificate.certificate import certify
from inv_certificate.errors import CertificateError
from inv_certificate.inputs import X_MAX, _check_params, _check_ts, _guarded, _vector
from inv_certificate.plan_proof import predict_states
from inv_certificate.records import Certificate
from inv_certificate.uncertainty import PlantUncertainty

__all__ = ['WindowBox', 'window_box', 'certify_window', 'model_refusal', 'MAX_WINDOW',
           'BOX_SLACK']

#: Longest window (control periods) a certificate is grown over.
MAX_WINDOW = 100_000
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
        The box's corners (W, var): every state ``x_j`` of the window lies in it.
    """

    steps: int
    x: tuple
    reference: tuple
    quantisation: tuple
    lo: tuple
    hi: tuple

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


def _pair(name, v, *, lo=-X_MAX):
    a = _vector(name, v)
    if np.any(a < lo):
        raise CertificateError(f'{name} must be >= {lo:g}, got {a.tolist()}')
    return (float(a[0]), float(a[1]))


@_guarded
def window_box(params: PlantParams, x, reference, gain, *, ts: float = 1e-3, steps: int,
               quantisation=(0.0, 0.0), uncertainty=None) -> WindowBox:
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

    Raises
    ------
    CertificateError
        Any bad input (as :func:`~inv_certificate.plan_proof.predict_states`), never any
        other exception.
    """
    _check_params(params)
    ts = _check_ts(ts)
    w = checks.integer('steps (the write window, periods)', steps, error=CertificateError,
                       lo=0, hi=MAX_WINDOW)
    xm = _pair('x', x)
    ref = _pair('reference', reference)
    qz = _pair('quantisation', quantisation, lo=0.0)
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


def model_refusal(params: PlantParams, gain, *, ts: float = 1e-3, uncertainty=None,
                  delay: int = 0, envelope=None) -> str | None:
    """None if a write window can be certified for this plant model, else why not: under a
    computation delay or a plant box, ``certify``'s own reason when it refuses them with a
    box around x0, else this module's (its box is the nominal, undelayed loop's states).
    Never raises."""
    if not delay:
        return None          # the nominal plant, or a plant box (the box's switch sets)
    try:
        certify(params, (0.0, 0.0), (0.0, 0.0), gain, ts=ts, envelope=envelope,
                uncertainty=uncertainty, delay=delay, x0_box=(1.0, 1.0))
    except CertificateError as exc:
        return f'a write window needs a box of states around x0: {exc}'
    except Exception as exc:  # noqa: BLE001 - documented: never raises
        return f'a write window cannot be certified for this model ({exc})'
    what = ('a computation delay' if uncertainty is None
            else 'a computation delay and a plant box')
    return (f'a write window under {what} is not proved: the window box holds the undelayed '
            'loop\'s states (under a delay the command in flight, which SunSpec does not '
            'expose, matters too); refused')


@_guarded
def certify_window(params: PlantParams, x_ref, x, reference, gain, *, ts: float = 1e-3,
                   steps: int, quantisation=(0.0, 0.0), mode: str = 'sampled', envelope=None,
                   noise=None, margin=None, uncertainty=None, delay: int = 0) -> Certificate:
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
        the robust walk's switch sets, the certificate the robust one); a delay is refused
        (module docstring).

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
    why = model_refusal(params, gain, ts=ts, uncertainty=uncertainty, delay=delay,
                        envelope=envelope)
    if why:
        raise CertificateError(why)
    box = window_box(params, x, reference, gain, ts=ts, steps=steps, quantisation=quantisation,
                     uncertainty=uncertainty)
    env = _envelope.shifted(envelope, box.steps) if envelope is not None else None
    cert = certify(params, x_ref, box.center, gain, ts=ts, mode=mode, envelope=env,
                   x0_box=box.half_widths, margin=margin, uncertainty=uncertainty)
    words = (f' (write window: a switch at any of the {box.steps + 1} control periods after '
             f'the measured state [{box.x[0]:g}, {box.x[1]:g}] under the reference '
             f'[{box.reference[0]:g}, {box.reference[1]:g}] in force, measured within '
             f'+-({box.quantisation[0]:g} W, {box.quantisation[1]:g} var))')
    return replace(cert, window=box.record(), reason=cert.reason + words)
