"""Sensor noise and a box around x0 in the robust walk (ROS-free): what they add to the sets
of :mod:`inv_certificate.robust_walk` (``robust_walk(..., noise_rad=, x0_rad=)``).

The controller measures ``x_k + n_k`` and ``V_k + m_k`` (:class:`~inv_certificate.envelope.
SensorNoise` bounds), so its command is the exact one plus ``z_k = -K n_k + [delta^m_k, 0]``
(``delta^m_k = (V_k + m_k)^2 - V_k^2``), and ``||z_k|| <= noise_rad[k]``
(:func:`noise_bounds`). Since ``B^-1 E = -e1`` on every plant, plant p
sees ``x_{k+1} = M_p x_k + G_p (c + z_k)``: by linearity ``x_k(p) = x^0_k(p) + e^z_k`` with
``x^0`` the noise-free trajectory the walk encloses and ``e^z_0 = 0``,
``e^z_{k+1} = M_p e^z_k + G_p z_k``. With the cell's proved ``||M_p||_W <= q`` and
``||R G_p|| <= gz = ||R|| (|G_c| + rho_gb)`` (``G_p`` is a rotation-scaling matrix within
``rho_gb`` of the centre's), ``||e^z_k||_W <= nz_k``, ``nz_{k+1} = q nz_k + gz noise_rad[k]``;
the offset applied, ``c - K x^0_k(p) - K e^z_k + z_k``, moves by at most
``kri nz_k + noise_rad[k]``: added to step k's disc. The tail after step k adds
``kri max(nz_k, gz zs_k / (1 - q)) + zs_k`` (``zs_k`` the largest bound at or after k: for
``j >= k``, ``||e^z_j||_W <= q^(j-k) nz_k + (1 - q^(j-k)) gz zs_k / (1 - q)``, a convex
combination of the two), the steady set ``kri gz zs / (1 - q) + zs``.

A box around x0 (half widths ``(p0, q0)``) is the walk's disc of initial states
(``x0_rad = hypot(p0, q0)``, the disc holding the box): every plant's deviation from the
trajectory out of x0 is ``M_p^k (x0' - x0)``, of W norm ``<= q^k ||R|| x0_rad``. Both only
add to the sets' discs: sound, as conservative as a disc (it ignores the direction of the
deviation).
"""

from __future__ import annotations

import numpy as np

from inv_certificate.envelope import band_arrays

__all__ = ['noise_bounds', 'noise_gain', 'noise_block', 'noise_states']

_NORM_SLACK = 1.0 + 1e-10


def noise_bounds(params, ts, k, envelope, noise):
    """``||z_k|| <= out[k]`` (V^2): the error sensor noise puts into the command of step k,
    ``z_k = -K n_k + [(V_k + m_k)^2 - V_k^2, 0]``, bounded by ``max_c ||K c||`` over the corners
    of ``[-p, p] x [-q, q]`` (convex in the noise) plus ``2 hi_k vg + vg^2`` (``hi_k`` the top
    of step k's band, ``vg_max`` after it); the last entry bounds every later step. None for
    no noise."""
    if noise is None:
        return None
    _, vg_hi = band_arrays(envelope, params, ts)
    hi = np.append(np.full(0, 0.0) if vg_hi is None else np.minimum(vg_hi, params.vg_max),
                   params.vg_max)
    kc = max(float(np.hypot(*(k @ np.array([noise.p, noise.q])))),
             float(np.hypot(*(k @ np.array([noise.p, -noise.q])))))
    return (kc + (2.0 * noise.vg) * hi + noise.vg * noise.vg) * (1.0 + 1e-12)


def noise_gain(rl):
    """``gz >= ||R G_p||`` per cell (C,): ``G_p`` is a rotation-scaling matrix within
    ``rho_gb`` of the centre's, so its spectral norm is at most ``|G_c| + rho_gb``."""
    enc = rl.lin.enc
    return rl.n_r * (np.abs(enc.gamma_b) + enc.rho_gb) * _NORM_SLACK


def noise_block(rl, col, offset, s, rad, t_rad, z, z_after):
    """The sensor noise's share of one block (module docstring): every plant's deviation
    ``e^z`` from its noise-free trajectory, ``||e^z_{k+1}||_W <= q ||e^z_k||_W
    + gz ||z_k||``, moves the offset by ``kri ||e^z_k||_W + ||z_k||``; the tail after the block
    by ``kri max(||e^z||_W, gz z_after / (1 - q)) + z_after``. Returns ``(rad, t_rad, nz)``."""
    cc = col.cc
    q, kri, gz = rl.q[cc], rl.kri[cc], noise_gain(rl)[cc]
    zk = z[offset:offset + s + 1]
    nz = np.empty((s + 1, cc.size))
    acc = col.nz
    for i in range(s + 1):
        nz[i] = acc
        acc = (q * acc + gz * zk[i]) * (1.0 + 1e-9)
    za = z_after[offset + s]
    rad = rad + (kri * nz[:s] + zk[:s, None]) * _NORM_SLACK
    t_rad = t_rad + (kri * np.maximum(nz[s], gz * za / (1.0 - q)) + za) * _NORM_SLACK
    return rad, t_rad, nz[s]


def noise_states(rl, noise_rad, steps: int):
    """``nz`` (C, steps + 1): ``||e^z_k||_W <= nz[:, k]`` per cell, the sensor noise's share of
    every plant's state ``k`` steps after a start with no noise deviation (``e^z_0 = 0``,
    ``e^z_{k+1} = M_p e^z_k + G_p z_k``, ``||z_k|| <= noise_rad[k]``, the last entry for every
    later step): the recursion of :func:`noise_block`, ``nz_{k+1} = q nz_k + gz ||z_k||``. A
    plan's switch set grows by ``||R^-1|| nz`` (:mod:`inv_certificate.robust_plan`)."""
    z = np.asarray(noise_rad, dtype=float)
    q, gz = rl.q, noise_gain(rl)
    nz = np.zeros((q.size, int(steps) + 1))
    acc = np.zeros(q.size)
    for i in range(int(steps)):
        acc = (q * acc + gz * z[min(i, z.size - 1)]) * (1.0 + 1e-9)
        nz[:, i + 1] = acc
    return nz
