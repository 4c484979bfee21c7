"""``./run up`` and ``./run admit`` parse their kinds with argparse: a mutually exclusive
group says what runs (whom to ask), each kind fills its own defaults, and an option of
another kind is an argparse error naming it (exit 2)."""

from __future__ import annotations

import pytest

from inv_bringup import admit, fleet_up, up, up_cli
from inv_bringup.cli_kinds import resolve_kind


def test_up_without_fleet_is_one_suite_with_its_defaults():
    args = up_cli.parse(['--grid', 'constant'])
    assert (args.kind, args.grid, args.timing, args.namespace, args.timeout) == \
        ('suite', 'constant', 'wait', '/inverter', 30.0), vars(args)
    assert args.processes is None, 'a fleet option got a value for one suite'
    assert up_cli.RUN[args.kind] is up.run


def test_up_fleet_is_a_fleet_with_its_defaults():
    args = up_cli.parse(['--fleet', 'f.yaml', '--record'])
    assert (args.kind, args.fleet, args.processes, args.timeout, args.record) == \
        ('fleet', 'f.yaml', 'inverter', 90.0, ''), vars(args)
    assert args.grid is None and args.namespace is None, vars(args)
    assert up_cli.RUN[args.kind] is fleet_up.run


@pytest.mark.parametrize('argv, flag', [
    (['--fleet', 'f.yaml', '--grid', 'sine'], '--grid'),
    (['--fleet', 'f.yaml', '--namespace', '/a'], '--namespace'),
    (['--processes', 'node'], '--processes'),
])
def test_up_an_option_of_another_kind_is_an_error_naming_it(argv, flag, capsys):
    with pytest.raises(SystemExit) as exc:
        up_cli.parse(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and flag in err, f'exit {exc.value.code}, stderr {err!r}'


def test_up_timeout_given_is_kept_for_either_kind():
    assert up_cli.parse(['--timeout', '7']).timeout == 7.0
    assert up_cli.parse(['--fleet', 'f.yaml', '--timeout', '7']).timeout == 7.0


def test_admit_kinds_and_their_defaults():
    ap = admit.parser()
    one = ap.parse_args(['--p', '1', '--q', '0'])
    resolve_kind(ap, one, 'suite', admit.KINDS, admit.LABEL, ('timeout',))
    assert (one.timeout, one.ack_timeout, one.mode, one.json, one.no_plot) == \
        (5.0, 5.0, '', False, False), vars(one)
    fl = ap.parse_args(['--fleet', '--p', '1', '--q', '0'])
    resolve_kind(ap, fl, 'fleet', admit.KINDS, admit.LABEL, ('timeout',))
    assert fl.timeout == 30.0, vars(fl)


@pytest.mark.parametrize('flag', ['--json', '--no-plot', '--mode=steady', '--ack-timeout=3',
                                  '--namespace=/a', '--service=/x'])
def test_admit_fleet_refuses_an_option_of_one_suite(flag, capsys):
    assert admit.main(['--fleet', '--p', '1', '--q', '0', flag]) == admit.EXIT_ERROR
    err = capsys.readouterr().err
    assert flag.split('=')[0] in err and 'not of --fleet' in err, err
