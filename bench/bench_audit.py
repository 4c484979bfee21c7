"""The audit of a fleet bag against the audit of one of its suites alone, per recorded step.

    ./run bench audit [--bag FLEET_BAG] [--suite /inv1] [--repeat N]

A fleet bag holds one suite per inverter namespace; ``./run replay BAG --audit`` checks it
suite by suite (docs/replay.md "Fleet bags"). This bench copies one suite of the bag alone into
a single-suite bag (its topics renamed to ``/inverter``), then times ``replay --audit`` of both,
alternating, best of ``--repeat``, and prints the time per recorded truth step of each and their
ratio (same process, same window: a ratio, not an absolute claim). Without ``--bag`` it records
the fleet demo (``scenarios/fleet.yaml``, lockstep) first; a longer bag (``./run up --fleet F
--record BAG``) shows more. The load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from inv_bag import integrity
from inv_bag.bagdata import load_run, load_runs, suite_namespaces
from inv_bag.mcap_bag import BagWriter
from inv_bag.replay import main as replay_main

ROOT = Path(__file__).resolve().parents[1]
FLEET_SCENARIO = ROOT / 'ros_ws/src/inv_bringup/scenarios/fleet.yaml'


def copy_suite(src: Path, dst: Path, suite: str) -> Path:
    """The topics of ``suite`` in ``src`` written alone to ``dst``, renamed to ``/inverter``."""
    prefix = suite.rstrip('/') + '/'
    with integrity.open_bag(src) as b, BagWriter(dst) as w:
        ids = {t: w.add_topic('/inverter/' + t[len(prefix):], ty)
               for t, ty in b.topics().items() if t.startswith(prefix)}
        for topic, _ty, log_ns, pub_ns, data in b.messages(list(ids)):
            w.write(ids[topic], data, log_ns, pub_ns)
    return dst


def _audit_s(bag: Path) -> float:
    sink = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        rc = replay_main([str(bag), '--audit'])
    dt = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f'error: ./run replay {bag} --audit exited {rc}:\n'
                         + sink.getvalue()[-2000:])
    return dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench audit', description=__doc__.splitlines()[0])
    ap.add_argument('--bag', type=Path, help='a fleet bag (default: record the fleet demo)')
    ap.add_argument('--suite', default=None, help='the suite copied alone (default: the first)')
    ap.add_argument('--repeat', type=int, default=2, help='timed runs of each audit (best of)')
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error('--repeat must be >= 1')
    with tempfile.TemporaryDirectory(prefix='bench-audit-') as tmp:
        fleet = args.bag
        if fleet is None:
            fleet = Path(tmp) / 'fleet.mcap'
            print(f'recording the fleet demo ({FLEET_SCENARIO.name}) ...', flush=True)
            r = subprocess.run([sys.executable, '-m', 'inv_bringup.demo', str(FLEET_SCENARIO),
                                '--bag', str(fleet)], capture_output=True, text=True)
            if r.returncode != 0:
                print(r.stdout[-2000:] + r.stderr[-2000:], file=sys.stderr)
                return 2
        with integrity.open_bag(fleet) as b:
            suites = suite_namespaces(b.counts())
        if len(suites) < 2:
            print(f'error: {fleet} holds {len(suites)} suite(s); a fleet bag has several',
                  file=sys.stderr)
            return 2
        suite = args.suite or suites[0]
        if suite not in suites:
            print(f'error: no suite {suite} in {fleet} (its suites: {", ".join(suites)})',
                  file=sys.stderr)
            return 2
        single = copy_suite(fleet, Path(tmp) / 'single.mcap', suite)
        steps = {'fleet': sum(len(r.truth['step']) for r in load_runs(fleet, suites).values()),
                 'single': len(load_run(single).truth['step'])}
        print(f'load average at start: {"/".join(f"{v:.1f}" for v in os.getloadavg())}')
        best = {'fleet': float('inf'), 'single': float('inf')}
        for _ in range(args.repeat):
            for name, bag in (('single', single), ('fleet', fleet)):
                best[name] = min(best[name], _audit_s(bag))
        print(f'load average at end: {"/".join(f"{v:.1f}" for v in os.getloadavg())}')
    per = {k: best[k] / steps[k] for k in best}
    for k in ('single', 'fleet'):
        print(f'{k:6s}: {steps[k]:7d} truth steps, audit {best[k]:.2f} s (best of '
              f'{args.repeat}), {per[k] * 1e6:.0f} us per step')
    print(f'fleet per step / single per step: {per["fleet"] / per["single"]:.2f} '
          f'({len(suites)} suites; start-up is spread over more steps in the fleet bag)')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
