"""An uncertain plant: the box of (R, L) (and optionally omega) a true inverter lies in.

The controller computes its law with the nominal :class:`inv_core.PlantParams`; the true
plant is any constant ``(R, L, omega)`` of a :class:`PlantUncertainty` box. This module
holds the mathematics every robust certificate needs about that box: its corners, its
split into cells, a rigorous enclosure of the discretised matrices over a cell, and the
matrices of the loop with one period of computation delay.

Closed forms (rotation-scaling matrices)
----------------------------------------
With ``A = -a I + omega J`` (``a = R/L``, ``J = [[0, -1], [1, 0]]``) and ``B = (1.5/L) I``,
``A`` acts on ``z = P + jQ`` as multiplication by ``lambda = -a + j omega``, so

    Phi(R, L)     = e^{lambda ts}                                     (complex scalar)
    Gamma B(R, L) = (1.5/L) h,   h = int_0^ts e^{lambda s} ds = (1 - e^{lambda ts}) / (a - j omega)

and a complex scalar ``c`` is the real matrix ``[[Re c, -Im c], [Im c, Re c]]``, whose
spectral norm is ``|c|`` (:func:`rotation_scaling`). ``1 - e^{lambda ts}`` is evaluated as
``-expm1(-a ts) cos(omega ts) + 2 sin^2(omega ts / 2) - j e^{-a ts} sin(omega ts)`` (no
cancellation). Because ``B^-1 E = [-1, 0]`` for every L, the measured V_G feedforward cancels
``E d`` on every plant of the box: without delay ``x_{k+1} = Phi x_k + Gamma B w_k`` with the
offset ``w_k = u_k - [d_k, 0]``.

Enclosure over a cell (:func:`cell_enclosure`, proved)
------------------------------------------------------
A cell ``[R_lo, R_hi] x [L_lo, L_hi] x [omega_lo, omega_hi]`` lies in the parameter box
``a in [R_lo/L_hi, R_hi/L_lo]``, ``m = 1/L in [1/L_hi, 1/L_lo]``, ``omega`` in its band (end
points rounded outward by one ulp, which covers the correctly rounded division). The centre
``(a_c, m_c, omega_c)`` is a float point of it, ``Da, Dm, Domega`` (rounded up) the largest
distances from it to the box. Then for every plant of the cell:

* ``|Phi - Phi_c| <= ts e^{-a_lo ts} (Da + Domega)``: ``dPhi/da = -ts Phi`` and
  ``dPhi/domega = j ts Phi``, ``|Phi| = e^{-a ts} <= e^{-a_lo ts}``; mean-value bound along the
  segment from the centre (the box is convex).
* ``|h - h_c| <= (ts^2 / 2) (Da + Domega)``: ``dh/da = -int_0^ts s e^{lambda s} ds`` and
  ``dh/domega = j int_0^ts s e^{lambda s} ds``, both of modulus ``<= int_0^ts s ds = ts^2 / 2``
  (``a >= 0``); also ``|h| <= ts``.
* ``Gamma B - (Gamma B)_c = 1.5 [(m - m_c) h + m_c (h - h_c)]``, so
  ``|Gamma B - (Gamma B)_c| <= 1.5 (Dm ts + m_c (ts^2 / 2) (Da + Domega))``.

The float centres ``Phi_c``, ``(Gamma B)_c`` returned are not the exact values at the centre:
their rounding is added to the radii (``16 u`` on ``Phi``, which has modulus <= 1;
``64 u ts (2 + omega ts)`` on ``h``, every term of the numerator over ``|a - j omega|`` being at
most ``ts (2 + omega ts)``; ``8 u`` relative on the product), with ``u = 2^-53`` and the
assumption that numpy's ``exp``, ``expm1``, ``sin``, ``cos`` are accurate to a few ulp (IEEE
libm is to <= 1 ulp). The radii are then multiplied by ``1 + 1e-12``. So ``Phi`` and ``Gamma B``
of every plant of the cell lie in the discs (complex plane) ``|Phi - Phi_c| <= rho_phi`` and
``|Gamma B - (Gamma B)_c| <= rho_gb``: as real matrices, within spectral distance ``rho``.

Delay (:func:`delayed_matrices`)
--------------------------------
With one period of computation delay the command ``u_k`` computed from the measurement of
step ``k`` (``u_k = -K (x_k - x_ref) + w0(x_ref) + [d_k, 0]``) acts over period ``k + 1``; over
period 0 the command in force before (``u_{-1}``) acts. With the augmented state
``xi_k = [x_k, u_{k-1}]`` (W, var, V^2, V^2):

    xi_{k+1} = F xi_k + H (w0 + K x_ref) + D d_k
    F = [[Phi, Gamma B], [-K, 0]],  H = [[0], [I]],  D = [-(Gamma B) e1, e1]

(``Gamma E d = -(Gamma B) e1 d``), and the inverter voltage over period k is
``U_k = ||u_{k-1}|| / V_G,k``. The state depends on V_G: through ``D d_k``.

Errors: the constructors raise ``ValueError`` with the field named (the public entry points
turn it into a :class:`~inv_certificate.errors.CertificateError`, a ValueError too).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from inv_core import PlantParams, as_gain

__all__ = ['PlantUncertainty', 'CellEnclosure', 'CellLinearisation', 'rotation_scaling',
           'discrete_closed_form', 'cell_enclosure', 'cell_linearisation', 'delayed_matrices',
           'U_ROUND', 'RADIUS_SLACK']

#: Unit roundoff of IEEE double.
U_ROUND = 2.0 ** -53
#: Relative slack multiplying every enclosure radius.
RADIUS_SLACK = 1e-12


def _interval(name, value, unit):
    if (isinstance(value, (str, bytes)) or not hasattr(value, '__len__') or len(value) != 2):
        raise ValueError(f'PlantUncertainty.{name} must be a pair ({name}_lo, {name}_hi) in '
                         f'{unit}, got {value!r:.80}')
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
            raise ValueError(f'PlantUncertainty.{name} must hold numbers ({unit}), got {v!r:.80}')
        try:
            v = float(v)
        except OverflowError:
            raise ValueError(f'PlantUncertainty.{name} must hold finite numbers ({unit}), got '
                             f'an integer beyond the float range') from None
        if not math.isfinite(v) or v <= 0.0:
            raise ValueError(f'PlantUncertainty.{name} must be finite and positive ({unit}), '
                             f'got {v!r}')
        out.append(v)
    if not out[0] <= out[1]:
        raise ValueError(f'PlantUncertainty.{name}: {name}_lo = {out[0]!r} {unit} must not '
                         f'exceed {name}_hi = {out[1]!r} {unit}')
    return tuple(out)


@dataclass(frozen=True)
class PlantUncertainty:
    """The box the true plant's constant parameters lie in.

    Parameters
    ----------
    r : (float, float)
        ``(r_lo, r_hi)``, filter resistance R (ohm), ``0 < r_lo <= r_hi``.
    l : (float, float)
        ``(l_lo, l_hi)``, filter inductance L (H), ``0 < l_lo <= l_hi``.
    omega : (float, float), optional
        Grid angular frequency band (rad/s); None: the nominal ``PlantParams.omega``.

    Raises
    ------
    ValueError
        If a bound is not a finite positive number or a pair is not ordered.
    """

    r: tuple
    l: tuple
    omega: tuple | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, 'r', _interval('r', self.r, 'ohm'))
        object.__setattr__(self, 'l', _interval('l', self.l, 'H'))
        if self.omega is not None:
            object.__setattr__(self, 'omega', _interval('omega', self.omega, 'rad/s'))

    @classmethod
    def relative(cls, params: PlantParams, *, r: float = 0.0, l: float = 0.0,
                 omega: float | None = None) -> 'PlantUncertainty':
        """The box ``R (1 +- r)``, ``L (1 +- l)`` (and ``omega (1 +- omega)``) around ``params``."""
        for name, v in (('r', r), ('l', l), ('omega', 0.0 if omega is None else omega)):
            if not (isinstance(v, (int, float)) and 0.0 <= v < 1.0):
                raise ValueError(f'PlantUncertainty.relative: {name} must be a fraction in '
                                 f'[0, 1), got {v!r:.80}')
        om = None if omega is None else (params.omega * (1 - omega), params.omega * (1 + omega))
        return cls(r=(params.r * (1 - r), params.r * (1 + r)),
                   l=(params.l * (1 - l), params.l * (1 + l)), omega=om)

    def as_tuple(self) -> tuple:
        """``((r_lo, r_hi), (l_lo, l_hi), (omega_lo, omega_hi) or None)``: the certificate's record."""
        return (self.r, self.l, self.omega)

    def describe(self, params: PlantParams | None = None) -> str:
        """The box in words: ``R in [.., ..] ohm, L in [.., ..] mH`` (and the omega band)."""
        out = (f'R in [{self.r[0]:.4g}, {self.r[1]:.4g}] ohm, L in [{self.l[0] * 1e3:.4g}, '
               f'{self.l[1] * 1e3:.4g}] mH')
        if self.omega is not None:
            out += f', omega in [{self.omega[0]:.6g}, {self.omega[1]:.6g}] rad/s'
        return out

    def omega_band(self, params: PlantParams) -> tuple:
        """``(omega_lo, omega_hi)`` (rad/s): the band, or the nominal omega twice."""
        return self.omega if self.omega is not None else (params.omega, params.omega)

    def is_degenerate(self, params: PlantParams) -> bool:
        """True when the box is the single plant ``params`` (R, L and omega)."""
        w = self.omega_band(params)
        return (self.r == (params.r, params.r) and self.l == (params.l, params.l)
                and w == (params.omega, params.omega))

    def corners(self, params: PlantParams) -> np.ndarray:
        """The box's corners as rows ``[R, L, omega]`` (ohm, H, rad/s), duplicates removed."""
        w = self.omega_band(params)
        c = np.array([[r, l, o] for r in self.r for l in self.l for o in w])
        return np.unique(c, axis=0)

    def cells(self, params: PlantParams, n_r: int, n_l: int, n_omega: int = 1) -> np.ndarray:
        """Split into ``n_r x n_l x n_omega`` equal cells (fewer along a degenerate side).

        Returns
        -------
        ndarray, shape (C, 3, 2)
            ``cells[c, i] = (lo, hi)`` of R (ohm), L (H), omega (rad/s); adjacent cells
            share their faces exactly (the same float), so they cover the box.
        """
        for name, n in (('n_r', n_r), ('n_l', n_l), ('n_omega', n_omega)):
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise ValueError(f'PlantUncertainty.cells: {name} must be a positive integer, '
                                 f'got {n!r:.80}')
        sides = []
        for (lo, hi), n in ((self.r, n_r), (self.l, n_l), (self.omega_band(params), n_omega)):
            if lo == hi:
                n = 1
            e = np.linspace(lo, hi, n + 1)
            e[0], e[-1] = lo, hi
            sides.append(np.column_stack([e[:-1], e[1:]]))
        out = np.array([[sr, sl, so] for sr in sides[0] for sl in sides[1] for so in sides[2]])
        return out.reshape(-1, 3, 2)

    def contains(self, r: float, l: float, omega: float, params: PlantParams) -> bool:
        """True if the plant ``(r, l, omega)`` lies in the box."""
        w = self.omega_band(params)
        return (self.r[0] <= r <= self.r[1] and self.l[0] <= l <= self.l[1]
                and w[0] <= omega <= w[1])


def rotation_scaling(c) -> np.ndarray:
    """The real matrices ``[[Re c, -Im c], [Im c, Re c]]`` of complex scalars, shape (..., 2, 2)."""
    c = np.asarray(c, dtype=complex)
    re, im = c.real, c.imag
    return np.stack([np.stack([re, -im], axis=-1), np.stack([im, re], axis=-1)], axis=-2)


def _phi_h(a, omega, ts):
    """Closed forms ``(e^{lambda ts}, h)``, ``lambda = -a + j omega``, vectorised (complex)."""
    a = np.asarray(a, dtype=float)
    omega = np.asarray(omega, dtype=float)
    ea = np.exp(-a * ts)
    c, s = np.cos(omega * ts), np.sin(omega * ts)
    phi = ea * c + 1j * (ea * s)
    sh = np.sin(0.5 * omega * ts)
    num = (-np.expm1(-a * ts) * c + 2.0 * sh * sh) - 1j * (ea * s)
    h = num * (a + 1j * omega) / (a * a + omega * omega)
    return phi, h


def discrete_closed_form(r, l, ts: float, omega):
    """``Phi`` and ``Gamma B`` of the plant ``(R, L, omega)`` in closed form, as complex scalars.

    Parameters
    ----------
    r, l, omega : array_like (broadcastable)
        R (ohm), L (H), omega (rad/s).
    ts : float
        Sample period (s).

    Returns
    -------
    phi, gamma_b : ndarray of complex
        ``e^{A ts}`` and ``(int_0^ts e^{A s} ds) B`` (W/(V^2)) as complex scalars; their
        matrices are :func:`rotation_scaling` of them.
    """
    r = np.asarray(r, dtype=float)
    l = np.asarray(l, dtype=float)
    phi, h = _phi_h(r / l, omega, ts)
    return phi, (1.5 / l) * h


@dataclass(frozen=True)
class CellEnclosure:
    """Discs containing ``Phi`` and ``Gamma B`` of every plant of each cell (arrays (C,)).

    ``phi``, ``gamma_b`` complex float centres; ``rho_phi``, ``rho_gb`` radii (moduli, which
    are spectral norms of the matrix differences); ``a``, ``m``, ``omega`` the centre
    ``(R/L, 1/L, omega)`` (1/s, 1/H, rad/s) the centres were computed at;
    ``a_lo`` the least R/L of the cell.
    """

    phi: np.ndarray
    gamma_b: np.ndarray
    rho_phi: np.ndarray
    rho_gb: np.ndarray
    a: np.ndarray
    m: np.ndarray
    omega: np.ndarray
    a_lo: np.ndarray


def _down(x):
    return np.nextafter(x, -np.inf)


def _up(x):
    return np.nextafter(x, np.inf)


def cell_enclosure(cells, ts: float) -> CellEnclosure:
    """Rigorous enclosure of ``Phi`` and ``Gamma B`` over each cell (module docstring).

    Parameters
    ----------
    cells : ndarray, shape (C, 3, 2)
        From :meth:`PlantUncertainty.cells` (R, L, omega intervals).
    ts : float
        Sample period (s).
    """
    cells = np.asarray(cells, dtype=float)
    r_lo, r_hi = cells[:, 0, 0], cells[:, 0, 1]
    l_lo, l_hi = cells[:, 1, 0], cells[:, 1, 1]
    w_lo, w_hi = cells[:, 2, 0], cells[:, 2, 1]
    a_lo, a_hi = _down(r_lo / l_hi), _up(r_hi / l_lo)
    m_lo, m_hi = _down(1.0 / l_hi), _up(1.0 / l_lo)
    degenerate_a = (r_lo == r_hi) & (l_lo == l_hi)
    degenerate_m = l_lo == l_hi
    # the centre: the plant itself when the cell is one plant (its a and m as floats)
    a_c = np.where(degenerate_a, r_lo / l_lo, 0.5 * (a_lo + a_hi))
    m_c = np.where(degenerate_m, 1.0 / l_lo, 0.5 * (m_lo + m_hi))
    w_c = 0.5 * (w_lo + w_hi)
    da = _up(np.maximum(a_hi - a_c, a_c - a_lo))
    da = np.where(degenerate_a, _up(np.abs(a_c) * (2 * U_ROUND)), da)     # fl(R/L) vs R/L
    dm = _up(np.maximum(m_hi - m_c, m_c - m_lo))
    dm = np.where(degenerate_m, _up(np.abs(m_c) * (2 * U_ROUND)), dm)
    dw = _up(np.maximum(w_hi - w_c, w_c - w_lo))
    a_min = np.maximum(a_c - da, 0.0)
    phi_c, h_c = _phi_h(a_c, w_c, ts)
    gb_c = (1.5 * m_c) * h_c
    rho_phi = ts * np.exp(-a_min * ts) * (da + dw) + 16 * U_ROUND
    rho_h_fl = 64 * U_ROUND * ts * (2.0 + np.abs(w_c) * ts)
    rho_gb = (1.5 * (dm * ts + m_c * (0.5 * ts * ts) * (da + dw) + m_c * rho_h_fl)
              + 8 * U_ROUND * np.abs(gb_c))
    slack = 1.0 + RADIUS_SLACK
    return CellEnclosure(phi=phi_c, gamma_b=gb_c, rho_phi=rho_phi * slack,
                         rho_gb=rho_gb * slack, a=a_c, m=m_c, omega=w_c, a_lo=a_min)


def delayed_matrices(r: float, l: float, gain, ts: float, omega: float):
    """The loop with one period of computation delay, for the plant ``(R, L, omega)``.

    State ``xi_k = [x_k, u_{k-1}]``; ``xi_{k+1} = F xi_k + H c + D d_k`` with
    ``c = w0(x_ref) + K x_ref`` (V^2, the law's constant part with the nominal w0) and
    ``d_k = V_G,k^2`` (module docstring).

    Returns
    -------
    F : ndarray, shape (4, 4)
    H : ndarray, shape (4, 2)
    D : ndarray, shape (4,)
    """
    k = as_gain(gain)
    phi, gb = discrete_closed_form(r, l, ts, omega)
    phi_m, gb_m = rotation_scaling(phi), rotation_scaling(gb)
    f = np.zeros((4, 4))
    f[:2, :2] = phi_m
    f[:2, 2:] = gb_m
    f[2:, :2] = -k
    h = np.zeros((4, 2))
    h[2:, :] = np.eye(2)
    d = np.zeros(4)
    d[:2] = -gb_m[:, 0]
    d[2] = 1.0
    return f, h, d


@dataclass(frozen=True)
class CellLinearisation:
    """First-order expansion of ``Phi`` and ``Gamma B`` over each cell, with a proved remainder.

    Parameters ``theta = (a, m, omega)`` (``a = R/L`` 1/s, ``m = 1/L`` 1/H, rad/s): for every
    plant of cell c with ``theta = theta_c + dtheta``, ``|dtheta_i| <= rho[c, i]``,

        |Phi - phi[c] - sum_i dtheta_i dphi[c, i]| <= nu_phi[c]
        |Gamma B - gamma_b[c] - sum_i dtheta_i dgb[c, i]| <= nu_gb[c]

    (complex moduli). ``enc`` is the zero-order :class:`CellEnclosure` of the same cells (its
    centres are ``phi``, ``gamma_b``).
    """

    enc: CellEnclosure
    rho: np.ndarray
    dphi: np.ndarray
    dgb: np.ndarray
    nu_phi: np.ndarray
    nu_gb: np.ndarray


def cell_linearisation(cells, ts: float) -> CellLinearisation:
    """First-order Taylor expansion of ``Phi``, ``Gamma B`` per cell with a rigorous remainder.

    Derivatives at the centre (``lambda = -a + j omega``, ``h1 = int_0^ts s e^{lambda s} ds
    = (ts Phi - h) / lambda``): ``dPhi/da = -ts Phi``, ``dPhi/domega = j ts Phi``, ``dPhi/dm = 0``;
    ``d(Gamma B)/da = -1.5 m h1``, ``d(Gamma B)/domega = 1.5 j m h1``, ``d(Gamma B)/dm = 1.5 h``.
    Second derivatives, bounded over the cell: those of ``Phi`` in ``(a, omega)`` have modulus
    ``ts^2 |Phi| <= ts^2 e^{-a_lo ts}``; of ``Gamma B``: ``1.5 m int s^2 e^{lambda s}`` (modulus
    ``<= 1.5 m_hi ts^3 / 3``) in ``(a, omega)``, ``1.5 h1`` (``<= 1.5 ts^2 / 2``) mixed with m,
    0 in ``(m, m)``. Taylor's theorem with the integral remainder along the segment from the
    centre gives ``nu = 1/2 sum_ij sup|d_ij f| rho_i rho_j``. The float centres' rounding
    (as in :func:`cell_enclosure`) and each float derivative's rounding times ``rho_i`` are
    added (``Phi`` to ``16 u``, ``h`` as in :func:`cell_enclosure`, ``h1`` from them over
    ``|lambda|``, ``8 u`` relative on each product); the results are multiplied by
    ``1 + 1e-12``.
    """
    cells = np.asarray(cells, dtype=float)
    enc = cell_enclosure(cells, ts)
    a_c, m_c, w_c = enc.a, enc.m, enc.omega
    l_lo, l_hi = cells[:, 1, 0], cells[:, 1, 1]
    m_lo, m_hi = _down(1.0 / l_hi), _up(1.0 / l_lo)
    r_lo, r_hi = cells[:, 0, 0], cells[:, 0, 1]
    a_lo, a_hi = _down(r_lo / l_hi), _up(r_hi / l_lo)
    w_lo, w_hi = cells[:, 2, 0], cells[:, 2, 1]
    degenerate_a = (r_lo == r_hi) & (l_lo == l_hi)
    degenerate_m = l_lo == l_hi
    da = np.where(degenerate_a, _up(np.abs(a_c) * (2 * U_ROUND)),
                  _up(np.maximum(a_hi - a_c, a_c - a_lo)))
    dm = np.where(degenerate_m, _up(np.abs(m_c) * (2 * U_ROUND)),
                  _up(np.maximum(m_hi - m_c, m_c - m_lo)))
    dw = np.where(w_lo == w_hi, 0.0, _up(np.maximum(w_hi - w_c, w_c - w_lo)))
    m_max = m_c + dm
    phi, h = _phi_h(a_c, w_c, ts)
    lam = -a_c + 1j * w_c
    h1 = (ts * phi - h) / lam
    dphi = np.stack([-ts * phi, np.zeros_like(phi), 1j * ts * phi], axis=-1)
    dgb = np.stack([-1.5 * m_c * h1, 1.5 * h, 1.5j * m_c * h1], axis=-1)
    rho = np.stack([da, dm, dw], axis=-1)
    saw = da + dw
    a_min = np.maximum(a_c - da, 0.0)
    # rounding of the float derivatives: Phi to 16 u, h to rho_h_fl (cell_enclosure), so
    # h1 = (ts Phi - h) / lambda to (16 u ts + rho_h_fl) / |lambda| + 8 u |h1|
    rho_h_fl = 64 * U_ROUND * ts * (2.0 + np.abs(w_c) * ts)
    err_h1 = (16 * U_ROUND * ts + rho_h_fl) / np.abs(lam) + 8 * U_ROUND * np.abs(h1)
    err_dphi = 16 * U_ROUND * ts + 4 * U_ROUND * np.abs(dphi[:, 0])
    err_dgb = np.stack([1.5 * m_c * err_h1, 1.5 * rho_h_fl, 1.5 * m_c * err_h1], axis=-1) + (
        4 * U_ROUND * np.abs(dgb))
    nu_phi = (0.5 * ts * ts * np.exp(-a_min * ts) * saw * saw + 16 * U_ROUND
              + err_dphi * (da + dw))
    nu_gb = (0.5 * (1.5 * m_max * ts ** 3 / 3.0 * saw * saw + 2.0 * 1.5 * 0.5 * ts * ts * dm * saw)
             + 1.5 * m_c * rho_h_fl + 8 * U_ROUND * np.abs(enc.gamma_b)
             + np.sum(err_dgb * rho, axis=-1))
    slack = 1.0 + RADIUS_SLACK
    return CellLinearisation(enc=enc, rho=rho, dphi=dphi, dgb=dgb, nu_phi=nu_phi * slack,
                             nu_gb=nu_gb * slack)
