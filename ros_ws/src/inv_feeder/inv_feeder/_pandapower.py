"""Everything this package takes from pandapower, fenced in one file (pinned 3.5.6).

Public API: ``pandapower.networks`` constructors, ``runpp``, ``runopp`` and the result
tables. Internal (may change on upgrade): the solved case ``net._ppc['internal']`` (bus
admittance matrix ``Ybus``, branch matrices ``Yf``/``Yt``, ``branch``, ``bus``, ``ref``,
``baseMVA``) and ``net._pd2ppc_lookups`` (pandapower bus / branch -> case index).
:func:`inv_feeder.network.build` checks at every build that its own power flow on these
matrices reproduces ``runpp``'s voltages, so a changed internal fails loudly there.
"""

from __future__ import annotations

import warnings

import numpy as np

__all__ = ['PINNED', 'version', 'make_network', 'run_pf', 'case_arrays', 'run_opf', 'poly_cost']

PINNED = '3.5.6'


def _pp():
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        import pandapower
        import pandapower.networks  # noqa: F401
    return pandapower


def version() -> str:
    return _pp().__version__


def make_network(name: str):
    """A fresh pandapower net from ``pandapower.networks.<name>()``."""
    pp = _pp()
    return getattr(pp.networks, name)()


def run_pf(net) -> None:
    """Newton-Raphson power flow (pandapower's automatic start, balanced positive sequence); raises
    ``RuntimeError`` if it does not converge."""
    pp = _pp()
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        try:
            pp.runpp(net, numba=False, init='auto', calculate_voltage_angles=True, max_iteration=30)
        except pp.LoadflowNotConverged as exc:
            raise RuntimeError(f'pandapower runpp did not converge: {exc}') from None


def case_arrays(net) -> dict:
    """The solved case as plain arrays (call after :func:`run_pf`).

    Keys: ``Y`` (n, n) complex dense bus admittance (pu on ``base_mva``), ``Yf``, ``Yt``
    (branches, n), ``f_bus``, ``t_bus`` (branches,), ``base_kv`` (n,), ``ref`` (slack
    index), ``V`` (n,) the solved voltages, ``bus_of`` (pandapower bus index -> case
    index, dict), ``line_rows``, ``trafo_rows`` (case branch range of each table).
    """
    ppci = net._ppc['internal']
    lk = net._pd2ppc_lookups
    ref = np.asarray(ppci['ref']).ravel()
    if ref.size != 1:
        raise RuntimeError(f'the case has {ref.size} slack buses; one external grid is modelled')
    bus_lookup = np.asarray(lk['bus'])
    bus_of = {int(b): int(bus_lookup[b]) for b in net.bus.index}
    br = lk['branch']
    branch = ppci['branch']
    return {
        'Y': np.asarray(ppci['Ybus'].todense(), dtype=complex),
        'Yf': np.asarray(ppci['Yf'].todense(), dtype=complex),
        'Yt': np.asarray(ppci['Yt'].todense(), dtype=complex),
        'f_bus': branch[:, 0].real.astype(int),
        't_bus': branch[:, 1].real.astype(int),
        'base_kv': ppci['bus'][:, 9].real.astype(float),
        'base_mva': float(ppci['baseMVA']),
        'ref': int(ref[0]),
        'V': np.asarray(ppci['V'], dtype=complex).ravel(),
        'bus_of': bus_of,
        'line_rows': tuple(br.get('line', (0, 0))),
        'trafo_rows': tuple(br.get('trafo', (0, 0))),
    }


def run_opf(net) -> bool:
    """pandapower's AC OPF (PIPS interior point); True if it converged."""
    pp = _pp()
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        try:
            pp.runopp(net, numba=False, calculate_voltage_angles=True, init='pf')
        except pp.OPFNotConverged:
            return False
    return True


def poly_cost(net, index: int, element: str, cp1_per_mw: float) -> None:
    """A linear OPF cost (per MW) on one element."""
    _pp().create_poly_cost(net, index, element, cp1_eur_per_mw=cp1_per_mw)
