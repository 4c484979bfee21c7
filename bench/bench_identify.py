"""Identification of R and L (docs/identify.md): intervals, coverage and cost against data.

    ./run bench identify [--steps 1000 4000 16000] [--r 0.7] [--l 0.9] [--delay 0]
                         [--noise 2 2 0.05] [--seeds 20] [--certify]

Closed-loop runs of the ROS-free simulator (tests/identify_runs.py) whose true plant is
``R x r``, ``L x l`` of nominal, with bounded uniform sensor noise (P W, Q var, V_G V) and a
new random setpoint every 300 steps; the law computed with the nominal plant. For each run
length: the estimate, the 95 % box, its widths, the residual and the time; then the box's
coverage of the truth over ``--seeds`` independent runs of the shortest length. ``--certify``
(delay 0): the paper domain certified under the 99 % box identified from 2000 steps
(``achievable_mask(..., uncertainty=)``) and the admitted setpoints walked on the true plant
(``tests/robust_reference.py``): how many cross, beside the exact certificate's.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tests'))

from identify_runs import NOMINAL, simulate  # noqa: E402

from inv_core import PlantParams  # noqa: E402
from inv_core.defaults import DEFAULT_TS  # noqa: E402
from inv_identify.estimate import identify_recording  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--steps', type=int, nargs='+', default=[1000, 4000, 16000])
    ap.add_argument('--r', type=float, default=0.7, help='true R / nominal R')
    ap.add_argument('--l', type=float, default=0.9, help='true L / nominal L')
    ap.add_argument('--delay', type=int, choices=(0, 1), default=0)
    ap.add_argument('--noise', type=float, nargs=3, default=[2.0, 2.0, 0.05],
                    help='sensor error bounds P W, Q var, V_G V')
    ap.add_argument('--seeds', type=int, default=20, help='runs for the coverage')
    ap.add_argument('--certify', action='store_true',
                    help='certify the paper domain under the identified box (delay 0)')
    a = ap.parse_args(argv)
    true = PlantParams(r=NOMINAL.r * a.r, l=NOMINAL.l * a.l)
    print(f'true plant R = {true.r:.5g} ohm, L = {true.l * 1e3:.5g} mH (nominal '
          f'{NOMINAL.r:g} ohm, {NOMINAL.l * 1e3:g} mH), delay {a.delay}, noise {a.noise}')
    print('| steps | R (ohm) | 95 % box R | L (mH) | 95 % box L | residual W, var | '
          'delay chosen | truth in box | time |')
    print('|---|---|---|---|---|---|---|---|---|')
    for n in a.steps:
        meas, cmd, _ = simulate(true, n, delay=a.delay, noise=tuple(a.noise))
        t = time.perf_counter()
        b, _ = identify_recording(meas, cmd, DEFAULT_TS, NOMINAL.omega)
        dt = time.perf_counter() - t
        print(f'| {n} | {b.r:.5g} | [{b.r_interval[0]:.5g}, {b.r_interval[1]:.5g}] | '
              f'{b.l * 1e3:.5g} | [{b.l_interval[0] * 1e3:.5g}, {b.l_interval[1] * 1e3:.5g}] | '
              f'{b.residual_rms[0]:.3g}, {b.residual_rms[1]:.3g} | {b.delay} | '
              f'{"yes" if b.contains(true.r, true.l) else "NO"} | '
              f'{dt * 1e3:.0f} ms (both delays) |')
    hits, n = 0, min(a.steps)
    for seed in range(a.seeds):
        meas, cmd, _ = simulate(true, n, delay=a.delay, noise=tuple(a.noise), seed=1000 + seed)
        b, _ = identify_recording(meas, cmd, DEFAULT_TS, NOMINAL.omega, delay=a.delay)
        hits += b.contains(true.r, true.l)
    print(f'coverage: the 95 % box held the true plant in {hits} of {a.seeds} runs of {n} steps '
          f'({hits / max(a.seeds, 1):.2f}; the box is stated at >= 0.95)')
    if a.certify:
        certify_under_identified(true)
    return 0


def certify_under_identified(true):
    """The paper domain admitted under the identified 99 % box, walked on the true plant."""
    import numpy as np
    from robust_reference import grid_margins
    from inv_certificate import achievable_mask
    from inv_certificate.domain import paper_domain
    from inv_certificate.uncertainty import PlantUncertainty
    from inv_core.defaults import DEFAULT_GAIN
    meas, cmd, _ = simulate(true, 2000)
    b, _ = identify_recording(meas, cmd, DEFAULT_TS, NOMINAL.omega, delay=0, confidence=0.99)
    unc = PlantUncertainty(r=b.r_interval, l=b.l_interval)
    k = np.array(DEFAULT_GAIN).reshape(2, 2)
    dom, x0 = paper_domain(), np.zeros(2)
    plant = np.array([[true.r, true.l]])
    out = []
    for name, kw in (('exact (nominal plant)', {}), ('identified 99 % box', {'uncertainty': unc})):
        adm = achievable_mask(NOMINAL, dom, x0, k, ts=DEFAULT_TS, **kw)
        m, _ = grid_margins(NOMINAL.as_dict(), plant, k, DEFAULT_TS, dom[adm], x0, steps=400,
                            n_vg=9)
        out.append(f'{name}: {int(adm.sum())} admitted, {int(np.sum(m < 0))} cross on the '
                   f'true plant')
    print(f'certify under the box identified from 2000 steps (R [{unc.r[0]:.5g}, '
          f'{unc.r[1]:.5g}] ohm, L [{unc.l[0] * 1e3:.5g}, {unc.l[1] * 1e3:.5g}] mH): '
          + '; '.join(out))


if __name__ == '__main__':
    raise SystemExit(main())
