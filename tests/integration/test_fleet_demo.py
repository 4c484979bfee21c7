"""./run demo scenarios/fleet.yaml: the fleet in one process, lockstep, one bag."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

pytest.importorskip('rclpy')

ROOT = Path(__file__).resolve().parents[2]
SCN = ROOT / 'ros_ws/src/inv_bringup/scenarios/fleet.yaml'


def test_fleet_demo_passes_and_its_bag_reads_independently(tmp_path):
    import subprocess
    import sys
    bag = tmp_path / 'fleet_demo.mcap'
    # its own process: the demo reserves a ROS domain of its own (as ./run demo does)
    r = subprocess.run([sys.executable, '-m', 'inv_bringup.demo', str(SCN), '--bag', str(bag)],
                       capture_output=True, text=True, timeout=600)
    out = r.stdout
    assert r.returncode == 0, out[-3000:] + r.stderr[-3000:]
    assert 'verification: PASSED' in out
    # the three commits switched every inverter at one step (the lockstep barrier)
    skews = re.findall(r'COMMITTED .* (\d+) steps, [\d.]+ ms', out)
    assert skews == ['0', '0', '0'], out
    # the last one needs plans: committed with them (each admission planned its own share)
    line = re.search(r'step 420: \[3500, 0\] plan: COMMITTED \((.*)\)', out)
    assert line and 'planned' in line.group(1), out
    assert 'NOT ACHIEVABLE' in out and 'ACHIEVABLE (dry run)' in out
    # the shared /diagnostics is checked too: published by the three admissions, all recorded
    diag = re.search(r'^\s*/diagnostics\s+(\d+)\s+(\d+)\s*$', out, re.M)
    assert diag and int(diag.group(1)) >= 3 and diag.group(1) == diag.group(2), out
    # rosbags (its own CDR decoder): one truth per step per inverter, none violating
    from rosbags.highlevel import AnyReader
    steps = {}
    diag_ns = set()
    with AnyReader([bag]) as reader:
        for conn, _t, raw in reader.messages():
            if conn.topic == '/diagnostics':
                m = reader.deserialize(raw, conn.msgtype)
                diag_ns |= {ds.hardware_id for ds in m.status}
            if conn.topic.endswith('/truth'):
                m = reader.deserialize(raw, conn.msgtype)
                steps.setdefault(conn.topic, []).append(m.step)
                assert not (m.violation and m.certificate_id)
    assert set(steps) == {'/inv1/truth', '/inv2/truth', '/inv3/truth'}
    for t, s in steps.items():
        assert s == list(range(601)), t
    assert diag_ns == {'/inv1', '/inv2', '/inv3'}, diag_ns


def test_bad_fleet_scenarios_are_one_line_errors(tmp_path):
    from inv_bringup.fleet_suite import load_fleet_scenario
    f = tmp_path / 's.yaml'
    for text, needle in [
        ('fleet_demo: {fleet: x.yaml, steps: 0}', 'steps'),
        ('fleet_demo: {fleet: x.yaml, steps: 10, bogus: 1}', 'unknown'),
        ('fleet_demo: {fleet: x.yaml, steps: 10, requests: [{at_step: 5, p: .nan, q: 0}]}',
         'finite'),
        ('fleet_demo: {fleet: x.yaml, steps: 10, requests: [{at_step: 50, p: 1, q: 0}]}',
         'at_step'),
    ]:
        f.write_text(text)
        with pytest.raises(ValueError, match=needle):
            load_fleet_scenario(f)
