"""The fleet's loop data stacked for vectorised margin evaluation (ROS-free).

:class:`FleetModel` holds, per inverter, the sampled closed loop ``M``, the gain, the
feedforward, the walk ``K M^k`` up to the horizon, the Lyapunov tail factors and the V_G
bounds, and evaluates the certificate's sound lower bound of the margin (the one closed form
of :mod:`inv_certificate._voltage`, broadcast over inverters and candidate shares) for the
split search of :mod:`inv_fleet.dispatch`; see that module's docstring for the mathematics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from inv_core import PlantParams, as_gain, closed_loop_matrix, feedforward_offset
from inv_core.model_params import describe_model
from inv_certificate import CertificateError, PlantUncertainty
from inv_certificate.envelope import GridEnvelope
from inv_certificate._voltage import extremes as _extremes
from inv_certificate._voltage import row_extremes_sq as _row_extremes_sq

__all__ = ['MARGIN_EPS', 'TRANSFER_DIRECTIONS', 'DispatchError', 'Unit', 'FleetModel', 'grid_of',
           'unit_model_kw', 'model_words', 'steps_to_switch']

#: A share counts as certified by the search only with a margin above this (V).
MARGIN_EPS = 1e-6
_HORIZONS = (48, 64, 96, 128, 192, 256, 512)
_TAIL_TARGET = 1e-3          # V of tail after H steps for a 10 kW error
#: The 12 directions of a pairwise transfer (unit vectors in the P-Q plane).
TRANSFER_DIRECTIONS = np.array([[math.cos(a), math.sin(a)] for a in np.arange(12) * (math.pi / 6)])
_STAGE1 = 16                 # steps of the first evaluation stage
_STAGE_TOL = 1e-4            # V of margin the stage-1 tail may cost
_STAGE_T = 48                # steps of the first stage of the transfers' walk


class DispatchError(ValueError):
    """Input the dispatch cannot work with (shapes, non-finite values, empty fleet)."""


@dataclass(frozen=True)
class Unit:
    """What the dispatch needs of one inverter: plant, gain (4-tuple row-major), ts (s),
    and the model its certificates prove: ``uncertainty`` the box of the true plant
    (``((r_lo, r_hi), (l_lo, l_hi), omega band or None)``; None: ``params`` exactly),
    ``delay`` (periods, 0 or 1) and the declared grid envelope, ``grid_rate`` (bound on
    ``|dV_G/dt|``, V/s; ``inf``: the box) and ``grid_measurement_error`` (V), the
    admission node's ``grid.rate`` / ``grid.measurement_error``. The split search walks
    the nominal loop in the box model (a search: it only proposes); every share is then
    certified under this model (``inv_fleet.dispatch``), the envelope centred on the
    inverter's measured V_G (:meth:`envelope`).

    Raises
    ------
    DispatchError
        A delay not 0 or 1, a rate that is not > 0 V/s or a measurement error that is not
        a finite number >= 0 V, or ``delay = 1`` with ``grid_rate = inf`` (the reason the
        certificate gives: in the box model V_G may cross its range within a period and
        the delayed command gives ``U = vg_max^2 / vg_min`` at rest).
    """

    params: PlantParams
    gain: tuple
    ts: float
    uncertainty: tuple | None = None
    delay: int = 0
    grid_rate: float = math.inf
    grid_measurement_error: float = 0.0

    def __post_init__(self):
        if isinstance(self.delay, bool) or self.delay not in (0, 1):
            raise DispatchError(f'delay must be 0 or 1 (periods), got {self.delay!r:.40}')
        r, e = self.grid_rate, self.grid_measurement_error
        if isinstance(r, bool) or not isinstance(r, (int, float)) or math.isnan(r) or r <= 0:
            raise DispatchError(f'grid.rate must be > 0 V/s (inf: no bound), got {r!r:.40}')
        if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e) \
                or e < 0:
            raise DispatchError(f'grid.measurement_error must be a finite voltage >= 0 V, '
                                f'got {e!r:.40}')
        if self.delay and math.isinf(r):
            p = self.params
            at_rest = p.vg_max ** 2 / p.vg_min if isinstance(p, PlantParams) else math.nan
            raise DispatchError(
                f'control.delay = 1 needs a finite grid.rate: in the box model V_G may cross '
                f'its whole range within a period, and the delayed command then gives U = '
                f'vg_max^2 / vg_min = {at_rest:.1f} V at rest: nothing is certifiable')

    @property
    def has_envelope(self) -> bool:
        """A finite rate is declared: certificates are decided under a grid envelope."""
        return not math.isinf(self.grid_rate)

    def envelope(self, vg_measured: float, steps: int) -> GridEnvelope | None:
        """The envelope of a certificate of this inverter: centred on ``vg_measured`` (V,
        its latest measured V_G), ``steps`` (>= 0) from that measurement to the switch step
        (the first command), error ``grid_measurement_error``; None without a finite rate
        (the box), as the admission node builds its own.

        Raises DispatchError for a bad V_G or step count (the envelope's reason)."""
        if not self.has_envelope:
            return None
        try:
            return GridEnvelope(vg_measured, float(self.grid_rate), steps,
                                float(self.grid_measurement_error))
        except CertificateError as exc:
            raise DispatchError(f'grid envelope: {exc}') from None

    def model_kw(self, vg_measured: float | None = None, steps: int = 0) -> dict:
        """``uncertainty``/``delay``/``envelope`` keyword arguments of a certificate of this
        inverter (the envelope of :meth:`envelope`; a finite rate needs ``vg_measured``:
        DispatchError without it)."""
        out = {}
        if self.has_envelope:
            if vg_measured is None:
                raise DispatchError('a grid envelope (grid.rate finite) needs each inverter\'s '
                                    'measured V_G')
            out['envelope'] = self.envelope(vg_measured, steps)
        if self.uncertainty is not None:
            out['uncertainty'] = PlantUncertainty(*self.uncertainty)
        if self.delay:
            out['delay'] = int(self.delay)
        return out

    def describe(self) -> str:
        """The model proved, in words (``describe_model`` and the envelope's rate)."""
        words = describe_model(self.uncertainty, self.delay)
        if self.has_envelope:
            words += (f', grid envelope {self.grid_rate:g} V/s from the measured V_G '
                      f'(error {self.grid_measurement_error:g} V)')
        return words


class FleetModel:
    """Per-inverter loop data stacked for vectorised margin evaluation.

    Parameters
    ----------
    units : sequence of Unit
    horizon : int, optional
        Steps walked explicitly; default: the smallest of 64, 128, 256, 512 whose
        tail bound for a 10 kW error is below 1e-4 V at every inverter.
    """

    def __init__(self, units, horizon: int | None = None) -> None:
        units = tuple(units)
        if not units:
            raise DispatchError('a fleet needs at least one inverter')
        self.units = units
        n = len(units)
        self.n = n
        mats, ks, rs, gs = [], [], [], []
        for i, u in enumerate(units):
            if not isinstance(u.params, PlantParams):
                raise DispatchError(f'inverter {i}: params must be an inv_core.PlantParams')
            k = as_gain(u.gain)
            m = closed_loop_matrix(u.params, k, u.ts)
            if not np.max(np.abs(np.linalg.eigvals(m))) < 1.0:
                raise DispatchError(f'inverter {i}: gain {k.ravel().tolist()} does not '
                                    f'stabilise its sampled loop')
            p = solve_discrete_lyapunov(m.T, np.eye(2))
            p = 0.5 * (p + p.T)
            r = np.linalg.cholesky(p).T
            mats.append(m)
            ks.append(k)
            rs.append(r)
            gs.append(float(np.linalg.norm(k @ np.linalg.inv(r), 2)) / u.params.vg_min)
        if horizon is None:
            horizon = _HORIZONS[-1]
            for h in _HORIZONS:
                if all(g * np.linalg.norm(r @ np.linalg.matrix_power(m, h + 1), 2) * 1e4
                       <= _TAIL_TARGET for g, r, m in zip(gs, rs, mats)):
                    horizon = h
                    break
        self.horizon = int(horizon)
        h = self.horizon
        # K M^k for k = 0..H, per inverter: (N, H+1, 2, 2)
        km = np.empty((n, h + 1, 2, 2))
        rmh = np.empty((n, 2, 2))
        h1 = min(_STAGE1, h)
        rm1 = np.empty((n, 2, 2))
        for i in range(n):
            pw = np.eye(2)
            for j in range(h + 1):
                km[i, j] = ks[i] @ pw
                pw = mats[i] @ pw
                if j == h1:
                    rm1[i] = rs[i] @ pw              # R M^(H1+1)
            rmh[i] = rs[i] @ pw                      # R M^(H+1)
        self.km = km
        self.km1 = np.ascontiguousarray(km[:, :h1 + 1])
        self.rmh = rmh
        self.rm1 = rm1
        self.g_tail = np.array(gs)
        self.ff = np.stack([feedforward_offset(u.params, np.eye(2)) for u in units])
        self.d_min = np.array([u.params.d_min for u in units])
        self.d_max = np.array([u.params.d_max for u in units])
        self.u_min = np.array([u.params.u_min for u in units])
        self.u_max = np.array([u.params.u_max for u in units])
        # static data of the pairwise transfers (one per direction): moving the share by
        # delta = rho * dir changes w_k by rho * (dir ff + K M^k dir), the steady offset by
        # rho * dir ff and R M^(H+1) e_0 by -rho * R M^(H+1) dir
        dirs = TRANSFER_DIRECTIONS
        self.dir_ff = np.einsum('dj,njk->ndk', dirs, self.ff)                       # (N, D, 2)
        self.dir_w = (self.dir_ff[:, None, :, :]
                      + np.einsum('nhij,dj->nhdi', km, dirs))                  # (N, H+1, D, 2)
        self.dir_tail = np.einsum('nij,dj->ndi', rmh, dirs)                         # (N, D, 2)
        # first stage of the transfers: _STAGE_T steps, the tail after them
        self.ht = min(_STAGE_T, h)
        self.rmt = np.stack([rs[i] @ np.linalg.matrix_power(mats[i], self.ht + 1)
                             for i in range(n)])                          # R M^(HT+1)
        self.dir_tail_t = np.einsum('nij,dj->ndi', self.rmt, dirs)
        # the transfers' data with the steps first (step, inverter, ...): every reduction
        # over the steps is then over the first axis, elementwise across rows (a reduction
        # over a middle axis costs about 4 times more); K M^k by its column j (what
        # multiplies e_j), (H+1, N, 2); the directions' responses by component
        self.km_steps = tuple(np.ascontiguousarray(km[..., j].transpose(1, 0, 2))
                              for j in range(2))
        self.dir_w1 = np.ascontiguousarray(self.dir_w[..., 0].transpose(1, 0, 2))  # (H+1, N, D)
        self.dir_w2 = np.ascontiguousarray(self.dir_w[..., 1].transpose(1, 0, 2))
        self.evaluations = 0

    def margins(self, idx, x_ref, x0, refine: bool = True,
                long_first: bool = False) -> np.ndarray:
        """Lower bounds ``m_lb`` (V) of the sampled margin of setpoints at inverters.

        Parameters
        ----------
        idx : array_like of int, shape (P,)
            Inverter of each row.
        x_ref, x0 : array_like, shape (P, 2)
            Setpoint and state [P, Q] (W, var).
        refine : bool
            Walk the full horizon where the short walk's tail costs margin
            (False: the short walk only, still a lower bound, looser).
        long_first : bool
            First stage of ``_STAGE_T`` (48) steps instead of 16 (with ``refine=False``:
            a cheap ranking bound whose tail is a few mV for kW errors).
        """
        idx = np.asarray(idx, dtype=np.intp)
        x_ref = np.asarray(x_ref, dtype=float)
        x0 = np.asarray(x0, dtype=float)
        self.evaluations += idx.size
        w_inf = np.einsum('pj,pjk->pk', x_ref, self.ff[idx])
        e0 = x0 - x_ref
        dmin = self.d_min[idx]
        dmax = self.d_max[idx]
        umin = self.u_min[idx]
        umax = self.u_max[idx]
        s_hi, _, s_lo, _ = _extremes(w_inf[:, 0], w_inf[:, 1], dmin, dmax)
        steady = np.minimum(s_lo - umin, umax - s_hi)
        # stage 1: the first H1 steps and the tail after them
        km1, rm1 = (self.km[:, :self.ht + 1], self.rmt) if long_first else (self.km1, self.rm1)
        traj, tail = self._walk(km1, rm1, idx, w_inf, e0, dmin, dmax, umin, umax)
        out = np.minimum(traj, steady - tail)
        # stage 2 where that tail still costs more than _STAGE_TOL of margin
        redo = np.flatnonzero(out < np.minimum(traj, steady) - _STAGE_TOL)
        if refine and redo.size and self.km.shape[1] > km1.shape[1]:
            r = redo
            traj2, tail2 = self._walk(self.km, self.rmh, idx[r], w_inf[r], e0[r], dmin[r],
                                      dmax[r], umin[r], umax[r])
            out[r] = np.minimum(traj2, steady[r] - tail2)
        return out

    def _walk(self, km, rm, idx, w_inf, e0, dmin, dmax, umin, umax):
        """(trajectory margin over the stacked steps, tail bound after them), V."""
        # K M^k e0 for every row, grouped by inverter: one (rows, 2) @ (2, 2 (H+1)) product
        # each (no per-row copy of the matrices)
        steps = km.shape[1]
        kme = np.empty((idx.size, steps, 2))
        flat = km.transpose(0, 3, 1, 2).reshape(km.shape[0], 2, steps * 2)
        if idx.size:
            order = np.argsort(idx, kind='stable')
            cuts = np.flatnonzero(np.diff(idx[order])) + 1
            for grp in np.split(order, cuts):
                kme[grp] = (e0[grp] @ flat[idx[grp[0]]]).reshape(-1, steps, 2)
        w = w_inf[:, None, :] - kme
        return (self._traj(w, dmin[:, None], dmax[:, None], umin, umax),
                self._tail(np.einsum('pij,pj->pi', rm[idx], e0), self.g_tail[idx]))

    @staticmethod
    def _traj(w, dmin, dmax, umin, umax, axis=1):
        """Smallest margin (V) over the steps on ``axis`` of the offsets ``w`` (..., 2).

        Reduced in the squared domain, one square root per row (sqrt is monotone, so
        this is exactly the minimum of the per-step margins in volts).
        """
        return FleetModel._traj2(w[..., 0], w[..., 1], dmin, dmax, umin, umax, axis)

    @staticmethod
    def _traj2(w1, w2, dmin, dmax, umin, umax, axis=0):
        """:meth:`_traj` of the offsets' components ``w1``, ``w2`` (the one closed form,
        :func:`inv_certificate._voltage.row_extremes_sq`: its reduction over ``axis`` is
        exactly that of the elementwise extremes)."""
        hi2, lo2 = _row_extremes_sq(w1, w2, dmin, dmax, axis=axis)
        return np.minimum(np.sqrt(lo2) - umin, umax - np.sqrt(hi2))

    @staticmethod
    def _tail(re, g):
        """Lyapunov tail bound (V) from ``R M^(H+1) e_0`` (..., 2) and ``||K R^-1|| / vg_min``."""
        return g * np.hypot(re[..., 0], re[..., 1])

    def steady_margins(self, idx, x_ref) -> np.ndarray:
        """Steady-state margins (V) of setpoints held forever (no transient): what a plan
        to the setpoint needs (``min(U_lo(w_inf) - u_min, u_max - U_hi(w_inf))``)."""
        idx = np.asarray(idx, dtype=np.intp)
        x_ref = np.asarray(x_ref, dtype=float)
        self.evaluations += idx.size
        w = np.einsum('pj,pjk->pk', x_ref, self.ff[idx])
        s_hi, _, s_lo, _ = _extremes(w[:, 0], w[:, 1], self.d_min[idx], self.d_max[idx])
        return np.minimum(s_lo - self.u_min[idx], self.u_max[idx] - s_hi)

    def steady_transfer_margins(self, x, i: int, rho: float):
        """As :meth:`transfer_margins`, for the steady-state margins only."""
        n = self.n
        rows = np.append(np.arange(n), i)
        sgn = np.ones((n + 1, 1, 1))
        sgn[-1] = -1.0
        w_inf = np.einsum('nj,njk->nk', np.asarray(x, dtype=float), self.ff)
        sw = w_inf[rows][:, None, :] - rho * sgn * self.dir_ff[rows]      # (R, D, 2)
        d_lo, d_hi = self.d_min[rows][:, None], self.d_max[rows][:, None]
        s_hi, _, s_lo, _ = _extremes(sw[..., 0], sw[..., 1], d_lo, d_hi)
        out = np.minimum(s_lo - self.u_min[rows][:, None], self.u_max[rows][:, None] - s_hi)
        self.evaluations += n * TRANSFER_DIRECTIONS.shape[0]
        return out[-1], out[:-1]

    def transfer_margins(self, x, x0s, i: int, rho: float):
        """Margin lower bounds (V) of every pairwise transfer of ``rho`` from split ``x``.

        Inverter ``i`` receives ``delta = rho * d`` for every direction ``d`` of the 12
        of the search and every other inverter ``j`` gives it (``x_j - delta``): the
        margins of ``x_i + delta`` (shape (D,)) and of ``x_n - delta`` for every ``n``
        (shape (N, D); row ``i`` is meaningless). The same bound as :meth:`margins`
        (``w_k`` is affine in the share, so the walk of every candidate is the base
        walk plus ``rho`` times a per-inverter direction response computed once per
        fleet: no gather of matrices, no matrix product per candidate), in the same
        two stages: the first ``_STAGE_T`` steps and their tail, then the rest of the
        horizon for the inverters where that tail costs more than ``_STAGE_TOL``.
        """
        x = np.asarray(x, dtype=float)
        x0s = np.asarray(x0s, dtype=float)
        n, nd = self.n, TRANSFER_DIRECTIONS.shape[0]
        self.evaluations += n * nd
        e = x0s - x                                                       # (N, 2)
        w_inf = np.einsum('nj,njk->nk', x, self.ff)                       # (N, 2)
        rows = np.append(np.arange(n), i)            # givers (x_n - delta), receiver i
        sgn = np.ones((n + 1, 1, 1))
        sgn[-1] = -1.0
        rs = rho * sgn                                                    # (R, 1, 1)
        d_lo, d_hi = self.d_min[rows][:, None], self.d_max[rows][:, None]
        u_lo, u_hi = self.u_min[rows][:, None], self.u_max[rows][:, None]
        g = self.g_tail[rows][:, None]
        # steady state: w_inf(x -+ delta) = w_inf(x) -+ rho dir ff
        sw = w_inf[rows][:, None, :] - rs * self.dir_ff[rows]              # (R, D, 2)
        s_hi, _, s_lo, _ = _extremes(sw[..., 0], sw[..., 1], d_lo, d_hi)
        steady = np.minimum(s_lo - u_lo, u_hi - s_hi)                    # (R, D)
        # stage 1: steps 0.._STAGE_T, laid out (step, row, direction); the receiver's row
        # is the last (x_i + delta: base - (-rho) dir)
        h1 = self.ht
        k0, k1 = self.km_steps
        base = w_inf[None] - (k0[:h1 + 1] * e[:, None, 0] + k1[:h1 + 1] * e[:, None, 1])
        w1 = np.empty((h1 + 1, n + 1, nd))
        w2 = np.empty((h1 + 1, n + 1, nd))
        for w, c, dw in ((w1, 0, self.dir_w1), (w2, 1, self.dir_w2)):
            np.subtract(base[:, :, c, None], rho * dw[:h1 + 1], out=w[:, :n])
            np.subtract(base[:, i, c, None], -rho * dw[:h1 + 1, i], out=w[:, n])
        traj = self._traj2(w1, w2, d_lo, d_hi, u_lo, u_hi)               # (R, D)
        re = np.einsum('nij,nj->ni', self.rmt, e)[rows][:, None, :] + rs * self.dir_tail_t[rows]
        out = np.minimum(traj, steady - self._tail(re, g))
        redo = np.flatnonzero(np.any(out < np.minimum(traj, steady) - _STAGE_TOL, axis=1))
        if redo.size and self.horizon > h1:
            r = rows[redo]
            e_r = e[r]
            base2 = w_inf[r][None] - (k0[h1 + 1:, r] * e_r[:, None, 0]
                                      + k1[h1 + 1:, r] * e_r[:, None, 1])
            s_r = rs[redo][None, :, :, 0]                                 # (1, r, 1)
            w21 = base2[:, :, 0, None] - s_r * self.dir_w1[h1 + 1:, r]
            w22 = base2[:, :, 1, None] - s_r * self.dir_w2[h1 + 1:, r]
            traj2 = self._traj2(w21, w22, d_lo[redo], d_hi[redo], u_lo[redo], u_hi[redo])
            re2 = (np.einsum('nij,nj->ni', self.rmh[r], e_r)[:, None, :]
                   + rs[redo] * self.dir_tail[r])
            out[redo] = np.minimum(np.minimum(traj[redo], traj2),
                                   steady[redo] - self._tail(re2, g[redo]))
        return out[-1], out[:-1]


def grid_of(model, vg, steps):
    """``(vg (N,) or None, steps (N,))``: each inverter's latest measured V_G (V) and the
    steps from that measurement to the switch step (the envelopes' data; ignored, None,
    when no unit declares an envelope); DispatchError for a bad shape or value, or a unit
    with an envelope and no V_G."""
    n = model.n
    if not any(u.has_envelope for u in model.units):
        return None, np.zeros(n, dtype=np.int64)       # the box: no V_G is used
    if vg is None:
        raise DispatchError('a grid envelope (grid.rate finite) needs every inverter\'s '
                            'measured V_G (vg=)')
    vg = np.asarray(vg, dtype=float)
    st = np.zeros(n, dtype=np.int64) if steps is None else np.asarray(steps)
    if vg.shape != (n,) or st.shape != (n,):
        raise DispatchError(f'vg and steps must have shape ({n},), got {vg.shape} and '
                            f'{st.shape}')
    if not (np.all(np.isfinite(vg)) and np.all(vg > 0)):
        raise DispatchError('every measured V_G must be a finite voltage > 0 V')
    if st.dtype.kind not in 'iu' or np.any(st < 0):
        raise DispatchError('steps to the switch must be integers >= 0')
    return vg, st.astype(np.int64)


def unit_model_kw(model, grid, i) -> dict:
    """The certificate keywords of inverter ``i`` (its :meth:`Unit.model_kw` with its
    measured V_G and steps to the switch from ``grid``, :func:`grid_of`)."""
    vg, st = grid
    return model.units[i].model_kw(None if vg is None else float(vg[i]), int(st[i]))


def model_words(model, names) -> str:
    """``'; certified under: <model>'`` (per inverter when they differ) for a fleet whose
    certificates prove more than the nominal plant in the box model; '' otherwise."""
    units = model.units
    if all(u.uncertainty is None and not u.delay and not u.has_envelope for u in units):
        return ''
    words = [u.describe() for u in units]
    if len(set(words)) == 1:
        return f'; certified under: {words[0]}'
    return '; certified under: ' + '; '.join(f'{n}: {w}' for n, w in zip(names, words))


def steps_to_switch(steps, stamps_ns, *, ts: float, switch_steps: int, lead_s: float,
                    now_ns: int) -> np.ndarray:
    """Per inverter, the steps from its latest measurement (step ``steps[i]``, stamped
    ``stamps_ns[i]``) to the switch step of a commit: each certificate's
    ``steps_since_measurement``, as the admission builds its own.

    With ``switch_steps > 0`` (the lockstep barrier) the common step ``max(steps) +
    switch_steps``; else the switch time ``now + lead_s`` mapped as the admission maps it
    (``inv_admission.reservation``: the first step whose stamp, one per ``ts`` after the
    measurement's, is at or after it): ``ceil((now + lead - stamp) / ts)``, at least 0.
    """
    steps = np.asarray(steps, dtype=np.int64)
    if switch_steps > 0:
        return int(steps.max()) + int(switch_steps) - steps
    ahead = ((int(now_ns) - np.asarray(stamps_ns, dtype=np.int64)) * 1e-9 + float(lead_s)) / ts
    return np.maximum(0, np.ceil(ahead - 1e-9)).astype(np.int64)
