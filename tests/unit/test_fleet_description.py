"""The fleet description: the shipped examples load; every bad input is one line naming it."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from inv_core import PlantParams, is_stabilising
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_fleet import FleetError, load_fleet, parse_fleet

SCEN = Path(__file__).resolve().parents[2] / 'ros_ws/src/inv_bringup/scenarios'

BASE = {'fleet': {'inverters': [{'name': 'inv1'}, {'name': 'inv2', 'plant': {'r': 0.2}}]}}


def _with(path, value):
    d = copy.deepcopy(BASE)
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    cur[path[-1]] = value
    return d


def test_examples_load_with_different_parameters():
    f3 = load_fleet(SCEN / 'fleet3.yaml')
    f4 = load_fleet(SCEN / 'fleet4.yaml')
    assert len(f3) == 3 and len(f4) == 4
    assert f3.names == ('inv1', 'inv2', 'inv3')
    assert len({s.params for s in f3.inverters}) == 3
    assert len({s.params for s in f4.inverters}) == 4
    for f in (f3, f4):
        for s in f.inverters:
            assert s.namespace == '/' + s.name
            assert is_stabilising(s.params, s.gain, f.ts)


def test_defaults_are_table_one_and_the_shipped_gain():
    f = parse_fleet({'fleet': {'inverters': [{'name': 'a'}]}})
    s = f.inverters[0]
    assert s.params == PlantParams()
    assert s.gain == tuple(DEFAULT_GAIN)
    assert f.ts == DEFAULT_TS
    assert s.hold == (0.0, 0.0) and s.x0 == (0.0, 0.0) and s.grid == {}


def test_gain_as_matrix_or_flat_and_fields_kept():
    d = _with(('fleet', 'inverters', 0), {
        'name': 'x', 'gain': [[0.01, 0.02], [0.03, 0.1]], 'hold': [100, -20], 'x0': [5, 6],
        'grid': {'kind': 'sine', 'vg': 111.0, 'amplitude': 1.5, 'seed': 3},
        'plant': {'r': 0.15, 'l': 0.005, 'vg_min': 106.0, 'vg_max': 114.0,
                  'u_min': 104.0, 'u_max': 116.0}})
    s = parse_fleet(d).inverters[0]
    assert s.gain == (0.01, 0.02, 0.03, 0.1)
    assert s.hold == (100.0, -20.0) and s.x0 == (5.0, 6.0)
    assert s.grid == {'kind': 'sine', 'vg': 111.0, 'amplitude': 1.5, 'seed': 3}
    assert s.params == PlantParams(r=0.15, l=0.005, vg_min=106.0, vg_max=114.0, u_min=104.0,
                                   u_max=116.0)


# (document, words the one-line error must contain)
BAD = [
    ({'inverters': []}, 'key "fleet"'),
    ({'fleet': {'inverters': []}}, 'non-empty list'),
    ({'fleet': {'inverters': [{'name': 'a'}], 'color': 1}}, "unknown key 'color'"),
    ({'fleet': {'inverters': [{'name': 'a'}], 'ts': 0}}, 'fleet.ts'),
    ({'fleet': {'inverters': [{'name': 'a'}], 'ts': 'fast'}}, 'fleet.ts'),
    (_with(('fleet', 'inverters', 1, 'name'), 'inv1'), "duplicate name 'inv1'"),
    (_with(('fleet', 'inverters', 1, 'name'), 'inv/2'), 'ROS name token'),
    (_with(('fleet', 'inverters', 1, 'name'), '2inv'), 'ROS name token'),
    (_with(('fleet', 'inverters', 1, 'name'), ''), 'ROS name token'),
    (_with(('fleet', 'inverters', 1, 'name'), 'fleet'), 'reserved'),
    (_with(('fleet', 'inverters', 1, 'name'), 7), 'ROS name token'),
    (_with(('fleet', 'inverters', 1, 'speed'), 3), "unknown key 'speed'"),
    (_with(('fleet', 'inverters', 1, 'plant'), {'rr': 0.1}), "unknown key 'rr'"),
    (_with(('fleet', 'inverters', 1, 'plant'), {'r': -0.1}), 'PlantParams.r must be positive'),
    (_with(('fleet', 'inverters', 1, 'plant'), {'r': float('nan')}), 'finite number'),
    (_with(('fleet', 'inverters', 1, 'plant'), {'vg_min': 115.0}), 'must be below'),
    (_with(('fleet', 'inverters', 1, 'plant'), {'u_max': 100.0}), 'must be below'),
    (_with(('fleet', 'inverters', 1, 'plant'), {'l': True}), 'finite number'),
    (_with(('fleet', 'inverters', 1, 'gain'), [[-1.0, 0.0], [0.0, -1.0]]),
     'does not stabilise'),
    (_with(('fleet', 'inverters', 1, 'gain'), [1, 2, 3]), 'gain must be 2x2'),
    (_with(('fleet', 'inverters', 1, 'gain'), [[1, 2], [3, 'x']]), 'finite number'),
    (_with(('fleet', 'inverters', 1, 'hold'), [1.0]), '[P, Q]'),
    (_with(('fleet', 'inverters', 1, 'hold'), [1e12, 0.0]), 'implausible'),
    (_with(('fleet', 'inverters', 1, 'x0'), [float('inf'), 0.0]), 'finite number'),
    (_with(('fleet', 'inverters', 1, 'grid'), {'kind': 'tsunami'}), 'unknown'),
    (_with(('fleet', 'inverters', 1, 'grid'), {'vgg': 1.0}), "unknown key 'vgg'"),
    (_with(('fleet', 'inverters', 1, 'grid'), {'vg': -3.0}), 'grid.vg'),
    (_with(('fleet', 'inverters', 1, 'grid'), {'vg': 5000.0}), 'grid.vg'),
    (_with(('fleet', 'inverters', 1, 'grid'), {'seed': 1.5}), 'integer'),
    (_with(('fleet', 'inverters', 1, 'grid'), {'sigma': -1.0}), '>= 0'),
    (_with(('fleet', 'inverters', 1, 'grid'), {'period': 0}), '>= 1 step'),
    (_with(('fleet', 'inverters', 1, 'grid'), {'hold': 3}), 'string'),
    (_with(('fleet', 'inverters', 1), 'inv2'), 'mapping'),
    (_with(('fleet', 'model'), {'control.delay': 1}), 'needs a finite envelope.rate'),
    (_with(('fleet', 'model'), {'control.delay': 2}), 'control.delay must be one of'),
    (_with(('fleet', 'model'), {'control.delay': True}), 'control.delay must be 0 or 1'),
    (_with(('fleet', 'model'), {'delay': 1}), "unknown key 'delay'"),
    (_with(('fleet', 'model'), {'plant.uncertainty.l_lo': 0.005,
                                'plant.uncertainty.l_hi': 0.004}), 'inverter inv1'),
    (_with(('fleet', 'model'), [1]), 'mapping'),
    (_with(('fleet', 'envelope'), {'rate': 0.0}), 'rate must be > 0'),
    (_with(('fleet', 'envelope'), {'rate': float('nan')}), 'rate must be > 0'),
    (_with(('fleet', 'envelope'), {'measurement_error': -1.0}), '>= 0'),
    (_with(('fleet', 'envelope'), {'slope': 1.0}), "unknown key 'slope'"),
]


def test_the_fleet_s_model_and_envelope_reach_every_node_kind():
    from inv_fleet.fleet import node_model_params
    doc = _with(('fleet', 'model'), {'control.delay': 1, 'plant.uncertainty.l_lo': 0.0036,
                                     'plant.uncertainty.l_hi': 0.0044})
    doc['fleet']['envelope'] = {'rate': 100, 'measurement_error': 0.1, 'recovery': 0.25}
    f = parse_fleet(doc, 'f.yaml')
    assert f.delay == 1 and f.envelope['rate'] == 100.0
    box = {'plant.uncertainty.l_lo': 0.0036, 'plant.uncertainty.l_hi': 0.0044}
    grid = {'grid.rate': 100.0, 'grid.measurement_error': 0.1}
    assert node_model_params(f, 'sim') == {'control.delay': 1, 'grid.rate': 100.0}
    assert node_model_params(f, 'controller') == {'control.delay': 1, **box, **grid}
    assert node_model_params(f, 'admission') == {'control.delay': 1, **box, **grid,
                                                 'grid.recovery': 0.25}
    assert node_model_params(f, 'dispatcher') == {'control.delay': 1, **box, **grid}
    assert isinstance(node_model_params(f, 'dispatcher')['control.delay'], int)
    plain = parse_fleet(BASE, 'f.yaml')
    assert plain.delay == 0 and all(node_model_params(plain, n) == {} for n in
                                    ('sim', 'controller', 'admission', 'dispatcher'))


@pytest.mark.parametrize('doc, words', BAD)
def test_bad_fleets_are_one_line_errors(doc, words):
    with pytest.raises(FleetError) as ei:
        parse_fleet(doc, 'f.yaml')
    msg = str(ei.value)
    assert words in msg, msg
    assert '\n' not in msg and msg.startswith('f.yaml')


def test_errors_name_the_inverter():
    with pytest.raises(FleetError, match=r'inverters\[1\] \(inv2\)\.plant'):
        parse_fleet(_with(('fleet', 'inverters', 1, 'plant'), {'r': -1.0}), 'f.yaml')


def test_file_errors(tmp_path):
    with pytest.raises(FleetError, match='cannot read'):
        load_fleet(tmp_path / 'nope.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('fleet: [\n')
    with pytest.raises(FleetError, match='not valid YAML') as ei:
        load_fleet(bad)
    assert '\n' not in str(ei.value)
    ok = tmp_path / 'ok.yaml'
    ok.write_text(yaml.safe_dump(BASE))
    assert load_fleet(ok).names == ('inv1', 'inv2')
