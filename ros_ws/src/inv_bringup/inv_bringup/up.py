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

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from inv_bringup.names import suite_names
from inv_ros.topics import (COMMAND, DECISIONS, DEFAULT_NAMESPACE, MEASUREMENT,
                            REQUEST_SETPOINT, SETPOINT, SETPOINT_ACK, TRUTH, qualified)

__all__ = ['main', 'node_commands', 'start', 'stop', 'wait_for_graph', 'new_pairing_token']


def _exe(pkg: str, name: str) -> str:
    prefix = os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
    for p in prefix:
        f = Path(p) / 'lib' / pkg / name
        if f.exists():
            return str(f)
    raise FileNotFoundError(f'{pkg}/{name} not found on AMENT_PREFIX_PATH; run ./run setup')


def _arr(v) -> str:
    return '[' + ','.join(repr(float(x)) for x in v) + ']'


def new_pairing_token() -> str:
    """A random token that pairs one controller with one admission node (not a secret:
    it prevents accidents between suites, not attacks)."""
    import secrets
    return 'pair-' + secrets.token_hex(8)


def node_commands(*, gain, ts, mode='realtime', grid=None, record=None, extra=None,
                  namespace=DEFAULT_NAMESPACE, pairing_token=None, view=None,
                  timing='wait') -> dict:
    """name -> argv of each node process, all in ``namespace``.

    ``timing``: the simulator's timing policy (``wait``: each step waits for its own
    command; ``hold``: a late command's step holds the latest one; docs/nodes.md).

    ``pairing_token`` (default: a new random one) goes to the controller and the
    admission node, so that the controller applies only this admission node's setpoints.
    ``view``: Foxglove port of the live view (inv_view).
    """
    from inv_bringup.names import admission_namespace, check_namespace, recorded_topics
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
    sim = [py, _exe('inv_sim', 'sim_node'), '--ros-args', *ns, '-p', f'mode:={mode}', *common,
           '-p', 'wait_for:=' + ', '.join(f'{t}:{n}' for t, n in wait.items()),
           '-p', f'start_grace:={3.0 if record else 1.0}', '-p', f'timing:={timing}']
    for k, v in grid.items():
        sim += ['-p', f'grid.{k}:={v}']
    token = pairing_token if pairing_token is not None else new_pairing_token()
    pair = ['-p', f'pairing_token:={token}']
    adm_extra = ['-p', f'controller_node:={names["controller"]}']
    cmds = {
        'sim': sim,
        'controller': [py, _exe('inv_controller', 'controller_node'), '--ros-args', *ns,
                       *common, '-p', f'gain:={_arr(gain)}', *pair],
        'admission': [py, _exe('inv_admission', 'admission_node'), '--ros-args',
                      '-r', f'__ns:={admission_namespace(namespace)}', *common,
                      '-p', f'gain:={_arr(gain)}', *adm_extra, *pair],
    }
    rec_topics = dict(topics)
    if view is not None:
        from inv_view.view_topics import view_topics
        decisions = names[DECISIONS]
        cmds['view'] = [py, _exe('inv_view', 'view_node'), '--ros-args', *common,
                        '-p', f'gain:={_arr(gain)}', '-p', f'port:={int(view)}',
                        '-p', f'decisions_topic:={decisions}']
        rec_topics.update(view_topics())
    if record:
        tl = '[' + ','.join(f'"{t}:{ty}"' for t, ty in rec_topics.items()) + ']'
        cmds['recorder'] = [py, _exe('inv_bag', 'recorder_node'), '--ros-args', *ns,
                            '-p', f'output:={record}', '-p', f'topics:={tl}']
    for name, args in (extra or {}).items():
        cmds[name] = cmds[name] + list(args)
    return cmds


def _popen(argv, env):
    # Own session: a Ctrl-C in the terminal reaches ./run up only, which stops the nodes
    # in order. SIGINT is reset to its default in the child (a background job of a
    # non-interactive shell inherits it ignored).
    def pre():
        signal.signal(signal.SIGINT, signal.SIG_DFL)
    return subprocess.Popen(argv, env=env, start_new_session=True, preexec_fn=pre)


def start(cmds: dict, env=None, *, record_path=None, timeout: float = 20.0,
          namespace=DEFAULT_NAMESPACE, should_stop=None) -> dict:
    """Start every node process and return once every node is ready (see
    :func:`wait_for_graph`). With a recorder, it goes first and the others only once
    its bag exists (it is subscribed), so that discovery does not cost the run's first
    seconds of recording. ``should_stop()`` true (a signal) stops everything started and
    raises :class:`Interrupted`."""
    procs = {}
    try:
        if 'recorder' in cmds:
            procs['recorder'] = _popen(cmds['recorder'], env)
            deadline = time.monotonic() + timeout
            while record_path and not Path(record_path).exists():
                if procs['recorder'].poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f'the recorder did not start recording {record_path}')
                time.sleep(0.05)
            time.sleep(0.5)          # let its subscriptions be announced
        for name, argv in cmds.items():
            if name != 'recorder':
                procs[name] = _popen(argv, env)
        try:
            wait_for_graph(namespace=namespace, nodes=list(procs), procs=procs,
                           recorder='recorder' in procs, timeout=timeout,
                           should_stop=should_stop)
        except TimeoutError as exc:
            raise RuntimeError(str(exc)) from None
    except BaseException:
        stop(procs)
        raise
    return procs


class Interrupted(RuntimeError):
    """A signal arrived while the suite was starting."""


def wait_for_graph(*, namespace=DEFAULT_NAMESPACE, nodes=('sim', 'controller', 'admission'),
                   procs=None, recorder=False, timeout: float = 20.0, should_stop=None) -> None:
    """Until every node of the suite is ready in the ROS graph: each node is there, the
    admission service is offered, every topic has its publisher and its subscribers (and,
    with ``recorder``, the recorder's: nothing the operator does afterwards goes
    unrecorded). Raises TimeoutError naming what is missing, RuntimeError if a process of
    ``procs`` ended."""
    import rclpy
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ.get('ROS_DOMAIN_ID', '0') or 0))
    node = rclpy.create_node(f'up_probe_{os.getpid()}', context=ctx)
    sn = suite_names(namespace)
    q = sn.__getitem__
    # topic -> (publishers, subscribers) needed (without the recorder's)
    need = {q(MEASUREMENT): (1, 2), q(COMMAND): (1, 1), q(SETPOINT_ACK): (1, 0),
            q(SETPOINT): (1, 1), q(TRUTH): (1, 0), q(DECISIONS): (1, 0)}
    if recorder:
        need = {t: (p, s + (t != q(SETPOINT))) for t, (p, s) in need.items()}
    try:
        deadline = time.monotonic() + timeout
        missing = ['the graph']
        while time.monotonic() < deadline:
            if should_stop is not None and should_stop():
                raise Interrupted('interrupted while the suite was starting')
            for n, p in (procs or {}).items():
                if p.poll() is not None:
                    raise RuntimeError(f'node process {n} ended (exit {p.returncode}) '
                                       'during start-up')
            present = {qualified(ns, nm) for nm, ns in node.get_node_names_and_namespaces()}
            missing = [f'node {sn[n]}' for n in nodes
                       if n in ('sim', 'controller', 'admission') and sn[n] not in present]
            if 'admission' in nodes:
                svc = {n for n, _t in node.get_service_names_and_types()}
                if q(REQUEST_SETPOINT) not in svc:
                    missing.append(f'service {q(REQUEST_SETPOINT)}')
            for t, (np_, ns_) in need.items():
                if node.count_publishers(t) < np_ or node.count_subscribers(t) < ns_:
                    missing.append(f'topic {t}')
            if not missing:
                if recorder:
                    time.sleep(3.0)  # matching is asymmetric: let every writer match the readers
                return
            time.sleep(0.1)
        raise TimeoutError(f'the suite was not ready within {timeout:g} s: missing '
                           + ', '.join(missing))
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def stop(procs: dict, timeout: float = 10.0) -> dict:
    """SIGINT the processes in order, the simulator first and the recorder last (so it takes
    everything the others sent), each given up to ``timeout`` before SIGKILL; name -> code."""
    order = sorted(procs, key=lambda n: {'sim': 0, 'recorder': 2}.get(n, 1))
    for name in order:
        p = procs[name]
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
    return {n: procs[n].returncode for n in procs}


def _domain_arg(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not an integer') from None
    if not 0 <= v <= 232:
        raise argparse.ArgumentTypeError(f'{v} is not a ROS domain id (0..232)')
    return v


def prepare_keys(keys_dir=None, *, create: bool = True) -> str:
    """Point the nodes at the key set (``$INV_KEYS_DIR``); one line telling the operator.

    A key directory that does not exist yet is created with ``keys init`` (new
    operator, dispatcher and admission keys of this user, owner-only: nothing is
    trusted that this user did not just create); ``create=False`` stops instead.
    One that exists but lacks the admission key, its public key or the trust
    directory is an error naming the file (never silently replaced).

    Raises
    ------
    KeyFileError
        One line with the ``./run keys init`` command.
    """
    from inv_auth.keys import ENV_KEYS_DIR, KeyFileError, KeyPaths, init_keys
    paths = KeyPaths.resolve(keys_dir)
    created = ''
    if not paths.keys_dir.exists():
        if not create:
            raise KeyFileError(f'no key set at {paths.keys_dir}: create one with ./run keys init '
                               f'{paths.keys_dir} (or set INV_KEYS_DIR, or pass --keys DIR)')
        init_keys(paths.keys_dir)
        created = 'created a new key set: '
    for f, what in ((paths.admission_key, 'admission signing key'),
                    (paths.admission_pub, 'admission public key'),
                    (paths.trusted_dir, 'trusted-keys directory')):
        if not f.exists():
            raise KeyFileError(f'no {what} at {f}: create the key set with ./run keys init '
                               f'{paths.keys_dir} (or set INV_KEYS_DIR, or pass --keys DIR)')
    os.environ[ENV_KEYS_DIR] = str(paths.keys_dir)
    trusted = sorted(p.stem for p in paths.trusted_dir.glob('*.pub'))
    return (f'keys: {created}{paths.keys_dir}; sign requests with {paths.operator_key} '
            f'(./run admit; another operator: ./run keys add-operator NAME PUB); the admission '
            f'trusts {paths.trusted_dir}/*.pub ({", ".join(trusted) or "none"}), the controller '
            f'applies setpoints signed by {paths.admission_pub}')


def domain_from_env(domain):
    """``domain`` (from --domain), else ``ROS_DOMAIN_ID``, else None (reserve a free one).

    Raises argparse.ArgumentTypeError (prefixed ``ROS_DOMAIN_ID:``) for a bad variable.
    """
    if domain is None and os.environ.get('ROS_DOMAIN_ID', '').strip():
        try:
            return _domain_arg(os.environ['ROS_DOMAIN_ID'].strip())
        except argparse.ArgumentTypeError as exc:
            raise argparse.ArgumentTypeError(f'ROS_DOMAIN_ID: {exc}') from None
    return domain


def stop_on_signals() -> dict:
    """SIGINT and SIGTERM set ``flag`` of the returned dict, also when SIGINT was inherited
    ignored (``./run up &`` from a non-interactive shell)."""
    stopping = {'flag': False}

    def on_signal(_signum, _frame):
        stopping['flag'] = True
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return stopping


def watch(procs: dict, stopping: dict, what: str) -> bool:
    """Wait until a signal or until a process ends; True if a process ended by itself."""
    while not stopping['flag']:
        dead = {n: p.returncode for n, p in procs.items() if p.poll() is not None}
        if dead:
            print(f'error: {what} ended: {dead}; stopping', file=sys.stderr)
            return True
        time.sleep(0.2)
    return False


def run_until_stopped(procs: dict, stopping: dict, *, state_file, state: dict, banner: str,
                      what: str, stopping_line: str, stop_fn, name: str) -> int:
    """The running part of ``./run up`` and ``./run up --fleet``: write the state file
    (``state`` plus this pid and the processes' pids), print ``banner``, :func:`watch` until a
    signal or a process ends, print ``stopping_line``, ``stop_fn(procs)`` (the stop order),
    remove the state file; exit status 0, or 1 if a process ended by itself or did not
    stop cleanly."""
    from inv_bringup.isolation import remove_state, write_state
    write_state(state_file, {**state, 'pid': os.getpid(),
                             'pids': {n: p.pid for n, p in procs.items()}})
    try:
        print(banner, flush=True)
        failed = watch(procs, stopping, what)
        print(stopping_line, flush=True)
        codes = stop_fn(procs)
    finally:
        remove_state(state_file, os.getpid())
    print(f'{name} stopped: {codes}', flush=True)
    return 1 if failed or not all(c in (0, -2, 130) for c in codes.values()) else 0


def main(argv=None) -> int:
    if '--fleet' in (sys.argv[1:] if argv is None else argv):   # a fleet: inv_bringup.fleet_up
        from inv_bringup.fleet_up import main as fleet_main
        return fleet_main(argv)
    if '--device' in (sys.argv[1:] if argv is None else argv):  # a device: inv_bringup.device_up
        from inv_bringup.device_up import main as device_main
        return device_main(argv)
    from inv_bringup.isolation import (DomainBusy, DomainReservation, isolate_env, read_state,
                                       state_path)
    from inv_bringup.scenario import config_gain
    ap = argparse.ArgumentParser(prog='./run up', description=__doc__.splitlines()[0])
    ap.add_argument('--record', nargs='?', const='', default=None, metavar='BAG',
                    help='also record to this .mcap (default bags/up_<time>.mcap)')
    ap.add_argument('--grid', default='random_walk', help='simulator grid profile')
    ap.add_argument('--timing', choices=('wait', 'hold'), default='wait',
                    help='simulator timing policy: wait (default; each step waits for its own '
                    'command, the loop the certificates prove) or hold (a command a period '
                    'late: the latest one is held; for studying late controllers, labelled in '
                    'the bag and the audit)')
    ap.add_argument('--domain', type=_domain_arg, default=None, metavar='N',
                    help='ROS domain id (default: $ROS_DOMAIN_ID, else a free one); held '
                         'reserved while the suite runs')
    ap.add_argument('--namespace', default=DEFAULT_NAMESPACE, metavar='NS',
                    help=f'namespace of the suite (default {DEFAULT_NAMESPACE})')
    ap.add_argument('--state', default=None, metavar='FILE',
                    help='state file read by ./run admit and ./run node (default '
                         '.setup/up/<namespace>.json)')
    ap.add_argument('--timeout', type=float, default=30.0, metavar='S',
                    help='seconds to wait for every node to be ready')
    ap.add_argument('--view', nargs='?', type=int, const=8765, default=None, metavar='PORT',
                    help='also serve the live view (Foxglove, ws://127.0.0.1:PORT, read-only; '
                    'default 8765; docs/view.md)')
    ap.add_argument('--keys', default=None, metavar='DIR',
                    help='key directory (default $INV_KEYS_DIR, else ~/.config/inv-suite/keys); '
                         'created with ./run keys init when it does not exist')
    ap.add_argument('--no-keys-init', action='store_true',
                    help='stop instead of creating a key set when there is none')
    args = ap.parse_args(argv)
    from inv_bringup.names import check_namespace
    try:
        ns = check_namespace(args.namespace)
        suite_names(ns)
    except ValueError as exc:
        print(f'error: --namespace: {exc}', file=sys.stderr)
        return 2
    try:
        domain = domain_from_env(args.domain)
    except argparse.ArgumentTypeError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    try:
        keys_line = prepare_keys(args.keys, create=not args.no_keys_init)
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    print(keys_line, flush=True)
    state_file = Path(args.state) if args.state else state_path(ns)
    try:
        other = read_state(state_file)
    except ValueError:
        other = None            # not ours: overwritten below
    if other is not None:
        print(f'error: another ./run up (pid {other["pid"]}, ROS domain {other["domain"]}, '
              f'namespace {other["namespace"]}) owns {state_file}; stop it, or start this one '
              'with --namespace NS (or --state FILE)', file=sys.stderr)
        return 2

    # SIGINT and SIGTERM stop the suite, in order (also a background ./run up &)
    stopping = stop_on_signals()

    reservation = DomainReservation(domain)
    try:
        domain = reservation.acquire()
    except (DomainBusy, RuntimeError, ValueError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    try:
        isolate_env(domain)
        print(f'ROS domain {domain} (reserved), namespace {ns}: starting the suite', flush=True)
        gain, ts = config_gain()
        record = None
        if args.record is not None:
            record = args.record or str(Path('bags') / time.strftime('up_%Y%m%dT%H%M%S.mcap'))
        cmds = node_commands(gain=gain, ts=ts, grid={'kind': args.grid}, record=record,
                             timing=args.timing,
                             namespace=ns, view=args.view)
        try:
            procs = start(cmds, record_path=record, timeout=args.timeout, namespace=ns,
                          should_stop=lambda: stopping['flag'])
        except Interrupted as exc:
            print(f'{exc}: every node started is stopped', file=sys.stderr)
            return 130
        except RuntimeError as exc:
            print(f'error: {exc}', file=sys.stderr)
            return 2
        ns_opt = '' if ns == DEFAULT_NAMESPACE else f' --namespace {ns}'
        return run_until_stopped(
            procs, stopping, state_file=state_file,
            state={'domain': domain, 'namespace': ns, 'record': record},
            banner=f'suite up on ROS domain {domain}, namespace {ns} ({", ".join(procs)} '
                   f'ready){f", recording to {record}" if record else ""}; state in '
                   f'{state_file}\n  in another terminal: ./run admit --p 500 --q 0{ns_opt}   '
                   '(Ctrl-C here stops the suite)',
            what='node process', stopping_line='stopping the suite (simulator first, recorder '
            'last)', stop_fn=stop, name='suite')
    finally:
        reservation.release()


if __name__ == '__main__':
    raise SystemExit(main())
