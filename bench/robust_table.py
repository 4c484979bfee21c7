"""The issue-22 table through the public API: admissions that cross a limit on a plant grid.

    ./run exec python bench/robust_table.py

Paper domain from the origin, shipped gain. Per box (R +- r, L +- l): the exact admissions
that some plant of a 9 x 9 grid over the box drives across a limit (worst V_G per step, 300
steps and the steady state, tests/robust_reference.py), the robust admissions
(``achievable_mask(uncertainty=)``) and how many of them cross, the grid's upper bound on
what any sound certificate admits and the ratio. Delay row: envelope 110 V, 100 V/s, 20 steps,
the brute force of tests/unit/test_certificate_delay.py (24 adversarial V_G sequences).
"""

import sys
import time
from pathlib import Path

import numpy as np

_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(_ROOT / 'tests'))
sys.path.insert(0, str(_ROOT / 'tests' / 'unit'))
from robust_reference import grid_margins, plant_grid  # noqa: E402
from inv_certificate import achievable_mask, PlantUncertainty, GridEnvelope
from inv_certificate.domain import paper_domain
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS
P = PlantParams(); K = np.array(DEFAULT_GAIN).reshape(2, 2); TS = DEFAULT_TS
dom = paper_domain(); x0 = np.zeros(2)
ex = achievable_mask(P, dom, x0, K)
print(f'exact: {ex.sum()} admitted')
for r, l in ((0.0, 0.05), (0.0, 0.1), (0.3, 0.0), (0.3, 0.1)):
    u = PlantUncertainty.relative(P, r=r, l=l)
    t = time.perf_counter(); m = achievable_mask(P, dom, x0, K, uncertainty=u); dt = time.perf_counter() - t
    plants = plant_grid(*u.r, *u.l, 9, 9)
    mg_ex, _ = grid_margins(P.as_dict(), plants, K, TS, dom[ex], x0, steps=300, n_vg=2)
    mg, _ = grid_margins(P.as_dict(), plants, K, TS, dom[m], x0, steps=300, n_vg=2)
    ub = int((mg_ex >= 0).sum())
    print(f'R +-{r:.0%} L +-{l:.0%}: exact admissions crossing on a 9x9 grid {int((mg_ex<0).sum())}/{ex.sum()}; '
          f'robust admitted {m.sum()} (S {m.mean():.4f}), crossing {int((mg<0).sum())}/{m.sum()}; '
          f'grid bound {ub} (S {ub/len(dom):.4f}), ratio {m.sum()/ub:.3f}; mask {dt:.2f} s')
import test_certificate_delay as td
env = td.ENV
md = achievable_mask(P, dom, x0, K, envelope=env, delay=1)
me = achievable_mask(P, dom, x0, K, envelope=env)
cross_e = sum(td._worst_margin(x, x0) < 0 for x in dom[me])
cross_d = sum(td._worst_margin(x, x0) < 0 for x in dom[md])
print(f'delay 1, envelope 110 V 100 V/s 20 steps: envelope admissions crossing {cross_e}/{me.sum()}; delay admitted {md.sum()}, crossing {cross_d}/{md.sum()}')
