"""Feeder files: every bad file is one FeederError line naming the key; buses and line
ampacities are checked against the network."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from inv_feeder.feeder import FeederError, load_feeder, parse_feeder
from inv_feeder.network import build

FEEDERS = Path(__file__).resolve().parents[2] / 'ros_ws' / 'src' / 'inv_feeder' / 'feeders'
CIGRE = yaml.safe_load((FEEDERS / 'cigre_lv.yaml').read_text())


def _with(path, value):
    d = copy.deepcopy(CIGRE)
    node = d['feeder']
    *head, last = path
    for k in head:
        node = node[k]
    if value is KeyError:
        del node[last]
    else:
        node[last] = value
    return d


@pytest.mark.parametrize('path, value, needle', [
    (('network',), 'create_ieee_bogus', 'feeder.network'),
    (('network',), KeyError, 'feeder.network'),
    (('slack_vm_pu',), 3.0, 'slack_vm_pu'),
    (('limits', 'vm_pu'), [1.1, 0.9], 'vm_pu'),
    (('limits', 'vm_pu'), [0.9], 'vm_pu'),
    (('limits', 'line_loading_percent'), 'lots', 'line_loading_percent'),
    (('limits', 'line_max_i_ka'), {'UG1': -1.0}, 'line_max_i_ka.UG1'),
    (('limits', 'colour'), 'red', "unknown key 'colour'"),
    (('loads', 'factor'), [0.6, 0.2], 'loads.factor'),
    (('loads', 'start'), 0.9, 'loads.start'),
    (('loads', 'seed'), 1.5, 'loads.seed'),
    (('inverters',), [], 'feeder.inverters'),
    (('inverters', 0, 'name'), '9x', 'inverters[0].name'),
    (('inverters', 1, 'name'), 'inv1', 'duplicate name'),
    (('inverters', 0, 'bus'), None, 'inverters[0] (inv1).bus'),
    (('inverters', 0, 'p'), [8000.0, 0.0], 'inverters[0] (inv1).p'),
    (('inverters', 0, 'q'), [0.0, float('nan')], 'inverters[0] (inv1).q'),
    (('inverters', 0, 'units'), 0, 'inverters[0] (inv1).units'),
    (('inverters', 0, 'vg_nominal'), True, 'vg_nominal'),
    (('inverters', 0, 'gain'), 1, "unknown key 'gain'"),
])
def test_bad_file_is_one_line_naming_the_key(path, value, needle):
    with pytest.raises(FeederError) as e:
        parse_feeder(_with(path, value), 'f.yaml')
    msg = str(e.value)
    assert needle in msg and '\n' not in msg and msg.startswith('f.yaml'), msg


def test_unreadable_and_not_yaml(tmp_path):
    with pytest.raises(FeederError, match='cannot read'):
        load_feeder(tmp_path / 'absent.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('feeder: [1, 2\n')
    with pytest.raises(FeederError, match='not valid YAML at line'):
        load_feeder(bad)


@pytest.mark.parametrize('name', ['cigre_lv.yaml', 'kerber_landnetz_kabel_1.yaml'])
def test_shipped_feeders_parse(name):
    f = load_feeder(FEEDERS / name)
    assert len(f.inverters) >= 4 and f.loads.factor[0] < f.loads.factor[1], f


@pytest.mark.parametrize('path, value, needle', [
    (('inverters', 0, 'bus'), 'Bus Z9', "bus 'Bus Z9' is not in"),
    (('inverters', 0, 'bus'), 999, 'bus index 999 is not in'),
    (('inverters', 0, 'bus'), 'Bus 0', 'is the slack'),
    (('limits', 'line_max_i_ka'), {'UG1': 0.36}, 'placeholder max_i_ka'),
    (('limits', 'line_max_i_ka'), {'UG1': 0.36, 'XX9': 0.1}, "'XX9' is neither"),
])
def test_build_refuses_what_the_network_contradicts(path, value, needle):
    f = parse_feeder(_with(path, value), 'f.yaml')
    with pytest.raises(FeederError) as e:
        build(f)
    assert needle in str(e.value) and '\n' not in str(e.value), str(e.value)


def test_real_line_limits_replace_the_placeholder():
    fn = build(parse_feeder(CIGRE))
    amps = CIGRE['feeder']['limits']['line_max_i_ka']
    net = fn.net
    for typ, ka in zip(net.line.std_type, net.line.max_i_ka):
        assert ka == amps[typ], (typ, ka)
