"""./run up [--fleet FLEET.yaml]: start the suite, or a fleet of suites, until a signal.

One argparse parser for every kind of ``./run up``: what runs is a mutually exclusive
group (nothing: one simulated suite, :mod:`inv_bringup.up`; ``--fleet FLEET.yaml``: a
fleet, :mod:`inv_bringup.fleet_up`); the options every kind takes, then each kind's own
options in its argument group, defaults per kind (:data:`KINDS`). Another kind (a device
at ``--device HOST:PORT``) is one option in the group, one entry in :data:`KINDS` and its
runner.
"""

from __future__ import annotations

import argparse
import sys

from inv_bringup import device_up, fleet_up, up
from inv_bringup.cli_kinds import resolve_kind
from inv_bringup.isolation import domain_arg, domain_from_env
from inv_ros.topics import DEFAULT_NAMESPACE

__all__ = ['KINDS', 'parser', 'parse', 'main']

#: kind -> {dest: default} of the options only it takes, and of those every kind takes
#: (:data:`SHARED`) with a default of its own.
KINDS = {
    'suite': {'grid': 'random_walk', 'timing': 'wait', 'namespace': DEFAULT_NAMESPACE,
              'timeout': 30.0},
    'fleet': {'processes': 'inverter', 'timeout': 90.0},
    'device': {'read_only': False, 'device_file': None, 'window_min': None,
               'namespace': DEFAULT_NAMESPACE, 'timeout': 30.0},
}
#: options every kind takes whose default is the kind's
SHARED = ('timeout',)
#: how an error message names each kind
LABEL = {'suite': 'one suite', 'fleet': '--fleet', 'device': '--device'}
#: kind -> its runner (parsed arguments -> exit status)
RUN = {'suite': up.run, 'fleet': fleet_up.run, 'device': device_up.run}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog='./run up', description=__doc__.splitlines()[0],
        epilog='one suite: ./run up [--record [BAG]] [--view [PORT]] ...; a fleet '
               '(docs/fleet.md): ./run up --fleet FLEET.yaml [--record [BAG]] '
               '[--processes inverter|node] ...; a device (docs/device.md): ./run up '
               '--device HOST:PORT [--read-only] [--device-file FILE] [--record [BAG]]')
    what = ap.add_mutually_exclusive_group()      # what runs; default: one simulated suite
    what.add_argument('--fleet', default=None, metavar='FLEET.yaml',
                      help='a fleet: every inverter of the fleet file its own suite, the '
                           'dispatcher and one recorder (docs/fleet.md); a feeder file: its '
                           'fleet, the grid node in the loop (docs/feeder.md)')
    what.add_argument('--device', default=None, type=device_up.parse_device,
                      metavar='HOST:PORT',
                      help='a SunSpec inverter over Modbus TCP (e.g. 127.0.0.1:1502 of ./run '
                           'device): its driver instead of simulator and controller, admission '
                           'and recorder as before (docs/device.md)')
    ap.add_argument('--record', nargs='?', const='', default=None, metavar='BAG',
                    help='also record to this .mcap (default bags/up_<time>.mcap; a fleet: '
                         'the whole fleet, default bags/fleet_<time>.mcap)')
    ap.add_argument('--domain', type=domain_arg, default=None, metavar='N',
                    help='ROS domain id (default: $ROS_DOMAIN_ID, else a free one); held '
                         'reserved while the suite runs')
    ap.add_argument('--state', default=None, metavar='FILE',
                    help='state file read by ./run admit and ./run node (default '
                         '.setup/up/<namespace>.json; a fleet: .setup/up/fleet.json, read by '
                         './run admit --fleet)')
    ap.add_argument('--timeout', type=float, default=None, metavar='S',
                    help='seconds to wait for every node to be ready (default 30; a fleet: 90)')
    ap.add_argument('--view', nargs='?', type=int, const=8765, default=None, metavar='PORT',
                    help='also serve the live view (Foxglove, ws://127.0.0.1:PORT, read-only; '
                    'default 8765; a fleet: every inverter; docs/view.md)')
    ap.add_argument('--keys', default=None, metavar='DIR',
                    help='key directory (default $INV_KEYS_DIR, else ~/.config/inv-suite/keys); '
                         'created with ./run keys init when it does not exist; a fleet: the '
                         'dispatcher signs with DIR/dispatcher.key, the admissions accept '
                         'reservations from DIR/dispatchers')
    ap.add_argument('--no-keys-init', action='store_true',
                    help='stop instead of creating a key set when there is none')
    suite = ap.add_argument_group('one suite (without --fleet)')
    suite.add_argument('--grid', default=None, help='simulator grid profile (default '
                       'random_walk)')
    suite.add_argument('--timing', choices=('wait', 'hold'), default=None,
                       help='simulator timing policy: wait (default; each step waits for its '
                       'own command, the loop the certificates prove) or hold (a command a '
                       'period late: the latest one is held; for studying late controllers, '
                       'labelled in the bag and the audit)')
    suite.add_argument('--namespace', default=None, metavar='NS',
                       help=f'namespace of the suite (default {DEFAULT_NAMESPACE})')
    fleet = ap.add_argument_group('a fleet (--fleet)')
    fleet.add_argument('--processes', choices=fleet_up.PROCESS_LAYOUTS, default=None,
                       help='one process per inverter, its simulator, controller and admission '
                            'composed (default; about half the CPU of node processes at 1 kHz, '
                            'docs/fleet.md), or one per node')
    device = ap.add_argument_group('a device (--device)')
    device.add_argument('--read-only', action='store_const', const=True, default=None,
                        help='read and certify only: the driver never writes the device')
    device.add_argument('--device-file', default=None, metavar='FILE',
                        help='the device file: R, L, uncertainty, gain, ts, delay of its loop '
                             '(default: the suite defaults, which ./run device runs)')
    device.add_argument('--window-min', type=_periods, default=None, metavar='PERIODS',
                        help="the driver's least write window, control periods (default 50, "
                             '200 for a device file with a delay: its re-verification takes '
                             'tens of ms, docs/device.md)')
    return ap


def _periods(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a whole number of periods') from None
    if not 0 <= n <= 100000:
        raise argparse.ArgumentTypeError(f'{n} periods: 0 ... 100000')
    return n


def parse(argv=None) -> argparse.Namespace:
    """The parsed arguments with ``kind`` and every default of that kind filled in; an
    option of another kind is an argparse error (exit 2, naming it)."""
    ap = parser()
    args = ap.parse_args(argv)
    kind = 'fleet' if args.fleet is not None else 'device' if args.device is not None \
        else 'suite'
    return resolve_kind(ap, args, kind, KINDS, LABEL, SHARED)


def main(argv=None) -> int:
    args = parse(argv)
    try:
        args.domain = domain_from_env(args.domain)
    except argparse.ArgumentTypeError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    return RUN[args.kind](args)


if __name__ == '__main__':
    raise SystemExit(main())
