"""./run bench device: a SunSpec device behind ./run up --device (docs/device.md, "Measured").

The simulated device runs in this process (its clock, its truth, the wall time at which its
loop took each write); ``up --device`` starts the driver and the admission node as processes
(50 Hz polling); ``admit`` is run N times, alternating two admissible setpoints, each from
rest. Reported: the time from the start of ``admit`` to the device's control period applying
the setpoint, and from admit's "ADMITTED" line to it (the suite's part, without the CLI's
start-up), p50 / p99, also as a ratio to the poll period; the driver's CPU (its process,
user + system over the run, % of one core); the device clock's wake-up lateness and the
steps it ran late; violations in the device's truth.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from inv_core import wait_until
from inv_device.config import DeviceConfig
from inv_device.device_server import DeviceServer

POLL_HZ = 50.0
TARGETS = ((400.0, -100.0), (300.0, 50.0))


def _cpu_s(pid: int) -> float:
    f = open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf('SC_CLK_TCK')


def _pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def _report_dds(bag) -> None:
    """The simulator's own counts (its last /diagnostics) of ./run up run beside it."""
    try:
        from inv_bag.bagdata import load_run
        rows = [d for d in load_run(str(bag), '/dds').diagnostics
                if d['name'] == '/dds/sim: real time']
    except Exception as exc:  # noqa: BLE001 - a report line, not the bench's result
        print(f'  DDS loop (./run up beside it): no report ({exc})')
        return
    if not rows:
        print('  DDS loop (./run up beside it): no simulator diagnostics in its bag')
        return
    v = rows[-1]['values']
    print(f'  DDS loop (./run up beside it, same run, timing {v.get("timing")}): {v.get("steps")} '
          f'steps, {v.get("waited")} waited for their command, {v.get("late")} late, '
          f'{v.get("missed_periods")} periods missed, max lag {v.get("max_lag_s")} s in its last '
          'second')


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench device')
    ap.add_argument('--n', type=int, default=20, help='admit requests (default 20)')
    ap.add_argument('--no-dds', action='store_true', help='do not run ./run up (simulator and '
                    'controller over DDS) beside it for the comparison of late steps')
    a = ap.parse_args(argv)
    dev = DeviceServer(DeviceConfig(), port=0).start()
    tmp = Path(tempfile.mkdtemp(prefix='bench-device-'))
    env = {k: v for k, v in os.environ.items() if k != 'ROS_DOMAIN_ID'}
    env['INV_STATE_DIR'] = str(tmp / 'state')
    state = tmp / 'state' / 'inverter.json'
    log = open(tmp / 'up.log', 'w')
    up = subprocess.Popen([sys.executable, '-m', 'inv_bringup.up_cli', '--device',
                           f'127.0.0.1:{dev.port}'], env=env, stdout=log,
                          stderr=subprocess.STDOUT, start_new_session=True)
    dds = None
    dds_bag = tmp / 'dds.mcap'
    if not a.no_dds:      # today's loop over DDS, in the same run, in its own namespace
        dds = subprocess.Popen([sys.executable, '-m', 'inv_bringup.up_cli', '--grid', 'constant',
                                '--namespace', '/dds', '--record', str(dds_bag)], env=env,
                               stdout=open(tmp / 'dds.log', 'w'), stderr=subprocess.STDOUT,
                               start_new_session=True)
    total, suite = [], []
    try:
        if not wait_until(lambda: state.exists() or up.poll() is not None, 120) or up.poll():
            print(f'error: up --device did not start: {(tmp / "up.log").read_text()}',
                  file=sys.stderr)
            return 2
        driver_pid = json.loads(state.read_text())['pids']['driver']
        cpu0, wall0 = _cpu_s(driver_pid), time.monotonic()
        j0 = len(dev.lateness)
        for i in range(a.n):
            p, q = TARGETS[i % 2]
            n_before = len(dev.applied_wall)
            t0 = time.time()
            proc = subprocess.Popen([sys.executable, '-m', 'inv_bringup.admit', '--p', str(p),
                                     '--q', str(q), '--timeout', '20', '--no-plot'], env=env,
                                    stdout=subprocess.PIPE, text=True)
            t_adm = None
            for line in proc.stdout:
                if t_adm is None and line.startswith('ADMITTED'):
                    t_adm = time.time()
            proc.wait(60)
            if proc.returncode != 0 or not wait_until(
                    lambda: len(dev.applied_wall) > n_before, 10):
                print(f'request {i} ({p}, {q}) not applied (exit {proc.returncode})',
                      file=sys.stderr)
                continue
            t_app = dev.applied_wall[n_before]
            total.append(t_app - t0)
            if t_adm is not None:
                suite.append(t_app - t_adm)
            # from rest: the next request is certified from a settled state
            wait_until(lambda: abs(dev.loop.p - p) < 0.1 and abs(dev.loop.q - q) < 0.1, 10)
        cpu = (_cpu_s(driver_pid) - cpu0) / (time.monotonic() - wall0)
    finally:
        if dds is not None and dds.poll() is None:
            os.kill(dds.pid, signal.SIGINT)
            try:
                dds.wait(60)
            except subprocess.TimeoutExpired:
                dds.kill()
        if up.poll() is None:
            os.kill(up.pid, signal.SIGINT)
            try:
                up.wait(30)
            except subprocess.TimeoutExpired:
                up.kill()
        dev.stop()
    period = 1.0 / POLL_HZ
    late = sorted(dev.lateness[j0:])
    print(f'{len(total)}/{a.n} requests applied at {POLL_HZ:g} Hz polling (poll period '
          f'{period * 1e3:g} ms); {os.cpu_count()} cores')
    for name, xs in (('admit start -> device applies', total),
                     ('admit "ADMITTED" line -> device applies', suite)):
        if xs:
            print(f'  {name}: p50 {_pct(xs, .5) * 1e3:.1f} ms ({_pct(xs, .5) / period:.2f} poll '
                  f'periods), p99 {_pct(xs, .99) * 1e3:.1f} ms ({_pct(xs, .99) / period:.2f})')
    print(f'  driver CPU: {cpu * 100:.1f} % of one core (user + system over the run)')
    if late:
        print(f'  device clock: {len(late)} wake-ups, lateness p50 {_pct(late, .5) * 1e6:.0f} us, '
              f'p99 {_pct(late, .99) * 1e6:.0f} us, max {late[-1] * 1e6:.0f} us; '
              f'{dev.late_steps} of {dev.loop.k} steps run more than a period late (the plant '
              'is simulated per step: a late wake-up delays no physics, only when a write lands)')
    print(f'  violations in the device truth: {dev.loop.violation_count} of {len(dev.loop.truth)} '
          'steps')
    print('  device: 0 steps with a late command (the law runs in the step it commands, in '
          'one process: by construction)')
    if dds is not None:
        _report_dds(dds_bag)
    return 0 if len(total) == a.n and dev.loop.violation_count == 0 else 1


if __name__ == '__main__':
    raise SystemExit(main())
