"""./run up --fleet FLEET.yaml: a fleet of suites as separate processes over DDS.

``FLEET.yaml`` may be a feeder description instead (top-level ``feeder:``, docs/feeder.md):
the fleet file is then written from it (:func:`feeder_fleet_file`: every plant with its
inverter's feeder V_G bounds, so the admission, the controller and the dispatcher certify
under them; every simulator's grid ``kind: feeder``), the grid node runs beside the fleet
(``/feeder/grid``: the power flow every :data:`GRID_PERIOD_STEPS` steps from the measured
P, Q, each inverter's V_G on ``/<name>/grid_vg``, the bus voltages on
``/feeder/bus_voltages``), the dispatcher checks every split against the network (its
``feeder`` parameter), the recorder records the bus voltages and the view shows them.

Every inverter ``<name>`` of the fleet file gets its own simulator (real time),
controller and admission node in ``/<name>`` (its plant, gain, hold setpoint,
initial state and grid profile from the file), each its own process; plus the
dispatcher (``/fleet/dispatcher``) and, with ``--record``, ONE recorder for the
whole fleet (the union of every inverter's topics). The fleet runs on a
reserved ROS domain of its own with localhost discovery, like ``./run up``,
and writes its state file (``.setup/up/fleet.json``) that ``./run admit
--fleet`` reads. Ctrl-C, SIGINT or SIGTERM stops everything in order: every
simulator first, then controllers, admissions, the dispatcher, the recorder
last (bounded).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from inv_bringup.compose import compose_argv
from inv_bringup.isolation import state_path
from inv_bringup.key_setup import check_dispatcher_keys, prepare_keys
from inv_bringup.names import FLEET_NAMESPACE, suite_names
from inv_bringup.supervise import (exe, owner_of, run_until_stopped, serve, start_processes,
                                   stop_in_order, wait_for_graph, wait_for_service)
from inv_bringup.up import float_array, node_commands
from inv_core.yamlfile import read_yaml
from inv_ros import topics as T

__all__ = ['FLEET_NAMESPACE', 'GRID_PERIOD_STEPS', 'fleet_commands', 'fleet_topics',
           'start_fleet', 'stop_fleet', 'fleet_view_command', 'fleet_view_topics',
           'is_feeder_file', 'feeder_fleet_file', 'run']

#: Control steps between the grid node's power-flow solves on a feeder (0.1 s at 1 ms).
GRID_PERIOD_STEPS = 100


def is_feeder_file(path) -> bool:
    """Whether ``path`` is a feeder description (a mapping with ``feeder:`` at the top)
    rather than a fleet file (an unreadable file is not: the fleet reader says why)."""
    try:
        data = read_yaml(path, ValueError)
    except ValueError:
        return False
    return isinstance(data, dict) and 'feeder' in data and 'fleet' not in data


def feeder_fleet_file(feeder_file, out) -> Path:
    """Write the fleet file of a feeder to ``out``: every inverter's plant with its feeder
    V_G bounds (``plant.vg_min`` / ``vg_max``), its grid ``kind: feeder``; ``out``.

    Raises ``inv_feeder.feeder.FeederError`` (one line) for a bad feeder."""
    # on demand: pandapower (about 3 s to import), only for a fleet on a feeder
    import yaml
    from inv_feeder.bounds import inverter_bounds
    from inv_feeder.feeder import load_feeder
    from inv_feeder.fleet_file import fleet_document
    from inv_feeder.network import build
    fn = build(load_feeder(feeder_file))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(f'# written by ./run up --fleet {feeder_file}: the fleet of feeder '
                   f'{fn.feeder.name}, V_G bounds from its power flow\n'
                   + yaml.safe_dump(fleet_document(fn, inverter_bounds(fn), on_feeder=True),
                                    sort_keys=False))
    return out


def _val(v) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return repr(v)
    return str(v)


#: The shared absolute topic every admission publishes its grid-envelope state on (ROS
#: convention); one topic for the whole fleet, each status names its node and namespace.
DIAGNOSTICS = ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray')


def fleet_topics(fleet) -> dict:
    """Topic -> type of the whole fleet (what the one recorder records): every suite's
    own topics and the shared ``/diagnostics``."""
    out = {}
    for s in fleet.inverters:
        out.update(T.suite_topics(s.namespace))
    out[DIAGNOSTICS[0]] = DIAGNOSTICS[1]
    return out


def fleet_view_topics(fleet) -> dict:
    """Topic -> type of what the fleet view adds to the fleet's recording: every inverter's
    ``view/...`` topics, and ``/diagnostics`` (its layout shows it)."""
    from inv_view.view_topics import DIAGNOSTICS, view_topics   # inv_view: only with --view
    out = {DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray'}
    for s in fleet.inverters:
        out.update(view_topics(s.namespace))
    return out


def fleet_view_command(fleet, port: int, feeder_topic: str | None = None) -> list:
    """argv of the fleet's one view node (``--view``, in ``/fleet``): every inverter's
    namespace, plant, gain and decisions topic from the fleet file (not discovery); with
    ``feeder_topic`` (a fleet on a feeder) the grid node's bus voltages too."""
    argv = [sys.executable, exe('inv_view', 'view_node'), '--ros-args',
            '-r', f'__ns:={FLEET_NAMESPACE}', '-p', f'ts:={fleet.ts!r}',
            '-p', f'port:={int(port)}',
            '-p', 'namespaces:=' + ','.join(s.namespace for s in fleet.inverters)]
    if feeder_topic:
        argv += ['-p', f'feeder_topic:={feeder_topic}']
    for s in fleet.inverters:
        k = f'ns.{s.name}.'
        for key, val in s.params.as_dict().items():
            argv += ['-p', f'{k}plant.{key}:={float(val)!r}']
        argv += ['-p', f'{k}gain:={float_array(s.gain)}',
                 '-p', f'{k}decisions_topic:={suite_names(s.namespace)[T.DECISIONS]}']
    return argv


#: ``processes``: one process per inverter (its nodes composed, inv_bringup.compose) or
#: one per node.
PROCESS_LAYOUTS = ('inverter', 'node')


def fleet_commands(fleet, fleet_file, *, record=None, dispatcher_params=(),
                   mode='realtime', view=None, processes='node', feeder=None,
                   grid_period: int = GRID_PERIOD_STEPS) -> dict:
    """Process key -> argv: per inverter ``<name>`` (``processes='inverter'``: its
    simulator, controller and admission composed in one process) or ``<name>/sim``,
    ``<name>/controller``, ``<name>/admission`` (``'node'``), then ``dispatcher``, and
    with ``record`` the one ``recorder``. With ``feeder`` (the feeder file of the fleet,
    :func:`feeder_fleet_file`) also ``grid``, the grid node (a solve every ``grid_period``
    steps), and the dispatcher's ``feeder``."""
    if processes not in PROCESS_LAYOUTS:
        raise ValueError(f'processes must be one of {", ".join(PROCESS_LAYOUTS)}, '
                         f'got {processes!r}')
    from inv_fleet.fleet import node_model_params   # the fleet's model: only for a fleet
    model = {n: [x for k, v in node_model_params(fleet, n).items()
                 for x in ('-p', f'{k}:={_val(v)}')]
             for n in ('sim', 'controller', 'admission', 'dispatcher')}
    cmds = {}
    for s in fleet.inverters:
        plant = []
        for k, v in s.params.as_dict().items():
            plant += ['-p', f'plant.{k}:={float(v)!r}']
        grid = {k: _val(v) for k, v in s.grid.items()}
        one = node_commands(gain=list(s.gain), ts=fleet.ts, mode=mode, grid=grid,
                            namespace=s.namespace, extra={
                                'sim': plant + ['-p', f'x0:={float_array(s.x0)}'] + model['sim'],
                                'controller': plant + ['-p', f'hold_ref:={float_array(s.hold)}']
                                + model['controller'],
                                'admission': plant + ['-p', f'hold_ref:={float_array(s.hold)}',
                                                      '-p', 'fleet_reservations:=true']
                                + model['admission']})
        # the simulator holds until every reader of its run is matched: controller,
        # admission and the dispatcher on measurement, and the one fleet recorder
        rec = 1 if record else 0
        grid_reader = 1 if feeder else 0          # the grid node reads every measurement
        wait = {T.qualified(s.namespace, T.MEASUREMENT): 3 + rec + grid_reader,
                T.qualified(s.namespace, T.COMMAND): 1 + rec}
        if record:
            for qn in T.suite_topics(s.namespace):
                if not qn.endswith('/' + T.SETPOINT):
                    wait.setdefault(qn, 1)
        for j, a in enumerate(one['sim']):
            if a.startswith('wait_for:='):
                one['sim'][j] = 'wait_for:=' + ', '.join(f'{t}:{n}' for t, n in wait.items())
            elif a.startswith('start_grace:=') and record:
                one['sim'][j] = 'start_grace:=3.0'
        if processes == 'inverter':
            cmds[s.name] = compose_argv(s.name, one)
        else:
            for k, argv in one.items():
                cmds[f'{s.name}/{k}'] = argv
    py = sys.executable
    dispatcher_params = list(dispatcher_params)
    if feeder:
        feeder = Path(feeder).resolve()
        cmds['grid'] = [py, exe('inv_grid', 'grid_node'), '--ros-args',
                        '-r', f'__ns:={T.FEEDER_NAMESPACE}', '-p', f'feeder:={feeder}',
                        '-p', f'ts:={fleet.ts!r}', '-p', f'period_steps:={int(grid_period)}']
        dispatcher_params.append(('feeder', str(feeder)))
    cmds['dispatcher'] = [py, exe('inv_fleet', 'dispatcher_node'), '--ros-args',
                          '-p', f'fleet_file:={Path(fleet_file).resolve()}', *model['dispatcher'],
                          *[x for k, v in dispatcher_params for x in ('-p', f'{k}:={_val(v)}')]]
    if view is not None:       # --view PORT: one view node for the whole fleet
        cmds['view'] = fleet_view_command(
            fleet, view, feeder_topic=T.qualified(T.FEEDER_NAMESPACE, T.BUS_VOLTAGES)
            if feeder else None)
    if record:
        rec_topics = {**fleet_topics(fleet), **(fleet_view_topics(fleet) if view is not None
                                                 else {}),
                      **(T.feeder_topics() if feeder else {})}
        tl = '[' + ','.join(f'"{t}:{ty}"' for t, ty in rec_topics.items()) + ']'
        cmds['recorder'] = [py, exe('inv_bag', 'recorder_node'), '--ros-args',
                            '-r', f'__ns:={FLEET_NAMESPACE}',
                            '-p', f'output:={record}', '-p', f'topics:={tl}']
    return cmds


def _order(key: str) -> int:
    """Stop order: simulators, controllers, admissions (composed inverters: their own
    order, simulator first), dispatcher, recorder."""
    if key == 'recorder':
        return 5
    if key == 'dispatcher':
        return 4
    return {'sim': 0, 'controller': 1, 'admission': 2}.get(key.rsplit('/', 1)[-1], 3)


def stop_fleet(procs: dict, timeout: float = 10.0) -> dict:
    """SIGINT every process in :func:`_order` (each group at once, then waited for, up
    to ``timeout`` each before SIGKILL); key -> exit code."""
    return stop_in_order(procs, _order, timeout)


def start_fleet(fleet, cmds: dict, env=None, *, record_path=None, timeout: float = 60.0,
                should_stop=None) -> dict:
    """Start every process (the recorder first, once its bag exists the others) and
    return when every suite is ready and the dispatcher serves; stops everything and
    raises on failure (RuntimeError) or a signal
    (:class:`~inv_bringup.supervise.Interrupted`)."""
    def ready(procs):
        t0 = time.monotonic()
        for s in fleet.inverters:
            left = max(1.0, timeout - (time.monotonic() - t0))
            wait_for_graph(namespace=s.namespace, procs=procs, recorder='recorder' in procs,
                           timeout=left, should_stop=should_stop)
        wait_for_service(T.qualified(FLEET_NAMESPACE, 'request_fleet'),
                         timeout=max(1.0, timeout - (time.monotonic() - t0)), procs=procs,
                         should_stop=should_stop)
    return start_processes(cmds, env, record_path=record_path, timeout=timeout, ready=ready,
                           stop_fn=stop_fleet)


def run(args) -> int:
    """``./run up --fleet``: the fleet of ``args.fleet`` until a signal (``args``: parsed by
    :mod:`inv_bringup.up_cli`, ``args.domain`` resolved); the exit status."""
    from inv_fleet import FleetError, load_fleet   # the fleet's model: only for a fleet
    state_file = Path(args.state) if args.state else state_path(FLEET_NAMESPACE)
    fleet_file, feeder = args.fleet, None
    if is_feeder_file(args.fleet):      # a fleet on a feeder: its fleet file, the grid node
        # on demand: pandapower, only for a fleet on a feeder
        from inv_feeder.feeder import FeederError
        feeder = Path(args.fleet).resolve()
        fleet_file = state_file.with_name(state_file.stem + '_feeder.fleet.yaml')
        try:
            feeder_fleet_file(feeder, fleet_file)
        except FeederError as exc:
            print(f'error: {exc}', file=sys.stderr)
            return 2
        print(f'feeder {args.fleet}: fleet file {fleet_file} (every plant with its feeder '
              f'V_G bounds; V_G from the grid node, a solve every {GRID_PERIOD_STEPS} steps)',
              flush=True)
    try:
        fleet = load_fleet(fleet_file)
    except FleetError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    try:                     # keys as ./run up, plus the dispatcher's (docs/security.md §4b)
        keys_line = prepare_keys(args.keys, create=not args.no_keys_init)
        dispatcher_key = check_dispatcher_keys(args.keys)
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    print(keys_line + f'; the dispatcher signs with {dispatcher_key}', flush=True)
    other = owner_of(state_file)
    if other is not None:
        print(f'error: another fleet (pid {other["pid"]}, ROS domain {other["domain"]}) owns '
              f'{state_file}; stop it or use --state FILE', file=sys.stderr)
        return 2

    def start_the_fleet(domain, stopping):
        record = None
        if args.record is not None:
            record = args.record or str(Path('bags') / time.strftime('fleet_%Y%m%dT%H%M%S.mcap'))
        cmds = fleet_commands(fleet, fleet_file, record=record, view=args.view,
                              processes=args.processes, feeder=feeder)
        if args.view is not None:      # the layout of this fleet: one tab per inverter
            from inv_view.layout import layout_json    # inv_view: only with --view
            layout = state_file.with_name(state_file.stem + '_layout.json')
            layout.parent.mkdir(parents=True, exist_ok=True)
            layout.write_text(layout_json(
                [s.namespace for s in fleet.inverters],
                T.qualified(T.FEEDER_NAMESPACE, T.BUS_VOLTAGES) if feeder else None))
            print(f'live view: ws://127.0.0.1:{args.view}, layout {layout}', flush=True)
        model = (f'; every node proves {fleet.model or "the nominal plant"} under the '
                 f'envelope {fleet.envelope or "of the box"}' if fleet.model or fleet.envelope
                 else '')
        print(f'ROS domain {domain} (reserved): starting fleet {fleet.name} '
              f'({len(fleet)} inverters, {len(cmds)} processes){model}', flush=True)
        procs = start_fleet(fleet, cmds, record_path=record, timeout=args.timeout,
                            should_stop=lambda: stopping['flag'])
        return lambda: run_until_stopped(
            procs, stopping, state_file=state_file,
            state={'domain': domain, 'namespace': FLEET_NAMESPACE,
                   'fleet': str(Path(fleet_file).resolve()), 'record': record,
                   'feeder': str(feeder) if feeder else None},
            banner=f'fleet up on ROS domain {domain}: {", ".join(fleet.names)}'
                   f'{", the grid node" if feeder else ""} and the '
                   f'dispatcher{f", recording to {record}" if record else ""}\n  in another '
                   'terminal: ./run admit --fleet --p 1500 --q 0 --dry-run   (Ctrl-C here '
                   'stops the fleet)',
            what='process', stopping_line='stopping the fleet (simulators first, recorder '
            'last)', stop_fn=stop_fleet, name='fleet')

    return serve(args.domain, start_the_fleet, stopped_line='every process started is stopped')
