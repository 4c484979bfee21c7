"""Scalar fast paths of the law and the plant for the nodes' per-step work.

At 10-20 kHz lockstep a numpy call on a 2-vector costs more than the
arithmetic. These classes precompute the same matrices as
:func:`inv_core.control_input` and :func:`inv_core.plant_step` (they are built
from them, and the tests check they agree to rounding) and evaluate with plain
floats.

Exceptions: the constructors raise ``ValueError`` (a gain or period that is not finite
real numbers, :mod:`inv_core.checks`) or ``TypeError`` (``params`` of another type). The
per-step calls (``ControlLaw.__call__``, ``SampledPlant.step``) are unchecked float
arithmetic, the hot path: the nodes validate a measurement before the law sees it. They
raise ``TypeError`` for a non-number and ``OverflowError`` for an integer beyond the
float range; NaN and inf propagate.
"""

from __future__ import annotations

import math

import numpy as np

from inv_core.control import as_gain, feedforward_offset
from inv_core.model import discretise
from inv_core.params import PlantParams

__all__ = ['ControlLaw', 'SampledPlant']


class ControlLaw:
    """``u = -K (x - x_ref) - B^-1 A x_ref + [d, 0]`` for one (params, gain).

    Parameters
    ----------
    params : PlantParams
    gain : array_like, shape (2, 2)
    """

    __slots__ = ('params', 'gain', '_k', '_ff')

    def __init__(self, params: PlantParams, gain) -> None:
        self.params = params
        self.gain = as_gain(gain)
        self._k = tuple(float(v) for v in self.gain.ravel())
        # feedforward_offset is linear: its matrix is its image of the unit vectors.
        f = feedforward_offset(params, np.eye(2))          # rows: images of e_P, e_Q
        self._ff = (float(f[0, 0]), float(f[1, 0]), float(f[0, 1]), float(f[1, 1]))

    def offset(self, p_ref: float, q_ref: float) -> tuple[float, float]:
        """Steady-state offset ``w_inf = -B^-1 A x_ref`` (V^2)."""
        f = self._ff
        return f[0] * p_ref + f[1] * q_ref, f[2] * p_ref + f[3] * q_ref

    def __call__(self, p: float, q: float, p_ref: float, q_ref: float,
                 d: float) -> tuple[float, float]:
        """Return ``(u_P, u_Q)`` (V^2) for state (p, q), setpoint, d = V_G^2."""
        k = self._k
        f = self._ff
        ep = p - p_ref
        eq = q - q_ref
        u_p = f[0] * p_ref + f[1] * q_ref - (k[0] * ep + k[1] * eq) + d
        u_q = f[2] * p_ref + f[3] * q_ref - (k[2] * ep + k[3] * eq)
        return u_p, u_q

    @staticmethod
    def physical(u_p: float, u_q: float, v_alpha: float, v_beta: float) -> tuple[float, float]:
        """Inverter voltage ``(u_alpha, u_beta)`` (V) realising u, as :func:`physical_voltage`."""
        vg2 = v_alpha * v_alpha + v_beta * v_beta
        return ((v_alpha * u_p + v_beta * u_q) / vg2, (v_beta * u_p - v_alpha * u_q) / vg2)


class SampledPlant:
    """Exact ZOH plant ``x+ = phi x + gamma_b u + gamma_e d`` with floats.

    Parameters
    ----------
    params : PlantParams
    ts : float
        Sample period, s.
    """

    __slots__ = ('params', 'ts', 'disc', '_phi', '_gb', '_ge')

    def __init__(self, params: PlantParams, ts: float) -> None:
        self.params = params
        self.disc = discretise(params, ts)
        self.ts = self.disc.ts
        self._phi = tuple(float(v) for v in self.disc.phi.ravel())
        self._gb = tuple(float(v) for v in self.disc.gamma_b.ravel())
        self._ge = tuple(float(v) for v in self.disc.gamma_e)

    def step(self, p: float, q: float, u_p: float, u_q: float,
             d: float) -> tuple[float, float]:
        """State after one period with u and d = V_G^2 held."""
        a, b, c = self._phi, self._gb, self._ge
        return (a[0] * p + a[1] * q + b[0] * u_p + b[1] * u_q + c[0] * d,
                a[2] * p + a[3] * q + b[2] * u_p + b[3] * u_q + c[1] * d)

    @staticmethod
    def voltage(u_p: float, u_q: float, vg: float) -> float:
        """``U = |u| / V_G`` (V)."""
        return math.hypot(u_p, u_q) / vg
