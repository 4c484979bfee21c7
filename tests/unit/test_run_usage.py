"""``./run help`` lists every option each command takes (from the commands' own --help)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

COMMANDS = {
    'demo': [sys.executable, '-m', 'inv_bringup.demo'],
    'up': [sys.executable, '-m', 'inv_bringup.up_cli'],
    'admit': [sys.executable, '-m', 'inv_bringup.admit'],
    'replay': [sys.executable, '-m', 'inv_bag.replay'],
    'reproduce': [sys.executable, '-m', 'inv_analysis.reproduce'],
    'identify': [sys.executable, '-m', 'inv_identify.cli'],
    'bench suite': [sys.executable, str(ROOT / 'bench' / 'bench_suite.py')],
    'bench auth': [sys.executable, str(ROOT / 'bench' / 'bench_auth.py')],
    'bench plan': [sys.executable, str(ROOT / 'bench' / 'bench_plan.py')],
    'bench fleet': [sys.executable, str(ROOT / 'bench' / 'bench_fleet.py')],
    'bench fleet --realtime': [sys.executable, str(ROOT / 'bench' / 'bench_fleet_realtime.py')],
    'bench view': [sys.executable, str(ROOT / 'bench' / 'bench_view.py')],
    'bench envelope': [sys.executable, str(ROOT / 'bench' / 'bench_envelope.py')],
    'bench planexec': [sys.executable, str(ROOT / 'bench' / 'bench_planexec.py')],
    'bench robust': [sys.executable, str(ROOT / 'bench' / 'bench_robust.py')],
    'bench identify': [sys.executable, str(ROOT / 'bench' / 'bench_identify.py')],
    'bench audit': [sys.executable, str(ROOT / 'bench' / 'bench_audit.py')],
    'bench feeder': [sys.executable, str(ROOT / 'bench' / 'bench_feeder.py')],
    'bench window': [sys.executable, str(ROOT / 'bench' / 'bench_window.py')],
}
#: ./run help block of each command (a variant is described in its command's block)
BLOCK = {'bench fleet --realtime': 'bench fleet'}

#: every ./run bench script: an unknown flag is an error (exit 2) naming it
BENCHES = ['certificate', 'suite', 'auth', 'view', 'plan', 'planexec', 'fleet', 'fleet_realtime',
           'envelope', 'robust', 'identify', 'audit', 'feeder', 'device', 'window', 'hosts']


def _usage_block(text: str, cmd: str) -> str:
    """The lines of ``./run help`` that describe ``cmd`` (to the next command)."""
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if re.match(rf'\s{{2}}{re.escape(cmd)}\b', ln))
    end = next((i for i in range(start + 1, len(lines))
                if re.match(r'\s{2}[a-z]', lines[i]) and not lines[i].startswith('   ')),
               len(lines))
    return '\n'.join(lines[start:end])


@pytest.fixture(scope='module')
def usage():
    r = subprocess.run([str(ROOT / 'run'), 'help'], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0
    return r.stdout


@pytest.mark.parametrize('cmd', sorted(COMMANDS))
def test_usage_lists_every_option(usage, cmd):
    r = subprocess.run([*COMMANDS[cmd], '--help'], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    options = set(re.findall(r'(?<![\w-])(--[a-z][a-z-]*)', r.stdout)) - {'--help'}
    options -= set(re.findall(r'--[a-z][a-z-]*', cmd))      # the variant's own flag
    assert options, r.stdout
    block = _usage_block(usage, BLOCK.get(cmd, cmd))
    missing = sorted(o for o in options if o not in block)
    assert not missing, f'./run help does not list {missing} for {cmd}:\n{block}'


def test_node_and_replay_domain_options_are_listed(usage):
    """The options ./run adds itself (inv_bringup.launch)."""
    assert '--domain N' in _usage_block(usage, 'node')
    assert '--namespace NS' in _usage_block(usage, 'node')
    assert '--domain N' in _usage_block(usage, 'replay')


@pytest.mark.parametrize('bench', BENCHES)
def test_unknown_bench_flags_are_errors(bench):
    r = subprocess.run([sys.executable, str(ROOT / 'bench' / f'bench_{bench}.py'),
                        '--no-such-flag'], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and '--no-such-flag' in r.stderr, \
        f'bench {bench} with an unknown flag: exit {r.returncode}, stderr {r.stderr[-300:]!r}'


@pytest.mark.parametrize('argv, says', [
    (['setup', '--help'], 'only set up'),
    (['exec', '--help'], 'usage: ./run exec CMD'),
    (['node', '--help'], 'start one node as its own process'),
    (['node', '-h'], 'start one node as its own process'),
    (['up', '--help'], 'up --fleet FLEET.yaml'),
])
def test_help_of_each_command_prints_its_usage(argv, says):
    r = subprocess.run([str(ROOT / 'run'), *argv], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and says in r.stdout, \
        (f'./run {" ".join(argv)}: exit {r.returncode}, expected {says!r} on stdout; '
         f'stdout {r.stdout[-400:]!r}, stderr {r.stderr[-400:]!r}')


def test_a_run_inside_the_project_environment_keeps_its_set_up_interpreter():
    """``./run`` called from ``./run exec`` / ``./run test`` (the venv's bin first on PATH)
    sets up with the same interpreter as from a plain shell: it used to take the venv's
    python3, which changed the venv's stamp, reinstalled it and rebuilt the whole workspace."""
    import os
    venv_bin = str(ROOT / '.venv' / 'bin')
    plain = os.pathsep.join(p for p in os.environ.get('PATH', '').split(os.pathsep)
                            if p != venv_bin)
    got = {}
    for name, path in (('plain', plain), ('nested', os.pathsep.join([venv_bin, plain]))):
        env = dict(os.environ, PATH=path)
        env.pop('PYTHON', None)
        r = subprocess.run([str(ROOT / 'run'), 'setup', '--print-python'], capture_output=True,
                           text=True, timeout=60, env=env)
        assert r.returncode == 0 and r.stdout.strip(), (name, r.stdout, r.stderr[-500:])
        got[name] = r.stdout.strip()
    assert got['nested'] == got['plain'] and '.venv' not in got['nested'], got
