"""One process for one inverter's suite: its simulator, controller and admission nodes.

ROS 2 composition, as a component container does it: the nodes are the same classes
as ``./run node sim|controller|admission`` starts, each with its own ROS arguments
(namespace, parameters), created in one process and one rclpy Context. They still talk
over DDS topics and services (everyone on the domain sees and can record them; Fast
DDS delivers between a writer and a reader of the same process without the transport).
Why: at 1 kHz each message between *processes* costs a wake-up of the receiving
process and its DDS threads. Measured here at 1 kHz (docs/fleet.md section 8): one
inverter's three nodes as three processes 97 % of one core, composed 53 %; with the
recorder and the dispatcher reading them, 91-100 % against 72-83 %.

Two executor threads (rclpy's EventsExecutor): the control loop (simulator,
controller) in the main thread, the admission (requests, certificates, its 1 kHz
measurement subscription) in a second one, so that a request being certified does
not hold the loop's callbacks in one queue; the interpreter's thread switch interval
is lowered so that the loop waits about ``SWITCH_INTERVAL_S``, not Python's 5 ms, for
the GIL.

Usage (what ``./run up --fleet`` starts per inverter)::

    python -m inv_bringup.compose --name inv1 \\
        --node sim --ros-args -r __ns:=/inv1 -p mode:=realtime ... \\
        --node controller --ros-args -r __ns:=/inv1 ... \\
        --node admission --ros-args -r __ns:=/inv1 ...

Start-up errors are one line each (``error: inv1/sim: ...``) and exit status 2, as for
one node (:func:`inv_ros.nodemain.run_node`); Ctrl-C, SIGINT or SIGTERM stop every node
(the simulator's destroyed first) and exit 0.
"""

from __future__ import annotations

import importlib
import sys

from inv_ros.nodemain import EXIT_CONFIG, EXIT_OK, quiet_interrupts, serve

__all__ = ['KINDS', 'LOOP_KINDS', 'SWITCH_INTERVAL_S', 'parse_args', 'compose_argv', 'main']

#: Node kind -> (module, class) of the node the kind starts.
KINDS = {
    'sim': ('inv_sim.sim_node', 'SimNode'),
    'controller': ('inv_controller.controller_node', 'ControllerNode'),
    'admission': ('inv_admission.admission_node', 'AdmissionNode'),
}
#: Kinds spun by the loop executor (main thread); the others by the service executor.
LOOP_KINDS = ('sim', 'controller')
#: sys.setswitchinterval in a composed process (Python's default is 5 ms).
SWITCH_INTERVAL_S = 2e-4



def parse_args(argv) -> tuple[str, list]:
    """``[--name NAME] --node KIND ARGS... [--node KIND ARGS...]`` -> (name, [(kind, args)]).

    ``ARGS`` are that node's own command-line arguments (``--ros-args ...``). ValueError
    names what is wrong: no node, an unknown or repeated kind, a missing name.
    """
    argv = list(argv)
    name = 'suite'
    if argv[:1] == ['--name']:
        if len(argv) < 2 or argv[1].startswith('--'):
            raise ValueError('--name needs a value')
        name, argv = argv[1], argv[2:]
    nodes: list = []
    for a in argv:
        if a == '--node':
            nodes.append(None)
        elif nodes and nodes[-1] is None:
            if a not in KINDS:
                raise ValueError(f'unknown node kind {a!r} (one of: {", ".join(KINDS)})')
            if any(k == a for k, _ in nodes[:-1]):
                raise ValueError(f'node kind {a!r} given twice')
            nodes[-1] = (a, [])
        elif nodes:
            nodes[-1][1].append(a)
        else:
            raise ValueError(f'unexpected argument {a!r} before the first --node')
    if not nodes:
        raise ValueError('no --node KIND given')
    if nodes[-1] is None:
        raise ValueError('--node needs a kind')
    return name, nodes


def compose_argv(name: str, node_argvs: dict) -> list:
    """The argv (``sys.executable -m inv_bringup.compose ...``) of one composed process
    from ``kind -> argv`` of the separate node processes (their arguments after the
    executable are kept as they are)."""
    argv = [sys.executable, '-m', 'inv_bringup.compose', '--name', name]
    for kind in KINDS:
        if kind in node_argvs:
            argv += ['--node', kind, *node_argvs[kind][2:]]
    return argv


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] in (['--help'], ['-h']):
        print(__doc__)
        return EXIT_OK
    try:
        name, nodes = parse_args(argv)
    except ValueError as exc:
        print(f'error: compose: {exc}', file=sys.stderr, flush=True)
        return EXIT_CONFIG
    import rclpy


    sys.setswitchinterval(SWITCH_INTERVAL_S)
    stop = quiet_interrupts()
    rclpy.init(args=['compose'])

    def factory(kind, args):
        module, cls = KINDS[kind]
        return lambda: getattr(importlib.import_module(module), cls)(cli_args=args)
    return serve([(f'{name}/{kind}', factory(kind, args), 0 if kind in LOOP_KINDS else 1)
                  for kind, args in nodes], stop)


if __name__ == '__main__':
    raise SystemExit(main())
