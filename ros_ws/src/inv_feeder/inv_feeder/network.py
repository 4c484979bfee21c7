"""The feeder's network and its power flow (balanced three-phase, positive sequence).

:func:`build` makes the pandapower net a :class:`inv_feeder.feeder.Feeder` names, sets its
line ampacities and slack voltage, checks every inverter's bus, solves it once with
pandapower and takes the bus admittance matrix ``Y`` of that case. The power flow of this
package is then the Z-bus fixed point on ``Y`` (slack ``0``, the others ``L``)::

    V_L = w + Z conj(s_L / V_L),   Z = Y_LL^-1,   w = -Z Y_L0 V_0

with ``s`` the complex power injected at each bus (pu on ``base_mva``; constant-power loads
negative, inverters positive), iterated to ``1e-12`` pu, vectorised over scenarios. It is
the same equation the bounds of :mod:`inv_feeder.bounds` enclose; :func:`build` checks that
it reproduces pandapower's Newton-Raphson solution of the case (to 1e-8 pu), and
:func:`pandapower_flow` recomputes any operating point with pandapower itself (the
independent check the tests and the demo's verification use).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from inv_feeder import _pandapower as ppw
from inv_feeder.feeder import PLACEHOLDER_MAX_I_KA, Feeder, FeederError

__all__ = ['FeederNetwork', 'Flow', 'build', 'pandapower_flow', 'load_factors']

_TOL = 1e-12
_MAX_ITER = 200
_SQRT3 = math.sqrt(3.0)


@dataclass(frozen=True)
class Flow:
    """Solved operating points (B scenarios).

    V : (B, n) complex bus voltages, pu (case bus order)
    vm : (B, n) magnitudes, pu
    line_loading : (B, lines) percent of each line's ampacity
    trafo_loading : (B, trafos) percent of each transformer's rating
    iterations : int
    """

    V: np.ndarray
    vm: np.ndarray
    line_loading: np.ndarray
    trafo_loading: np.ndarray
    iterations: int


class FeederNetwork:
    """The network of a feeder as arrays (see the module docstring); made by :func:`build`."""

    def __init__(self, feeder: Feeder, net, case: dict) -> None:
        self.feeder = feeder
        self.net = net
        self.base_mva = case['base_mva']
        y = case['Y']
        self.n = y.shape[0]
        self.ref = case['ref']
        self.others = np.array([i for i in range(self.n) if i != self.ref])
        yll = y[np.ix_(self.others, self.others)]
        self.Z = np.linalg.inv(yll)
        self.Y = y
        self.v0 = complex(case['V'][self.ref])
        self.w = -self.Z @ (y[self.others, self.ref] * self.v0)
        self.bus_of = case['bus_of']
        self.bus_name = {}
        for b in net.bus.index:
            self.bus_name.setdefault(self.bus_of[b], str(net.bus.at[b, 'name']))
        self.Yf, self.Yt = case['Yf'], case['Yt']
        self.f_bus, self.t_bus = case['f_bus'], case['t_bus']
        base_kv = case['base_kv']
        self.bus_vn_kv = np.asarray(base_kv, dtype=float)            # (n,) nominal, kV (L-L)
        self.i_base_f = self.base_mva / (_SQRT3 * base_kv[self.f_bus])     # kA per pu
        self.i_base_t = self.base_mva / (_SQRT3 * base_kv[self.t_bus])
        lo, hi = case['line_rows']
        self.line_rows = np.arange(lo, hi)
        ln = net.line.loc[net.line.in_service]
        self.line_names = tuple(str(x) for x in ln.name)
        self.line_rating_ka = (ln.max_i_ka * ln.df * ln.parallel).to_numpy(float)
        lo, hi = case['trafo_rows']
        self.trafo_rows = np.arange(lo, hi)
        tr = net.trafo.loc[net.trafo.in_service]
        self.trafo_names = tuple(str(x) for x in tr.name)
        self.trafo_rating_hv = (tr.sn_mva / (_SQRT3 * tr.vn_hv_kv) * tr.parallel).to_numpy(float)
        self.trafo_rating_lv = (tr.sn_mva / (_SQRT3 * tr.vn_lv_kv) * tr.parallel).to_numpy(float)
        ld = net.load.loc[net.load.in_service]
        self.load_bus = np.array([self.bus_of[b] for b in ld.bus], dtype=int)
        self.load_s0 = ((ld.p_mw + 1j * ld.q_mvar) * ld.scaling).to_numpy(complex) / self.base_mva
        self.load_names = tuple(str(x) for x in ld.name)
        sg = net.sgen.loc[net.sgen.in_service.astype(bool)]
        self.fixed_s = np.zeros(self.n, complex)
        for b, p, q, sc in zip(sg.bus, sg.p_mw, sg.q_mvar, sg.scaling):
            self.fixed_s[self.bus_of[b]] += (p + 1j * q) * sc / self.base_mva
        self.inv_bus = np.array([self._bus(i) for i in feeder.inverters], dtype=int)
        self.inv_units = np.array([i.units for i in feeder.inverters], dtype=float)
        self.vg_nominal = np.array([i.vg_nominal for i in feeder.inverters])
        self.p_box = np.array([i.p for i in feeder.inverters])
        self.q_box = np.array([i.q for i in feeder.inverters])

    def _bus(self, inv):
        net = self.net
        if isinstance(inv.bus, str):
            hits = list(net.bus.index[net.bus.name == inv.bus])
            if len(hits) != 1:
                raise FeederError(f'feeder {self.feeder.name}: inverter {inv.name}: bus '
                                  f'{inv.bus!r} {"is not" if not hits else "is not unique"} in '
                                  f'{self.feeder.network} (buses: {_some(net.bus.name)})')
            b = hits[0]
        else:
            if inv.bus not in net.bus.index:
                raise FeederError(f'feeder {self.feeder.name}: inverter {inv.name}: bus index '
                                  f'{inv.bus} is not in {self.feeder.network} '
                                  f'(0..{len(net.bus) - 1})')
            b = inv.bus
        k = self.bus_of[int(b)]
        if k == self.ref:
            raise FeederError(f'feeder {self.feeder.name}: inverter {inv.name}: bus {inv.bus!r} '
                              f'is the slack (external grid) bus')
        return k

    # -- injections ----------------------------------------------------------------------
    def injections(self, pq, factors) -> np.ndarray:
        """Bus injections ``s`` (B, n) complex pu from inverter powers ``pq`` (B, N, 2) or
        (N, 2) in W, var (each inverter's, before ``units``) and load factors (B, loads)
        or (loads,) or a scalar. FeederError for other shapes or non-finite values."""
        n = self.inv_bus.size
        try:
            pq = np.asarray(pq, dtype=float)
            fa = np.asarray(factors, dtype=float)
        except (TypeError, ValueError):
            raise FeederError(f'inverter powers must be real numbers of shape (N={n}, 2) or '
                              f'(B, {n}, 2), load factors real numbers') from None
        if pq.ndim not in (2, 3) or pq.shape[-2:] != (n, 2):
            raise FeederError(f'inverter powers must have shape ({n}, 2) or (B, {n}, 2), got '
                              f'{pq.shape}')
        if not (np.all(np.isfinite(pq)) and np.all(np.isfinite(fa))):
            raise FeederError('inverter powers and load factors must be finite')
        try:
            np.broadcast_to(fa, (pq.shape[0] if pq.ndim == 3 else 1, self.load_bus.size))
        except ValueError:
            raise FeederError(f'load factors must broadcast to (B, loads={self.load_bus.size}), '
                              f'got shape {fa.shape}') from None
        batch = pq.ndim == 3
        pq = pq.reshape((-1,) + pq.shape[-2:])
        f = np.broadcast_to(np.asarray(factors, dtype=float),
                            (pq.shape[0], self.load_bus.size)) if self.load_bus.size else None
        s = np.tile(self.fixed_s, (pq.shape[0], 1))
        g = (pq[..., 0] + 1j * pq[..., 1]) * self.inv_units / (1e6 * self.base_mva)
        np.add.at(s, (slice(None), self.inv_bus), g)
        if f is not None:
            np.add.at(s, (slice(None), self.load_bus), -f * self.load_s0)
        return s if batch else s[0]

    # -- power flow ----------------------------------------------------------------------
    def solve(self, s) -> Flow:
        """Power flow at injections ``s`` ((n,) or (B, n) complex pu); FeederError if the
        fixed point does not converge (no operating point near nominal: collapse), or for
        a shape other than (n,) / (B, n) or non-finite values."""
        try:
            s = np.atleast_2d(np.asarray(s, dtype=complex))
        except (TypeError, ValueError):
            raise FeederError('injections must be complex numbers of shape (n,) or (B, n)') from None
        if s.ndim != 2 or s.shape[1] != self.n or not np.all(np.isfinite(s)):
            raise FeederError(f'injections must be finite, of shape ({self.n},) or (B, {self.n}), '
                              f'got {s.shape}')
        sl = s[:, self.others]
        v = np.tile(self.w, (s.shape[0], 1))
        zt = self.Z.T
        for it in range(1, _MAX_ITER + 1):
            vn = self.w + np.conj(sl / v) @ zt
            d = float(np.max(np.abs(vn - v)))
            v = vn
            if not np.all(np.isfinite(v)):
                break
            if d < _TOL:
                break
        else:
            it = _MAX_ITER
        if not (np.all(np.isfinite(v)) and d < 1e-9):
            raise FeederError(f'feeder {self.feeder.name}: the power flow does not converge '
                              f'(step {d:.2e} pu after {it} iterations): no operating point '
                              f'near nominal at these injections')
        V = np.empty((s.shape[0], self.n), complex)
        V[:, self.ref] = self.v0
        V[:, self.others] = v
        return self._flow(V, it)

    def _flow(self, V, it) -> Flow:
        i_f = np.abs(V @ self.Yf.T) * self.i_base_f
        i_t = np.abs(V @ self.Yt.T) * self.i_base_t
        lr, tr = self.line_rows, self.trafo_rows
        line = 100.0 * np.maximum(i_f[:, lr], i_t[:, lr]) / self.line_rating_ka
        trafo = 100.0 * np.maximum(i_f[:, tr] / self.trafo_rating_hv,
                                   i_t[:, tr] / self.trafo_rating_lv)
        return Flow(V, np.abs(V), line, trafo, it)

    def inverter_vg(self, flow: Flow) -> np.ndarray:
        """(B, N) each inverter's V_G = |V_bus| (pu) x its nominal V_G (V)."""
        return flow.vm[:, self.inv_bus] * self.vg_nominal


def _some(names, k=6):
    names = [str(x) for x in names]
    return ', '.join(names[:k]) + (f', ... ({len(names)})' if len(names) > k else '')


def _apply(feeder: Feeder, net) -> None:
    """Slack voltage and line ampacities of the feeder file into ``net``."""
    if feeder.slack_vm_pu is not None:
        net.ext_grid['vm_pu'] = feeder.slack_vm_pu
    amps = feeder.limits.line_max_i_ka
    known = set(net.line.std_type.astype(str)) | set(net.line.name.astype(str))
    for k in amps:
        if k not in known:
            raise FeederError(f'feeder {feeder.name}: limits.line_max_i_ka: {k!r} is neither a '
                              f'line std_type nor a line name of {feeder.network}')
    for idx in net.line.index:
        name, typ = str(net.line.at[idx, 'name']), str(net.line.at[idx, 'std_type'])
        if name in amps:
            net.line.at[idx, 'max_i_ka'] = amps[name]
        elif typ in amps:
            net.line.at[idx, 'max_i_ka'] = amps[typ]
        elif net.line.at[idx, 'max_i_ka'] == PLACEHOLDER_MAX_I_KA:
            raise FeederError(f'feeder {feeder.name}: line {name!r} ({typ}) carries the '
                              f'placeholder max_i_ka = {PLACEHOLDER_MAX_I_KA} kA of '
                              f'{feeder.network}; set limits.line_max_i_ka.{typ}')


def _check_supported(feeder: Feeder, net) -> None:
    where = f'feeder {feeder.name} ({feeder.network})'
    if len(net.ext_grid.loc[net.ext_grid.in_service]) != 1:
        raise FeederError(f'{where}: one external grid is modelled, the network has '
                          f'{len(net.ext_grid)}')
    for table in ('gen', 'storage', 'ward', 'xward', 'dcline', 'impedance', 'trafo3w'):
        if table in net and len(net[table]):
            raise FeederError(f'{where}: elements of type {table!r} are not modelled')
    ld = net.load
    for col in ('const_z_p_percent', 'const_i_p_percent', 'const_z_q_percent',
                'const_i_q_percent', 'const_z_percent', 'const_i_percent'):
        if col in ld and np.any(np.asarray(ld[col].fillna(0.0), float) != 0.0):
            raise FeederError(f'{where}: voltage-dependent loads ({col}) are not modelled; '
                              f'constant-power loads only')


def build(feeder: Feeder) -> FeederNetwork:
    """The :class:`FeederNetwork` of ``feeder``; FeederError (one line) on a bus that is not
    in the network, a placeholder ampacity left, an unsupported element, or a pandapower
    whose internals no longer give this package's power flow."""
    if not isinstance(feeder, Feeder):
        raise FeederError(f'build needs an inv_feeder.Feeder, got {type(feeder).__name__}')
    net = ppw.make_network(feeder.network)
    _check_supported(feeder, net)
    _apply(feeder, net)
    try:
        ppw.run_pf(net)
    except RuntimeError as exc:
        raise FeederError(f'feeder {feeder.name}: nominal case: {exc}') from None
    case = ppw.case_arrays(net)
    fn = FeederNetwork(feeder, net, case)
    zero = np.zeros((len(feeder.inverters), 2))
    mine = fn.solve(fn.injections(zero, 1.0))
    err = float(np.max(np.abs(mine.V[0] - case['V'])))
    if not err < 1e-8:
        raise FeederError(f'feeder {feeder.name}: this package\'s power flow differs from '
                          f'pandapower {ppw.version()} by {err:.2e} pu at the nominal case '
                          f'(pinned {ppw.PINNED}: its internals changed)')
    return fn


def pandapower_flow(fn: FeederNetwork, pq, factors) -> dict:
    """Recompute one operating point with pandapower's own Newton-Raphson (independent of
    :meth:`FeederNetwork.solve`): inverters as static generators, loads scaled.

    Returns ``{'vm_pu': {bus name: pu}, 'inverter_vg': (N,) V, 'line_loading': (lines,) %,
    'trafo_loading': (trafos,) %}``. FeederError if it does not converge, or for the
    inputs :meth:`FeederNetwork.injections` refuses (one operating point: ``pq`` (N, 2)).
    """
    fn.injections(pq, factors)
    pq = np.asarray(pq, dtype=float)
    if pq.ndim != 2:
        raise FeederError(f'pandapower_flow recomputes one operating point: pq (N, 2), got '
                          f'{pq.shape}')
    net = copy.deepcopy(fn.net)
    f = np.broadcast_to(np.asarray(factors, dtype=float), (len(net.load),))
    net.load['scaling'] = net.load['scaling'].to_numpy(float) * f
    import pandas as pd
    rows = []
    pd_bus = {}
    for b in net.bus.index:
        pd_bus.setdefault(fn.bus_of[b], b)
    for inv, k, (p, q) in zip(fn.feeder.inverters, fn.inv_bus, pq):
        rows.append({'name': inv.name, 'bus': pd_bus[int(k)], 'p_mw': p * inv.units / 1e6,
                     'q_mvar': q * inv.units / 1e6, 'scaling': 1.0, 'in_service': True})
    net.sgen = pd.concat([net.sgen, pd.DataFrame(rows)], ignore_index=True)
    try:
        ppw.run_pf(net)
    except RuntimeError as exc:
        raise FeederError(f'feeder {fn.feeder.name}: {exc}') from None
    vm = net.res_bus.vm_pu
    invbus = [pd_bus[int(k)] for k in fn.inv_bus]
    return {
        'vm_pu': {str(net.bus.at[b, 'name']): float(vm.at[b]) for b in net.bus.index},
        'inverter_vg': np.array([vm.at[b] for b in invbus]) * fn.vg_nominal,
        'line_loading': net.res_line.loading_percent.to_numpy(float),
        'trafo_loading': net.res_trafo.loading_percent.to_numpy(float),
    }


def load_factors(feeder: Feeder, steps: int, loads: int) -> np.ndarray:
    """(steps, loads) load factors of the seeded profile: independent random walks from
    ``start``, step ``sigma``, reflected into ``factor``."""
    lp = feeder.loads
    lo, hi = lp.factor
    rng = np.random.default_rng(lp.seed)
    out = np.empty((int(steps), int(loads)))
    f = np.full(int(loads), lp.start)
    for k in range(int(steps)):
        out[k] = f
        f = f + lp.sigma * rng.standard_normal(int(loads))
        if hi > lo:
            span = 2.0 * (hi - lo)
            r = np.mod(f - lo, span)
            f = lo + np.where(r > hi - lo, span - r, r)
        else:
            f = np.full(int(loads), lo)
    return out
