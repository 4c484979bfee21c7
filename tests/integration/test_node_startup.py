"""Node processes: ``--help`` prints the parameters; start-up errors are one line each
(exit 2, no traceback), unknown parameters are refused."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

INSTALL = Path(__file__).resolve().parents[2] / 'ros_ws' / 'install' / 'lib'
EXE = {'controller': INSTALL / 'inv_controller' / 'controller_node',
       'admission': INSTALL / 'inv_admission' / 'admission_node',
       'sim': INSTALL / 'inv_sim' / 'sim_node'}


def _run(name, *args, timeout=60):
    return subprocess.run([sys.executable, str(EXE[name]), *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize('name, must', [
    ('controller', ('gain_lead_steps', 'pairing_token', 'gain', 'plant.u_max')),
    ('admission', ('pairing_token', 'lead_steps', 'controller_node', 'default_mode')),
    ('sim', ('grid.kind', 'stop_at_step', 'mode')),
])
def test_help_prints_the_parameters(name, must):
    from importlib import import_module
    mod = import_module({'controller': 'inv_controller.controller_node',
                         'admission': 'inv_admission.admission_node',
                         'sim': 'inv_sim.sim_node'}[name])
    r = _run(name, '--help')
    assert r.returncode == 0, r.stderr
    for spec in mod.SPECS:                       # every parameter, from the specs
        assert f'  {spec.name} (default {spec.default!r}' in r.stdout, spec.name
    assert all(m in r.stdout for m in must) and r.stderr == ''


@pytest.mark.parametrize('name, params, needle', [
    ('controller', ['gian:=[0.1, 0.1, 0.1, 0.1]'], 'unknown parameter'),
    ('admission', ['lead_step:=5'], 'unknown parameter'),
    ('sim', ['grid.vgg:=110.0'], 'unknown parameter'),
    ('controller', ['ts:=5.0'], "'ts'"),                                 # out of range
    ('controller', ['gain:=hello'], "'gain'"),                           # wrong type
    ('admission', ['lead_steps:=2.5'], "'lead_steps'"),                  # wrong type
    ('controller', ['gain:=[-0.08, -0.06, 0.02, -0.16]'], 'does not stabilise'),
    ('admission', ['default_mode:=bogus'], 'default_mode'),
])
def test_startup_errors_are_one_line(name, params, needle):
    args = ['--ros-args']
    for p in params:
        args += ['-p', p]
    r = _run(name, *args)
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith('error: '), r.stderr
    assert needle in err[0] and 'Traceback' not in r.stderr, err[0]
