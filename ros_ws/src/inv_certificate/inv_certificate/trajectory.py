"""Predicted worst-case U along a trajectory, step by step (for figures and operators).

A trajectory is a schedule of references: segments ``(start_step, (P_ref, Q_ref))`` in force
for the commands of steps ``[start_j, start_{j+1})`` (one segment: an admitted setpoint;
several: a plan), the same schedule semantics as :func:`inv_certificate.plan.plan_certificate`.
The states come from :func:`inv_certificate.plan.predict_states` (``x+ = v + M (x - v)``), the
offset of step k is ``w_k = w_inf(v_k) - K (x_k - v_k)`` and its extremes over every V_G in
``[vg_min, vg_max]`` are the one closed form (:func:`inv_certificate._voltage.extremes`).

This is a *display* of the trajectory a certificate speaks about, not a decision: the
decision (and its tail bound beyond the steps shown) is the certificate's walk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inv_certificate import _voltage
from inv_certificate.certificate import steady_state_voltage
from inv_certificate.errors import CertificateError
from inv_certificate.inputs import _gain
from inv_certificate.plan_proof import _split, _step_refs, predict_states
from inv_core import feedforward_offset

__all__ = ['Envelope', 'voltage_envelope']


@dataclass(frozen=True)
class Envelope:
    """Per-step worst case of U (V) over every V_G in ``[vg_min, vg_max]``.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Time of each command from the first one, s.
    u_lo, u_hi : ndarray, shape (n,)
        Smallest and largest U at each step, V.
    steady_lo, steady_hi : float
        Steady-state extremes under the last reference, V.
    u_min, u_max : float
        The limits, V.
    """

    t: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    steady_lo: float
    steady_hi: float
    u_min: float
    u_max: float

    @property
    def margin(self) -> float:
        """Smallest distance to a limit over the steps and the steady state, V (< 0: crossed)."""
        lo = min(float(np.min(self.u_lo)), self.steady_lo)
        hi = max(float(np.max(self.u_hi)), self.steady_hi)
        return min(lo - self.u_min, self.u_max - hi)


def _per_step(params, k, starts, refs, xs):
    n = len(xs)
    v = _step_refs(starts, refs, n)
    w = feedforward_offset(params, v) - (xs - v) @ k.T
    hi, _, lo, _ = _voltage.extremes(w[:, 0], w[:, 1], params.d_min, params.d_max)
    return lo, hi


def voltage_envelope(params, segments, x0, gain, *, ts: float = 1e-3, steps: int | None = None,
                     settle_v: float = 1e-4, max_steps: int = 20000) -> Envelope:
    """Worst-case U at every command step of the trajectory from ``x0``.

    Parameters
    ----------
    params : inv_core.PlantParams
    segments : sequence of (int, (float, float))
        ``(start_step, (P_ref, Q_ref))``, the first at step 0, increasing (W, var).
    x0 : array_like, shape (2,)
        State at the first command [P, Q], W, var.
    gain : array_like, shape (2, 2) or 4 numbers
        K, V^2/W.
    ts : float
        Control period, s.
    steps : int, optional
        Steps to compute. Default: past the last switch until the per-step extremes are
        within ``settle_v`` (V) of the steady state (at most ``max_steps``).

    Raises
    ------
    CertificateError
        Bad segments, x0, ts or a gain that does not stabilise the loop.
    """
    starts, refs = _split(segments)
    k, _ = _gain(gain)
    s_lo, s_hi = (float(a) for a in steady_state_voltage(params, refs[-1]))
    if steps is not None:
        n = int(steps)
        if n < 1:
            raise CertificateError(f'steps must be >= 1, got {steps!r}')
    else:
        n = max(int(starts[-1]) + 64, 64)
    while True:
        n = min(n, int(max_steps))
        xs = predict_states(params, segments, x0, gain, ts=ts, steps=n)[:-1]
        lo, hi = _per_step(params, k, starts, refs, xs)
        if steps is not None or n >= max_steps:
            break
        tail = slice(int(starts[-1]) + 1, None)
        close = (np.abs(lo[tail] - s_lo) < settle_v) & (np.abs(hi[tail] - s_hi) < settle_v)
        if close.size and close.any():
            # first step after the last switch from which it stays settled
            bad = np.flatnonzero(~close)
            first = int(starts[-1]) + 1 + (int(bad[-1]) + 1 if bad.size else 0)
            if first < n:
                n_keep = first + 1
                lo, hi = lo[:n_keep], hi[:n_keep]
                break
        n *= 2
    return Envelope(t=np.arange(len(lo)) * float(ts), u_lo=np.asarray(lo), u_hi=np.asarray(hi),
                    steady_lo=s_lo, steady_hi=s_hi, u_min=params.u_min, u_max=params.u_max)
