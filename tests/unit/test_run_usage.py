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
    'up': [sys.executable, '-m', 'inv_bringup.up'],
    'admit': [sys.executable, '-m', 'inv_bringup.admit'],
    'replay': [sys.executable, '-m', 'inv_bag.replay'],
    'reproduce': [sys.executable, '-m', 'inv_analysis.reproduce'],
    'bench suite': [sys.executable, str(ROOT / 'bench' / 'bench_suite.py')],
    'bench auth': [sys.executable, str(ROOT / 'bench' / 'bench_auth.py')],
    'bench plan': [sys.executable, str(ROOT / 'bench' / 'bench_plan.py')],
    'bench fleet': [sys.executable, str(ROOT / 'bench' / 'bench_fleet.py')],
}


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
    assert options, r.stdout
    block = _usage_block(usage, cmd)
    missing = sorted(o for o in options if o not in block)
    assert not missing, f'./run help does not list {missing} for {cmd}:\n{block}'


def test_node_and_replay_domain_options_are_listed(usage):
    """The options ./run adds itself (inv_bringup.launch)."""
    assert '--domain N' in _usage_block(usage, 'node')
    assert '--namespace NS' in _usage_block(usage, 'node')
    assert '--domain N' in _usage_block(usage, 'replay')
