"""Predicted worst-case U of a trajectory, step by step (ROS-free).

A trajectory is a schedule of references: segments ``(start_step, x_ref)`` in force for
the commands of steps ``[start_j, start_{j+1})`` (one segment: an admitted setpoint; several:
a plan). Under a fixed reference v the sampled loop's error ``e = x - v`` obeys
``e_{k+1} = M e_k`` with ``M = phi - gamma B K``, and the command's offset is
``w_k = w_inf(v) - K (x_k - v)``; at a switch x is continuous and only v jumps. At every
step the extremes of U over every V_G in bounds are the closed form of
:func:`inv_certificate.worst_case_voltage` (the one definition).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ['Envelope', 'predicted_envelope', 'envelope_from_certificate']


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


def _segments(segments):
    out = []
    for s in segments:
        try:
            start, ref = s
            ref = np.asarray(ref, dtype=float)
            start = int(start)
        except (TypeError, ValueError):
            raise ValueError(f'a segment is (start_step, [P_ref, Q_ref]), got {s!r}') from None
        if ref.shape != (2,) or not np.all(np.isfinite(ref)) or start < 0:
            raise ValueError(f'a segment needs start_step >= 0 and a finite [P, Q], got {s!r}')
        out.append((start, ref))
    if not out or out[0][0] != 0:
        raise ValueError('the first segment must start at step 0')
    if any(b[0] <= a[0] for a, b in zip(out, out[1:])):
        raise ValueError('segment start steps must increase')
    return out


def predicted_envelope(params, x0, segments, gain, ts: float, *, steps: int | None = None,
                       settle_v: float = 1e-4, max_steps: int = 20000) -> Envelope:
    """Worst-case U at every command step of the trajectory from ``x0``.

    Parameters
    ----------
    params : inv_core.PlantParams
    x0 : array_like, shape (2,)
        State at the first command [P, Q], W, var.
    segments : sequence of (int, array_like)
        ``(start_step, [P_ref, Q_ref])``, the first at step 0, increasing.
    gain : array_like, shape (2, 2) or 4 numbers
        K, V^2/W.
    ts : float
        Control period, s.
    steps : int, optional
        Steps to compute. Default: past the last switch until the per-step extremes are
        within ``settle_v`` (V) of the steady state (at most ``max_steps``).

    Raises
    ------
    ValueError
        Bad segments, a non-finite x0, or a gain that does not stabilise the loop.
    """
    from inv_certificate import worst_case_voltage
    from inv_core import as_gain, check_gain, closed_loop_matrix, feedforward_offset
    segs = _segments(segments)
    x = np.asarray(x0, dtype=float)
    if x.shape != (2,) or not np.all(np.isfinite(x)):
        raise ValueError(f'x0 must be a finite [P, Q], got {x0!r}')
    k = as_gain(gain)
    why = check_gain(params, k, ts)
    if why:
        raise ValueError(why)
    m = closed_loop_matrix(params, k, ts)
    last = segs[-1][1]
    s_lo, _, s_hi, _ = worst_case_voltage(params, feedforward_offset(params, last))
    s_lo, s_hi = float(s_lo), float(s_hi)
    fixed = steps is not None
    n_cap = int(steps) if fixed else int(max_steps)
    lo, hi = [], []
    j = 0
    for step in range(n_cap):
        while j + 1 < len(segs) and segs[j + 1][0] <= step:
            j += 1
        v = segs[j][1]
        e = x - v
        w = feedforward_offset(params, v) - k @ e
        a, _, b, _ = worst_case_voltage(params, w)
        lo.append(float(a))
        hi.append(float(b))
        x = v + m @ e
        if (not fixed and j == len(segs) - 1 and step >= 1
                and abs(lo[-1] - s_lo) < settle_v and abs(hi[-1] - s_hi) < settle_v):
            break
    return Envelope(t=np.arange(len(lo)) * float(ts), u_lo=np.array(lo), u_hi=np.array(hi),
                    steady_lo=s_lo, steady_hi=s_hi, u_min=params.u_min, u_max=params.u_max)


def envelope_from_certificate(cert, *, steps: int | None = None) -> Envelope:
    """The envelope of the trajectory a certificate admits (one segment from its x0).

    ``cert`` is an ``inv_certificate.Certificate`` (attributes ``params``, ``x0``,
    ``x_ref``, ``gain``, ``ts``).
    """
    return predicted_envelope(cert.params, cert.x0, [(0, cert.x_ref)], cert.gain, cert.ts,
                              steps=steps)
