"""Hostile inputs to inv_feeder's entry points are FeederError refusals, never another
exception; the bounds reach the fleet description every certifying node reads."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from inv_feeder.bounds import inverter_bounds
from inv_feeder.check import check_dispatch, feeder_dispatch, opf_max_total
from inv_feeder.feeder import FeederError, load_feeder, parse_feeder
from inv_feeder.fleet_file import fleet_document
from inv_feeder.network import build, pandapower_flow
from inv_fleet.fleet import parse_fleet

FEEDER = Path(__file__).resolve().parents[2] / 'ros_ws/src/inv_feeder/feeders/cigre_lv.yaml'
HOSTILE = [None, 'x', math.nan, math.inf, 1j, [[1, 2, 3]], np.zeros((6, 3)), object(),
           np.full((6, 2), np.nan), [[1, 2], [3]]]


@pytest.fixture(scope='module')
def fn():
    return build(load_feeder(FEEDER))


@pytest.mark.parametrize('bad', HOSTILE, ids=range(len(HOSTILE)))
def test_hostile_powers_are_refused(fn, bad):
    calls = {'injections': lambda: fn.injections(bad, 0.4),
             'injections factors': lambda: fn.injections(np.zeros((6, 2)), bad),
             'check_dispatch': lambda: check_dispatch(fn, bad), 'solve': lambda: fn.solve(bad),
             'feeder_dispatch': lambda: feeder_dispatch(fn, lambda t: (None, t, ''), bad,
                                                        (0.0, 0.0))}
    if bad is not None:                    # None is the default box
        calls['inverter_bounds'] = lambda: inverter_bounds(fn, pq_box=bad)
    for name, call in calls.items():
        try:
            call()
        except FeederError:
            continue
        except Exception as exc:           # noqa: BLE001 - the point of the test
            pytest.fail(f'{name}({bad!r}) raised {type(exc).__name__}: {exc}')
        pytest.fail(f'{name}({bad!r}) was not refused')


@pytest.mark.parametrize('bad', [None, 'x', math.nan, -1.0, [1.0, 2.0]])
def test_hostile_load_factors_are_refused(fn, bad):
    with pytest.raises(FeederError):
        opf_max_total(fn, bad)
    with pytest.raises(FeederError):
        pandapower_flow(fn, np.zeros((6, 2)), bad if bad != -1.0 else math.inf)


@pytest.mark.parametrize('doc', [None, 1, [], {'feeder': None}, {'feeder': {}, 'x': 1},
                                 {'feeder': {'network': 1}}])
def test_hostile_documents_are_refused(doc):
    with pytest.raises(FeederError):
        parse_feeder(doc)


def test_build_refuses_a_non_feeder():
    with pytest.raises(FeederError):
        build({'feeder': {}})


def test_bounds_reach_the_fleet_file(fn):
    b = inverter_bounds(fn)
    fleet = parse_fleet(fleet_document(fn, b, ts=1e-3), 'from-feeder')
    assert fleet.names == fn.feeder.names
    for spec, lo, hi in zip(fleet.inverters, b.vg_min, b.vg_max):
        assert spec.params.vg_min == lo and spec.params.vg_max == hi, spec
        assert lo <= spec.grid['vg'] <= hi, (spec.grid, lo, hi)


def test_fleet_file_command_writes_a_fleet_the_fleet_reads(tmp_path, capsys):
    from inv_feeder.fleet_file import main
    from inv_fleet.fleet import load_fleet
    out = tmp_path / 'fleet.yaml'
    assert main([str(FEEDER), '--out', str(out), '--ts', '0.001']) == 0
    fleet = load_fleet(out)
    assert len(fleet) == 6 and all(s.params.vg_min > 105.6 for s in fleet.inverters), fleet
    bad = tmp_path / 'bad.yaml'
    bad.write_text('feeder: {network: nope}\n')
    assert main([str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith('error: ') and err.count('\n') == 1 and 'feeder.network' in err, err
