"""The floating-point error bound of the one walk (:func:`error_bound`, ROS-free).

Its own module because it is a proof about :mod:`inv_certificate._walk`'s arithmetic, not
part of the walk: ``certify`` checks its decision margin against it, and tests check the
bound. See docs/certificate.md, "Numerical error of the walk".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from inv_core import discretise, state_matrices

from inv_certificate._loop import _MAX_CHUNK, FINE_STEPS, MAX_STEPS, LoopData, chunk_schedule

__all__ = ['ErrorBound', 'error_bound']


#: Unit roundoff of IEEE double (round to nearest).
_U = 2.0 ** -53


@dataclass(frozen=True)
class ErrorBound:
    """A bound on the floating-point error of the walk's voltages (V), see
    docs/certificate.md, "Numerical error of the walk".

    ``|U_computed - U_exact| <= beta0 + beta1 ||e_0||_P`` at every walked step, for the
    steady state and the tail-closed bounds, where ``U_exact`` is the worst case over V_G
    of the exact discretisation of the model (``expm`` in exact arithmetic) and
    ``||e||_P = ||R e||`` (``P = R^T R``, the loop's Lyapunov matrix). ``e_star`` bounds
    ``||e_0||_P`` for every trajectory whose decision the error could flip (its first two
    commands within a volt of the limits); ``bound = beta0 + beta1 e_star`` (V).
    ``delta_m`` is the bound used on ``||M_computed - M||_2``.
    """

    beta0: float
    beta1: float
    e_star: float
    bound: float
    delta_m: float


def error_bound(ld: LoopData) -> ErrorBound:
    """The walk's numerical error bound for one sampled loop (cached on ``ld``).

    Constants (``u = 2^-53``; norms 2-norms unless marked P; ``kappa = cond(R)``,
    ``g = ||R M R^-1|| < 1``, ``W = vg_max (u_max + 1 + vg_max)`` bounds ``||w||`` of
    any command within a volt of the limits):

    * ``delta_m = 2^8 u (||phi|| + ||gamma B|| ||K||)`` (times ``4^s`` if ``expm`` squares
      ``s`` times, ``||A ts||_1 > 1``): ``expm`` (scipy's Pade,
      ``||A ts||_1 <= 1``: no squaring; backward error <= u, Al-Mohy and Higham 2009) and forming
      ``M = phi - gamma B K``, 2^7 u each, conservative (measured: about u).
    * a stored power ``M^j`` (at most 36 rounded 2x2 products deep) errs by at most
      ``2^8 u kappa^3 g^j`` in the P norm; a block step ``e <- M^c e`` injects at most
      ``xi_c g^c ||e||_P`` with ``xi_c = (2^8 + 8) u kappa^3 + c kappa delta_m / g``, so after
      the blocks before step ``k``: ``||e_k - e_k^exact||_P <= 2 g^k ||e_0||_P sum xi_c``.
    * the offset ``w_k = w_inf - K M^j e_s`` then errs by at most
      ``||K R^-1|| (that + (2^8 u kappa^3 + j kappa delta_m / g) g^k ||e_0||_P)
      + 2^3 u ||K|| kappa^2 g^k ||e_0||_P + 2^4 u W``; U is ``1/vg_min``-Lipschitz in w;
      the closed form over V_G adds ``2^4 u (d_max + 2 W + W^2 / d_min) / (2 (u_min - 1))``;
      the tail ``||K R^-1|| ||R e|| / vg_min`` adds the same state error once more.
    """
    got = getattr(ld, '_error_bound', None)
    if got is not None:
        return got
    p = ld.params
    k = ld.k
    disc = discretise(p, ld.ts)
    rinv = np.linalg.inv(ld.r)
    kappa = float(np.linalg.cond(ld.r)) * (1.0 + 1e-12)
    g = float(np.linalg.norm(ld.r @ ld.step @ rinv, 2)) * (1.0 + 1e-12)
    nk = float(np.linalg.norm(k, 2))
    krinv = float(np.linalg.norm(k @ rinv, 2)) * (1.0 + 1e-12)
    delta_m = 2.0 ** 8 * _U * (float(np.linalg.norm(disc.phi, 2))
                               + float(np.linalg.norm(disc.gamma_b, 2)) * nk)
    # expm squares s times when ||[[A, I], [0, 0]] ts||_1 > 1 (not for Table I at 1 ms):
    # each squaring may double the relative error; 4^s is the conservative side
    a_, _, _ = state_matrices(p)
    norm1 = ld.ts * max(float(np.max(np.sum(np.abs(a_), axis=0))), 1.0)
    if norm1 > 1.0:
        delta_m *= 4.0 ** math.ceil(math.log2(norm1))
    w_max = p.vg_max * (p.u_max + 1.0 + p.vg_max)
    eps_cf = (2.0 ** 4 * _U * (p.d_max + 2.0 * w_max + w_max * w_max / p.d_min)
              / (2.0 * (p.u_min - 1.0)))
    beta0 = eps_cf + 2.0 ** 4 * _U * w_max / p.vg_min
    # beta1: the largest per-unit-||e_0||_P error over the walk's steps (block schedule)
    best = 0.0
    acc = 0.0                       # sum of xi_c over the blocks before the current one
    offset = 0
    gk = 1.0                        # g^offset
    while offset < MAX_STEPS and gk > 1e-300:
        c = chunk_schedule(offset)
        j = np.arange(c, dtype=float)
        gj = gk * g ** j
        state = 2.0 * acc * gj                                   # ||D||_P / ||e_0||_P
        table = (2.0 ** 8 * _U * kappa ** 3 + j * kappa * delta_m / g) * gj
        per = (krinv * (state + table) + 2.0 ** 3 * _U * nk * kappa ** 2 * gj
               + krinv * state)                                  # the tail's share
        best = max(best, float(per.max()))
        acc += (2.0 ** 8 + 8) * _U * kappa ** 3 + c * kappa * delta_m / g
        offset += c
        gk *= g ** c
        xi_max = (2.0 ** 8 + 8) * _U * kappa ** 3 + _MAX_CHUNK * kappa * delta_m / g
        later = (krinv * (3.0 * (acc + 300 * xi_max) + 2.0 ** 8 * _U * kappa ** 3
                          + _MAX_CHUNK * kappa * delta_m / g) + 2.0 ** 3 * _U * nk * kappa ** 2)
        if offset > FINE_STEPS and gk * later < 1e-6 * best:
            break                   # no later step adds a millionth of the bound
    beta1 = best / p.vg_min
    # e_star: ||K e_0|| <= 2 W and ||K M e_0|| <= 2 W for a flippable decision (both its
    # first commands are walked, in the first block): ||e_0|| <= 2 W / sigma_min([K; K M])
    stack = np.vstack([k, k @ ld.step])
    smin = float(np.linalg.svd(stack, compute_uv=False)[-1])
    e_star = math.inf if smin == 0.0 else float(np.linalg.norm(ld.r, 2)) * 2.0 * w_max / smin
    bound = beta0 + (0.0 if beta1 == 0.0 else beta1 * e_star)
    got = ErrorBound(beta0=beta0, beta1=beta1, e_star=e_star, bound=bound, delta_m=delta_m)
    ld._error_bound = got
    return got
