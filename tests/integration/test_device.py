"""The simulated SunSpec inverter over Modbus TCP on localhost (free ports, no ROS).

pysunspec2's own client scans it and reads every point; a setpoint written in one FC16
request is in force from one control period on, both components at once; the truth record
has every step; writes that SunSpec or the device refuse come back as exceptions.
"""

from __future__ import annotations

import pytest
import sunspec2.device as ss_device
import sunspec2.modbus.client as ss_client

from inv_core import wait_until
from inv_device.config import DeviceConfig, config_from
from inv_device.device_server import DeviceServer
from inv_sunspec.client import DeviceException, SunSpecClient
from inv_sunspec.der import read_measurement, read_setpoint, setpoint_raw
from inv_sunspec.models import VENDOR_MODEL_DIR, VENDOR_MODEL_ID, model_map


@pytest.fixture
def device():
    dev = DeviceServer(DeviceConfig(), port=0).start()
    yield dev
    dev.stop()


@pytest.fixture
def client(device):
    c = SunSpecClient('127.0.0.1', device.port)
    c.connect()
    c.scan()
    yield c
    c.close()


def test_pysunspec2_scans_and_reads_every_point(device):
    saved = list(ss_device.get_model_defs_path())
    ss_device.set_model_defs_path([ss_device.models_dir, str(VENDOR_MODEL_DIR)])
    d = ss_client.SunSpecModbusClientDeviceTCP(slave_id=1, ipaddr='127.0.0.1', ipport=device.port,
                                               timeout=5)
    try:
        d.scan()
        ids = sorted(k for k in d.models if isinstance(k, int))
        assert ids == [1, 701, 702, 704, VENDOR_MODEL_ID], f'scanned models {ids}'
        seen = 0
        for mid in ids:
            m = d.models[mid][0]
            m.read()
            for name, p in m.points.items():
                _ = p.cvalue        # scale factors resolved, sentinels read as None
                seen += 1
            for gname, g in m.groups.items():
                for p in (g[0] if isinstance(g, list) else g).points.values():
                    _ = p.cvalue
                    seen += 1
        expected = sum(len(model_map(m).points) for m in ids)
        assert seen == expected, f'{seen} points read, the maps have {expected}'
        m701 = d.models[701][0]
        assert m701.LNV.cvalue == pytest.approx(110.0 / 2 ** 0.5, abs=0.01)
        assert m701.W.cvalue == pytest.approx(0.0, abs=0.1)
        assert d.models[704][0].WSetEnaRvrt.value == 0
        assert d.models[704][0].WRmp.value is None, 'WRmp should be "not implemented"'
    finally:
        d.close()
        ss_device.set_model_defs_path(saved)


def test_only_the_configured_unit_answers():
    """A Modbus request to another unit id gets exception 11 (gateway target failed to
    respond) and reads nothing; the configured unit (here 7) is answered."""
    dev = DeviceServer(config_from({'unit_id': 7}), port=0).start()
    try:
        ours = SunSpecClient('127.0.0.1', dev.port, unit_id=7)
        ours.connect()
        assert ours.read(40000, 2) == [21365, 28243], 'the configured unit reads "SunS"'
        assert 704 in ours.scan().addresses, 'the configured unit should scan to model 704'
        ours.close()
        other = SunSpecClient('127.0.0.1', dev.port, unit_id=1)
        other.connect()
        with pytest.raises(DeviceException) as exc:
            other.read(40000, 2)
        assert exc.value.code == 11, f'another unit should get exception 11, got {exc.value}'
        other.close()
    finally:
        dev.stop()


def test_a_write_is_in_force_from_the_next_period_and_truth_has_every_step(device, client):
    assert wait_until(lambda: device.loop.k > 0, timeout=10), 'the device clock does not run'
    m704 = client.read_model(704)
    raw, p_w, q_w = setpoint_raw(m704, 1000.004, 300.0)
    assert (p_w, q_w) == (1000.0, 300.0)
    k_before = device.loop.k
    addr, regs = client.write_points(m704, raw)
    assert addr == device.bank.layout.address(704, 'WSetEna')
    assert len(regs) > 6, 'the write should span WSetEna ... VarSet'
    assert read_setpoint(client.read_model(704)) == (1000.0, 300.0)
    assert wait_until(lambda: device.loop.applied, timeout=10), 'the loop never took the write'
    (k_applied, p_ref, q_ref), = device.loop.applied
    assert (p_ref, q_ref) == (1000.0, 300.0)
    assert k_applied >= k_before
    t = device.loop.truth
    # both components change at the same step: no [P_new, Q_old] step exists
    assert t.p_ref[k_applied] == 1000.0 and t.q_ref[k_applied] == 300.0
    assert t.p_ref[k_applied - 1] == 0.0 and t.q_ref[k_applied - 1] == 0.0
    vend = client.read_model(VENDOR_MODEL_ID)
    assert vend.raw('WrSeq') == 1 and vend.raw('ApplStep') <= k_applied
    assert wait_until(lambda: abs(read_measurement(client.read_model(701)).p - 1000.0) < 1.0,
                      timeout=20), 'measured P never reached 1000 W'
    with device.lock:
        assert len(t) == device.loop.k, f'truth has {len(t)} steps, the loop ran {device.loop.k}'
    assert device.loop.violation_count == t.violations(*device.loop.limits) == 0


@pytest.mark.parametrize('point,value', [('WSetMod', 0), ('VarSetMod', 1), ('WSetEna', 2)])
def test_modes_and_enables_the_loop_does_not_run_are_refused(client, device, point, value):
    m704 = client.read_model(704)
    raw, _, _ = setpoint_raw(m704, 10.0, 0.0)
    raw[point] = value
    with pytest.raises(DeviceException, match='exception 3'):
        client.write_points(m704, raw)
    assert read_setpoint(client.read_model(704)) == (None, None)
    assert device.loop.applied == []


def test_out_of_rating_and_reversion_writes_are_refused(client, device):
    m704 = client.read_model(704)
    raw, _, _ = setpoint_raw(m704, 3000.5, 0.0)
    with pytest.raises(DeviceException, match='exception 3'):
        client.write_points(m704, raw)
    with pytest.raises(DeviceException, match='exception 3'):
        client.write_points(m704, {'WSetEnaRvrt': 1})
    lay = client.layout
    with pytest.raises(DeviceException, match='exception 2'):
        client.write(lay.address(701, 'W'), [5])
    with pytest.raises(DeviceException, match='exception 2'):     # half of the int32 WSet
        client.write(lay.address(704, 'WSet') + 1, [5])
    assert device.loop.applied == []


def test_delay_and_true_plant_from_the_configuration():
    cfg = config_from({'device': {'delay': 1}, 'true_plant': {'r': 0.15, 'l': 0.0044}})
    assert cfg.plant.r == 0.15 and cfg.device.plant.r == 0.12
    from inv_device.loop import DeviceLoop
    loop = DeviceLoop(cfg)
    loop.set_reference(800.0, 0.0)
    for _ in range(3000):
        loop.step()
    # no integral action: the true plant settles off the target, by what the model predicts
    import numpy as np
    from inv_core import discretise
    from inv_certificate.uncertainty import delayed_matrices
    f, h, dvec = delayed_matrices(0.15, 0.0044, cfg.device.gain, cfg.device.ts, 314.0)
    from inv_core.control import feedforward_offset
    x_ref = np.array([800.0, 0.0])
    c = feedforward_offset(cfg.device.plant, x_ref) + np.asarray(cfg.device.gain).reshape(2, 2) @ x_ref
    d = 110.0 ** 2
    xi = np.linalg.solve(np.eye(4) - f, h @ c + dvec * d)
    assert loop.p == pytest.approx(xi[0], abs=1e-6) and loop.q == pytest.approx(xi[1], abs=1e-6)
    assert abs(loop.p - 800.0) > 1.0, 'the off-nominal plant should settle off the target'
    assert discretise(cfg.plant, cfg.device.ts).ts == cfg.device.ts


@pytest.mark.parametrize('data,what', [
    ({'nope': 1}, 'unknown keys'), ({'device': {'delay': 3}}, 'delay'),
    ({'x0': [1.0]}, 'x0'), ({'scale': {'W_SF': 20}}, 'W_SF'), ({'scale': {'X': 1}}, 'unknown'),
    ({'faults': {'bogus': 1}}, 'bogus'), ({'true_plant': {'r': -1.0}}, 'r'),
    ({'vg': 10.0, 'vg_sine': {'amplitude': 20.0}}, 'positive'), ({'unit_id': 300}, 'unit_id')])
def test_bad_configurations_are_one_line_refusals(data, what):
    from inv_device.config import DeviceConfigError
    with pytest.raises(DeviceConfigError, match=what):
        config_from(data)


def test_run_device_with_a_bad_config_exits_2_with_one_line(tmp_path):
    import subprocess
    import sys
    f = tmp_path / 'dev.yaml'
    f.write_text('device: {delay: 5}\n')
    r = subprocess.run([sys.executable, '-m', 'inv_device.device_server', '--config', str(f), '--port',
                        '0'], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith('error: ') and \
        len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_loop_truth_matches_the_vectorised_model_step_by_step():
    """Delay 0: U_k and the state from inv_core's vectorised law and plant, step by step."""
    import numpy as np
    from inv_core import control_input, discretise, inverter_voltage, plant_step
    from inv_device.loop import DeviceLoop
    cfg = config_from({'vg': 108.0, 'vg_sine': {'amplitude': 2.0, 'frequency': 50.0}})
    loop = DeviceLoop(cfg)
    loop.set_reference(300.0, 50.0)
    for _ in range(200):
        loop.step()
    disc = discretise(cfg.plant, cfg.device.ts)
    x = np.array(cfg.x0)
    for k in range(200):
        vg = loop.vg_at(k)
        u = control_input(cfg.device.plant, x, (300.0, 50.0), vg * vg, cfg.device.gain)
        assert loop.truth.u[k] == pytest.approx(float(inverter_voltage(u, vg)), abs=1e-9), k
        assert loop.truth.vg[k] == vg and loop.truth.p[k] == pytest.approx(x[0], abs=1e-9)
        x = plant_step(disc, x, u, vg * vg)
    assert (loop.p, loop.q) == (pytest.approx(x[0], abs=1e-9), pytest.approx(x[1], abs=1e-9))
