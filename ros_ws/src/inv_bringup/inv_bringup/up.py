"""./run up: the suite as separate processes over DDS, in real time.

Starts the simulator (real time, wall timer at ts), the controller and the
admission node (and with ``--record`` the recorder), each its own process,
with one shared configuration (plant defaults, gain and ts from
inv_core/controller.yaml). Ctrl-C (or SIGTERM) stops them all (bounded).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

__all__ = ['main', 'node_commands']


def _exe(pkg: str, name: str) -> str:
    prefix = os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
    for p in prefix:
        f = Path(p) / 'lib' / pkg / name
        if f.exists():
            return str(f)
    raise FileNotFoundError(f'{pkg}/{name} not found on AMENT_PREFIX_PATH; run ./run setup')


def _arr(v) -> str:
    return '[' + ','.join(repr(float(x)) for x in v) + ']'


def node_commands(*, gain, ts, mode='realtime', grid=None, record=None, extra=None,
                  view=None) -> dict:
    """name -> argv of each node process; ``view``: Foxglove port of the live view (inv_view)."""
    py = sys.executable
    common = ['-p', f'ts:={ts!r}']
    grid = grid or {}
    # the simulator holds until every node that takes its measurements (and the recorder,
    # which also takes the truth) is matched: no run step goes unrecorded or uncontrolled
    from inv_bringup.suite import TOPICS
    wait = {'/inverter/measurement': 2, '/inverter/command': 1}      # controller, admission; sim
    if record:
        wait = {t: wait.get(t, 0) + 1 for t in TOPICS if t != '/inverter/setpoint'}
    # A subscription in the graph is not yet matched by every writer (FastDDS may take up to
    # its 3 s participant-announcement period): with a recorder, hold one period more.
    sim = [py, _exe('inv_sim', 'sim_node'), '--ros-args', '-p', f'mode:={mode}', *common,
           '-p', 'wait_for:=' + ', '.join(f'{t}:{n}' for t, n in wait.items()),
           '-p', f'start_grace:={3.0 if record else 1.0}']
    for k, v in grid.items():
        sim += ['-p', f'grid.{k}:={v}']
    cmds = {
        'sim': sim,
        'controller': [py, _exe('inv_controller', 'controller_node'), '--ros-args', *common,
                       '-p', f'gain:={_arr(gain)}'],
        'admission': [py, _exe('inv_admission', 'admission_node'), '--ros-args', *common,
                      '-p', f'gain:={_arr(gain)}'],
    }
    rec_topics = dict(TOPICS)
    if view is not None:
        from inv_view.names import view_topics
        decisions = next(t for t, ty in TOPICS.items() if ty.endswith('/Decision'))
        cmds['view'] = [py, _exe('inv_view', 'view_node'), '--ros-args', *common,
                        '-p', f'gain:={_arr(gain)}', '-p', f'port:={int(view)}',
                        '-p', f'decisions_topic:={decisions}']
        rec_topics.update(view_topics())
    if record:
        topics = '[' + ','.join(f'"{t}:{ty}"' for t, ty in rec_topics.items()) + ']'
        cmds['recorder'] = [py, _exe('inv_bag', 'recorder_node'), '--ros-args',
                            '-p', f'output:={record}', '-p', f'topics:={topics}']
    for name, args in (extra or {}).items():
        cmds[name] = cmds[name] + list(args)
    return cmds


def start(cmds: dict, env=None, *, record_path=None, timeout: float = 20.0) -> dict:
    """Start every node process. With a recorder, it goes first and the others only once
    its bag exists (it is subscribed), so that discovery does not cost the run's first
    seconds of recording."""
    procs = {}
    if 'recorder' in cmds:
        procs['recorder'] = subprocess.Popen(cmds['recorder'], env=env)
        deadline = time.monotonic() + timeout
        while record_path and not Path(record_path).exists():
            if procs['recorder'].poll() is not None or time.monotonic() > deadline:
                stop(procs)
                raise RuntimeError(f'the recorder did not start recording {record_path}')
            time.sleep(0.05)
        time.sleep(0.5)          # let its subscriptions be announced
    for name, argv in cmds.items():
        if name != 'recorder':
            procs[name] = subprocess.Popen(argv, env=env)
    if 'recorder' in cmds:
        try:
            wait_for_graph(timeout=timeout)
        except TimeoutError:
            stop(procs)
            raise RuntimeError('the recorder did not see every topic of the suite') from None
    return procs


def wait_for_graph(*, timeout: float = 20.0) -> None:
    """Until every suite topic has a publisher and a subscriber (the recorder) in the
    ROS graph: nothing the operator does afterwards goes unrecorded."""
    import rclpy
    from inv_bringup.suite import TOPICS
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f'up_probe_{os.getpid()}', context=ctx)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(node.count_publishers(t) >= 1 and node.count_subscribers(t) >= 1
                   for t in TOPICS if t != '/inverter/setpoint'):
                time.sleep(3.0)     # matching is asymmetric: let every writer match the readers
                return
            time.sleep(0.1)
        raise TimeoutError('suite topics not all matched')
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


def main(argv=None) -> int:
    from inv_bringup.scenario import config_gain
    ap = argparse.ArgumentParser(prog='./run up', description=__doc__.splitlines()[0])
    ap.add_argument('--record', nargs='?', const='', default=None,
                    help='also record to this .mcap (default bags/up_<time>.mcap)')
    ap.add_argument('--grid', default='random_walk', help='simulator grid profile')
    ap.add_argument('--view', nargs='?', type=int, const=8765, default=None, metavar='PORT',
                    help='also serve the live view (Foxglove, ws://127.0.0.1:PORT, read-only; '
                    'default 8765; docs/view.md)')
    args = ap.parse_args(argv)
    gain, ts = config_gain()
    record = None
    if args.record is not None:
        record = args.record or str(Path('bags') / time.strftime('up_%Y%m%dT%H%M%S.mcap'))
    cmds = node_commands(gain=gain, ts=ts, grid={'kind': args.grid}, record=record,
                         view=args.view)
    try:
        procs = start(cmds, record_path=record)
    except RuntimeError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    print(f'suite up ({", ".join(procs)}), ROS_DOMAIN_ID={os.environ.get("ROS_DOMAIN_ID", "0")}; '
          'in another terminal: ./run admit --p 500 --q 0   (Ctrl-C here stops the suite)',
          flush=True)
    stopping = {'flag': False}

    def on_signal(signum, _frame):
        stopping['flag'] = True
    signal.signal(signal.SIGTERM, on_signal)
    try:
        while not stopping['flag']:
            dead = {n: p.returncode for n, p in procs.items() if p.poll() is not None}
            if dead:
                print(f'error: node process ended: {dead}; stopping the suite', file=sys.stderr)
                break
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    codes = stop(procs)
    print(f'suite stopped: {codes}')
    return 0 if not stopping['flag'] or all(c in (0, -2, 130) for c in codes.values()) else 1


if __name__ == '__main__':
    raise SystemExit(main())
