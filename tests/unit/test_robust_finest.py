"""The finest split of a single setpoint's robust certificate (``robust.FINEST``, 32 x 32
cells): what only it admits keeps every limit on a grid of plants of the box, and it is used.

Reference: ``tests/robust_reference.py`` (expm of each grid plant's block matrix, the law
written out with the nominal model, U at candidate V_G of every step and at the steady
state); nothing of the package under test.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from inv_certificate import PlantUncertainty, achievable_mask, certify
from inv_certificate import robust as rb
from inv_certificate.domain import paper_domain
from inv_core import PlantParams
from inv_core.defaults import DEFAULT_GAIN, DEFAULT_TS

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from robust_reference import grid_margins, plant_grid  # noqa: E402

P = PlantParams()
NOM = P.as_dict()
K0 = np.array(DEFAULT_GAIN).reshape(2, 2)
BOX = PlantUncertainty.relative(P, r=0.3, l=0.2)


def test_what_only_the_finest_split_admits_keeps_the_limits(monkeypatch):
    dom = paper_domain()
    finest = achievable_mask(P, dom, (0.0, 0.0), K0, uncertainty=BOX)
    monkeypatch.setattr(rb, 'FINEST', rb.REFINE[-1])      # the 16 x 16 level once more
    coarser = achievable_mask(P, dom, (0.0, 0.0), K0, uncertainty=BOX)
    monkeypatch.undo()
    assert not np.any(coarser & ~finest), 'a finer split lost an admission'
    only = dom[finest & ~coarser]
    assert only.shape[0] >= 10, f'the finest split admitted {only.shape[0]} more setpoints: ' \
                                'the test shows nothing'
    plants = plant_grid(*BOX.r, *BOX.l, 9, 9)
    margin, where = grid_margins(NOM, plants, K0, DEFAULT_TS, only, (0.0, 0.0), steps=300)
    i = int(np.argmin(margin))
    assert margin[i] >= 0.0, (f'{only[i].tolist()} admitted by the 32 x 32 split crosses a '
                              f'limit by {-margin[i]:.3g} V on plant {plants[int(where[i, 0])]} '
                              f'at step {int(where[i, 1])}')
    # certify decides these alike, and says it proved them for every plant of the box
    for x in only[:: max(1, only.shape[0] // 5)]:
        c = certify(P, x, (0.0, 0.0), K0, ts=DEFAULT_TS, uncertainty=BOX)
        assert c.admitted and 'every plant' in c.reason, c.reason
