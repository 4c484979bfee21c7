"""./run bench window: what a write window costs of the paper domain (docs/device.md).

For typical device states (at rest at a reference in force, and still moving 5 or 20 control
periods after a step between two references; 20 periods is one 50 Hz poll after a write), the fraction of the paper domain
(:func:`inv_certificate.domain.paper_domain`, 9755 setpoints) admitted

* from the exact state at an exact switch step (the controller's certificate),
* over a write window of W = 0, 1, 2, 5, 20, 50 periods from the box of states
  (:func:`inv_certificate.window.window_box`, with the simulated device's register
  quantisation of 0.05 W, 0.05 var),

each with the shipped gain and period. The box does not depend on the setpoint, so each
(state, W) is one ``achievable_mask`` over the domain from the box (``x0_box``; the same
decision as ``certify``, checked here against ``certify_window`` on a sample).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from inv_certificate import achievable_mask
from inv_certificate.domain import paper_domain
from inv_certificate.plan_proof import predict_states
from inv_certificate.window import certify_window, window_box
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

WINDOWS = (0, 1, 2, 5, 20, 50)
QUANT = (0.05, 0.05)
#: references in force: the device at rest at each, and moving from one to the next
REFS = ((0.0, 0.0), (2000.0, -300.0), (4000.0, -800.0), (6000.0, -1200.0))


def _states(params):
    out = [(f'at rest at [{r[0]:g}, {r[1]:g}]', r, r) for r in REFS]
    for a, b in zip(REFS, REFS[1:]):
        xs = predict_states(params, ((0, b),), a, DEFAULT_GAIN, ts=DEFAULT_TS, steps=20)
        for j in (5, 20):
            out.append((f'moving [{a[0]:g}, {a[1]:g}] -> [{b[0]:g}, {b[1]:g}], {j} periods in',
                        b, tuple(map(float, xs[j]))))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--check', type=int, default=40,
                    help='setpoints per row checked against certify_window (default 40)')
    args = ap.parse_args(argv)
    params = PlantParams()
    dom = paper_domain()
    rng = np.random.default_rng(2026)
    t0 = time.perf_counter()
    rows, checked = [], 0
    for name, ref, x in _states(params):
        exact = achievable_mask(params, dom, x, DEFAULT_GAIN, ts=DEFAULT_TS)
        fr = [exact.mean()]
        for w in WINDOWS:
            box = window_box(params, x, ref, DEFAULT_GAIN, ts=DEFAULT_TS, steps=w,
                             quantisation=QUANT)
            m = achievable_mask(params, dom, box.center, DEFAULT_GAIN, ts=DEFAULT_TS,
                                x0_box=box.half_widths)
            assert not np.any(m & ~exact), f'{name}, W={w}: the box admits what x does not'
            for i in rng.choice(len(dom), size=min(args.check, len(dom)), replace=False):
                c = certify_window(params, dom[i], x, ref, DEFAULT_GAIN, ts=DEFAULT_TS,
                                   steps=w, quantisation=QUANT)
                assert c.admitted == m[i], f'{name}, W={w}, {dom[i]}: mask and certify differ'
                checked += 1
            fr.append(m.mean())
        rows.append((name, fr))
    dt = time.perf_counter() - t0
    head = ' | '.join(['exact'] + [f'W = {w}' for w in WINDOWS])
    print(f'fraction of the paper domain ({len(dom)} setpoints) admitted; W periods of '
          f'{DEFAULT_TS * 1e3:g} ms, quantisation +-{QUANT[0]:g} W, +-{QUANT[1]:g} var '
          f'({checked} decisions checked against certify_window; {dt:.1f} s)\n')
    print(f'| device state | {head} |')
    print('|' + '---|' * (len(WINDOWS) + 2))
    for name, fr in rows:
        cells = ' | '.join(f'{100 * f:.2f} %' for f in fr)
        print(f'| {name} | {cells} |')
    mean = np.mean([fr for _, fr in rows], axis=0)
    rel = mean / mean[0]
    print('| **mean** | ' + ' | '.join(f'**{100 * f:.2f} %**' for f in mean) + ' |')
    print('| **of the exact** | ' + ' | '.join(f'{100 * r:.1f} %' for r in rel) + ' |')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
