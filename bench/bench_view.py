"""./run bench view: late commands of the real-time suite with and without the live view.

Runs ``./run up``'s processes (simulator in real time at 1 kHz, controller, admission)
in a domain of their own: alone, with the view node and a Foxglove protocol client
subscribed to every channel it advertises (so the view forwards every message), with the
view forwarding every n-th 1 kHz message (``forward_every``), and alone again. A probe node here takes the measurements and commands (raw) and counts a
command *late* when it arrived after the next measurement (the simulator then applies the
previous command for one more step). Reported: late fraction and command latency
(p50/p99, measurement received -> its command received) per condition, and the ratio of
late fractions (view / baseline), both measured in the same run.

  ./run bench view [--seconds 10]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time

import numpy as np


def _probe(ctx, stop, out):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from inv_interfaces.msg import Command, Measurement
    from inv_ros.cdr import COMMAND, MEASUREMENT
    node = rclpy.create_node(f'bench_view_probe_{os.getpid()}', context=ctx)
    q = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    meas, cmd = out['meas'], out['cmd']

    def on_meas(data):
        step = MEASUREMENT.decode(data)[2][0]
        meas.setdefault(step, time.monotonic())

    def on_cmd(data):
        step = COMMAND.decode(data)[2][0]
        cmd.setdefault(step, time.monotonic())
    node.create_subscription(Measurement, '/inverter/measurement', on_meas, q, raw=True)
    node.create_subscription(Command, '/inverter/command', on_cmd, q, raw=True)
    from rclpy.experimental import EventsExecutor
    ex = EventsExecutor(context=ctx)
    ex.add_node(node)
    while not stop.is_set():
        ex.spin_once(timeout_sec=0.05)
    ex.shutdown()
    node.destroy_node()


def _client(port, stop, counts):
    from websockets.sync.client import connect
    deadline = time.monotonic() + 20
    while True:
        try:
            cm = connect(f'ws://127.0.0.1:{port}', subprotocols=['foxglove.sdk.v1'])
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    with cm as ws:
        channels = {}
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            try:
                m = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(m, str):
                j = json.loads(m)
                if j['op'] == 'advertise':
                    channels.update({c['id']: c['topic'] for c in j['channels']})
        ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
            {'id': cid, 'channelId': cid} for cid in channels]}))
        while not stop.is_set():
            try:
                m = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(m, bytes):
                sub = int.from_bytes(m[1:5], 'little')
                counts[channels.get(sub, sub)] = counts.get(channels.get(sub, sub), 0) + 1


def _run(view: bool, seconds: float, port: int, every: int = 1) -> dict:
    import rclpy
    from inv_bringup.scenario import config_gain
    from inv_bringup.up import node_commands, start, stop
    gain, ts = config_gain()
    cmds = node_commands(gain=gain, ts=ts, grid={'kind': 'random_walk'},
                         view=port if view else None)
    if view and every > 1:
        cmds['view'] += ['-p', f'forward_every:={every}']
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    out = {'meas': {}, 'cmd': {}}
    halt = threading.Event()
    probe = threading.Thread(target=_probe, args=(ctx, halt, out), daemon=True)
    probe.start()
    procs = start(cmds)
    counts = {}
    client = None
    try:
        if view:
            client = threading.Thread(target=_client, args=(port, halt, counts), daemon=True)
            client.start()
        # warm-up: until commands flow, then measure for `seconds`
        deadline = time.monotonic() + 60
        while len(out['cmd']) < 500 and time.monotonic() < deadline:
            time.sleep(0.1)
        first = max(out['meas']) if out['meas'] else 0
        time.sleep(seconds)
        last = max(out['meas'])
    finally:
        halt.set()
        probe.join(5)
        if client is not None:
            client.join(5)
        codes = stop(procs)
        rclpy.try_shutdown(context=ctx)
    steps = [k for k in range(first, last) if k in out['meas'] and k + 1 in out['meas']]
    late = lat = 0
    lats = []
    for k in steps:
        c = out['cmd'].get(k)
        if c is None or c > out['meas'][k + 1]:
            late += 1
        if c is not None:
            lats.append(c - out['meas'][k])
            lat += 1
    lats = np.array(lats) * 1e3
    return {'steps': len(steps), 'late': late, 'late_fraction': late / max(1, len(steps)),
            'missing': len(steps) - lat, 'p50_ms': float(np.percentile(lats, 50)) if lat else None,
            'p99_ms': float(np.percentile(lats, 99)) if lat else None, 'codes': codes,
            'client_messages': sum(counts.values()), 'client_topics': len(counts)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench view', description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=10.0, help='measured seconds per condition')
    ap.add_argument('--port', type=int, default=18765, help='Foxglove port of the view run')
    ap.add_argument('--every', type=int, default=10, help='forward_every of the third run')
    args = ap.parse_args(argv)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    from domain_coordinator import domain_id
    with domain_id() as dom:
        os.environ['ROS_DOMAIN_ID'] = str(dom)
        print(f'ROS_DOMAIN_ID={dom}, {args.seconds:g} s per condition, simulator real time 1 kHz',
              flush=True)
        res = {}
        for name, view, every in (('baseline (no view)', False, 1),
                                  ('with view + 1 client', True, 1),
                                  (f'view, forward_every {args.every}', True, args.every),
                                  ('baseline again', False, 1)):
            r = _run(view, args.seconds, args.port, every)
            res[name] = r
            extra = (f', client received {r["client_messages"]} messages on '
                     f'{r["client_topics"]} topics' if view else '')
            print(f'{name:26s}: {r["steps"]} steps, late {r["late"]} '
                  f'({100 * r["late_fraction"]:.2f} %), no command {r["missing"]}, latency p50 '
                  f'{r["p50_ms"]:.3f} ms p99 {r["p99_ms"]:.3f} ms{extra}', flush=True)
    base = (res['baseline (no view)']['late_fraction'] + res['baseline again']['late_fraction']) / 2
    v = res['with view + 1 client']['late_fraction']
    ratio = v / base if base > 0 else float('inf') if v > 0 else 1.0
    print(f'late fraction with the view / without: {ratio:.2f} '
          f'({100 * v:.2f} % vs {100 * base:.2f} %, mean of the two baselines)')
    v2 = res[f'view, forward_every {args.every}']['late_fraction']
    print(f'late fraction with the view forwarding every {args.every}th 1 kHz message / '
          f'without: {v2 / base if base > 0 else float("nan"):.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
