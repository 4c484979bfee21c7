"""Process supervision of ``./run up`` and ``./run up --fleet``: start, watch, stop in order.

Both start their node processes here (:func:`start_processes`: a recorder first, the
others once its bag exists, then until every node is ready), run until a signal or until
a process ends (:func:`run_until_stopped`) and stop in their own order
(:func:`stop_in_order`). What a suite or a fleet is (its processes' argv, its readiness,
its stop order) is theirs: :mod:`inv_bringup.up`, :mod:`inv_bringup.fleet_up`.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from inv_bringup.isolation import (DomainBusy, DomainReservation, isolate_env, read_state,
                                   remove_state, write_state)
from inv_bringup.names import suite_names
from inv_core.waiting import wait_until
from inv_ros.topics import (COMMAND, DECISIONS, DEFAULT_NAMESPACE, MEASUREMENT,
                            REQUEST_SETPOINT, SETPOINT, SETPOINT_ACK, TRUTH, qualified)

__all__ = ['check_running', 'probe', 'close_probe', 'Interrupted', 'exe', 'popen', 'serve', 'owner_of', 'start_processes', 'stop_in_order',
           'stop_on_signals', 'watch', 'run_until_stopped', 'wait_for_graph', 'wait_for_service']


class Interrupted(RuntimeError):
    """A signal arrived while the suite was starting."""


def exe(pkg: str, name: str) -> str:
    """The installed executable ``lib/<pkg>/<name>`` on ``AMENT_PREFIX_PATH``.

    Raises FileNotFoundError (naming ``./run setup``) when it is not installed."""
    prefix = os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
    for p in prefix:
        f = Path(p) / 'lib' / pkg / name
        if f.exists():
            return str(f)
    raise FileNotFoundError(f'{pkg}/{name} not found on AMENT_PREFIX_PATH; run ./run setup')


def popen(argv, env):
    """Start one node process in its own session: a Ctrl-C in the terminal reaches the
    supervisor only, which stops the nodes in order. SIGINT is reset to its default in
    the child (a background job of a non-interactive shell inherits it ignored)."""
    def pre():
        signal.signal(signal.SIGINT, signal.SIG_DFL)
    return subprocess.Popen(argv, env=env, start_new_session=True, preexec_fn=pre)


def start_processes(cmds: dict, env=None, *, record_path=None, timeout: float, ready,
                    stop_fn) -> dict:
    """Start every process of ``cmds`` (key -> argv) and return key -> Popen once
    ``ready(procs)`` returned. With a ``recorder`` key, it goes first and the others only
    once its bag (``record_path``) exists (it is subscribed), so that discovery does not
    cost the run's first seconds of recording. On any failure (``ready`` raising
    TimeoutError becomes RuntimeError with its message; :class:`Interrupted` passes)
    ``stop_fn(procs)`` stops everything started, then it raises."""
    procs = {}
    try:
        if 'recorder' in cmds:
            procs['recorder'] = popen(cmds['recorder'], env)
            rec = procs['recorder']
            if record_path:
                wait_until(lambda: Path(record_path).exists() or rec.poll() is not None,
                           timeout=timeout, period=0.05)
                if not Path(record_path).exists():
                    raise RuntimeError(f'the recorder did not start recording {record_path}')
            time.sleep(0.5)          # let its subscriptions be announced
        for name, argv in cmds.items():
            if name != 'recorder':
                procs[name] = popen(argv, env)
        try:
            ready(procs)
        except TimeoutError as exc:
            raise RuntimeError(str(exc)) from None
    except BaseException:
        stop_fn(procs)
        raise
    return procs


def stop_in_order(procs: dict, rank, timeout: float = 10.0) -> dict:
    """SIGINT the processes group by group, lowest ``rank(key)`` first (a group at once,
    then each waited for up to ``timeout`` before SIGKILL); key -> exit code."""
    groups: dict = {}
    for k in procs:
        groups.setdefault(rank(k), []).append(k)
    for g in sorted(groups):
        for k in groups[g]:
            if procs[k].poll() is None:
                procs[k].send_signal(signal.SIGINT)
        for k in groups[g]:
            try:
                procs[k].wait(timeout)
            except subprocess.TimeoutExpired:
                procs[k].kill()
                procs[k].wait(5)
    return {k: procs[k].returncode for k in procs}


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


def owner_of(state_file) -> dict | None:
    """The state of the running command that owns ``state_file``, or None (none, or a file
    that is not a state file: it is overwritten)."""
    try:
        return read_state(state_file)
    except ValueError:
        return None


def serve(domain, start, *, stopped_line: str) -> int:
    """The life of ``./run up`` and ``./run up --fleet`` once their arguments are checked:
    SIGINT and SIGTERM set ``stopping['flag']`` (:func:`stop_on_signals`); ``domain`` (None:
    a free one) is reserved for the whole life and this process's environment isolated to
    it; ``start(domain, stopping)`` starts the processes and returns their running part
    (a callable -> exit status, :func:`run_until_stopped`), which is then run.

    Exit status 2 with the reason when the domain is refused or the start failed
    (RuntimeError), 130 when a signal interrupted the start (``stopped_line`` after the
    reason), else the running part's."""
    stopping = stop_on_signals()
    reservation = DomainReservation(domain)
    try:
        domain = reservation.acquire()
    except (DomainBusy, RuntimeError, ValueError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    try:
        isolate_env(domain)
        try:
            running = start(domain, stopping)
        except Interrupted as exc:
            print(f'{exc}: {stopped_line}', file=sys.stderr)
            return 130
        except RuntimeError as exc:
            print(f'error: {exc}', file=sys.stderr)
            return 2
        return running()
    finally:
        reservation.release()


def run_until_stopped(procs: dict, stopping: dict, *, state_file, state: dict, banner: str,
                      what: str, stopping_line: str, stop_fn, name: str) -> int:
    """The running part of ``./run up`` and ``./run up --fleet``: write the state file
    (``state`` plus this pid and the processes' pids), print ``banner``, :func:`watch` until a
    signal or a process ends, print ``stopping_line``, ``stop_fn(procs)`` (the stop order),
    remove the state file; exit status 0, or 1 if a process ended by itself or did not
    stop cleanly."""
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


def check_running(procs, should_stop, starting: str, process: str) -> None:
    """Raise :class:`Interrupted` on a signal (while ``starting`` was starting),
    RuntimeError when a process of ``procs`` ended (called ``process`` in it)."""
    if should_stop is not None and should_stop():
        raise Interrupted(f'interrupted while the {starting} was starting')
    for n, p in (procs or {}).items():
        if p.poll() is not None:
            raise RuntimeError(f'{process} {n} ended (exit {p.returncode}) during start-up')


def probe(name: str):
    """(context, node) of a throw-away probe node on this process's ROS domain."""
    import rclpy
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ.get('ROS_DOMAIN_ID', '0') or 0))
    return ctx, rclpy.create_node(f'{name}_{os.getpid()}', context=ctx)


def close_probe(ctx, node) -> None:
    import rclpy
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def wait_for_graph(*, namespace=DEFAULT_NAMESPACE, nodes=('sim', 'controller', 'admission'),
                   procs=None, recorder=False, timeout: float = 20.0, should_stop=None) -> None:
    """Until every node of the suite in ``namespace`` is ready in the ROS graph: each node
    is there, the admission service is offered, every topic has its publisher and its
    subscribers (and, with ``recorder``, the recorder's: nothing the operator does
    afterwards goes unrecorded). Raises TimeoutError naming what is missing, RuntimeError
    if a process of ``procs`` ended, :class:`Interrupted` when ``should_stop()``."""
    ctx, node = probe('up_probe')
    sn = suite_names(namespace)
    q = sn.__getitem__
    # topic -> (publishers, subscribers) needed (without the recorder's)
    need = {q(MEASUREMENT): (1, 2), q(COMMAND): (1, 1), q(SETPOINT_ACK): (1, 0),
            q(SETPOINT): (1, 1), q(TRUTH): (1, 0), q(DECISIONS): (1, 0)}
    if recorder:
        need = {t: (p, s + (t != q(SETPOINT))) for t, (p, s) in need.items()}
    missing = ['the graph']

    def ready() -> bool:
        check_running(procs, should_stop, 'suite', 'node process')
        present = {qualified(ns, nm) for nm, ns in node.get_node_names_and_namespaces()}
        missing[:] = [f'node {sn[n]}' for n in nodes
                      if n in ('sim', 'controller', 'admission') and sn[n] not in present]
        if 'admission' in nodes:
            svc = {n for n, _t in node.get_service_names_and_types()}
            if q(REQUEST_SETPOINT) not in svc:
                missing.append(f'service {q(REQUEST_SETPOINT)}')
        for t, (np_, ns_) in need.items():
            if node.count_publishers(t) < np_ or node.count_subscribers(t) < ns_:
                missing.append(f'topic {t}')
        return not missing

    try:
        if not wait_until(ready, timeout=timeout, period=0.1):
            raise TimeoutError(f'the suite was not ready within {timeout:g} s: missing '
                               + ', '.join(missing))
        if recorder:
            time.sleep(3.0)  # matching is asymmetric: let every writer match the readers
    finally:
        close_probe(ctx, node)


def wait_for_service(service: str, *, timeout: float, procs=None,
                     should_stop=None) -> None:
    """Until ``service`` (the fleet dispatcher's) is offered in the ROS graph. Raises
    TimeoutError, RuntimeError if a process of ``procs`` ended, :class:`Interrupted` when
    ``should_stop()``."""
    ctx, node = probe('fleet_probe')
    try:
        def offered() -> bool:
            check_running(procs, should_stop, 'fleet', 'process')
            return service in {n for n, _t in node.get_service_names_and_types()}
        if not wait_until(offered, timeout=timeout, period=0.1):
            raise TimeoutError(f'the dispatcher service {service} did not appear within '
                               f'{timeout:g} s')
    finally:
        close_probe(ctx, node)
