"""./run demo scenarios/feeder_cigre_lv.yaml: six inverters on CIGRE LV in lockstep with the
grid node; the run verifies (fleet: 0 violations, every message recorded; feeder: the
recorded V_G and bus voltages equal to pandapower's own power flow at the recorded P, Q,
every bus in its band), the bag holds every solve's bus voltages and decodes them with its
own schema, and a bad scenario is one error line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

SCENARIO = (Path(__file__).resolve().parents[2] / 'ros_ws' / 'src' / 'inv_bringup' /
            'scenarios' / 'feeder_cigre_lv.yaml')


def _demo(*args):
    return subprocess.run([sys.executable, '-m', 'inv_bringup.demo', *args],
                          capture_output=True, text=True, timeout=600)


def test_feeder_demo_verifies_against_pandapower(tmp_path):
    r = _demo(str(SCENARIO), '--bag', str(tmp_path / 'feeder.mcap'))
    out = r.stdout
    assert r.returncode == 0, out[-3000:] + r.stderr[-2000:]
    assert 'verification: PASSED' in out and 'feeder verification: PASSED' in out, out[-3000:]
    # no callback failed on the way (a guard logs it and the node stays up)
    assert 'the node stays up' not in r.stderr, [ln for ln in r.stderr.splitlines()
                                                 if 'the node stays up' in ln][:3]
    assert 'COMMITTED' in out and 'NOT ACHIEVABLE' in out, out[-3000:]
    from inv_bag.bagdata import topic_messages
    buses = topic_messages(tmp_path / 'feeder.mcap', '/feeder/bus_voltages')
    steps, period = (yaml.safe_load(SCENARIO.read_text())['feeder_demo'][k]
                     for k in ('steps', 'period_steps'))
    got = [int(m.step) for m in buses]
    assert got[:steps // period] == list(range(0, steps, period)) and set(got) <= set(
        range(0, steps + 1, period)), got
    assert all(len(m.buses) == 41 and sum(b.slack for b in m.buses) == 1 for m in buses)
    assert '/feeder/bus_voltages' in out and 'bus voltages within' in out, out[-3000:]
    fleet = yaml.safe_load((tmp_path / 'feeder.fleet.yaml').read_text())['fleet']
    assert len(fleet['inverters']) == 6
    assert all(i['grid']['kind'] == 'feeder' and 105.6 < i['plant']['vg_min'] for i in
               fleet['inverters'])


def test_bad_feeder_scenario_is_one_error_line(tmp_path):
    d = yaml.safe_load(SCENARIO.read_text())
    d['feeder_demo']['steps'] = 0
    d['feeder_demo']['feeder'] = str(SCENARIO.parent / d['feeder_demo']['feeder'])
    f = tmp_path / 'bad.yaml'
    f.write_text(yaml.safe_dump(d))
    r = _demo(str(f))
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(err) == 1 and 'feeder_demo.steps' in err[0], r.stderr
    assert str(f) in err[0], err[0]
