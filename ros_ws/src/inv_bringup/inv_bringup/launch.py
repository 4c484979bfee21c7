"""``./run node`` and ``./run replay``: where they run, then exec the real program.

* ``node NAME [--domain N] [--namespace NS] [--state FILE] [ARGS...]``: joins the
  suite of ``./run up`` (domain and namespace from its state file, see
  :mod:`inv_bringup.isolation`), prints the domain, and execs the node with ARGS
  (``--ros-args ...``, ``--help``); the node goes into the suite's namespace unless
  ARGS remap ``__ns``.
* ``replay BAG [--domain N] [ARGS...]``: republishing runs on ``--domain N``, else a
  free domain it reserves for its lifetime (printed, so that a listener can join it);
  ``--recertify``, ``--audit`` and ``--recover`` start no ROS and run as they are.
"""

from __future__ import annotations

import os
import sys

from inv_bringup.isolation import DomainBusy, DomainReservation, isolate_env, resolve_join
from inv_bringup.names import admission_namespace, check_namespace
from inv_bringup.supervise import exe as exe_path

__all__ = ['main']

#: The nodes ``./run node NAME`` starts: name -> (package, executable); and the other names
#: it takes for each (its package, its executable). The one table (``run`` defers to it).
NODES = {'sim': ('inv_sim', 'sim_node'), 'controller': ('inv_controller', 'controller_node'),
         'admission': ('inv_admission', 'admission_node'), 'recorder': ('inv_bag', 'recorder_node'),
         'driver': ('inv_driver', 'driver_node'), 'grid': ('inv_grid', 'grid_node')}
ALIASES = {'inv_sim': 'sim', 'sim_node': 'sim', 'inv_controller': 'controller',
           'controller_node': 'controller', 'inv_admission': 'admission',
           'admission_node': 'admission', 'recorder_node': 'recorder', 'inv_driver': 'driver',
           'driver_node': 'driver', 'inv_grid': 'grid', 'grid_node': 'grid'}


def _take(args: list, flag: str):
    """Remove ``flag VALUE`` / ``flag=VALUE`` from ``args`` (before ``--ros-args``); VALUE."""
    end = args.index('--ros-args') if '--ros-args' in args else len(args)
    for i in range(end):
        if args[i] == flag:
            if i + 1 >= end:
                raise ValueError(f'{flag} needs a value')
            v = args[i + 1]
            del args[i:i + 2]
            return v
        if args[i].startswith(flag + '='):
            v = args[i].split('=', 1)[1]
            del args[i]
            return v
    return None


def _int(flag: str, v):
    if v is None:
        return None
    try:
        return int(v)
    except ValueError:
        raise ValueError(f'{flag} {v!r} is not an integer') from None


def _node(argv: list) -> int:
    if not argv:
        print('usage: ./run node NAME [--domain N] [--namespace NS] [--state FILE] '
              '[--help | --ros-args ...]', file=sys.stderr)
        return 2
    name = ALIASES.get(argv[0], argv[0])
    if name not in NODES:
        print(f"error: unknown node '{argv[0]}' (one of: {', '.join(NODES)})", file=sys.stderr)
        return 2
    args = list(argv[1:])
    try:
        domain = _int('--domain', _take(args, '--domain'))
        ns_arg = _take(args, '--namespace')
        state = _take(args, '--state')
        domain, ns, source = resolve_join(domain, check_namespace(ns_arg or '/inverter'), state)
        exe = exe_path(*NODES[name])
    except (ValueError, FileNotFoundError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    isolate_env(domain)
    if '--help' not in args and '-h' not in args:
        print(f'ROS domain {domain} ({source}), namespace {ns}', file=sys.stderr, flush=True)
        remapped = any(a.startswith('__ns:=') for a in args)
        if name != 'recorder' and not remapped:
            node_ns = admission_namespace(ns) if name == 'admission' else ns
            if '--ros-args' not in args:
                args.append('--ros-args')
            i = args.index('--ros-args') + 1
            args[i:i] = ['-r', f'__ns:={node_ns}']
    os.execv(sys.executable, [sys.executable, exe, *args])
    return 2      # not reached


def _replay(argv: list) -> int:
    args = list(argv)
    try:
        domain = _int('--domain', _take(args, '--domain'))
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    publishes = not any(a in ('--recertify', '--audit', '-h', '--help') or
                        a.startswith('--recover') for a in args)
    if publishes:
        res = DomainReservation(domain)
        try:
            domain = res.acquire()
        except (DomainBusy, RuntimeError, ValueError) as exc:
            print(f'error: {exc}', file=sys.stderr)
            return 2
        # the reservation is held by the replay process itself, for its lifetime
        res.keep_across_exec()
        isolate_env(domain)
        print(f'replay: publishing on ROS domain {domain} (reserved; listen with '
              f'ROS_DOMAIN_ID={domain} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST)',
              file=sys.stderr, flush=True)
    os.execv(sys.executable, [sys.executable, '-m', 'inv_bag.replay', *args])
    return 2      # not reached


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ('node', 'replay'):
        print('usage: python -m inv_bringup.launch node|replay ...', file=sys.stderr)
        return 2
    return _node(argv[1:]) if argv[0] == 'node' else _replay(argv[1:])


if __name__ == '__main__':
    raise SystemExit(main())
