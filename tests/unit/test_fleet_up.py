"""./run up --fleet: the process set (one per node, one recorder) and the stop order."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip('rclpy')

from inv_bringup.fleet_up import _order, fleet_commands, fleet_topics, stop_fleet  # noqa: E402
from inv_fleet import load_fleet  # noqa: E402
from inv_ros.topics import suite_topics  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FLEET3 = ROOT / 'ros_ws/src/inv_bringup/scenarios/fleet3.yaml'


def _param(argv, name):
    vals = [a.split(':=', 1)[1] for a in argv if a.startswith(name + ':=')]
    assert len(vals) == 1, (name, argv)
    return vals[0]


def test_every_inverter_gets_its_own_configuration_and_one_recorder_takes_all(tmp_path):
    fleet = load_fleet(FLEET3)
    cmds = fleet_commands(fleet, FLEET3, record=str(tmp_path / 'f.mcap'))
    assert sorted(cmds) == sorted([f'{s.name}/{k}' for s in fleet.inverters
                                   for k in ('sim', 'controller', 'admission')]
                                  + ['dispatcher', 'recorder'])
    for s in fleet.inverters:
        for k in ('sim', 'controller', 'admission'):
            argv = cmds[f'{s.name}/{k}']
            assert f'__ns:={s.namespace}' in argv
            assert float(_param(argv, 'plant.r')) == s.params.r
            assert float(_param(argv, 'plant.u_max')) == s.params.u_max
        sim = cmds[f'{s.name}/sim']
        assert [float(v) for v in _param(sim, 'x0').strip('[]').split(',')] == list(s.x0)
        assert _param(sim, 'grid.kind') == s.grid['kind']
        assert f'{s.namespace}/measurement:4' in _param(sim, 'wait_for')
        for k in ('controller', 'admission'):
            argv = cmds[f'{s.name}/{k}']
            assert [float(v) for v in _param(argv, 'hold_ref').strip('[]').split(',')] == \
                list(s.hold)
            assert [float(v) for v in _param(argv, 'gain').strip('[]').split(',')] == \
                list(s.gain)
        # the controller and the admission of one inverter are paired, and only they
        tok = _param(cmds[f'{s.name}/controller'], 'pairing_token')
        assert _param(cmds[f'{s.name}/admission'], 'pairing_token') == tok
        assert all(_param(cmds[f'{o.name}/controller'], 'pairing_token') != tok
                   for o in fleet.inverters if o.name != s.name)
    want = {}
    for s in fleet.inverters:
        want.update(suite_topics(s.namespace))
    # the admissions' shared /diagnostics too (the fleet recorder once recorded none of it)
    want['/diagnostics'] = 'diagnostic_msgs/msg/DiagnosticArray'
    assert fleet_topics(fleet) == want
    rec = _param(cmds['recorder'], 'topics')
    assert all(f'"{t}:{ty}"' in rec for t, ty in want.items())
    assert str(FLEET3.resolve()) == _param(cmds['dispatcher'], 'fleet_file')


class _Proc:
    def __init__(self, name, log):
        self.name, self.log, self.returncode = name, log, None

    def poll(self):
        return self.returncode

    def send_signal(self, _sig):
        self.log.append(self.name)
        self.returncode = 0

    def wait(self, _timeout=None):
        return self.returncode

    def kill(self):
        self.returncode = -9


def test_stop_order_simulators_first_recorder_last():
    log = []
    keys = ['recorder', 'dispatcher', 'inv1/admission', 'inv2/sim', 'inv1/controller',
            'inv1/sim', 'inv2/controller', 'inv2/admission']
    codes = stop_fleet({k: _Proc(k, log) for k in keys})
    assert set(codes) == set(keys)
    assert [_order(k) for k in log] == sorted(_order(k) for k in log)
    assert log[:2] == ['inv2/sim', 'inv1/sim'] or log[:2] == ['inv1/sim', 'inv2/sim']
    assert log[-2:] == ['dispatcher', 'recorder']


FEEDER = ROOT / 'ros_ws/src/inv_feeder/feeders/cigre_lv.yaml'


def test_a_feeder_file_is_a_fleet_with_its_bounds_its_grid_node_and_its_network(tmp_path):
    """./run up --fleet FEEDER.yaml: the fleet file written from the feeder (every plant with
    its inverter's feeder V_G bounds, grid kind feeder), the grid node beside the fleet (its
    readers counted before the simulators start), the dispatcher's network check, the bus
    voltages recorded and served."""
    from inv_bringup.fleet_up import feeder_fleet_file, fleet_view_command, is_feeder_file
    from inv_feeder.bounds import inverter_bounds
    from inv_feeder.feeder import load_feeder
    from inv_feeder.network import build
    assert is_feeder_file(FEEDER) and not is_feeder_file(FLEET3)
    assert not is_feeder_file(tmp_path / 'missing.yaml')
    fleet_file = feeder_fleet_file(FEEDER, tmp_path / 'fleet.yaml')
    fleet = load_fleet(fleet_file)
    bounds = inverter_bounds(build(load_feeder(FEEDER)))
    assert list(fleet.names) == list(bounds.names)
    cmds = fleet_commands(fleet, fleet_file, record=str(tmp_path / 'f.mcap'), view=9125,
                          processes='node', feeder=FEEDER, grid_period=50)
    for s, lo, hi in zip(fleet.inverters, bounds.vg_min, bounds.vg_max):
        for k in ('sim', 'controller', 'admission'):      # every node's plant: the bounds
            argv = cmds[f'{s.name}/{k}']
            assert (float(_param(argv, 'plant.vg_min')), float(_param(argv, 'plant.vg_max'))) \
                == (lo, hi), (s.name, k)
        sim = cmds[f'{s.name}/sim']
        assert _param(sim, 'grid.kind') == 'feeder'
        # controller, admission, dispatcher, the grid node and the recorder read measurement
        assert f'{s.namespace}/measurement:5' in _param(sim, 'wait_for')
    grid = cmds['grid']
    assert grid[1].endswith('inv_grid/grid_node') and '__ns:=/feeder' in grid
    assert _param(grid, 'feeder') == str(FEEDER.resolve())
    assert int(_param(grid, 'period_steps')) == 50 and float(_param(grid, 'ts')) == fleet.ts
    assert _param(cmds['dispatcher'], 'feeder') == str(FEEDER.resolve())
    assert _param(cmds['dispatcher'], 'fleet_file') == str(fleet_file.resolve())
    assert '"/feeder/bus_voltages:inv_interfaces/msg/BusVoltages"' in _param(
        cmds['recorder'], 'topics')
    assert _param(cmds['view'], 'feeder_topic') == '/feeder/bus_voltages'
    # without a feeder: none of it
    plain = fleet_commands(fleet, fleet_file, record=str(tmp_path / 'f.mcap'), view=9125)
    assert 'grid' not in plain and not any(a.startswith('feeder') for a in plain['dispatcher'])
    assert 'bus_voltages' not in _param(plain['recorder'], 'topics')
    assert not any(a.startswith('feeder_topic') for a in fleet_view_command(fleet, 9125))
    assert _order('grid') < _order('dispatcher')      # stopped after the simulators


def test_a_bad_feeder_is_one_error_line(tmp_path):
    import yaml
    from inv_bringup.fleet_up import feeder_fleet_file, is_feeder_file
    from inv_feeder.feeder import FeederError
    d = yaml.safe_load(FEEDER.read_text())
    d['feeder']['inverters'][0]['bus'] = 'Bus nowhere'
    bad = tmp_path / 'bad.yaml'
    bad.write_text(yaml.safe_dump(d))
    assert is_feeder_file(bad)
    with pytest.raises(FeederError, match='Bus nowhere') as exc:
        feeder_fleet_file(bad, tmp_path / 'fleet.yaml')
    assert '\n' not in str(exc.value)


def test_the_fleet_files_delay_and_envelope_reach_every_process(tmp_path):
    import yaml
    doc = yaml.safe_load(FLEET3.read_text())
    doc['fleet']['model'] = {'control.delay': 1}
    doc['fleet']['envelope'] = {'rate': 100.0, 'measurement_error': 0.1}
    f = tmp_path / 'fleet_delay.yaml'
    f.write_text(yaml.safe_dump(doc))
    cmds = fleet_commands(load_fleet(f), f)
    for name in ('inv1', 'inv2', 'inv3'):
        assert _param(cmds[f'{name}/sim'], 'control.delay') == '1'
        assert _param(cmds[f'{name}/sim'], 'grid.rate') == '100.0'
        for node in ('controller', 'admission'):
            argv = cmds[f'{name}/{node}']
            assert _param(argv, 'control.delay') == '1', (name, node)
            assert _param(argv, 'grid.rate') == '100.0', (name, node)
            assert _param(argv, 'grid.measurement_error') == '0.1', (name, node)
    assert _param(cmds['dispatcher'], 'control.delay') == '1'
    assert _param(cmds['dispatcher'], 'grid.rate') == '100.0'
    plain = fleet_commands(load_fleet(FLEET3), FLEET3)
    assert not any(a.startswith(('control.delay:=', 'grid.rate:=')) for argv in plain.values()
                   for a in argv)
