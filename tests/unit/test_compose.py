"""One process per inverter (inv_bringup.compose): its arguments, the fleet's process
layouts, one-line start-up errors, and a clean stop on SIGINT."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from waiting import wait_until

from inv_bringup.compose import compose_argv, parse_args


def test_parse_args_splits_the_nodes_and_their_own_arguments():
    name, nodes = parse_args(['--name', 'inv1', '--node', 'sim', '--ros-args', '-p', 'a:=1',
                              '--node', 'admission', '--ros-args', '-r', '__ns:=/inv1'])
    assert name == 'inv1'
    assert nodes == [('sim', ['--ros-args', '-p', 'a:=1']),
                     ('admission', ['--ros-args', '-r', '__ns:=/inv1'])]


@pytest.mark.parametrize('argv, needle', [
    ([], 'no --node'),
    (['--node'], 'needs a kind'),
    (['--node', 'toaster'], 'unknown node kind'),
    (['--node', 'sim', '--node', 'sim'], 'given twice'),
    (['-p', 'x:=1', '--node', 'sim'], 'before the first --node'),
    (['--name'], '--name needs a value'),
])
def test_parse_args_refuses_with_the_reason(argv, needle):
    with pytest.raises(ValueError, match=needle):
        parse_args(argv)


def test_compose_argv_keeps_each_nodes_arguments_in_the_simulator_first_order():
    argv = compose_argv('inv2', {'admission': ['py', 'adm', '--ros-args', '-p', 'b:=2'],
                                 'sim': ['py', 'sim', '--ros-args', '-p', 'a:=1']})
    assert argv[1:5] == ['-m', 'inv_bringup.compose', '--name', 'inv2']
    assert argv[5:] == ['--node', 'sim', '--ros-args', '-p', 'a:=1',
                        '--node', 'admission', '--ros-args', '-p', 'b:=2']


def test_fleet_commands_one_process_per_inverter_or_per_node(tmp_path):
    from inv_bringup.fleet_up import _order, fleet_commands
    from inv_fleet import load_fleet
    f = tmp_path / 'f.yaml'
    f.write_text('fleet:\n  name: t\n  inverters:\n    - name: a\n    - name: b\n')
    fleet = load_fleet(f)
    per_node = fleet_commands(fleet, f, record=str(tmp_path / 'x.mcap'))
    per_inv = fleet_commands(fleet, f, record=str(tmp_path / 'x.mcap'), processes='inverter')
    assert set(per_inv) == {'a', 'b', 'dispatcher', 'recorder'}
    assert {'a/sim', 'a/controller', 'a/admission'} <= set(per_node)
    for name in ('a', 'b'):
        _, nodes = parse_args(per_inv[name][per_inv[name].index('--name'):])
        assert [k for k, _ in nodes] == ['sim', 'controller', 'admission']
        for kind, args in nodes:          # the same node arguments as the separate process
            strip = lambda a: [x for x in a if not x.startswith('pairing_token:=')]  # noqa: E731
            assert strip(args) == strip(per_node[f'{name}/{kind}'][2:])
        tokens = {x for _, a in nodes for x in a if x.startswith('pairing_token:=')}
        assert len(tokens) == 1           # the controller and admission of one inverter pair
    # composed inverters stop before the dispatcher and the recorder
    assert _order('a') < _order('dispatcher') < _order('recorder')
    with pytest.raises(ValueError, match='processes'):
        fleet_commands(fleet, f, processes='thread')


def _interrupt_after(p, needle: str, settle_s: float = 0.0) -> str:
    """SIGINT ``p`` once ``needle`` appears on its stderr (then ``settle_s`` later); its
    stderr. Bounded; the process is killed if it does not end."""
    try:
        def said() -> bool:
            line = p.stderr.readline()
            assert line or p.poll() is None, f'the process ended before {needle!r}'
            return needle in line
        assert wait_until(said, timeout=60, period=0.0), f'no {needle!r} within 60 s'
        time.sleep(settle_s)
        p.send_signal(signal.SIGINT)
        _out, err = p.communicate(timeout=30)
        return err
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)


def _compose(args, **kw):
    return subprocess.Popen([sys.executable, '-m', 'inv_bringup.compose', *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_a_bad_parameter_is_one_line_naming_the_node_and_exit_2():
    p = _compose(['--name', 'invx', '--node', 'sim', '--ros-args', '-p', 'ts:=-1.0'])
    out, err = p.communicate(timeout=60)
    assert p.returncode == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith('error: invx/sim: '), err
    assert 'ts' in lines[0] and 'Traceback' not in err


@pytest.mark.parametrize('layout', ['composed', 'one node'])
def test_sigint_stops_cleanly_without_a_traceback(layout):
    # Ctrl-C lands while callbacks run at 1 kHz: no KeyboardInterrupt traceback, no FATAL
    # (inv_ros.nodemain.quiet_interrupts), exit 0
    ns = f'/compose_{os.getpid()}_{layout[0]}'
    common = ['--ros-args', '-r', f'__ns:={ns}', '-p', 'ts:=0.001']
    if layout == 'composed':
        p = _compose(['--name', 'invc', '--node', 'sim', *common, '-p', 'mode:=realtime',
                      '--node', 'controller', *common, '--node', 'admission', *common])
    else:
        p = subprocess.Popen([sys.executable, '-m', 'inv_sim.sim_node', *common,
                              '-p', 'mode:=realtime'], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    err = _interrupt_after(p, 'simulating realtime', settle_s=1.0)  # callbacks in flight
    assert p.returncode == 0, err
    assert 'Traceback' not in err and 'FATAL' not in err, err


def test_sigint_while_the_nodes_are_being_built_is_a_clean_stop():
    # the signal lands after the controller is built, while the admission is: exit 0, no
    # "error:" line (a node built on a context that went away is not a start-up error)
    ns = f'/compose_{os.getpid()}_start'
    common = ['--ros-args', '-r', f'__ns:={ns}', '-p', 'ts:=0.001']
    p = _compose(['--name', 'invs', '--node', 'sim', *common, '-p', 'mode:=realtime',
                  '--node', 'controller', *common, '--node', 'admission', *common])
    err = _interrupt_after(p, 'controller K=')
    assert p.returncode == 0, err
    assert 'error:' not in err and 'Traceback' not in err, err
