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
