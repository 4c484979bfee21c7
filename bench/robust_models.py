"""S under the combined plant models (issue 22): ``./run exec python bench/robust_models.py``.

The paper domain from the origin, the shipped gain: the admitted count, S (the fraction of the
domain) and the CPU time of one ``achievable_mask`` (after a warm-up call that builds the cells)
for the exact model, the envelope (110 V, 100 V/s, 20 steps), the delay under it with sensor
noise (2 W, 2 var, 0.05 V) and a box around x0 (20 W, 20 var), the box R +- 30 %, L +- 10 %
with the same noise and box, and the plant box with the delay (with the noise, the box or
both). Prints a markdown table and the load average before and after.
"""

from __future__ import annotations

import os
import time

import numpy as np

from inv_certificate import GridEnvelope, PlantUncertainty, SensorNoise, achievable_mask
from inv_certificate.domain import paper_domain
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN


def main() -> None:
    p = PlantParams()
    k = np.array(DEFAULT_GAIN).reshape(2, 2)
    dom = paper_domain()
    env = GridEnvelope(110.0, 100.0, 20)
    nz = SensorNoise(2.0, 2.0, 0.05)
    bx = (20.0, 20.0)
    rl = PlantUncertainty.relative(p, r=0.3, l=0.1)
    rows = [
        ('exact', {}),
        ('envelope', dict(envelope=env)),
        ('delay 1, envelope', dict(envelope=env, delay=1)),
        ('delay 1, envelope, noise', dict(envelope=env, delay=1, noise=nz)),
        ('delay 1, envelope, box 20 W, 20 var', dict(envelope=env, delay=1, x0_box=bx)),
        ('delay 1, envelope, noise and box', dict(envelope=env, delay=1, noise=nz, x0_box=bx)),
        ('R +- 30 %, L +- 10 %', dict(uncertainty=rl)),
        ('R +- 30 %, L +- 10 %, noise', dict(uncertainty=rl, noise=nz)),
        ('R +- 30 %, L +- 10 %, box', dict(uncertainty=rl, x0_box=bx)),
        ('R +- 30 %, L +- 10 %, noise and box', dict(uncertainty=rl, noise=nz, x0_box=bx)),
        ('L +- 5 %, delay 1, envelope',
         dict(uncertainty=PlantUncertainty.relative(p, l=0.05), envelope=env, delay=1)),
        ('L +- 10 %, delay 1, envelope',
         dict(uncertainty=PlantUncertainty.relative(p, l=0.1), envelope=env, delay=1)),
        ('L +- 10 %, delay 1, envelope, noise',
         dict(uncertainty=PlantUncertainty.relative(p, l=0.1), envelope=env, delay=1, noise=nz)),
        ('L +- 10 %, delay 1, envelope, box',
         dict(uncertainty=PlantUncertainty.relative(p, l=0.1), envelope=env, delay=1, x0_box=bx)),
        ('L +- 10 %, delay 1, envelope, noise and box',
         dict(uncertainty=PlantUncertainty.relative(p, l=0.1), envelope=env, delay=1, noise=nz,
              x0_box=bx)),
        ('R +- 30 %, L +- 10 %, delay 1, envelope', dict(uncertainty=rl, envelope=env, delay=1)),
        ('R +- 30 %, L +- 10 %, delay 1, envelope, noise',
         dict(uncertainty=rl, envelope=env, delay=1, noise=nz)),
        ('R +- 30 %, L +- 10 %, delay 1, envelope, box',
         dict(uncertainty=rl, envelope=env, delay=1, x0_box=bx)),
        ('R +- 30 %, L +- 10 %, delay 1, envelope, noise and box',
         dict(uncertainty=rl, envelope=env, delay=1, noise=nz, x0_box=bx)),
    ]
    print(f'load average {os.getloadavg()[0]:.2f}')
    print('| model | admitted | S | mask (CPU) |\n|---|---|---|---|')
    for name, kw in rows:
        achievable_mask(p, dom[:50], (0.0, 0.0), k, **kw)
        t = time.process_time()
        m = achievable_mask(p, dom, (0.0, 0.0), k, **kw)
        dt = time.process_time() - t
        print(f'| {name} | {int(m.sum()):,} | {m.sum() / len(dom):.4f} | {dt:.3f} s |',
              flush=True)
    print(f'load average {os.getloadavg()[0]:.2f}')


if __name__ == '__main__':
    main()
