"""The fleet description: which inverters, in which namespaces, with what plant (ROS-free).

A fleet file is YAML::

    fleet:
      name: feeder-a            # optional label
      ts: 0.001                 # control period of every inverter, s (default: inv_core.defaults)
      inverters:
        - name: inv1            # the inverter's namespace is /inv1
          plant: {r: 0.12, l: 0.004, vg_min: 105.6, vg_max: 114.4, u_min: 104.5, u_max: 115.5}
          gain: [[0.0288, 0.0937], [0.0978, 0.3207]]   # default: the shipped gain
          hold: [0.0, 0.0]      # setpoint before any admitted one [P, Q], W, var
          x0: [0.0, 0.0]        # simulator initial state [P, Q], W, var
          grid: {kind: random_walk, vg: 110.0, sigma: 0.05, seed: 1}
      model: {control.delay: 1}                  # optional: the loop model of every node
      envelope: {rate: 100.0, measurement_error: 0.0, recovery: 0.5}   # optional

``model`` (optional, for the whole fleet) holds the parameters of the loop model every
inverter's nodes and the dispatcher prove (``inv_core.MODEL_PARAM_SPECS``:
``plant.uncertainty.*`` bounds, 0 meaning that inverter's nominal value, and
``control.delay``; the simulators run that delay); ``envelope`` the declared grid envelope
(``rate`` V/s, ``measurement_error`` V, ``recovery`` s: the admission nodes', controllers'
and dispatcher's ``grid.*``; the simulators' profiles honour the rate). ``control.delay:
1`` needs a finite ``envelope.rate``, as every node refuses it otherwise.

Every ``plant`` field defaults to paper Table I (:class:`inv_core.PlantParams`);
``grid`` holds the simulator's ``grid.*`` parameters (names and types as in
``inv_sim``'s parameter table; their values are validated again by the
simulator when it starts). The fleet file, not DDS discovery, says who is in
the fleet.

Every problem is a :class:`FleetError` with one line naming the file, the
inverter and the key.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field


from inv_core import MODEL_PARAM_SPECS, PlantParams, check_gain, loop_model_from
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_core.yamlfile import read_yaml

__all__ = ['FleetError', 'InverterSpec', 'Fleet', 'parse_fleet', 'load_fleet', 'RESERVED_NAMES',
           'GRID_KEYS', 'MAX_INVERTERS', 'MODEL_KEYS', 'ENVELOPE_KEYS', 'node_model_params']

#: Names an inverter may not take (the dispatcher's namespace, the single suite's).
RESERVED_NAMES = ('fleet', 'admission', 'inverter', 'rosout', 'parameter_events')

#: The simulator's grid.* parameters and their types (inv_sim.sim_node's table).
GRID_KEYS = {
    'kind': str, 'vg': float, 'vg2': float, 'at_step': int, 'end_step': int,
    'amplitude': float, 'frequency': float, 'sigma': float, 'seed': int, 'period': int,
    'hold': str,
}
_GRID_KINDS = ('constant', 'step', 'ramp', 'sine', 'random_walk', 'bang_bang', 'feeder')

#: Largest fleet a file may describe.
MAX_INVERTERS = 256

_NAME = re.compile(r'^[A-Za-z][A-Za-z0-9_]{0,62}$')
_TOP_KEYS = ('name', 'ts', 'inverters', 'model', 'envelope')
#: The keys of a fleet's ``model`` (the loop-model parameters every node declares).
MODEL_KEYS = tuple(s.name for s in MODEL_PARAM_SPECS)
#: The keys of a fleet's ``envelope`` (the nodes' ``grid.<key>``).
ENVELOPE_KEYS = ('rate', 'measurement_error', 'recovery')
_INV_KEYS = ('name', 'plant', 'gain', 'hold', 'x0', 'grid')
_PLANT_KEYS = tuple(PlantParams().as_dict())
#: |P|, |Q| above this are typos, not setpoints (W, var).
_MAX_POWER = 1e7


class FleetError(ValueError):
    """An invalid fleet description (one line: where and what)."""


@dataclass(frozen=True)
class InverterSpec:
    """One inverter of the fleet.

    Attributes
    ----------
    name : str
        ROS name token; the inverter's namespace is ``'/' + name``.
    params : PlantParams
    gain : tuple of 4 float
        K, row-major (V^2 per W).
    hold : tuple of 2 float
        Setpoint before any admitted one, [P, Q] (W, var).
    x0 : tuple of 2 float
        Simulator initial state, [P, Q] (W, var).
    grid : dict
        The simulator's ``grid.*`` parameters (without the prefix).
    """

    name: str
    params: PlantParams = field(default_factory=PlantParams)
    gain: tuple = DEFAULT_GAIN
    hold: tuple = (0.0, 0.0)
    x0: tuple = (0.0, 0.0)
    grid: dict = field(default_factory=dict)

    @property
    def namespace(self) -> str:
        """``'/' + name``."""
        return '/' + self.name


@dataclass(frozen=True)
class Fleet:
    """A validated fleet: inverters in file order, a common control period ``ts`` (s)."""

    inverters: tuple
    ts: float = DEFAULT_TS
    name: str = 'fleet'
    #: the loop model every node proves ({parameter name: value}; empty: nominal, no delay)
    model: dict = field(default_factory=dict)
    #: the declared grid envelope ({rate V/s, measurement_error V, recovery s}; empty: box)
    envelope: dict = field(default_factory=dict)

    @property
    def delay(self) -> int:
        """Periods of computation delay of every inverter's loop (``model``)."""
        return int(self.model.get('control.delay', 0))

    def __len__(self) -> int:
        return len(self.inverters)

    @property
    def names(self) -> tuple:
        return tuple(s.name for s in self.inverters)

    def get(self, name: str) -> InverterSpec:
        """The inverter called ``name`` (KeyError if none)."""
        for s in self.inverters:
            if s.name == name:
                return s
        raise KeyError(name)


def _number(where, v, unit=''):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise FleetError(f'{where} must be a finite number{f" ({unit})" if unit else ""}, '
                         f'got {v!r}')
    return float(v)


def _pair(where, v, unit):
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise FleetError(f'{where} must be [P, Q] ({unit}), got {v!r}')
    out = tuple(_number(where, x, unit) for x in v)
    if max(abs(x) for x in out) > _MAX_POWER:
        raise FleetError(f'{where} = {list(out)} is implausible (|P|, |Q| <= {_MAX_POWER:g})')
    return out


def _unknown(where, got: dict, known) -> None:
    extra = [k for k in got if k not in known]
    if extra:
        raise FleetError(f'{where}: unknown key {extra[0]!r} (known: {", ".join(known)})')


def _grid(where, g, params: PlantParams) -> dict:
    if g is None:
        return {}
    if not isinstance(g, dict):
        raise FleetError(f'{where} must be a mapping of grid.* parameters, got {g!r}')
    _unknown(where, g, tuple(GRID_KEYS))
    out = {}
    for k, v in g.items():
        t = GRID_KEYS[k]
        if t is str:
            if not isinstance(v, str):
                raise FleetError(f'{where}.{k} must be a string, got {v!r}')
        elif t is int:
            if isinstance(v, bool) or not isinstance(v, int) or v < 0 or v > 2 ** 62:
                raise FleetError(f'{where}.{k} must be an integer in [0, 2^62], got {v!r}')
        else:
            v = _number(f'{where}.{k}', v)
        out[k] = v
    if 'kind' in out and out['kind'] not in _GRID_KINDS:
        raise FleetError(f'{where}.kind {out["kind"]!r} is unknown (one of: '
                         f'{", ".join(_GRID_KINDS)})')
    for k in ('vg', 'vg2'):
        if k in out and not 0.0 < out[k] <= 10.0 * params.vg_max:
            raise FleetError(f'{where}.{k} = {out[k]:g} V must be in (0, 10 x vg_max = '
                             f'{10.0 * params.vg_max:g}] V')
    for k in ('amplitude', 'frequency', 'sigma'):
        if k in out and out[k] < 0.0:
            raise FleetError(f'{where}.{k} must be >= 0, got {out[k]:g}')
    if 'period' in out and out['period'] < 1:
        raise FleetError(f'{where}.period must be >= 1 step, got {out["period"]}')
    return out


def _inverter(where, d, ts) -> InverterSpec:
    if not isinstance(d, dict):
        raise FleetError(f'{where} must be a mapping with at least a name, got {d!r}')
    _unknown(where, d, _INV_KEYS)
    name = d.get('name')
    if not isinstance(name, str) or not _NAME.match(name):
        raise FleetError(f'{where}.name must be a ROS name token (a letter, then letters, '
                         f'digits or _; at most 63 characters): got {name!r}')
    where = f'{where} ({name})'
    if name in RESERVED_NAMES:
        raise FleetError(f'{where}: the name {name!r} is reserved ({", ".join(RESERVED_NAMES)})')
    plant = d.get('plant') or {}
    if not isinstance(plant, dict):
        raise FleetError(f'{where}.plant must be a mapping, got {plant!r}')
    _unknown(f'{where}.plant', plant, _PLANT_KEYS)
    for k, v in plant.items():
        _number(f'{where}.plant.{k}', v)
    try:
        params = PlantParams(**plant)
    except ValueError as exc:
        raise FleetError(f'{where}.plant: {exc}') from None
    gain = d.get('gain', DEFAULT_GAIN)
    flat = gain
    if isinstance(gain, (list, tuple)) and len(gain) == 2 and all(
            isinstance(r, (list, tuple)) for r in gain):
        flat = [x for r in gain for x in r]
    if not isinstance(flat, (list, tuple)) or len(flat) != 4:
        raise FleetError(f'{where}.gain must be 2x2 [[k11, k12], [k21, k22]] or 4 numbers, '
                         f'got {gain!r}')
    flat = tuple(_number(f'{where}.gain', x, 'V^2/W') for x in flat)
    why = check_gain(params, flat, ts)
    if why is not None:
        raise FleetError(f'{where}.gain: {why}')
    hold = _pair(f'{where}.hold', d.get('hold', [0.0, 0.0]), 'W, var')
    x0 = _pair(f'{where}.x0', d.get('x0', [0.0, 0.0]), 'W, var')
    grid = _grid(f'{where}.grid', d.get('grid'), params)
    return InverterSpec(name=name, params=params, gain=flat, hold=hold, x0=x0, grid=grid)


def _model(where, m, envelope, specs) -> dict:
    """The fleet's ``model`` mapping, checked against every inverter's nominal plant."""
    if m is None:
        return {}
    if not isinstance(m, dict):
        raise FleetError(f'{where} must be a mapping of {", ".join(MODEL_KEYS)}, got {m!r}')
    _unknown(where, m, MODEL_KEYS)
    out = {}
    for k, v in m.items():
        if k == 'control.delay':
            if isinstance(v, bool) or not isinstance(v, int):
                raise FleetError(f'{where}.control.delay must be 0 or 1 (periods), got {v!r}')
            out[k] = v
        else:
            out[k] = _number(f'{where}.{k}', v)
    for s in specs:
        try:
            loop_model_from(out, s.params)
        except ValueError as exc:
            raise FleetError(f'{where} (inverter {s.name}): {exc}') from None
    if out.get('control.delay', 0) and not math.isfinite(envelope.get('rate', math.inf)):
        raise FleetError(f'{where}.control.delay = 1 needs a finite envelope.rate: with the whole '
                         'command delayed the plant sees the V_G change between two samples, '
                         'unbounded in the box model (nothing is certifiable)')
    return out


def _envelope(where, e) -> dict:
    """The fleet's ``envelope`` mapping (rate > 0 V/s, may be .inf; the others finite >= 0)."""
    if e is None:
        return {}
    if not isinstance(e, dict):
        raise FleetError(f'{where} must be a mapping of {", ".join(ENVELOPE_KEYS)}, got {e!r}')
    _unknown(where, e, ENVELOPE_KEYS)
    out = {}
    for k, v in e.items():
        if k == 'rate':
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) or v <= 0:
                raise FleetError(f'{where}.rate must be > 0 V/s (.inf: no bound), got {v!r}')
            out[k] = float(v)
        else:
            v = _number(f'{where}.{k}', v, 'V' if k == 'measurement_error' else 's')
            if v < 0:
                raise FleetError(f'{where}.{k} must be >= 0, got {v!r}')
            out[k] = v
    return out


def parse_fleet(data, source: str = 'fleet') -> Fleet:
    """A :class:`Fleet` from parsed YAML (``{'fleet': {...}}``); FleetError if invalid.

    Parameters
    ----------
    data : dict
        The parsed document.
    source : str
        Prefix of every error message (the file name).
    """
    if not isinstance(data, dict) or set(data) != {'fleet'}:
        raise FleetError(f'{source}: the document must be one mapping with the key "fleet", '
                         f'got {list(data) if isinstance(data, dict) else type(data).__name__}')
    top = data['fleet']
    if not isinstance(top, dict):
        raise FleetError(f'{source}: fleet must be a mapping, got {top!r}')
    _unknown(f'{source}: fleet', top, _TOP_KEYS)
    ts = top.get('ts', DEFAULT_TS)
    ts = _number(f'{source}: fleet.ts', ts, 's')
    if not 0.0 < ts <= 1.0:
        raise FleetError(f'{source}: fleet.ts must be in (0, 1] s, got {ts!r}')
    name = top.get('name', 'fleet')
    if not isinstance(name, str) or not name or len(name) > 100:
        raise FleetError(f'{source}: fleet.name must be a non-empty string, got {name!r}')
    invs = top.get('inverters')
    if not isinstance(invs, list) or not invs:
        raise FleetError(f'{source}: fleet.inverters must be a non-empty list, got {invs!r}')
    if len(invs) > MAX_INVERTERS:
        raise FleetError(f'{source}: fleet.inverters has {len(invs)} entries, at most '
                         f'{MAX_INVERTERS}')
    specs = []
    seen = {}
    for i, d in enumerate(invs):
        s = _inverter(f'{source}: fleet.inverters[{i}]', d, ts)
        if s.name in seen:
            raise FleetError(f'{source}: fleet.inverters[{i}]: duplicate name {s.name!r} '
                             f'(also inverters[{seen[s.name]}])')
        seen[s.name] = i
        specs.append(s)
    envelope = _envelope(f'{source}: fleet.envelope', top.get('envelope'))
    model = _model(f'{source}: fleet.model', top.get('model'), envelope, specs)
    return Fleet(inverters=tuple(specs), ts=ts, name=name, model=model, envelope=envelope)


def load_fleet(path) -> Fleet:
    """Read and validate a fleet YAML file; FleetError (one line) if unreadable or invalid."""
    return parse_fleet(read_yaml(path, FleetError), str(path))


def node_model_params(fleet: Fleet, node: str) -> dict:
    """Parameter name -> value of the fleet's ``model`` and ``envelope`` for one node kind
    of every inverter (``'sim'``, ``'controller'``, ``'admission'``) or the
    ``'dispatcher'``: the loop model to all but the simulator, which runs the delay only
    and honours the envelope's rate (unless its grid sets one); the envelope's rate and
    measurement error to the controllers, admissions and dispatcher, its recovery to the
    admissions. Float bounds, an integer delay; an infinite rate is left out (the
    parameters' default)."""
    env = fleet.envelope
    out = {}
    if node == 'sim':
        if fleet.delay:
            out['control.delay'] = fleet.delay
        if math.isfinite(env.get('rate', math.inf)):
            out['grid.rate'] = env['rate']
        return out
    for k, v in fleet.model.items():
        out[k] = int(v) if k == 'control.delay' else float(v)
    keys = ('rate', 'measurement_error') + (('recovery',) if node == 'admission' else ())
    for k in keys:
        if k in env and math.isfinite(env[k]):
            out[f'grid.{k}'] = float(env[k])
    return out
