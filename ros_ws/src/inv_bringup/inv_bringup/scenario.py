"""Demo scenarios: YAML -> validated dataclasses (ROS-free)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from inv_core import DELAYS, PlantParams, as_gain, loop_model_from
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_core.yamlfile import read_yaml

__all__ = ['Request', 'Scenario', 'load_scenario', 'default_scenario_path', 'config_gain',
           'scenario_kind', 'share_file']

#: The top-level key that makes a scenario file a fleet's or a feeder's (else one suite's).
SCENARIO_KINDS = ('fleet_demo', 'feeder_demo')


def scenario_kind(path) -> str:
    """``'fleet_demo'``, ``'feeder_demo'`` or ``'suite'``: which demo a scenario file is for,
    from its top-level key (a file that does not read is ``'suite'``: its loader then says
    what is wrong with it)."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError):
        return 'suite'
    if isinstance(data, dict):
        for k in SCENARIO_KINDS:
            if k in data:
                return k
    return 'suite'


_PKG_SRC = Path(__file__).resolve().parents[1]


def share_file(*parts: str) -> Path:
    """A file of this package: the installed share/ copy if any, else the source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory
        p = Path(get_package_share_directory('inv_bringup')).joinpath(*parts)
        if p.exists():
            return p
    except Exception:
        pass
    return _PKG_SRC.joinpath(*parts)


def default_scenario_path() -> Path:
    return share_file('scenarios', 'default.yaml')


def config_gain() -> tuple[tuple, float]:
    """(gain row-major 4-tuple, ts) of the shipped configuration (inv_core.defaults)."""
    return DEFAULT_GAIN, DEFAULT_TS


@dataclass(frozen=True)
class Request:
    at_step: int
    p: float | str          # a number, or 'suggestion' (the previous answer's suggestion)
    q: float | str
    mode: str = ''
    dry_run: bool = False
    note: str = ''
    plan: bool = False      # ask for a certified transition plan (RequestSetpoint.plan)


@dataclass(frozen=True)
class Scenario:
    name: str
    ts: float
    steps: int
    gain: tuple
    lead_steps: int
    x0: tuple
    grid: dict
    requests: tuple
    params: PlantParams = field(default_factory=PlantParams)
    source: str = ''
    envelope: dict = field(default_factory=dict)   # declared grid envelope (SuiteConfig)
    noise: dict = field(default_factory=dict)      # sensor noise (SuiteConfig)
    # the simulated (true) plant when it differs from the nominal ``params`` (SuiteConfig)
    true_params: PlantParams | None = None
    # the model the admission node and the controller prove: plant.uncertainty.* values
    uncertainty: dict = field(default_factory=dict)
    # periods of computation delay: of the simulated inverter and of the model proved
    delay: int = 0


#: The keys a scenario file may have, and those of one request.
SCENARIO_KEYS = ('name', 'ts', 'steps', 'gain', 'lead_steps', 'x0', 'plant', 'true_plant',
                 'uncertainty', 'delay', 'grid', 'envelope', 'noise', 'requests')
#: The keys of a scenario's ``uncertainty`` (the plant.uncertainty.* parameters, ohm, H, rad/s).
UNCERTAINTY_KEYS = ('r_lo', 'r_hi', 'l_lo', 'l_hi', 'omega_lo', 'omega_hi')
REQUEST_KEYS = ('at_step', 'p', 'q', 'mode', 'dry_run', 'note', 'plan')


def _unknown(keys, allowed, where) -> None:
    """ValueError naming the keys of ``keys`` not in ``allowed`` (a typo would be ignored)."""
    bad = [str(k) for k in keys if k not in allowed]
    if bad:
        raise ValueError(f'{where}: unknown key{"s" if len(bad) > 1 else ""} '
                         f'{", ".join(repr(k) for k in bad)} (known: {", ".join(allowed)})')


def _num(v, what):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f'{what} must be a number, got {v!r}')
    return float(v)


def load_scenario(path) -> Scenario:
    """Read and check a scenario file; ValueError naming the bad entry."""
    path = Path(path)
    data = read_yaml(path, ValueError, f'scenario {path}')
    if not isinstance(data, dict):
        raise ValueError(f'scenario {path} must be a mapping')
    _unknown(data, SCENARIO_KEYS, f'scenario {path}')
    gain = data.get('gain', 'config')
    cfg_gain, cfg_ts = config_gain()
    gain = cfg_gain if gain == 'config' else tuple(float(v) for v in as_gain(gain).ravel())
    ts = _num(data.get('ts', cfg_ts), 'ts')
    steps = int(data.get('steps', 2000))
    if steps < 1:
        raise ValueError(f'steps must be >= 1, got {steps}')
    plant = data.get('plant', {}) or {}
    if not isinstance(plant, dict):
        raise ValueError(f'scenario {path}: plant must be a mapping, got {plant!r}')
    _unknown(plant, tuple(PlantParams.__dataclass_fields__), f'scenario {path}: plant')
    params = PlantParams(**plant)
    true_params, unc = _plant_model(data, params, path)
    reqs = []
    for i, r in enumerate(data.get('requests', []) or []):
        if not isinstance(r, dict) or 'at_step' not in r:
            raise ValueError(f'requests[{i}] must be a mapping with at_step, p, q')
        _unknown(r, REQUEST_KEYS, f'scenario {path}: requests[{i}]')
        at = int(r['at_step'])
        if not 0 <= at < steps:
            raise ValueError(f'requests[{i}].at_step={at} is outside [0, {steps})')
        pq = []
        for key in ('p', 'q'):
            v = r.get(key)
            if v == 'suggestion':
                pq.append(v)
            else:
                pq.append(_num(v, f'requests[{i}].{key}'))   # NaN passes: it is a test input
        reqs.append(Request(at, pq[0], pq[1], str(r.get('mode', '')), bool(r.get('dry_run', False)),
                            str(r.get('note', '')), bool(r.get('plan', False))))
    if any(b.at_step < a.at_step for a, b in zip(reqs, reqs[1:])):
        raise ValueError('requests must be in order of at_step')
    x0 = tuple(_num(v, 'x0') for v in data.get('x0', [0.0, 0.0]))
    if len(x0) != 2 or not all(math.isfinite(v) for v in x0):
        raise ValueError(f'x0 must be two finite numbers, got {x0}')
    return Scenario(name=str(data.get('name', path.stem)), ts=ts, steps=steps, gain=gain,
                    lead_steps=int(data.get('lead_steps', 20)), x0=x0,
                    grid=dict(data.get('grid', {}) or {}), requests=tuple(reqs), params=params,
                    source=str(path), envelope=_mapping(data, 'envelope',
                                                        ('rate', 'measurement_error', 'recovery')),
                    noise=_mapping(data, 'noise', ('p', 'q', 'vg', 'seed', 'adversarial')),
                    true_params=true_params, uncertainty=unc, delay=_delay(data))


def _delay(data) -> int:
    """The scenario's ``delay`` (0 or 1 periods; default 0); ValueError otherwise."""
    d = data.get('delay', 0)
    if isinstance(d, bool) or d not in DELAYS:
        raise ValueError(f'delay must be one of {DELAYS} (periods of computation delay), '
                         f'got {d!r}')
    return int(d)


def _plant_model(data, params, path) -> tuple:
    """``(true PlantParams or None, plant.uncertainty.* values)`` of a scenario.

    ``true_plant``: the fields of the simulated plant that differ from ``plant`` (the
    nominal plant the controller's law and the certificates use; a sensor's limits and
    V_G bounds are the nominal ones, only R, L, omega may differ). ``uncertainty``: the
    box the admission node and the controller prove (``inv_core.model_box``: 0 or absent
    is the nominal value).
    """
    tp = data.get('true_plant', {}) or {}
    if not isinstance(tp, dict):
        raise ValueError(f'scenario {path}: true_plant must be a mapping, got {tp!r}')
    _unknown(tp, ('r', 'l', 'omega'), f'scenario {path}: true_plant')
    true_params = dataclasses.replace(params, **{k: _num(v, f'true_plant.{k}')
                                                 for k, v in tp.items()}) if tp else None
    unc = data.get('uncertainty', {}) or {}
    if not isinstance(unc, dict):
        raise ValueError(f'scenario {path}: uncertainty must be a mapping, got {unc!r}')
    _unknown(unc, UNCERTAINTY_KEYS, f'scenario {path}: uncertainty')
    values = {f'plant.uncertainty.{k}': _num(v, f'uncertainty.{k}') for k, v in unc.items()}
    try:
        loop_model_from(values, params)
    except ValueError as exc:
        raise ValueError(f'scenario {path}: uncertainty: {exc}') from None
    return true_params, values


def _mapping(data, key, allowed) -> dict:
    v = data.get(key, {}) or {}
    if not isinstance(v, dict) or set(v) - set(allowed):
        raise ValueError(f'{key} must be a mapping with keys among {", ".join(allowed)}, got {v!r}')
    out = {}
    for k, x in v.items():
        if k == 'adversarial':
            out[k] = bool(x)
        elif k == 'seed':
            out[k] = int(x)
        else:
            out[k] = _num(x, f'{key}.{k}')
    return out
