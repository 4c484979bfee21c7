"""Plan execution by the controller core: CPU per ``on_measurement`` call over a planned run
(the plan to [8000, -3000] from the origin, shipped gain), exact re-verification
at every switch (the reference path, before) against switches proved ahead of time (after),
and the CPU of one proof ahead of time (off the measurement path).

    ./run exec python bench/bench_planexec.py [--repeat N]

CPU time (time.thread_time) of the calling thread; the machine may be loaded, so the figures
that matter are the ratios and the max/p99 against the 1 ms control period.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from inv_core import PlantParams, discretise, plant_step
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
from inv_certificate.plan import plan_certificate, plan_transition, warm_up
from inv_control import Controller, SetpointOrder

P = PlantParams()
K = np.reshape(DEFAULT_GAIN, (2, 2))
DISC = discretise(P, DEFAULT_TS)
TARGET = (8000.0, -3000.0)
START = 30


def _plan():
    tight = dataclasses.replace(P, u_min=P.u_min + 0.02, u_max=P.u_max - 0.02)
    pl = plan_transition(tight, TARGET, (0.0, 0.0), K, ts=DEFAULT_TS, suggest=False)
    assert pl.status == 'planned' and plan_certificate(P, pl.segments, (0.0, 0.0), K,
                                                       DEFAULT_TS).verified
    return pl


def run(pl, precompute: bool):
    ctl = Controller(P, K, DEFAULT_TS)
    order = SetpointOrder(TARGET[0], TARGET[1], START, 1, 'bench', True, tuple(np.ravel(K)),
                          DEFAULT_TS, P, segments=tuple(pl.segments))
    x = np.zeros(2)
    cpu, anchor_cpu, phases = [], [], []
    end = START + pl.segments[-1][0]
    for k in range(end + 5):
        if k == 5:
            assert ctl.offer(order) is None
        t0 = time.thread_time()
        up, uq, acks = ctl.on_measurement(k, 1, float(x[0]), float(x[1]), 110.0)
        dt = time.thread_time() - t0
        if START <= k <= end:
            cpu.append(dt)
        phases += [a.phase for a in acks if getattr(a, 'phase', '')]
        if precompute:
            t0 = time.thread_time()
            if ctl.compute_anchors():
                anchor_cpu.append(time.thread_time() - t0)
        x = plant_step(DISC, x, np.array([up - 110.0 ** 2, uq]) + [110.0 ** 2, 0.0], 110.0 ** 2)
    assert phases == ['started', 'completed'], phases
    return np.array(cpu), anchor_cpu, dict(ctl.stats)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run bench planexec', description=__doc__.split('\n\n')[0])
    ap.add_argument('--repeat', type=int, default=5)
    a = ap.parse_args(argv)
    warm_up(P)
    pl = _plan()
    print(f'plan: {len(pl.segments)} segments, last switch {pl.segments[-1][0]} steps')
    res = {}
    for name, pre in (('exact at every switch (before)', False),
                      ('proved ahead of time (after)', True)):
        cpus, anchors = [], []
        for _ in range(a.repeat):
            cpu, anc, stats = run(pl, pre)
            cpus.append(cpu)
            anchors += anc
        cpu = np.concatenate(cpus)
        res[name] = cpu
        print(f'{name}: on_measurement CPU over the plan steps: max {cpu.max() * 1e3:.3f} ms, '
              f'p99 {np.percentile(cpu, 99) * 1e3:.3f} ms, median {np.median(cpu) * 1e3:.4f} '
              f'ms ({len(cpu)} calls; fast {stats["fast"]}, exact {stats["exact"]} per run)')
        if anchors:
            print(f'  proof ahead of time (worker, off the measurement path): CPU median '
                  f'{np.median(anchors) * 1e3:.1f} ms, max {max(anchors) * 1e3:.1f} ms')
    b, f = res.values()
    print(f'target: max CPU per call well under the 1 ms period: before {b.max() * 1e3:.3f} ms '
          f'({"met" if b.max() < 1e-3 else "missed"}), after {f.max() * 1e3:.3f} ms '
          f'({"met" if f.max() < 1e-3 else "missed"}); p99 ratio after/before '
          f'{np.percentile(f, 99) / np.percentile(b, 99):.3f}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
