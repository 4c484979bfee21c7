"""The feeder description: which pandapower network, which inverters where, loads, limits.

A feeder file is YAML::

    feeder:
      name: cigre-lv                       # optional label
      network: create_cigre_network_lv     # a function of pandapower.networks (NETWORKS)
      slack_vm_pu: 1.02                    # optional: the external grid's voltage, pu
      limits:
        vm_pu: [0.94, 1.06]                # every bus except the slack's, pu
        line_loading_percent: 100.0        # of each line's max_i_ka
        trafo_loading_percent: 100.0       # of each transformer's sn_mva
        line_max_i_ka: {UG1: 0.36, OH1: 0.31}   # by line std_type or line name, kA
      loads:                               # every load of the network follows a profile
        factor: [0.2, 0.6]                 # the scenarios: each load's P, Q x a factor in this range
        start: 0.4                         # factor at step 0
        sigma: 0.01                        # random-walk step of the factor per grid period
        seed: 7
      inverters:
        - name: inv1                       # the fleet's name of the inverter
          bus: Bus R11                     # bus name (or index) in the network
          p: [0.0, 8000.0]                 # capability box: every P it may take, W (injected)
          q: [-2500.0, 200.0]              # every Q it may take, var (injected)
          units: 1                         # identical inverters behind this one (network x units)
          vg_nominal: 110.0                # V_G = bus vm_pu x vg_nominal, V (Table I)

A network line whose ``max_i_ka`` is the placeholder 1.0 kA (all of CIGRE LV's) must get a
limit from ``line_max_i_ka``. P and Q are injected into the grid (generator convention);
the power flow is balanced three-phase (positive sequence).

Every problem is a :class:`FeederError` with one line naming the file and the key.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

from inv_core.yamlfile import read_yaml

__all__ = ['FeederError', 'FeederInverter', 'LoadProfile', 'Limits', 'Feeder', 'NETWORKS',
           'parse_feeder', 'load_feeder', 'PLACEHOLDER_MAX_I_KA']

#: The pandapower.networks functions a feeder may name (no arguments are passed).
NETWORKS = ('create_cigre_network_lv', 'create_kerber_landnetz_kabel_1',
            'create_kerber_landnetz_kabel_2', 'create_kerber_landnetz_freileitung_1',
            'create_kerber_dorfnetz', 'create_dickert_lv_network')
#: max_i_ka that a benchmark network uses as "not given" (CIGRE LV: every line).
PLACEHOLDER_MAX_I_KA = 1.0
MAX_INVERTERS = 256

_NAME = re.compile(r'^[A-Za-z][A-Za-z0-9_]{0,62}$')
_TOP = ('name', 'network', 'slack_vm_pu', 'limits', 'loads', 'inverters')
_LIMITS = ('vm_pu', 'line_loading_percent', 'trafo_loading_percent', 'line_max_i_ka')
_LOADS = ('factor', 'start', 'sigma', 'seed')
_INV = ('name', 'bus', 'p', 'q', 'units', 'vg_nominal')


class FeederError(ValueError):
    """An invalid feeder description, or a feeder the power flow cannot use (one line)."""


@dataclass(frozen=True)
class FeederInverter:
    """One inverter on the feeder: bus (name or index), capability box (W, var), units,
    nominal V_G (V)."""

    name: str
    bus: object
    p: tuple = (0.0, 8000.0)
    q: tuple = (-2500.0, 200.0)
    units: int = 1
    vg_nominal: float = 110.0


@dataclass(frozen=True)
class LoadProfile:
    """Every load's P and Q times a factor: a seeded reflected random walk in ``factor``.

    factor : (lo, hi), the load scenarios (the bounds hold for any factors in it)
    start : factor at step 0; sigma : step standard deviation; seed : RNG seed.
    """

    factor: tuple = (0.2, 0.6)
    start: float = 0.4
    sigma: float = 0.01
    seed: int = 0


@dataclass(frozen=True)
class Limits:
    """Bus voltage band (pu), line and transformer loading (%), line ampacities (kA)."""

    vm_pu: tuple = (0.94, 1.06)
    line_loading_percent: float = 100.0
    trafo_loading_percent: float = 100.0
    line_max_i_ka: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Feeder:
    """A validated feeder description (the network is built by :mod:`inv_feeder.network`)."""

    network: str
    inverters: tuple
    limits: Limits = field(default_factory=Limits)
    loads: LoadProfile = field(default_factory=LoadProfile)
    slack_vm_pu: float | None = None
    name: str = 'feeder'

    @property
    def names(self) -> tuple:
        return tuple(i.name for i in self.inverters)


def _number(where, v, lo=-math.inf, hi=math.inf, unit=''):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise FeederError(f'{where} must be a finite number{f" ({unit})" if unit else ""}, '
                          f'got {v!r}')
    if not lo <= v <= hi:
        raise FeederError(f'{where} = {v!r} must be in [{lo:g}, {hi:g}]{f" {unit}" if unit else ""}')
    return float(v)


def _range(where, v, lo, hi, unit):
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise FeederError(f'{where} must be [low, high] ({unit}), got {v!r}')
    a, b = (_number(where, x, lo, hi, unit) for x in v)
    if not a <= b:
        raise FeederError(f'{where} = [{a:g}, {b:g}] must have low <= high')
    return (a, b)


def _mapping(where, v, known):
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise FeederError(f'{where} must be a mapping, got {v!r}')
    extra = [k for k in v if k not in known]
    if extra:
        raise FeederError(f'{where}: unknown key {extra[0]!r} (known: {", ".join(known)})')
    return v


def _limits(where, d) -> Limits:
    d = _mapping(where, d, _LIMITS)
    vm = _range(f'{where}.vm_pu', d.get('vm_pu', [0.94, 1.06]), 0.5, 1.5, 'pu')
    if vm[0] == vm[1]:
        raise FeederError(f'{where}.vm_pu must be a band, got {list(vm)}')
    ll = _number(f'{where}.line_loading_percent', d.get('line_loading_percent', 100.0),
                 1.0, 1000.0, '%')
    tl = _number(f'{where}.trafo_loading_percent', d.get('trafo_loading_percent', 100.0),
                 1.0, 1000.0, '%')
    amps = d.get('line_max_i_ka', {}) or {}
    if not isinstance(amps, dict):
        raise FeederError(f'{where}.line_max_i_ka must map a line std_type or name to kA, '
                          f'got {amps!r}')
    out = {}
    for k, v in amps.items():
        if not isinstance(k, str):
            raise FeederError(f'{where}.line_max_i_ka: key {k!r} must be a std_type or line name')
        out[k] = _number(f'{where}.line_max_i_ka.{k}', v, 1e-4, 100.0, 'kA')
    return Limits(vm, ll, tl, out)


def _loads(where, d) -> LoadProfile:
    d = _mapping(where, d, _LOADS)
    f = _range(f'{where}.factor', d.get('factor', [0.2, 0.6]), 0.0, 10.0, 'x nominal')
    start = _number(f'{where}.start', d.get('start', 0.5 * (f[0] + f[1])), f[0], f[1],
                    'x nominal')
    sigma = _number(f'{where}.sigma', d.get('sigma', 0.01), 0.0, 1.0, 'x nominal per period')
    seed = d.get('seed', 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 63:
        raise FeederError(f'{where}.seed must be an integer in [0, 2^63), got {seed!r}')
    return LoadProfile(f, start, sigma, seed)


def _inverter(where, d) -> FeederInverter:
    if not isinstance(d, dict):
        raise FeederError(f'{where} must be a mapping with name and bus, got {d!r}')
    _mapping(where, d, _INV)
    name = d.get('name')
    if not isinstance(name, str) or not _NAME.match(name):
        raise FeederError(f'{where}.name must be a ROS name token (a letter, then letters, '
                          f'digits or _), got {name!r}')
    where = f'{where} ({name})'
    bus = d.get('bus')
    if isinstance(bus, bool) or not isinstance(bus, (str, int)) or bus == '':
        raise FeederError(f'{where}.bus must be a bus name or index of the network, got {bus!r}')
    p = _range(f'{where}.p', d.get('p', [0.0, 8000.0]), -1e7, 1e7, 'W')
    q = _range(f'{where}.q', d.get('q', [-2500.0, 200.0]), -1e7, 1e7, 'var')
    units = d.get('units', 1)
    if isinstance(units, bool) or not isinstance(units, int) or not 1 <= units <= 10000:
        raise FeederError(f'{where}.units must be an integer in [1, 10000], got {units!r}')
    vgn = _number(f'{where}.vg_nominal', d.get('vg_nominal', 110.0), 1.0, 1e6, 'V')
    return FeederInverter(name, bus, p, q, units, vgn)


def parse_feeder(data, source: str = 'feeder') -> Feeder:
    """A :class:`Feeder` from parsed YAML (``{'feeder': {...}}``); FeederError if invalid.

    The network name and the buses are checked against the network by
    :func:`inv_feeder.network.build` (it needs pandapower); this checks the file alone.
    """
    if not isinstance(data, dict) or set(data) != {'feeder'}:
        raise FeederError(f'{source}: the document must be one mapping with the key "feeder", '
                          f'got {list(data) if isinstance(data, dict) else type(data).__name__}')
    top = _mapping(f'{source}: feeder', data['feeder'], _TOP)
    name = top.get('name', 'feeder')
    if not isinstance(name, str) or not name or len(name) > 100:
        raise FeederError(f'{source}: feeder.name must be a non-empty string, got {name!r}')
    network = top.get('network')
    if network not in NETWORKS:
        raise FeederError(f'{source}: feeder.network {network!r} is not one of: '
                          f'{", ".join(NETWORKS)}')
    slack = top.get('slack_vm_pu')
    if slack is not None:
        slack = _number(f'{source}: feeder.slack_vm_pu', slack, 0.8, 1.2, 'pu')
    limits = _limits(f'{source}: feeder.limits', top.get('limits'))
    loads = _loads(f'{source}: feeder.loads', top.get('loads'))
    invs = top.get('inverters')
    if not isinstance(invs, list) or not invs:
        raise FeederError(f'{source}: feeder.inverters must be a non-empty list, got {invs!r}')
    if len(invs) > MAX_INVERTERS:
        raise FeederError(f'{source}: feeder.inverters has {len(invs)} entries, at most '
                          f'{MAX_INVERTERS}')
    out, seen = [], {}
    for i, d in enumerate(invs):
        inv = _inverter(f'{source}: feeder.inverters[{i}]', d)
        if inv.name in seen:
            raise FeederError(f'{source}: feeder.inverters[{i}]: duplicate name {inv.name!r} '
                              f'(also inverters[{seen[inv.name]}])')
        seen[inv.name] = i
        out.append(inv)
    return Feeder(network, tuple(out), limits, loads, slack, name)


def load_feeder(path) -> Feeder:
    """Read and validate a feeder YAML file; FeederError (one line) if unreadable or invalid."""
    return parse_feeder(read_yaml(path, FeederError), str(path))
