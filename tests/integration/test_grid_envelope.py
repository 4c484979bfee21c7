"""A recorded run whose grid breaks its declared envelope (scenario grid_fault.yaml).

The bag must show /diagnostics ERROR with the observed rate, the refusal with its reason,
the certificate in its transient flagged in the decisions, and replay --recertify must
reproduce the certificates (under the envelope they state) and the flags. The same
scenario without the fault shows none of it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

SCENARIO = (Path(__file__).resolve().parents[2] / 'ros_ws' / 'src' / 'inv_bringup' /
            'scenarios' / 'grid_fault.yaml')


def _run(tmp: Path, name: str, data: dict):
    f = tmp / f'{name}.yaml'
    f.write_text(yaml.safe_dump(data))
    bag = tmp / f'{name}.mcap'
    r = subprocess.run([sys.executable, '-m', 'inv_bringup.demo', str(f), '--bag', str(bag)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    from inv_bag.bagdata import load_run
    return r, bag, load_run(bag)


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp('grid')
    data = yaml.safe_load(SCENARIO.read_text())
    fault = _run(d, 'fault', data)
    calm = dict(data, grid={'kind': 'random_walk', 'vg': 110.0, 'sigma': 0.4, 'seed': 7})
    return fault, _run(d, 'calm', calm)


def test_the_monitor_catches_the_fault(runs):
    (_, _, run), _ = runs
    decs = run.decisions
    assert [d['refused'] for d in decs] == [False, False, True, False]
    assert decs[0]['admitted'] and decs[1]['admitted'] and decs[0]['scheduled']
    c = decs[0]['certificate']
    assert c.envelope is not None and c.envelope[1] == 100.0 and c.envelope[2] == 20
    assert 'envelope' in c.reason
    # the request after the fault is refused with the reason
    assert 'broke its declared envelope' in decs[2]['error'] and 'step 1230' in decs[2]['error']
    # the certificate whose transient the fault hit is flagged; the first one is not
    assert decs[2]['envelope_broken'] == [decs[1]['cert_id']]
    assert decs[3]['envelope_broken'] == [decs[1]['cert_id']]
    # /diagnostics: ERROR with the observed rate (4 V in one 1 ms step = 4000 V/s), then
    # WARN while recovering, then OK
    levels = [x['level'] for x in run.diagnostics]
    assert 2 in levels
    err = next(x for x in run.diagnostics if x['level'] == 2)
    assert abs(float(err['values']['observed_rate_V_per_s']) - 4000.0) < 1e-3
    assert err['values']['declared_rate_V_per_s'] == '100'
    assert decs[1]['cert_id'] in err['values']['envelope_broken']
    i = levels.index(2)
    assert 1 in levels[i:] and levels[-1] == 0


def test_replay_recertify_reproduces_certificates_and_flags(runs):
    (_, bag, run), _ = runs
    from inv_bag.audit import envelope_flags
    from inv_bag.recertify import recertify
    rep = recertify(run.decisions)
    assert rep.ok and len(rep.items) == 3
    assert envelope_flags(run) == [run.decisions[1]['cert_id']]
    r = subprocess.run([sys.executable, '-m', 'inv_bag.replay', str(bag), '--recertify'],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert 'recertify: PASSED' in r.stdout
    assert f"recorded flags ['{run.decisions[1]['cert_id']}']" in r.stdout


def test_without_the_fault_nothing_is_flagged_and_the_grid_honours_its_rate(runs):
    _, (_, _, run) = runs
    import numpy as np
    decs = run.decisions
    assert not any(d['refused'] for d in decs)
    assert all(d['envelope_broken'] == [] for d in decs)
    assert all(x['level'] == 0 for x in run.diagnostics)
    dv = np.abs(np.diff(run.meas['vg']))
    assert np.max(dv) <= 100.0 * 1e-3 + 1e-12          # the declared rate, honoured
    from inv_bag.audit import envelope_flags
    assert envelope_flags(run) == []
