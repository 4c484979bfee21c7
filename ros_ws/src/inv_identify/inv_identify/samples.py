"""Regression samples of the current dynamics from recorded measurements and commands.

The plant (``docs/identify.md``), as complex scalars ``z = P + jQ``: over step k it gets the
command in force ``u`` (the one computed at step k, or with one period of computation delay
the one of step k - 1) and the grid's ``d_k = V_G,k^2``; since ``B^-1 E = [-1, 0]`` for every
L, ``x_{k+1} = Phi x_k + Gamma B w_k`` with the offset ``w_k = u - [d_k, 0]``, i.e.

    z_{k+1} = phi z_k + g w_k,
    phi = e^{(-R/L + j omega) ts},  g = (1.5/L) (1 - phi) / (R/L - j omega).

A sample is ``(z_k, w_k, z_{k+1})`` with, as instruments, the same quantities one step earlier
(``z_{k-1}``, ``w_{k-1}``): all from one run (``run_id``), at consecutive steps. Repeated
messages of a step (a lockstep simulator republishes a measurement whose command is late)
count once: the first; a sample with a non-finite value is left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inv_core.checks import real_array

__all__ = ['Samples', 'regression_samples', 'DELAYS']

#: Periods of computation delay a sample can be built for.
DELAYS = (0, 1)


@dataclass(frozen=True)
class Samples:
    """Aligned samples, complex arrays of shape (N,) (W + j var; V^2 + j V^2).

    ``z0``, ``w``, ``z1``: measured state at k, offset over step k, measured state at k+1;
    ``zi``, ``wi``: the state and offset of step k - 1 (the instruments); ``step``: k.
    """

    z0: np.ndarray
    w: np.ndarray
    z1: np.ndarray
    zi: np.ndarray
    wi: np.ndarray
    step: np.ndarray
    delay: int

    def __len__(self) -> int:
        return int(self.z0.shape[0])

    def window(self, start: int, stop: int) -> 'Samples':
        """The samples ``[start, stop)`` (by position)."""
        s = slice(start, stop)
        return Samples(self.z0[s], self.w[s], self.z1[s], self.zi[s], self.wi[s],
                       self.step[s], self.delay)


def _first_by_key(run_id, step):
    key = np.asarray(run_id, dtype=np.int64) * (1 << 40) + np.asarray(step, dtype=np.int64)
    uniq, first = np.unique(key, return_index=True)
    return uniq, first


def _lookup(uniq, keys):
    """Positions of ``keys`` in the sorted ``uniq`` and whether each is there."""
    if uniq.shape[0] == 0:
        return np.zeros(keys.shape, np.int64), np.zeros(keys.shape, bool)
    pos = np.minimum(np.searchsorted(uniq, keys), uniq.shape[0] - 1)
    return pos, uniq[pos] == keys


def regression_samples(meas: dict, cmd: dict, delay: int) -> Samples:
    """Samples of one recording (``inv_bag.bagdata.RunData.meas`` / ``.cmd`` columns).

    Parameters
    ----------
    meas : dict
        ``step``, ``run_id``, ``p`` (W), ``q`` (var), ``vg`` (V): arrays of one length.
    cmd : dict
        ``step`` (the measurement step it answers), ``run_id``, ``u_p``, ``u_q`` (V^2).
    delay : {0, 1}
        Periods of computation delay of the loop that was recorded.

    Raises
    ------
    ValueError
        A missing column, columns of unequal lengths or not of numbers, a bad delay.
    """
    if (isinstance(delay, bool) or not isinstance(delay, (int, np.integer))
            or int(delay) not in DELAYS):
        raise ValueError(f'delay must be 0 or 1 (periods), got {delay!r}')
    cols = {}
    for name, src, keys in (('measurement', meas, ('step', 'run_id', 'p', 'q', 'vg')),
                            ('command', cmd, ('step', 'run_id', 'u_p', 'u_q'))):
        if not isinstance(src, dict) or any(k not in src for k in keys):
            raise ValueError(f'{name} columns must be a dict with {", ".join(keys)}')
        arrs = {k: np.asarray(src[k]) for k in keys}
        n = {a.shape for a in arrs.values()}
        if len(n) != 1 or len(next(iter(n))) != 1:
            raise ValueError(f'{name} columns must be 1-d arrays of one length, got shapes '
                             f'{sorted(str(s) for s in n)}')
        for k in keys[2:]:
            arrs[k] = real_array(f'{name} {k}', arrs[k])
        cols[name] = arrs
    m, c = cols['measurement'], cols['command']
    mu, mf = _first_by_key(m['run_id'], m['step'])
    cu, cf = _first_by_key(c['run_id'], c['step'])
    z = (m['p'] + 1j * m['q'])[mf]
    d = (m['vg'] ** 2)[mf]
    u = (c['u_p'] + 1j * c['u_q'])[cf]
    # for each measurement key k: k + 1 and k - 1 measured, the command in force over k and k-1
    k_next, ok_next = _lookup(mu, mu + 1)
    k_prev, ok_prev = _lookup(mu, mu - 1)
    delay = int(delay)
    c_now, ok_c = _lookup(cu, mu - delay)
    c_prev, ok_cp = _lookup(cu, mu - delay - 1)
    # keys of one run differ in their low 40 bits only: k +- 1 stays in the run unless the
    # step wrapped, which a uint64 step below 2^40 does not
    ok = ok_next & ok_prev & ok_c & ok_cp
    w_now = u[c_now] - d
    w_prev = u[c_prev] - d[k_prev]
    ok &= np.isfinite(z) & np.isfinite(w_now) & np.isfinite(z[k_next]) & np.isfinite(
        z[k_prev]) & np.isfinite(w_prev)
    sel = np.flatnonzero(ok)
    return Samples(z0=z[sel], w=w_now[sel], z1=z[k_next[sel]], zi=z[k_prev[sel]],
                   wi=w_prev[sel], step=(mu[sel] & ((1 << 40) - 1)), delay=int(delay))
