"""``./run up --device``'s processes (``inv_bringup.device_up.device_commands``): the admission
node proves the device file's plant box, exactly the one the driver proves
(``DeviceFile.box``), or the nominal plant when the file states none."""

from __future__ import annotations

import ast

import pytest

from inv_bringup.device_up import device_commands
from inv_core import loop_model_from
from inv_sunspec.device_file import load_device_file


def _params(argv):
    """``{name: value}`` of the ``-p name:=value`` pairs of a node's argv."""
    out = {}
    for flag, arg in zip(argv, argv[1:]):
        if flag == '-p':
            name, value = arg.split(':=', 1)
            try:
                out[name] = ast.literal_eval(value)
            except (ValueError, SyntaxError):
                out[name] = value
    return out


@pytest.mark.parametrize('text', ['uncertainty: {r: 0.3, l: 0.1}\n', 'ts: 0.001\n'])
def test_the_admission_node_proves_the_driver_s_plant_box(tmp_path, text):
    f = tmp_path / 'device.yaml'
    f.write_text(text)
    dev = load_device_file(f)
    cmds = device_commands(host='127.0.0.1', port=1502, device_file=str(f))
    values = _params(cmds['admission'])
    assert values.get('write_window') == 'true', 'the admission node must certify over windows'
    box, delay = loop_model_from(values, dev.plant)
    want = dev.box()
    if want is None:
        assert box is None, f'a device file without a box gave the admission node {box}'
    else:
        assert box is not None and tuple(box[:2]) == tuple(want[:2]), \
            f'the admission node proves {box}, the driver {want}'
    assert delay == 0


def test_the_admission_node_proves_the_driver_s_delay_and_envelope(tmp_path):
    f = tmp_path / 'device.yaml'
    f.write_text('delay: 1\nsnapshot: model_64900\ngrid: {rate: 100.0, measurement_error: 0.1}\n')
    dev = load_device_file(f)
    values = _params(device_commands(host='127.0.0.1', port=1502,
                                     device_file=str(f))['admission'])
    assert values.get('control.delay') == dev.delay == 1, values
    assert values.get('grid.rate') == dev.grid_rate == 100.0, values
    assert values.get('grid.measurement_error', 0.0) >= dev.grid_error, values
    plain = tmp_path / 'plain.yaml'
    plain.write_text('ts: 0.001\n')
    values = _params(device_commands(host='127.0.0.1', port=1502,
                                     device_file=str(plain))['admission'])
    assert 'control.delay' not in values and 'grid.rate' not in values, values


@pytest.mark.parametrize('window_min', [None, 200])
def test_the_driver_s_least_window_and_the_recorded_write_window(tmp_path, window_min):
    """``--window-min`` reaches the driver (None: its default); the recorder records the
    driver's write_window (the audit re-proves a delayed write from it)."""
    cmds = device_commands(host='127.0.0.1', port=1502, window_min=window_min,
                           record=str(tmp_path / 'b.mcap'))
    assert _params(cmds['driver']).get('window_min') == window_min, cmds['driver']
    topics = _params(cmds['recorder'])['topics']
    assert '/inverter/write_window:inv_interfaces/msg/WriteWindow' in topics, topics


def test_window_min_is_an_option_of_a_device_only():
    from inv_bringup.up_cli import parse
    assert parse(['--device', '127.0.0.1:1502', '--window-min', '200']).window_min == 200
    with pytest.raises(SystemExit):
        parse(['--window-min', '200'])
    with pytest.raises(SystemExit):
        parse(['--device', '127.0.0.1:1502', '--window-min', 'x'])


def test_a_delayed_device_gets_a_write_window_its_re_proof_fits(tmp_path):
    from inv_bringup.device_up import DELAYED_WINDOW_MIN
    f = tmp_path / 'device.yaml'
    f.write_text('delay: 1\nsnapshot: model_64900\ngrid: {rate: 100.0, measurement_error: 0.1}\n')
    drv = _params(device_commands(host='127.0.0.1', port=1502, device_file=str(f))['driver'])
    assert drv.get('window_min') == DELAYED_WINDOW_MIN, drv
    given = _params(device_commands(host='127.0.0.1', port=1502, device_file=str(f),
                                    window_min=80)['driver'])
    assert given.get('window_min') == 80, given
    plain = tmp_path / 'plain.yaml'
    plain.write_text('ts: 0.001\n')
    assert 'window_min' not in _params(device_commands(host='127.0.0.1', port=1502,
                                                       device_file=str(plain))['driver'])
