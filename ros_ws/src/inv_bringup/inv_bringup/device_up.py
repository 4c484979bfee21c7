"""./run up --device HOST:PORT: the suite against a SunSpec device (docs/device.md).

The SunSpec driver (inv_driver) takes the place of the simulator and the controller: the
device runs the loop; admission (and with ``--record`` the recorder) run as with ``./run up``,
configured from the device file (plant, gain, ts) and with the registers' measurement
quantisation as the measurement noise; the admission node certifies over the write window the
driver measures (``write_window``; the quantisation is then the window box's).
``--read-only`` starts the driver read-only: it reads and the admission node certifies,
nothing is written (the safe way to meet a real inverter).
Same domain reservation, key set, state file and stop order as ``./run up``
(:mod:`inv_bringup.up`), so ``./run admit`` works unchanged.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from inv_bringup.key_setup import prepare_keys
from inv_bringup.supervise import (check_running, close_probe, exe, probe, run_until_stopped,
                                   serve, start_processes)
from inv_core.waiting import wait_until
from inv_bringup.up import new_pairing_token, node_commands, stop
from inv_ros.topics import (DEFAULT_NAMESPACE, MEASUREMENT, REQUEST_SETPOINT, SETPOINT,
                            WRITE_WINDOW, qualified)
from inv_bringup.isolation import domain_from_env, read_state, state_path
from inv_bringup.names import check_namespace, suite_names
from inv_sunspec.client import SunSpecClient
from inv_sunspec.device_file import DeviceFile, DeviceFileError, load_device_file
from inv_sunspec.models import SunSpecError

__all__ = ['run', 'device_commands', 'parse_device', 'measurement_quantisation']

#: Measurement error bounds (W, var, V) when none are given: half a register step of the
#: simulated device's default scale factors (W_SF, Var_SF -1; V_SF -2, as an amplitude).
QUANTISATION = (0.05, 0.05, 0.005 * 2 ** 0.5)


def parse_device(text: str) -> tuple[str, int]:
    host, sep, port = str(text).rpartition(':')
    if not sep or not host:
        raise argparse.ArgumentTypeError(f'--device {text!r}: HOST:PORT expected')
    try:
        p = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f'--device {text!r}: port {port!r} is not a number') \
            from None
    if not 1 <= p <= 65535:
        raise argparse.ArgumentTypeError(f'--device {text!r}: port {p} is not a TCP port')
    return host, p


#: The driver's least write window (periods) for a device with a computation delay when none
#: is given: its re-verification over the delayed window takes 35-80 ms (docs/device.md), so
#: the driver's default of 50 periods at 1 kHz would refuse most writes as too slow.
DELAYED_WINDOW_MIN = 200


def device_commands(*, host: str, port: int, device_file=None, read_only=False, record=None,
                    namespace=DEFAULT_NAMESPACE, noise=QUANTISATION, window_min=None) -> dict:
    """name -> argv: driver, admission (and recorder), all in ``namespace``
    (``window_min``: the driver's least write window, periods; None: its default, or
    :data:`DELAYED_WINDOW_MIN` for a device file with a delay)."""
    dev = load_device_file(device_file) if device_file else DeviceFile()
    token = new_pairing_token()
    # the recorder also takes the driver's write_window: under a delay the audit re-proves
    # each write from the command in force of its poll (inv_bag.reproof.device_write)
    base = node_commands(gain=dev.gain, ts=dev.ts, record=record, namespace=namespace,
                         pairing_token=token,
                         record_extra={qualified(namespace, WRITE_WINDOW):
                                       'inv_interfaces/msg/WriteWindow'})
    plant = [a for k, v in dev.plant.as_dict().items() for a in ('-p', f'plant.{k}:={v!r}')]
    box = dev.box()             # the driver proves the same box (DeviceFile.box)
    if box is not None:
        plant += [a for n, (lo, hi) in zip('rl', box[:2])
                  for a in ('-p', f'plant.uncertainty.{n}_lo:={lo!r}',
                            '-p', f'plant.uncertainty.{n}_hi:={hi!r}')]
    if dev.delay:               # the driver proves the same delay and envelope
        plant += ['-p', f'control.delay:={int(dev.delay)}']
    if dev.grid_rate != float('inf'):
        plant += ['-p', f'grid.rate:={dev.grid_rate!r}',
                  '-p', f'grid.measurement_error:={dev.grid_error + noise[2]!r}']
    nz = ['-p', f'noise.p:={noise[0]!r}', '-p', f'noise.q:={noise[1]!r}',
          '-p', f'noise.vg:={noise[2]!r}']
    if window_min is None and dev.delay:
        window_min = DELAYED_WINDOW_MIN
    cmds = {'driver': [sys.executable, exe('inv_driver', 'driver_node'), '--ros-args',
                       '-r', f'__ns:={namespace}', '-p', f'device.host:={host}',
                       '-p', f'device.port:={int(port)}', '-p', f'read_only:={bool(read_only)}',
                       '-p', f'pairing_token:={token}',
                       *(['-p', f'device_file:={os.path.abspath(device_file)}']
                         if device_file else []),
                       *(['-p', f'window_min:={int(window_min)}']
                         if window_min is not None else [])],
            'admission': base['admission'] + plant + nz + ['-p', 'max_measurement_age:=1.0',
                                                            '-p', 'write_window:=true']}
    if 'recorder' in base:
        cmds['recorder'] = base['recorder']
    return cmds


def measurement_quantisation(host: str, port: int, unit_id: int = 1) -> tuple:
    """Half a register step of the device's W, Var and LNV (as an amplitude): the
    measurement error bounds the admission node certifies with. SunSpecError (one line) if
    the device cannot be read."""
    c = SunSpecClient(host, port, unit_id, timeout=2.0)
    c.connect()
    try:
        c.scan()
        m = c.read_model(701)
        w, var, v = (0.5 * 10.0 ** (m.sf(n) or 0) for n in ('W', 'Var', 'LNV'))
    finally:
        c.close()
    return w, var, v * 2 ** 0.5


def _wait_ready(namespace, procs, timeout, should_stop) -> None:
    """Until the driver, admission and their topics are in the graph and the driver has
    published its write window (the admission node certifies over it; TRANSIENT_LOCAL, so
    the admission node has it too) (RuntimeError if not; :class:`Interrupted` on a signal):
    the probe, checks and wait of ``supervise``."""
    # on demand: rclpy and the interfaces (rclpy type support) once the suite is starting,
    # after the arguments are checked (as the probe itself)
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from inv_interfaces.msg import WriteWindow
    ctx, node = probe('up_device_probe')
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    sn = suite_names(namespace)
    window_topic = qualified(namespace, WRITE_WINDOW)
    windows = []
    node.create_subscription(WriteWindow, window_topic, windows.append,
                             QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    missing = ['the graph']

    def ready() -> bool:
        check_running(procs, should_stop, 'suite', 'node process')
        ex.spin_once(timeout_sec=0.0)
        present = {qualified(ns, nm) for nm, ns in node.get_node_names_and_namespaces()}
        missing[:] = [f'node {n}' for n in (sn['admission'], qualified(namespace, 'driver'))
                      if n not in present]
        if sn[REQUEST_SETPOINT] not in {n for n, _ in node.get_service_names_and_types()}:
            missing.append(f'service {sn[REQUEST_SETPOINT]}')
        if node.count_publishers(sn[MEASUREMENT]) < 1:
            missing.append(f'measurements on {sn[MEASUREMENT]} (is the device reachable?)')
        if node.count_subscribers(sn[SETPOINT]) < 1:
            missing.append(f'topic {sn[SETPOINT]}')
        if node.count_subscribers(window_topic) < 2:        # the admission node's and ours
            missing.append(f'the admission node on {window_topic}')
        if not windows:
            missing.append(f'the driver\'s write window on {window_topic} (is the device '
                           'reachable?)')
        return not missing

    try:
        if not wait_until(ready, timeout=timeout, period=0.1):
            raise RuntimeError(f'the suite was not ready within {timeout:g} s: missing '
                               + ', '.join(missing))
    finally:
        ex.shutdown()
        close_probe(ctx, node)


def run(args) -> int:
    """``./run up --device HOST:PORT``, parsed by :mod:`inv_bringup.up_cli` (``device`` a
    (host, port) pair, ``read_only``, ``device_file``, ``record``, ``domain``, ``namespace``,
    ``state``, ``timeout``, ``keys``, ``no_keys_init``): exit status."""
    if getattr(args, 'view', None) is not None:
        print('error: --view is not served with --device (the view is built on the '
              'simulator\'s topics: truth, command)', file=sys.stderr)
        return 2
    try:
        ns = check_namespace(args.namespace)
        suite_names(ns)
        if args.device_file:
            load_device_file(args.device_file)
        domain = domain_from_env(args.domain)
        keys_line = prepare_keys(args.keys, create=not args.no_keys_init)
    except (ValueError, DeviceFileError, argparse.ArgumentTypeError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    print(keys_line, flush=True)
    state_file = Path(args.state) if args.state else state_path(ns)
    try:
        other = read_state(state_file)
    except ValueError:
        other = None
    if other is not None:
        print(f'error: another ./run up (pid {other["pid"]}) owns {state_file}; stop it, or use '
              '--namespace NS (or --state FILE)', file=sys.stderr)
        return 2
    host, port = args.device

    def start_against_device(domain, stopping):
        try:
            noise = measurement_quantisation(host, port)
        except SunSpecError as exc:
            raise RuntimeError(f'the device {host}:{port}: {exc}') from None
        print(f'device {host}:{port} answers SunSpec; measurement quantisation (W, var, V) '
              f'{noise[0]:g}, {noise[1]:g}, {noise[2]:.4g}', flush=True)
        record = None
        if args.record is not None:
            record = args.record or str(Path('bags') / time.strftime('up_%Y%m%dT%H%M%S.mcap'))
        cmds = device_commands(host=host, port=port, device_file=args.device_file,
                               read_only=args.read_only, record=record, namespace=ns,
                               noise=noise, window_min=getattr(args, 'window_min', None))
        print(f'ROS domain {domain} (reserved), namespace {ns}: starting the suite against '
              f'{host}:{port}{" (read-only)" if args.read_only else ""}', flush=True)
        procs = start_processes(
            cmds, record_path=record, timeout=args.timeout, stop_fn=stop,
            ready=lambda procs: _wait_ready(ns, procs, args.timeout, lambda: stopping['flag']))
        ns_opt = '' if ns == DEFAULT_NAMESPACE else f' --namespace {ns}'
        return lambda: run_until_stopped(
            procs, stopping, state_file=state_file,
            state={'domain': domain, 'namespace': ns, 'record': record,
                   'device': f'{host}:{port}', 'read_only': args.read_only},
            banner=f'suite up against the device {host}:{port} on ROS domain {domain}, '
                   f'namespace {ns} ({", ".join(procs)} ready); state in {state_file}\n'
                   f'  in another terminal: ./run admit --p 400 --q -100{ns_opt}   '
                   '(Ctrl-C here stops the suite)',
            what='node process', stopping_line='stopping the suite (driver first, recorder '
            'last)', stop_fn=stop, name='suite')

    # SIGINT and SIGTERM stop the suite, in order (also a background ./run up --device &)
    return serve(domain, start_against_device, stopped_line='every node started is stopped')

