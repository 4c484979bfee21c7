"""``./run up --device HOST:PORT`` end to end in processes over Modbus TCP on localhost.

The simulated device runs in this process (its truth is checked here); ``up --device`` starts
the driver and the admission node as processes on a domain of their own; ``admit`` asks.
An admissible request changes 704 and the device's P, Q reach it with no violation in the
device's truth; an inadmissible one leaves the registers untouched; the bag audits clean;
``--read-only`` never writes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest
from waiting import wait_until

from inv_device.config import DeviceConfig
from inv_device.device_server import DeviceServer
from inv_sunspec.client import SunSpecClient
from inv_sunspec.der import read_measurement, read_setpoint


def _registers(port):
    c = SunSpecClient('127.0.0.1', port)
    c.connect()
    try:
        c.scan()
        return read_setpoint(c.read_model(704)), read_measurement(c.read_model(701))
    finally:
        c.close()


class Up:
    def __init__(self, tmp_path, port, *extra):
        self.env = {k: v for k, v in os.environ.items() if k != 'ROS_DOMAIN_ID'}
        self.env['INV_STATE_DIR'] = str(tmp_path / 'state')
        self.log = tmp_path / 'up.log'
        self.state = tmp_path / 'state' / 'inverter.json'
        self.proc = subprocess.Popen(
            [sys.executable, '-m', 'inv_bringup.up_cli', '--device', f'127.0.0.1:{port}', *extra],
            env=self.env, stdout=open(self.log, 'w'), stderr=subprocess.STDOUT,
            start_new_session=True)
        ok = wait_until(lambda: self.state.exists() or self.proc.poll() is not None, 90)
        assert ok and self.proc.poll() is None, f'up --device did not start:\n{self.log.read_text()}'

    def admit(self, p, q):
        return subprocess.run([sys.executable, '-m', 'inv_bringup.admit', '--p', str(p), '--q',
                               str(q), '--timeout', '20', '--no-plot'], env=self.env,
                              capture_output=True, text=True, timeout=120)

    def close(self):
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.log.read_text()


@pytest.fixture
def device():
    dev = DeviceServer(DeviceConfig(), port=0).start()
    yield dev
    dev.stop()


def test_up_device_admit_applies_and_refuses(tmp_path, device):
    bag = tmp_path / 'device.mcap'
    up = Up(tmp_path, device.port, '--record', str(bag))
    try:
        st = json.loads(up.state.read_text())
        assert st['device'] == f'127.0.0.1:{device.port}' and set(st['pids']) == {
            'driver', 'admission', 'recorder'}
        assert st['domain'] != int(os.environ['ROS_DOMAIN_ID'])
        r = up.admit(400, -100)
        assert r.returncode == 0, r.stdout + r.stderr
        assert 'APPLIED' in r.stdout, r.stdout
        (sp, _m) = _registers(device.port)
        assert sp == (400.0, -100.0), f'704 holds {sp}'
        assert wait_until(lambda: abs(_registers(device.port)[1].p - 400.0) < 0.2
                          and abs(_registers(device.port)[1].q + 100.0) < 0.2, 30)
        k0 = device.loop.applied[-1][0]
        assert device.loop.truth.violations(*device.loop.limits, start=0) == 0
        assert len(device.loop.truth) > k0
        r = up.admit(5000, 0)
        assert r.returncode == 1, r.stdout + r.stderr
        assert _registers(device.port)[0] == (400.0, -100.0)
        assert len(device.loop.applied) == 1
    finally:
        out = up.close()
    assert "suite stopped: {'recorder': 0, 'driver': 0, 'admission': 0}" in out, out
    # the bag audits clean: the applied setpoint re-certified from the recorded poll it was
    # re-verified from, every signature verified
    r = subprocess.run([sys.executable, '-m', 'inv_bringup.launch', 'replay', str(bag), '--audit',
                        '--keys', os.environ['INV_KEYS_DIR']], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and 'audit: PASSED' in r.stdout, r.stdout + r.stderr
    assert 'applied setpoints took effect at their start_step: 1 checked, 0 failures OK' in r.stdout


def test_up_device_read_only_never_writes(tmp_path, device):
    up = Up(tmp_path, device.port, '--read-only')
    try:
        r = up.admit(400, -100)
        assert r.returncode == 1, r.stdout + r.stderr
        assert 'read-only' in r.stdout, r.stdout
        assert _registers(device.port)[0] == (None, None) and device.loop.applied == []
    finally:
        up.close()


def test_up_device_unreachable_is_a_one_line_error(tmp_path):
    import socket
    s = socket.socket()
    s.bind(('127.0.0.1', 0))
    port = s.getsockname()[1]
    s.close()                      # nothing listens there now
    env = {k: v for k, v in os.environ.items() if k != 'ROS_DOMAIN_ID'}
    env['INV_STATE_DIR'] = str(tmp_path / 'state')
    r = subprocess.run([sys.executable, '-m', 'inv_bringup.up_cli', '--device', f'127.0.0.1:{port}'],
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f'error: the device 127.0.0.1:{port}' in r.stderr, r.stderr
