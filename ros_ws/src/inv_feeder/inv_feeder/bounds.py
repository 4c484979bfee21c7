"""Sound bounds on every bus voltage over a box of injections (the fleet's capability boxes
and the load scenarios), and from them each inverter's V_G bounds.

Setting. The power flow of :mod:`inv_feeder.network`, ``V = w + Z conj(s / V)`` on the
non-slack buses, with ``s = s* + sum_t tau_t g_t`` for every ``tau`` in ``[-1, 1]^T``: one
generator ``g_t`` (complex bus vector, pu) per inverter P, per inverter Q (its capability box
times its units) and per load factor (the profile's range). ``V*`` solves the centre ``s*``.

Enclosure (a fixed point with a bounded remainder). With ``e = V - V*`` and
``delta = w + Z conj(s*/V*) - V*`` (the residual of the computed ``V*``)::

    e = l(tau) + r(e),  l(tau) = sum_t tau_t c_t,  c_t = Z conj(g_t / V*)          (linear)
    r(e) = -Z conj(s e / (V* (V* + e))) + delta                                  (remainder)

On the polydisc ``E = {|e_j| <= eps_j}``, ``|s_j| <= smax_j = |s*_j| + sum_t |g_tj|`` and
``|V*_j + e_j| >= |V*_j| - eps_j`` give ``|r_i| <= R_i(eps) = sum_j |Z_ij| smax_j eps_j /
(|V*_j| (|V*_j| - eps_j)) + |delta_i|``. If ``L_i + R_i(eps) <= eps_i`` for every ``i``
(``L_i = sum_t |c_ti|``) the map ``e -> l + r(e)`` sends ``E`` into itself for every
``tau``; if moreover its Lipschitz constant in the norm ``max_i |e_i| / eps_i``,
``q = max_i sum_j |Z_ij| smax_j eps_j / (eps_i (|V*_j| - eps_j)^2)``, is below 1, it is a
contraction: for every injection of the box there is exactly one power-flow solution in
``V* + E``, continuous in ``tau`` (the operating point: the branch through ``V*``). Both
conditions are checked numerically for the ``eps`` found by iterating ``eps <- L + R(eps)``;
a box for which they fail is refused (:class:`BoundError`).

Magnitudes. With ``u = V*_i / |V*_i|``, ``X_i = sum_t |Re(c_ti conj u)|`` (the exact range of
the linear part along ``V*``) and ``Y_i = sum_t |Im(c_ti conj u)|``::

    |V*_i| - X_i - R_i  <=  |V_i|  <=  sqrt((|V*_i| + X_i)^2 + Y_i^2) + R_i

What is assumed: the network model (balanced, positive sequence, pandapower's admittance
matrix), constant-power loads, every inverter's P and Q inside its declared capability box
at every instant (transients included: the box is what the inverter can physically
inject), the load factors inside the profile's range; floating-point arithmetic, whose
error (about 1e-13 pu here) is covered by an added ``1e-9`` pu.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inv_feeder.feeder import FeederError
from inv_feeder.network import FeederNetwork

__all__ = ['BoundError', 'Enclosure', 'enclosure', 'box_generators', 'inverter_bounds',
           'branch_current_bounds',
           'InverterBounds', 'FLOAT_PAD']

#: pu added to every bound for floating-point error.
FLOAT_PAD = 1e-9
_MAX_ITER = 200


class BoundError(FeederError):
    """The enclosure's conditions fail for this box (too wide for one linearisation)."""


@dataclass(frozen=True)
class Enclosure:
    """Bounds on every bus voltage magnitude (pu, case bus order) over a box of injections.

    vm_lo, vm_hi : (n,) ; vm_center : (n,) at the box centre ; eps : (n,) radius of ``E``
    remainder : (n,) the bound ``R`` ; contraction : the Lipschitz constant ``q`` (< 1)
    v_center : (n,) complex ``V*`` ; linear : (T, n) complex ``c_t`` (0 at the slack)
    """

    vm_lo: np.ndarray
    vm_hi: np.ndarray
    vm_center: np.ndarray
    eps: np.ndarray
    remainder: np.ndarray
    contraction: float
    v_center: np.ndarray = None
    linear: np.ndarray = None


def box_generators(fn: FeederNetwork, pq_box=None, factor_box=None):
    """Centre ``s*`` (n,) and generators ``G`` (T, n) of the injection box.

    pq_box : (N, 2, 2) ``[[p_lo, p_hi], [q_lo, q_hi]]`` per inverter, W and var (default:
    every capability box); factor_box : (lo, hi) of every load factor (default: the
    profile's range), or (loads, 2).
    """
    n_inv = fn.inv_bus.size
    if pq_box is None:
        pq_box = np.stack([fn.p_box, fn.q_box], axis=1)
    if factor_box is None:
        factor_box = fn.feeder.loads.factor
    try:
        pq_box = np.asarray(pq_box, dtype=float).reshape(n_inv, 2, 2)
        fb = np.broadcast_to(np.asarray(factor_box, dtype=float), (fn.load_bus.size, 2))
    except (TypeError, ValueError):
        raise FeederError(f'pq_box must be ({n_inv}, 2, 2) and factor_box (lo, hi) or '
                          f'(loads, 2) real numbers') from None
    if not (np.all(np.isfinite(pq_box)) and np.all(np.isfinite(fb))) or np.any(
            pq_box[:, :, 0] > pq_box[:, :, 1]) or np.any(fb[:, 0] > fb[:, 1]):
        raise FeederError('every box must be finite [low, high] with low <= high')
    centre_pq = pq_box.mean(axis=2)
    half_pq = 0.5 * (pq_box[:, :, 1] - pq_box[:, :, 0])
    s_c = fn.injections(centre_pq, fb.mean(axis=1))
    gens = []
    scale = fn.inv_units / (1e6 * fn.base_mva)
    for k in range(n_inv):
        for j, unit in ((0, 1.0), (1, 1j)):
            if half_pq[k, j] > 0.0:
                g = np.zeros(fn.n, complex)
                g[fn.inv_bus[k]] = unit * half_pq[k, j] * scale[k]
                gens.append(g)
    half_f = 0.5 * (fb[:, 1] - fb[:, 0])
    for j in range(fn.load_bus.size):
        if half_f[j] > 0.0:
            g = np.zeros(fn.n, complex)
            g[fn.load_bus[j]] = -half_f[j] * fn.load_s0[j]
            gens.append(g)
    return s_c, (np.array(gens) if gens else np.zeros((0, fn.n), complex))


def enclosure(fn: FeederNetwork, s_center, gens) -> Enclosure:
    """The bounds of the module docstring for the box ``s_center + G^T [-1, 1]^T``.

    Raises BoundError if the self-map or the contraction condition fails.
    """
    o = fn.others
    flow = fn.solve(s_center)
    vs = flow.V[0, o]
    sc = np.asarray(s_center, complex)[o]
    g = np.asarray(gens, complex).reshape(-1, fn.n)[:, o]          # (T, m)
    z = fn.Z
    az = np.abs(z)
    a = np.abs(vs)
    # residual of the computed centre: delta = Z (Y_LL V* + Y_L0 V0 - conj(s*/V*))
    yll = fn.Y[np.ix_(o, o)]
    eta = yll @ vs + fn.Y[o, fn.ref] * fn.v0 - np.conj(sc / vs)
    delta = az @ np.abs(eta) + FLOAT_PAD
    c = np.conj(g / vs) @ z.T                                       # (T, m): c_t = Z conj(g_t/V*)
    lin = np.sum(np.abs(c), axis=0)
    smax = np.abs(sc) + np.sum(np.abs(g), axis=0)

    def rem(eps):
        return az @ (smax * eps / (a * (a - eps))) + delta

    eps = lin + delta
    ok = False
    for _ in range(_MAX_ITER):
        if np.any(eps >= a):
            break
        grown = lin + rem(eps)
        if np.all(grown <= eps):
            ok = True
            break
        eps = np.maximum(grown, eps) * (1.0 + 1e-9) + 1e-15
    if not ok:
        raise BoundError(f'feeder {fn.feeder.name}: the injection box is too wide for the '
                         f'enclosure (the fixed-point radius does not close): split it')
    r = rem(eps)
    q = float(np.max((az @ (smax * eps / (a - eps) ** 2)) / eps))
    if not q < 1.0:
        raise BoundError(f'feeder {fn.feeder.name}: the enclosure is not a contraction '
                         f'(q = {q:.3f} >= 1): split the injection box')
    u = vs / a
    proj = c * np.conj(u)
    x = np.sum(np.abs(proj.real), axis=0)
    y = np.sum(np.abs(proj.imag), axis=0)
    lo = np.empty(fn.n)
    hi = np.empty(fn.n)
    v0 = abs(fn.v0)
    lo[fn.ref] = hi[fn.ref] = v0
    lo[o] = a - x - r - FLOAT_PAD
    hi[o] = np.sqrt((a + x) ** 2 + y ** 2) + r + FLOAT_PAD
    epsn = np.zeros(fn.n)
    epsn[o] = eps
    rn = np.zeros(fn.n)
    rn[o] = r
    cn = np.zeros((c.shape[0], fn.n), complex)
    cn[:, o] = c
    return Enclosure(lo, hi, flow.vm[0], epsn, rn, q, flow.V[0], cn)


def _magnitude_hi(centre, lin):
    """Upper bound of ``|centre + sum_t tau_t lin_t|`` over ``tau`` in ``[-1, 1]^T``
    (componentwise; ``lin`` (T, k)): ``sqrt((|c| + X)^2 + Y^2)`` along ``u = c / |c|``."""
    a = np.abs(centre)
    u = np.where(a > 0.0, centre / np.where(a > 0.0, a, 1.0), 1.0)
    proj = lin * np.conj(u)
    x = np.sum(np.abs(proj.real), axis=0)
    y = np.sum(np.abs(proj.imag), axis=0)
    return np.sqrt((a + x) ** 2 + y ** 2)


def branch_current_bounds(fn: FeederNetwork, enc: Enclosure):
    """Upper bounds (kA) of every branch current at its from and to end over the box of
    ``enc``: ``I = Yf V`` with ``V = V* + l + r``, so ``|I| <= |Yf V* + Yf l| + |Yf| R``."""
    out = []
    for yb, base in ((fn.Yf, fn.i_base_f), (fn.Yt, fn.i_base_t)):
        centre = yb @ enc.v_center
        lin = enc.linear @ yb.T
        hi = _magnitude_hi(centre, lin) + np.abs(yb) @ (enc.remainder + FLOAT_PAD)
        out.append(hi * base)
    return out[0], out[1]


@dataclass(frozen=True)
class InverterBounds:
    """Each inverter's V_G bounds from the feeder (V), and the bus bounds behind them."""

    names: tuple
    vg_min: np.ndarray
    vg_max: np.ndarray
    enclosure: Enclosure

    def plant_overrides(self) -> dict:
        """``{name: {'vg_min': V, 'vg_max': V}}``: what replaces the box in each inverter's
        plant parameters (fleet files, ``plant.vg_min`` / ``plant.vg_max`` of the nodes)."""
        return {n: {'vg_min': float(lo), 'vg_max': float(hi)}
                for n, lo, hi in zip(self.names, self.vg_min, self.vg_max)}


def inverter_bounds(fn: FeederNetwork, pq_box=None, factor_box=None) -> InverterBounds:
    """V_G bounds of every inverter over the whole injection box (default: every
    capability box and the load profile's range): ``vm`` bounds of its bus x ``vg_nominal``."""
    s_c, g = box_generators(fn, pq_box, factor_box)
    enc = enclosure(fn, s_c, g)
    lo = enc.vm_lo[fn.inv_bus] * fn.vg_nominal
    hi = enc.vm_hi[fn.inv_bus] * fn.vg_nominal
    return InverterBounds(fn.feeder.names, lo, hi, enc)
