"""Plans under a non-nominal plant model (issue 22, items 3 and 6): how many targets that need
a plan get one, checked by the independent brute force.

``./run exec python bench/robust_plans.py [--n N] [--seed S]``: ``N`` targets of the paper
domain that are steady-admissible but not admitted in one step from the origin (shipped gain),
each planned by ``plan_transition`` under the exact model, the box R +- 30 %, L +- 10 %, and
one period of delay under the envelope 110 V, 100 V/s, 20 steps; prints the statuses, the
median plan length, the time per plan, and the worst margin of the box's plans over a 5 x 5
grid of plants (worst V_G per step, tests/robust_reference.py).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from inv_certificate import GridEnvelope, PlantUncertainty, achievable_mask, plan_transition
from inv_certificate.domain import paper_domain
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tests'))
from robust_reference import offset_margin, plant_grid, schedule_states  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--n', type=int, default=40)
    ap.add_argument('--seed', type=int, default=0)
    a = ap.parse_args()
    p = PlantParams()
    nom = p.as_dict()
    k = np.array(DEFAULT_GAIN).reshape(2, 2)
    box = PlantUncertainty.relative(p, r=0.3, l=0.1)
    env = GridEnvelope(vg_measured=110.0, rate=100.0, steps_since_measurement=20)
    dom = paper_domain()
    z = np.zeros(2)
    cand = dom[achievable_mask(p, dom, z, k, mode='steady') & ~achievable_mask(p, dom, z, k)]
    rng = np.random.default_rng(a.seed)
    pts = cand[rng.choice(cand.shape[0], min(a.n, cand.shape[0]), replace=False)]
    plants = plant_grid(*box.r, *box.l, 5, 5)
    for name, kw in (('exact', {}), ('box R +-30 %, L +-10 %', dict(uncertainty=box)),
                     ('delay 1, envelope 110 V, 100 V/s, 20 steps', dict(envelope=env, delay=1))):
        stat, lens, worst = {}, [], np.inf
        t = time.process_time()
        for x in pts:
            pl = plan_transition(p, x, z, k, ts=DEFAULT_TS, **kw)
            stat[pl.status] = stat.get(pl.status, 0) + 1
            if pl.status == 'planned':
                lens.append(pl.duration_steps)
                if 'uncertainty' in kw:
                    refs = np.array([v for _, v in pl.segments])
                    starts = [s for s, _ in pl.segments]
                    worst = min(worst, min(offset_margin(nom, schedule_states(
                        nom, q, k, DEFAULT_TS, refs, starts, z, 400)[1]) for q in plants))
        dt = (time.process_time() - t) / len(pts)
        med = f'{np.median(lens):.0f}' if lens else '-'
        extra = (f'; worst brute-force margin of its plans {worst:.4f} V'
                 if np.isfinite(worst) else '')
        print(f'{name}: {stat}, median last switch {med} steps, {dt:.2f} s CPU per target{extra}')
    print(f'{len(pts)} targets; load average {os.getloadavg()[0]:.2f}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
