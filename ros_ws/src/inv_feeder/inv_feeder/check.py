"""The network check of a fleet dispatch, the feeder-aware dispatch, the OPF anchor.

:func:`check_dispatch` proves, for fixed inverter setpoints and every load factor in the
profile's range, that every bus (except the slack) is within the voltage band and every
line and transformer within its loading limit: the enclosure of :mod:`inv_feeder.bounds`
with the inverters' boxes shrunk to the shares gives bus voltage bounds and branch current
bounds (:func:`inv_feeder.bounds.branch_current_bounds`). A refusal names the binding bus,
line or transformer and by how much.

:func:`feeder_dispatch` wraps a certified split (a callable: the fleet's
``inv_fleet.dispatch.dispatch`` in practice, so this package imports nothing of the suite):
a total is committed only if its split is certified *and* passes the network check;
otherwise the largest total on the segment from the fleet's current total toward the
request that passes both (bisection), with the binding element at the request.

:func:`opf_max_total` is the anchor: pandapower's AC OPF (``runopp``) maximising the fleet's
total P within every capability box, bus band and loading limit, at given load factors -
no transient limit of any inverter.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass

import numpy as np

from inv_feeder import _pandapower as ppw
from inv_feeder.bounds import box_generators, branch_current_bounds, enclosure
from inv_feeder.feeder import FeederError
from inv_feeder.network import FeederNetwork

__all__ = ['NetworkCheck', 'check_dispatch', 'FeederDispatch', 'feeder_dispatch',
           'opf_max_total']


@dataclass(frozen=True)
class NetworkCheck:
    """Result of :func:`check_dispatch`.

    ok : every limit holds for every load factor in the range
    binding : the element with the smallest margin, e.g. ``'bus Bus R11'``
    margin : its margin (pu for a bus, percent points for a branch; < 0: violated)
    violations : one text per violated element
    vm_lo, vm_hi : (n,) bus voltage bounds (pu); line_max, trafo_max : loading bounds (%)
    """

    ok: bool
    binding: str
    margin: float
    violations: tuple
    vm_lo: np.ndarray
    vm_hi: np.ndarray
    line_max: np.ndarray
    trafo_max: np.ndarray

    @property
    def reason(self) -> str:
        if self.ok:
            return f'network ok (closest: {self.binding}, margin {self.margin:.4g})'
        return 'network: ' + '; '.join(self.violations[:3]) + (
            f' (and {len(self.violations) - 3} more)' if len(self.violations) > 3 else '')


def check_dispatch(fn: FeederNetwork, shares, factor_box=None) -> NetworkCheck:
    """Check the shares ``(N, 2)`` (W, var per inverter, before units) against every limit
    of the feeder for every load factor in ``factor_box`` (default: the profile's range).

    Raises FeederError for a shares array of the wrong shape or non-finite values, or a
    box the enclosure cannot close (:class:`inv_feeder.bounds.BoundError`).
    """
    try:
        sh = np.asarray(shares, dtype=float)
    except (TypeError, ValueError):
        raise FeederError(f'shares must be {fn.inv_bus.size} finite [P, Q] pairs') from None
    if sh.shape != (fn.inv_bus.size, 2) or not np.all(np.isfinite(sh)):
        raise FeederError(f'shares must be {fn.inv_bus.size} finite [P, Q] pairs, got shape '
                          f'{sh.shape}')
    s_c, g = box_generators(fn, np.repeat(sh[:, :, None], 2, axis=2), factor_box)
    enc = enclosure(fn, s_c, g)
    i_f, i_t = branch_current_bounds(fn, enc)
    lr, tr = fn.line_rows, fn.trafo_rows
    line = 100.0 * np.maximum(i_f[lr], i_t[lr]) / fn.line_rating_ka
    trafo = 100.0 * np.maximum(i_f[tr] / fn.trafo_rating_hv, i_t[tr] / fn.trafo_rating_lv)
    lim = fn.feeder.limits
    items = []                                    # (margin, name, text)
    for k in fn.others:
        name = f'bus {fn.bus_name[int(k)]}'
        lo, hi = enc.vm_lo[k], enc.vm_hi[k]
        m_lo, m_hi = lo - lim.vm_pu[0], lim.vm_pu[1] - hi
        if m_lo <= m_hi:
            items.append((m_lo, name, f'{name} may reach {lo:.4f} pu < {lim.vm_pu[0]:g}'))
        else:
            items.append((m_hi, name, f'{name} may reach {hi:.4f} pu > {lim.vm_pu[1]:g}'))
    for nm, v in zip(fn.line_names, line):
        items.append((lim.line_loading_percent - v, f'line {nm}',
                      f'line {nm} may reach {v:.1f} % > {lim.line_loading_percent:g} %'))
    for nm, v in zip(fn.trafo_names, trafo):
        items.append((lim.trafo_loading_percent - v, f'transformer {nm}',
                      f'transformer {nm} may reach {v:.1f} % > {lim.trafo_loading_percent:g} %'))
    # compare bus margins (pu) and branch margins (%) on one scale: pu x 100 vs % / 10
    def scaled(it):
        m, name, _ = it
        return m * 100.0 if name.startswith('bus') else m / 10.0
    items.sort(key=scaled)
    bad = tuple(t for m, _, t in items if m < 0.0)
    m, name, _ = items[0]
    return NetworkCheck(not bad, name, float(m), bad, enc.vm_lo, enc.vm_hi, line, trafo)


@dataclass(frozen=True)
class FeederDispatch:
    """Answer of :func:`feeder_dispatch`: achievable, total (W, var), alpha on the segment,
    shares (N, 2) or None, the network check of the shares, the reason (naming the binding
    bus, line, transformer or inverter), compute time (s), trials."""

    achievable: bool
    total: tuple
    alpha: float
    shares: np.ndarray | None
    check: NetworkCheck | None
    reason: str
    compute_time_s: float
    trials: int


def feeder_dispatch(fn: FeederNetwork, certified, total, current, *, bisect_steps: int = 8,
                    factor_box=None) -> FeederDispatch:
    """A split of ``total`` whose every share is certified and whose power flow keeps every
    limit (or the largest such total toward it).

    Parameters
    ----------
    certified : callable
        ``certified(total) -> (shares (N, 2) or None, reached (2,), reason)``: the fleet's
        certified split of ``total`` or, when that is not certified, of the largest
        certified total ``reached`` on the segment from ``current`` toward it (every share
        certified under the feeder's V_G bounds). ``inv_fleet.dispatch.dispatch`` is one.
    total, current : array_like (2,)
        Requested total and the fleet's current total, W and var.
    bisect_steps : int
        Bisection steps on the segment from ``current`` to the certified total when the
        network refuses it.
    factor_box : (lo, hi), optional
        Load factors the network check covers (default: the profile's range).
    """
    t0 = time.perf_counter()
    try:
        total = np.asarray(total, dtype=float).reshape(2)
        current = np.asarray(current, dtype=float).reshape(2)
    except (TypeError, ValueError):
        raise FeederError('total and current must be [P, Q] pairs of real numbers') from None
    if not (np.all(np.isfinite(total)) and np.all(np.isfinite(current))):
        raise FeederError('total and current must be finite')
    trials = 1
    shares, reached, why = certified(total)
    if shares is None:
        return FeederDispatch(False, tuple(map(float, current)), 0.0, None, None,
                              f'not achievable: no certified split even at the current total '
                              f'(certificate: {why})', time.perf_counter() - t0, trials)
    reached = np.asarray(reached, dtype=float)
    span = total - current
    norm = float(span @ span)
    alpha_c = float((reached - current) @ span / norm) if norm > 0.0 else 1.0
    chk = check_dispatch(fn, shares, factor_box)
    if chk.ok:
        ok = alpha_c >= 1.0
        text = (f'achievable: every share certified; {chk.reason}' if ok else
                f'not achievable: the largest certified total toward the request is '
                f'[{reached[0]:.1f} W, {reached[1]:.1f} var] ({100 * alpha_c:.1f} %), the '
                f'network allows it ({chk.reason}); binding: certificate: {why}')
        return FeederDispatch(ok, tuple(map(float, reached)), min(alpha_c, 1.0), shares, chk,
                              text, time.perf_counter() - t0, trials)
    binding = chk.reason

    def passes(tot):
        nonlocal trials
        trials += 1
        s, r, _ = certified(tot)
        if s is None or not np.allclose(r, tot, rtol=0.0, atol=1e-6):
            return None
        c = check_dispatch(fn, s, factor_box)
        return (s, c) if c.ok else None

    best = passes(current)
    lo, hi = 0.0, 1.0
    for _ in range(int(bisect_steps) if best is not None else 0):
        mid = 0.5 * (lo + hi)
        got = passes(current + mid * (reached - current))
        if got is not None:
            lo, best = mid, got
        else:
            hi = mid
    if best is None:
        return FeederDispatch(False, tuple(map(float, current)), 0.0, None, chk,
                              f'not achievable even at the current total: {binding}',
                              time.perf_counter() - t0, trials)
    tot = current + lo * (reached - current)
    alpha = lo * alpha_c
    return FeederDispatch(False, tuple(map(float, tot)), alpha, best[0], best[1],
                          f'not achievable: the largest total toward the request passing '
                          f'certificate and network is [{tot[0]:.1f} W, {tot[1]:.1f} var] '
                          f'({100 * alpha:.1f} %); binding: {binding}',
                          time.perf_counter() - t0, trials)


def opf_max_total(fn: FeederNetwork, factors) -> dict:
    """The OPF anchor: pandapower ``runopp`` maximising ``sum_k P_k`` (each inverter's P,
    before units) over the capability boxes (Q free in its box), every bus in the band,
    every line and transformer within its loading, loads at ``factors``.

    Returns ``{'converged': bool, 'total_p': W, 'p': (N,) W, 'q': (N,) var}``.
    """
    import pandas as pd
    try:
        f = np.broadcast_to(np.asarray(factors, dtype=float), (len(fn.net.load),))
    except (TypeError, ValueError):
        raise FeederError('load factors must be a number or one per load') from None
    if not np.all(np.isfinite(f)) or np.any(f < 0.0):
        raise FeederError('load factors must be finite and >= 0')
    net = copy.deepcopy(fn.net)
    net.load['scaling'] = net.load['scaling'].to_numpy(float) * f
    lim = fn.feeder.limits
    net.bus['min_vm_pu'] = lim.vm_pu[0]
    net.bus['max_vm_pu'] = lim.vm_pu[1]
    net.line['max_loading_percent'] = lim.line_loading_percent
    net.trafo['max_loading_percent'] = lim.trafo_loading_percent
    pd_bus = {}
    for b in net.bus.index:
        pd_bus.setdefault(fn.bus_of[b], b)
    # the slack bus is free: pandapower's OPF limits it like any other bus
    net.bus.loc[net.ext_grid.bus, ['min_vm_pu', 'max_vm_pu']] = [0.0, 2.0]
    rows = []
    for inv, k in zip(fn.feeder.inverters, fn.inv_bus):
        u = inv.units / 1e6
        rows.append({'name': inv.name, 'bus': pd_bus[int(k)], 'p_mw': inv.p[0] * u,
                     'q_mvar': 0.0, 'scaling': 1.0, 'in_service': True, 'controllable': True,
                     'min_p_mw': inv.p[0] * u, 'max_p_mw': inv.p[1] * u,
                     'min_q_mvar': inv.q[0] * u, 'max_q_mvar': inv.q[1] * u})
    first = len(net.sgen)
    net.sgen = pd.concat([net.sgen, pd.DataFrame(rows)], ignore_index=True)
    net.sgen['controllable'] = net.sgen['controllable'].fillna(False).astype(bool)
    for i, inv in enumerate(fn.feeder.inverters):
        ppw.poly_cost(net, first + i, 'sgen', -1.0 / inv.units)
    for e in net.ext_grid.index:
        ppw.poly_cost(net, e, 'ext_grid', 0.0)
    ok = ppw.run_opf(net)
    if not ok:
        return {'converged': False, 'total_p': float('nan'), 'p': None, 'q': None}
    res = net.res_sgen.iloc[first:]
    units = np.array([i.units for i in fn.feeder.inverters], float)
    p = res.p_mw.to_numpy(float) * 1e6 / units
    q = res.q_mvar.to_numpy(float) * 1e6 / units
    return {'converged': True, 'total_p': float(p.sum()), 'p': p, 'q': q}
