"""./run up: the suite as separate processes over DDS, in real time.

Starts the simulator (real time, wall timer at ts), the controller and the
admission node (and with ``--record`` the recorder), each its own process,
with one shared configuration (plant defaults, gain and ts from
inv_core/controller.yaml). Ctrl-C, SIGINT or SIGTERM stops them all, in order
(simulator first, recorder last; bounded). It runs on a reserved ROS domain
(``--domain``, else ``$ROS_DOMAIN_ID``, else a free one) and writes where it runs
to a state file that ``./run admit`` and ``./run node`` read
(:mod:`inv_bringup.isolation`).
"""

from __future__ import annotations

import secrets
import sys
import time
from pathlib import Path

from inv_bringup.isolation import state_path
from inv_bringup.key_setup import prepare_keys
from inv_bringup.names import admission_namespace, check_namespace, recorded_topics, suite_names
from inv_bringup.scenario import config_gain
from inv_bringup.supervise import (exe, owner_of, run_until_stopped, serve, start_processes,
                                   stop_in_order, wait_for_graph)
from inv_ros.topics import COMMAND, DECISIONS, DEFAULT_NAMESPACE, MEASUREMENT, SETPOINT

__all__ = ['run', 'node_commands', 'start', 'stop', 'new_pairing_token', 'float_array']


def float_array(v) -> str:
    """A ROS parameter value of floats: ``[1.0,2.0]``."""
    return '[' + ','.join(repr(float(x)) for x in v) + ']'


def new_pairing_token() -> str:
    """A random token that pairs one controller with one admission node (not a secret:
    it prevents accidents between suites, not attacks)."""
    return 'pair-' + secrets.token_hex(8)


def node_commands(*, gain, ts, mode='realtime', grid=None, record=None, extra=None,
                  namespace=DEFAULT_NAMESPACE, pairing_token=None, view=None,
                  timing='wait', record_extra=None) -> dict:
    """name -> argv of each node process, all in ``namespace``.

    ``timing``: the simulator's timing policy (``wait``: each step waits for its own
    command; ``hold``: a late command's step holds the latest one; docs/nodes.md).

    ``pairing_token`` (default: a new random one) goes to the controller and the
    admission node, so that the controller applies only this admission node's setpoints.
    ``view``: Foxglove port of the live view (inv_view). ``record_extra``: topic -> type
    recorded besides the suite's (a device's driver: its ``write_window``).
    """
    py = sys.executable
    namespace = check_namespace(namespace)
    names = suite_names(namespace)
    ns = ['-r', f'__ns:={namespace}']
    common = ['-p', f'ts:={ts!r}']
    grid = grid or {}
    topics = recorded_topics(namespace)
    # the simulator holds until every node that takes its measurements (and the recorder,
    # which also takes the truth) is matched: no run step goes unrecorded or uncontrolled
    wait = {names[MEASUREMENT]: 2, names[COMMAND]: 1}
    if record:
        wait = {t: wait.get(t, 0) + 1 for t in topics if t != names[SETPOINT]}
    # A subscription in the graph is not yet matched by every writer (FastDDS may take up to
    # its 3 s participant-announcement period): with a recorder, hold one period more.
    sim = [py, exe('inv_sim', 'sim_node'), '--ros-args', *ns, '-p', f'mode:={mode}', *common,
           '-p', 'wait_for:=' + ', '.join(f'{t}:{n}' for t, n in wait.items()),
           '-p', f'start_grace:={3.0 if record else 1.0}', '-p', f'timing:={timing}']
    for k, v in grid.items():
        sim += ['-p', f'grid.{k}:={v}']
    token = pairing_token if pairing_token is not None else new_pairing_token()
    pair = ['-p', f'pairing_token:={token}']
    adm_extra = ['-p', f'controller_node:={names["controller"]}']
    cmds = {
        'sim': sim,
        'controller': [py, exe('inv_controller', 'controller_node'), '--ros-args', *ns,
                       *common, '-p', f'gain:={float_array(gain)}', *pair],
        'admission': [py, exe('inv_admission', 'admission_node'), '--ros-args',
                      '-r', f'__ns:={admission_namespace(namespace)}', *common,
                      '-p', f'gain:={float_array(gain)}', *adm_extra, *pair],
    }
    rec_topics = {**topics, **(record_extra or {})}
    if view is not None:
        from inv_view.view_topics import view_topics   # inv_view: only with --view
        decisions = names[DECISIONS]
        cmds['view'] = [py, exe('inv_view', 'view_node'), '--ros-args', *common,
                        '-p', f'gain:={float_array(gain)}', '-p', f'port:={int(view)}',
                        '-p', f'decisions_topic:={decisions}']
        rec_topics.update(view_topics())
    if record:
        tl = '[' + ','.join(f'"{t}:{ty}"' for t, ty in rec_topics.items()) + ']'
        cmds['recorder'] = [py, exe('inv_bag', 'recorder_node'), '--ros-args', *ns,
                            '-p', f'output:={record}', '-p', f'topics:={tl}']
    for name, args in (extra or {}).items():
        cmds[name] = cmds[name] + list(args)
    return cmds


def start(cmds: dict, env=None, *, record_path=None, timeout: float = 20.0,
          namespace=DEFAULT_NAMESPACE, should_stop=None) -> dict:
    """Start every node process of one suite and return once every node is ready (see
    :func:`inv_bringup.supervise.wait_for_graph`); a recorder first
    (:func:`inv_bringup.supervise.start_processes`). ``should_stop()`` true (a signal)
    stops everything started and raises :class:`~inv_bringup.supervise.Interrupted`."""
    def ready(procs):
        wait_for_graph(namespace=namespace, nodes=list(procs), procs=procs,
                       recorder='recorder' in procs, timeout=timeout, should_stop=should_stop)
    return start_processes(cmds, env, record_path=record_path, timeout=timeout, ready=ready,
                           stop_fn=stop)


def stop(procs: dict, timeout: float = 10.0) -> dict:
    """SIGINT the processes one by one in order, the simulator first and the recorder last
    (so it takes everything the others sent), each given up to ``timeout`` before SIGKILL;
    name -> code."""
    order = {n: i for i, n in enumerate(procs)}
    return stop_in_order(procs, lambda n: ({'sim': 0, 'recorder': 2}.get(n, 1), order[n]),
                         timeout)


def run(args) -> int:
    """``./run up``: one simulated suite until a signal (``args``: parsed by
    :mod:`inv_bringup.up_cli`, ``args.domain`` resolved); the exit status."""
    try:
        ns = check_namespace(args.namespace)
        suite_names(ns)
    except ValueError as exc:
        print(f'error: --namespace: {exc}', file=sys.stderr)
        return 2
    try:
        keys_line = prepare_keys(args.keys, create=not args.no_keys_init)
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    print(keys_line, flush=True)
    state_file = Path(args.state) if args.state else state_path(ns)
    other = owner_of(state_file)
    if other is not None:
        print(f'error: another ./run up (pid {other["pid"]}, ROS domain {other["domain"]}, '
              f'namespace {other["namespace"]}) owns {state_file}; stop it, or start this one '
              'with --namespace NS (or --state FILE)', file=sys.stderr)
        return 2

    def start_suite(domain, stopping):
        print(f'ROS domain {domain} (reserved), namespace {ns}: starting the suite', flush=True)
        gain, ts = config_gain()
        record = None
        if args.record is not None:
            record = args.record or str(Path('bags') / time.strftime('up_%Y%m%dT%H%M%S.mcap'))
        cmds = node_commands(gain=gain, ts=ts, grid={'kind': args.grid}, record=record,
                             timing=args.timing, namespace=ns, view=args.view)
        procs = start(cmds, record_path=record, timeout=args.timeout, namespace=ns,
                      should_stop=lambda: stopping['flag'])
        ns_opt = '' if ns == DEFAULT_NAMESPACE else f' --namespace {ns}'
        return lambda: run_until_stopped(
            procs, stopping, state_file=state_file,
            state={'domain': domain, 'namespace': ns, 'record': record},
            banner=f'suite up on ROS domain {domain}, namespace {ns} ({", ".join(procs)} '
                   f'ready){f", recording to {record}" if record else ""}; state in '
                   f'{state_file}\n  in another terminal: ./run admit --p 500 --q 0{ns_opt}   '
                   '(Ctrl-C here stops the suite)',
            what='node process', stopping_line='stopping the suite (simulator first, recorder '
            'last)', stop_fn=stop, name='suite')

    # SIGINT and SIGTERM stop the suite, in order (also a background ./run up &)
    return serve(args.domain, start_suite, stopped_line='every node started is stopped')
